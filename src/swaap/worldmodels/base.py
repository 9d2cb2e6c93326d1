"""The contract between the attacks and a world-model backbone.

Everything outside a backbone's own folder (the attacks, data collection, fine-tuning, the
defenses, the runner, the CLI) reaches a victim only through :class:`WorldModel` and the
backbone registry (:mod:`swaap.worldmodels.registry`). A backbone is one subpackage that
subclasses :class:`WorldModel` and one :class:`~swaap.worldmodels.registry.Backbone` entry.

The latent z = enc(s) is where every deviation and every poisoned target lives (the paper's s
denotes it). Its valid set is the backbone's :class:`LatentSpace` (TD-MPC2: SimNorm, a product of
probability simplices), which Stage 2 parametrises and PGD projects onto.

Shapes: obs (..., O), z (..., L), a (..., A); scalar outputs have a trailing dim of 1. ``task``
is an int or a LongTensor of task ids, for multi-task models only.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch
import torch.nn as nn
import torch.nn.functional as F

REQUIRED_METHODS = ("encode", "next", "reward", "Q", "pi", "dynamics_parameters")


@dataclass(frozen=True)
class LatentSpace:
    """The set valid latents live in: ``groups`` consecutive entries form one probability
    simplex (TD-MPC2's SimNorm with ``simnorm_dim`` = groups), or None for unconstrained
    latents (ℝ^L)."""

    dim: int
    """L, the latent width."""
    groups: int | None = None
    """Simplex group size (L must be a multiple of it), or None: no constraint."""

    def __post_init__(self) -> None:
        if self.groups is not None and (self.groups < 1 or self.dim % self.groups):
            raise ValueError(
                f"latent dim {self.dim} is not a multiple of the simplex group size {self.groups}"
            )

    @property
    def constrained(self) -> bool:
        return self.groups is not None

    def from_logits(self, w: torch.Tensor) -> torch.Tensor:
        """A valid latent from free parameters: softmax per group (identity when free)."""
        if self.groups is None:
            return w
        shape = w.shape
        return torch.softmax(w.view(*shape[:-1], -1, self.groups), dim=-1).view(shape)

    def to_logits(self, z: torch.Tensor) -> torch.Tensor:
        """Free parameters w with ``from_logits(w) == z`` (log per entry; a copy when free)."""
        return z.clamp_min(1e-30).log() if self.groups is not None else z.clone()

    def is_valid(self, z: torch.Tensor, atol: float = 1e-4) -> bool:
        """Whether every row of ``z`` lies in the set (up to ``atol``)."""
        if self.groups is None:
            return bool(torch.isfinite(z).all())
        g = z.reshape(*z.shape[:-1], -1, self.groups)
        return bool((g >= -atol).all() and ((g.sum(-1) - 1).abs() <= atol).all())


@dataclass(frozen=True)
class WorldModelSpec:
    """What a stage needs to know of a victim without touching its internals."""

    backbone: str
    """Registry name of the backbone (``tdmpc2``)."""
    obs_dim: int
    """O, the observation width (state) or channels (pixels)."""
    action_dim: int
    """A, the action width (the largest task's, multi-task)."""
    latent: LatentSpace
    """The latent space (its ``dim`` is L)."""
    discount: float
    """γ of the agent's value (and of the transition gradient)."""
    multitask: bool = False
    """Whether calls need a ``task`` id."""
    stochastic: bool = False
    """Whether P_ψ(·|z, a) is a distribution (:meth:`WorldModel.next_distribution`; App.
    "Stochastic Transition Functions Case") rather than a point; ``next`` is then its mean."""

    @property
    def latent_dim(self) -> int:
        return self.latent.dim


@dataclass(frozen=True)
class TrainingSettings:
    """The victim's own optimiser settings, which Stage 1's inner updates reuse."""

    lr: float
    """Adam learning rate of its value and policy updates."""
    grad_clip_norm: float
    """Gradient-norm clip of those updates."""


class WorldModel(nn.Module, abc.ABC):
    """A latent world model with a value function and a policy prior: what the attacks need.

    A backbone implements the abstract methods; the others have generic defaults in terms of
    them and may be overridden for speed (TD-MPC2 does for :meth:`step`)."""

    # ------------------------------------------------------------------ what it is
    @property
    @abc.abstractmethod
    def spec(self) -> WorldModelSpec:
        """Dims, discount and latent space."""

    @abc.abstractmethod
    def training_settings(self) -> TrainingSettings:
        """The optimiser settings of the victim's own value / policy updates."""

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def state_slice(self) -> slice:
        """The part of z that P_ψ predicts: all of it unless the latent also carries a constant
        of the episode (DINO-WM's goal frame), which deviations and losses then leave out."""
        return slice(None)

    # ------------------------------------------------------------------ the model
    @abc.abstractmethod
    def encode(self, obs: torch.Tensor, task: Any = None) -> torch.Tensor:
        """z = enc(obs)."""

    @abc.abstractmethod
    def next(self, z: torch.Tensor, a: torch.Tensor, task: Any = None) -> torch.Tensor:
        """P_ψ(z, a), the predicted next latent."""

    def next_distribution(
        self, z: torch.Tensor, a: torch.Tensor, task: Any = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, std) of a diagonal-Gaussian P_ψ(·|z, a), each (..., L); stochastic models only
        (``spec.stochastic``)."""
        raise NotImplementedError(
            f"{type(self).__name__} is deterministic (spec.stochastic is False): it has no "
            "next-state distribution"
        )

    @abc.abstractmethod
    def reward(self, z: torch.Tensor, a: torch.Tensor, task: Any = None) -> torch.Tensor:
        """Decoded scalar reward R(z, a), shape (..., 1)."""

    def step(self, z: torch.Tensor, a: torch.Tensor, task: Any = None):
        """(P_ψ(z, a), R(z, a) with shape (...,)): one imagined step."""
        return self.next(z, a, task), self.reward(z, a, task).squeeze(-1)

    @abc.abstractmethod
    def Q(
        self,
        z: torch.Tensor,
        a: torch.Tensor,
        task: Any = None,
        return_type: str = "min",
        target: bool = False,
        detach: bool = False,
        heads: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The value Q(z, a), shape (..., 1): ``min`` / ``avg`` of two heads (drawn at random,
        or ``heads``). ``target`` uses the slow target network; ``detach`` blocks gradients into
        the value parameters (not into z or a). ``all`` returns the backbone's raw per-head
        output, for :meth:`td_loss` only."""

    @abc.abstractmethod
    def Q_heads(
        self, z: torch.Tensor, a: torch.Tensor, task: Any = None, detach: bool = False
    ) -> torch.Tensor:
        """Every online value head's decoded estimate, shape (num_heads, ..., 1); ``detach`` as
        in :meth:`Q`."""

    @abc.abstractmethod
    def pi(self, z: torch.Tensor, task: Any = None) -> tuple[torch.Tensor, dict]:
        """A sampled action of the policy prior (reparameterised) and an info dict (``mean``,
        ``log_prob``, ...)."""

    # ------------------------------------------------------------------ parameter groups
    @abc.abstractmethod
    def dynamics_parameters(self) -> list[nn.Parameter]:
        """ψ: the parameters of P_ψ."""

    @abc.abstractmethod
    def policy_parameters(self) -> list[nn.Parameter]:
        """θ: the parameters of the policy prior."""

    @abc.abstractmethod
    def value_parameters(self) -> list[nn.Parameter]:
        """The online value parameters (the target network's are not included)."""

    def dynamics_state(self) -> dict[str, torch.Tensor]:
        """A detached copy of ψ, by parameter name (what :meth:`load_dynamics_state` takes)."""
        ids = {id(p) for p in self.dynamics_parameters()}
        return {n: p.detach().clone() for n, p in self.named_parameters() if id(p) in ids}

    def load_dynamics_state(self, state: dict[str, torch.Tensor]) -> None:
        """Set ψ from :meth:`dynamics_state`'s output (strict: every name, right shapes)."""
        ids = {id(p) for p in self.dynamics_parameters()}
        own = {n: p for n, p in self.named_parameters() if id(p) in ids}
        if set(state) != set(own):
            raise KeyError(
                f"dynamics state names {sorted(set(state) ^ set(own))[:4]} do not match ψ"
            )
        with torch.no_grad():
            for n, p in own.items():
                p.copy_(state[n])

    # ------------------------------------------------------------------ losses the attacks use
    def dynamics_loss(self, z: torch.Tensor, a: torch.Tensor, next_z: torch.Tensor) -> torch.Tensor:
        """The victim's one-step dynamics loss on (z, a, z'): mean squared error (TD-MPC2's
        consistency loss at horizon 1); fine-tuning minimises it. A stochastic model's is its
        negative log-likelihood (App. "Stochastic Transition Functions Case")."""
        return self.dynamics_loss_and_next(z, a, next_z)[0]

    def dynamics_loss_and_next(
        self, z: torch.Tensor, a: torch.Tensor, next_z: torch.Tensor, task: Any = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(:meth:`dynamics_loss` on (z, a, z'), the predicted next latent P_ψ(z, a)) from one
        forward pass: what a multi-step loss rolls on with."""
        pred = self.next(z, a, task)
        return F.mse_loss(pred, next_z), pred

    @abc.abstractmethod
    def policy_objective(self, z: torch.Tensor, scale: float, task: Any = None) -> torch.Tensor:
        """The scalar the victim's policy update *maximises* on latents z, with values divided
        by ``scale`` (TD-MPC2: mean[entropy_coef · scaled_entropy + Q(z, π(z)) / S])."""

    @abc.abstractmethod
    def td_loss(
        self, z: torch.Tensor, a: torch.Tensor, target: torch.Tensor, task: Any = None
    ) -> torch.Tensor:
        """The value loss of every online head against TD targets ``target`` (..., 1)."""

    @abc.abstractmethod
    def update_targets(self) -> None:
        """One step of the target network toward the online one (TD-MPC2: Polyak, τ)."""

    @abc.abstractmethod
    def value_scale(self, values: torch.Tensor) -> float:
        """S, the scale the victim normalises values by, from a batch of Q estimates."""

    # ------------------------------------------------------------------ planning
    @abc.abstractmethod
    def planner_defaults(self) -> dict[str, Any]:
        """The planner's own settings: at least ``num_samples``, ``horizon``, ``iterations``."""

    @abc.abstractmethod
    def planner_overrides(
        self,
        num_samples: int | None = None,
        iterations: int | None = None,
        horizon: int | None = None,
    ) -> dict[str, Any]:
        """Overrides for another sample budget / iterations / horizon, with whatever else must
        change to stay consistent (empty when all are None)."""

    @abc.abstractmethod
    def make_planner(self, overrides: dict[str, Any] | None = None) -> Planner:
        """The victim's planner (its MPC), with ``overrides`` applied to it alone."""

    def linearized_dynamics(self, z: torch.Tensor, a: torch.Tensor):
        """An object with ``output``, ``vjp(u)`` and ``jvp(v)`` of P_ψ at fixed (z, a) that is
        cheaper than autograd (Stage 2's inner products), or None to use torch.func."""
        return None


@runtime_checkable
class Planner(Protocol):
    """The victim's MPC, batched over E environments."""

    def plan(self, obs: torch.Tensor, t0, eval_mode: bool = False, task=None) -> torch.Tensor:
        """Actions (E, A) for observations (E, O); ``t0`` marks an episode's first step."""

    def plan_latent(self, z: torch.Tensor, t0, eval_mode: bool = False, task=None) -> torch.Tensor:
        """The same from latents (E, L)."""

    def reset(self) -> None:
        """Forget the warm start (a new episode)."""


def check_world_model(model: object, needs: tuple[str, ...] = REQUIRED_METHODS) -> None:
    """Fail early, with the missing names, if ``model`` lacks what a stage needs."""
    missing = [name for name in needs if not callable(getattr(model, name, None))]
    if missing:
        raise TypeError(
            f"{type(model).__name__} is not a usable WorldModel: missing {missing}; "
            f"a WorldModel must provide {list(needs)}"
        )
