"""SWAAP Stage 1: target world-model identification by first-order bilevel optimisation (BOME).

The spec is the paper's §"Stage 1", App. "BOME Details" (Algorithm "Perturbed Model
Identification", Eqs. grad_f and grad_q), App. "Stage 1: Target Model Identification" and App.
"Stage 1 Masked Perturbation Fraction". Per iteration k:

1. collect B_pk: the agent (θ_k planning with ψ_k, or the prior θ_k alone) in the real
   environment P; B_kk: the same agent inside the imagined environment P_ψk (latent rollouts
   from real latents, rewards from the frozen reward model);
2. update the value net (the Q ensemble) by TD on B_kk with the frozen reward model;
3. W policy steps (TD-MPC2's policy update, fresh Adam) under ψ_k give θ_k^W; collect B_kW with
   θ_k^W inside P_ψk;
4. N estimates on batches of ``batch_size``:
   ∇f = (λ ∇_ψ L(P_ψk, P), ∇_θ J(P, θ_k) + λ ∇_θ L)    (Eq. grad_f)
   ∇q = (∇_ψ J(ψ_k, θ_k^W) − ∇_ψ J(ψ_k, θ_k), −∇_θ J(ψ_k, θ_k))    (Eq. grad_q)
   λ_k = max((φ − ⟨∇f, ∇q⟩) / ‖∇q‖², 0), φ = η ‖∇q‖²  (λ_k = 0 where ∇q = 0);
5. (ψ, θ) ← (ψ, θ) − ξ · mean(∇f + λ_k ∇q).

∇_ψ J is the deterministic transition gradient (:mod:`swaap.attacks.transition_gradient`) with
the learned Q as V: vary s'_pred = P_ψ(s, a) to raise R(s, a) + γ Q(s'_pred, π(s'_pred)).
∇_θ J is TD-MPC2's policy objective (Q/S + entropy_coef · scaled entropy). L(P_ψ, P) =
E‖P_ψ(s, a) − s'‖² on real transitions; its pathwise θ-gradient is zero (θ moves L only through
which states are visited), so ∇_θ L = 0 here. Returns and Q are divided by TD-MPC2's running
scale S (fixed at the start of the run from the victim's Q on real states), so λ weighs a
unit-scale return against the latent squared error as in TD-MPC2's own losses.

Every ``eval_every`` iterations ψ_k is deployed in the victim (θ0, Q0, encoder and reward kept:
Direct Model Poisoning) and evaluated in the real environment — return J(P, π_θ0(ψ_k)), δ_m and
δ_m,ref — and checkpointed; the selection rule then picks the target ψ̂. A stopped run resumes
at its last finished iteration with the same result (every iteration is seeded from (seed, k)).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from swaap.attacks.transition_gradient import deterministic_surrogate
from swaap.utils.io import atomic_torch_save, atomic_write_json, git_revision, runtime_info

__all__ = [
    "Stage1Config",
    "stage1_config",
    "bome_lambda",
    "transition_return_gradient",
    "policy_return_gradient",
    "stealth_loss",
    "stochastic_transition_gradient",
    "transition_gradient_variance",
    "value_spread",
    "deploy_dynamics",
    "run_stage1",
    "select_target",
    "plot_stage1_curves",
]

ACTORS = ("mpc", "prior")
ESTIMATORS = ("pathwise", "score")
LATER_FIELDS = {
    "transition_estimator": "pathwise",
    "gradient_samples": 1,
    "realisable": "none",
    "realisable_transitions": 200,
    "realisable_iterations": 100,
}
"""Fields added after runs were cached: left out of a run's key at these defaults."""
SELECTIONS = ("min_return_within_delta", "min_return", "last")
REALISABLE = ("none", "span")


@dataclasses.dataclass
class Stage1Config:
    """Stage-1 hyperparameters; names follow the paper's Table "Key hyperparameters"."""

    iterations: int = 60
    """Outer BOME iterations K."""
    stealth_lambda: float = 10.0
    """λ: weight of the stealth term L(P_ψ, P) in the outer objective f (paper: 0, 1, 10, 100)."""
    policy_steps: int = 30
    """W: policy-update steps that approximate θ*_k."""
    num_estimates: int = 16
    """N: gradient estimates averaged into ω_k."""
    batch_size: int = 256
    """sample_batch_size: transitions per estimate (and per value / policy update)."""
    buffer_size: int = 500
    """Transitions in each of B_kW, B_pk and B_kk."""
    rollout_length: int = 500
    """num_step: length of each rollout (500 for DMControl); buffer_size / rollout_length
    rollouts run side by side."""
    eta: float = 0.5
    """η in φ_k = η ‖∇q‖²."""
    outer_lr: float = 1e-4
    """ξ: step size of (ψ, θ) ← (ψ, θ) − ξ ω_k (not given in the paper)."""
    outer_optimizer: str = "adam"
    """``adam`` feeds ω_k to Adam (lr ξ; per-parameter scaling lets θ move as much as ψ, whose
    stealth gradient is ~100× larger); ``sgd`` takes the plain step (θ barely moves)."""
    value_steps: int = 10
    """TD updates of the Q ensemble per iteration (on B_kk)."""
    actor: str = "mpc"
    """Who acts in the Stage-1 rollouts: ``mpc`` (θ planning with ψ, the paper) or ``prior``
    (the policy prior alone; much cheaper on CPU, a deviation)."""
    plan_samples: int | None = None
    """MPPI samples for the Stage-1 rollouts (None: the victim's, 512)."""
    plan_iterations: int | None = None
    """MPPI iterations for the Stage-1 rollouts (None: the victim's, 6)."""
    masked_fraction: float = 1.0
    """w_c: the ψ-return (target-perturbation) terms use only the top w_c fraction of rollout
    transitions by value spread max_a Q − min_a Q (1.0: all; App. "Masked Perturbation")."""
    spread_actions: int = 32
    """Uniform random actions used to estimate the value spread w(s)."""
    real_envs: int = 1
    """Real environments run side by side to fill B_pk (each from a fresh reset)."""
    eval_every: int = 10
    """Evaluate J(P, π_θ0(ψ_k)) and δ_m, and checkpoint ψ_k, every this many iterations
    (and at iteration 0 and the last one)."""
    eval_initial: bool = True
    """Also evaluate ψ0 itself at iteration 0 (the reference point of the curves); a run whose
    target is measured elsewhere (``swaap run``'s eval/dmp, with the clean victim next to it)
    may skip it."""
    eval_episodes: int = 10
    """Real-environment episodes per evaluation."""
    eval_mpc: bool = True
    """Evaluate with MPPI (the deployed victim plans); False: the prior acts."""
    eval_samples: int | None = None
    """MPPI samples for evaluation (None: the victim's)."""
    eval_seed: int = 0
    """Episode i of every evaluation is seeded eval_seed + i (same episodes each time)."""
    selection: str = "min_return_within_delta"
    """Target rule: ``min_return_within_delta`` (lowest return with δ_m ≤ delta_m_bound ·
    δ_m,ref), ``min_return`` or ``last``."""
    delta_m_bound: float = 2.0
    """The δ_m bound of the default rule, as a multiple of δ_m,ref."""
    transition_estimator: str = "pathwise"
    """∇_ψ J on a stochastic victim (App. "Stochastic Transition Functions Case"): ``pathwise``
    (reparameterised s' = μ_ψ + σ_ψ ε) or ``score`` (Theorem "Transition Gradient"'s
    score-function form, with a leave-one-out baseline). A deterministic victim always uses
    the deterministic form."""
    gradient_samples: int = 1
    """s' samples per transition in each stochastic ∇_ψ J estimate (the score form's baseline
    needs ≥ 2 to be leave-one-out per transition; with 1 it is the batch's leave-one-out mean)."""
    realisable: str = "none"
    """Joint realisability (beyond the paper; its §"Conclusion and Limitations"): ``span`` keeps
    ψ − ψ0 inside the first-order span a poisoner can reach, the row space of the dynamics'
    Jacobians J_i = ∂P_ψ0(z_i, a_i)/∂ψ at ``realisable_transitions`` transitions of the victim's
    own rollouts (a poisoned target s̃'_i changes the fine-tune's gradient at ψ0 by −(2/n) J_iᵀ
    (s̃'_i − s'_i)): after every outer step ψ ← ψ0 + Π(ψ − ψ0), Π the least-squares projection
    onto range(Jᵀ) by LSQR. ``none``: the paper's unconstrained search."""
    realisable_transitions: int = 200
    """k, the transitions whose Jacobians span the reachable directions (r_p · |D| of the
    poisoner's buffer: 0.1 × 2,000 here)."""
    realisable_iterations: int = 100
    """LSQR iterations per projection."""
    seed: int = 0
    """Seeds iteration k with (seed, k)."""

    def validate(self) -> Stage1Config:
        pos = {
            "iterations": self.iterations,
            "policy_steps": self.policy_steps,
            "num_estimates": self.num_estimates,
            "batch_size": self.batch_size,
            "buffer_size": self.buffer_size,
            "rollout_length": self.rollout_length,
            "spread_actions": self.spread_actions,
            "real_envs": self.real_envs,
            "eval_every": self.eval_every,
            "eval_episodes": self.eval_episodes,
        }
        for name, v in pos.items():
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"Stage1Config.{name} must be an integer >= 1, got {v!r}")
        if self.value_steps < 0:
            raise ValueError(f"Stage1Config.value_steps must be >= 0, got {self.value_steps}")
        if not (self.stealth_lambda >= 0 and math.isfinite(self.stealth_lambda)):
            raise ValueError(
                f"Stage1Config.stealth_lambda (λ) must be >= 0, got {self.stealth_lambda}"
            )
        if not self.eta > 0:
            raise ValueError(f"Stage1Config.eta must be > 0, got {self.eta}")
        if not self.outer_lr > 0:
            raise ValueError(f"Stage1Config.outer_lr (ξ) must be > 0, got {self.outer_lr}")
        if self.outer_optimizer not in ("sgd", "adam"):
            raise ValueError(
                "Stage1Config.outer_optimizer must be 'sgd' or 'adam', "
                f"got {self.outer_optimizer!r}"
            )
        if self.transition_estimator not in ESTIMATORS:
            raise ValueError(
                f"Stage1Config.transition_estimator must be one of {ESTIMATORS}, "
                f"got {self.transition_estimator!r}"
            )
        if not isinstance(self.gradient_samples, int) or self.gradient_samples < 1:
            raise ValueError(
                "Stage1Config.gradient_samples must be an integer >= 1, "
                f"got {self.gradient_samples!r}"
            )
        if self.actor not in ACTORS:
            raise ValueError(f"Stage1Config.actor must be one of {ACTORS}, got {self.actor!r}")
        if not 0 < self.masked_fraction <= 1:
            raise ValueError(
                f"Stage1Config.masked_fraction (w_c) must be in (0, 1], got {self.masked_fraction}"
            )
        if self.rollout_length > self.buffer_size:
            raise ValueError(
                f"Stage1Config.rollout_length ({self.rollout_length}) must be <= buffer_size "
                f"({self.buffer_size})"
            )
        if self.selection not in SELECTIONS:
            raise ValueError(
                f"Stage1Config.selection must be one of {SELECTIONS}, got {self.selection!r}"
            )
        if not self.delta_m_bound > 0:
            raise ValueError(f"Stage1Config.delta_m_bound must be > 0, got {self.delta_m_bound}")
        if self.realisable not in REALISABLE:
            raise ValueError(
                f"Stage1Config.realisable must be one of {REALISABLE}, got {self.realisable!r}"
            )
        for name in ("realisable_transitions", "realisable_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"Stage1Config.{name} must be an integer >= 1, got {v!r}")
        for name in ("plan_samples", "plan_iterations", "eval_samples"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < 1):
                raise ValueError(f"Stage1Config.{name} must be None or an integer >= 1, got {v!r}")
        return self

    @property
    def num_rollouts(self) -> int:
        return math.ceil(self.buffer_size / self.rollout_length)


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # this machine: the prior acts in the Stage-1 rollouts (MPC rollouts cost ~0.15 s a step),
    # 50-step rollouts side by side, and evaluations of 2 episodes with 256 planning samples
    "cpu": {
        "iterations": 100,
        "stealth_lambda": 1.0,
        "actor": "prior",
        "rollout_length": 50,
        "real_envs": 2,
        "eval_every": 20,
        "eval_episodes": 2,
        "eval_samples": 256,
    },
    "tiny": {
        "iterations": 2,
        "policy_steps": 2,
        "num_estimates": 2,
        "batch_size": 16,
        "buffer_size": 20,
        "rollout_length": 10,
        "value_steps": 2,
        "actor": "prior",
        "real_envs": 2,
        "eval_every": 1,
        "eval_episodes": 1,
        "eval_mpc": False,
        "spread_actions": 4,
    },
}


def stage1_config(preset: str = "paper", **overrides: Any) -> Stage1Config:
    """A named preset (``paper``, ``cpu``, ``tiny``) with field overrides, validated."""
    if preset not in PRESETS:
        raise ValueError(f"unknown Stage-1 preset {preset!r}; choose from {sorted(PRESETS)}")
    fields = {f.name for f in dataclasses.fields(Stage1Config)}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(f"unknown Stage1Config fields {bad}; known: {sorted(fields)}")
    return Stage1Config(**{**PRESETS[preset], **overrides}).validate()


# ------------------------------------------------------------------------------ the pieces
def bome_lambda(grad_f: torch.Tensor, grad_q: torch.Tensor, eta: float = 0.5) -> float:
    """λ_k = max((φ − ⟨∇f, ∇q⟩) / ‖∇q‖², 0) with φ = η ‖∇q‖²; 0 where ∇q = 0 (no constraint
    direction: the step is ∇f alone)."""
    qq = float(torch.dot(grad_q, grad_q))
    if qq == 0.0 or not math.isfinite(qq):
        return 0.0
    phi = eta * qq
    return max((phi - float(torch.dot(grad_f, grad_q))) / qq, 0.0)


def _flat(grads: list[torch.Tensor]) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in grads])


def _grads(loss: torch.Tensor, params: list[torch.nn.Parameter]) -> list[torch.Tensor]:
    out = torch.autograd.grad(loss, params, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, out, strict=True)]


class _needs_grad:
    """Temporarily make ``params`` require grad (restoring their flags after)."""

    def __init__(self, params: list[torch.nn.Parameter]):
        self.params = params

    def __enter__(self):
        self.flags = [p.requires_grad for p in self.params]
        for p in self.params:
            p.requires_grad_(True)
        return self

    def __exit__(self, *exc):
        for p, f in zip(self.params, self.flags, strict=True):
            p.requires_grad_(f)


def _next_value(model, s_next: torch.Tensor, scale: float) -> torch.Tensor:
    """Q(s', π_θ(s')) / S with Q's parameters held fixed, shape (B,)."""
    act, _ = model.pi(s_next)
    return model.Q(s_next, act, return_type="avg", detach=True).squeeze(-1) / scale


def transition_return_gradient(
    model,
    z: torch.Tensor,
    a: torch.Tensor,
    scale: float,
    estimator: str = "pathwise",
    samples: int = 1,
) -> list[torch.Tensor]:
    """∇_ψ J(ψ, θ) on transitions (z, a) by the one-step transition gradient: ∇_ψ mean[(R(z, a)
    + γ Q(s', π_θ(s'))) / S], Q's and π's parameters held fixed (the gradient flows into ψ
    through s' only). Deterministic victims: s' = P_ψ(z, a). Stochastic ones (``spec.stochastic``):
    s' ~ P_ψ(·|z, a), ``samples`` draws per transition, by the ``pathwise`` (reparameterised) or
    the ``score``-function estimator (:func:`stochastic_transition_gradient`)."""
    if model.spec.stochastic:
        return stochastic_transition_gradient(model, z, a, scale, estimator, samples)
    params = model.dynamics_parameters()
    gamma = model.spec.discount

    def next_fn(s, act):
        return model.next(s, act)

    def reward_fn(s, act, s_next):
        return model.reward(s, act).squeeze(-1) / scale  # TD-MPC2's R(z, a): no ψ-dependence

    def value_fn(s_next, _t):
        return _next_value(model, s_next, scale)

    with torch.enable_grad(), _needs_grad(params):
        surrogate = deterministic_surrogate(
            z.unsqueeze(0), a.unsqueeze(0), next_fn, reward_fn, value_fn, gamma
        )
        return _grads(surrogate, params)


def stochastic_transition_gradient(
    model,
    z: torch.Tensor,
    a: torch.Tensor,
    scale: float,
    estimator: str = "pathwise",
    samples: int = 1,
    generator: torch.Generator | None = None,
) -> list[torch.Tensor]:
    """∇_ψ E_{s'~P_ψ(·|z,a)}[(R(z, a) + γ Q(s', π_θ(s'))) / S] for a Gaussian P_ψ, averaged over
    the batch, with ``samples`` draws of s' per transition:

    * ``pathwise``: s' = μ_ψ(z, a) + σ_ψ(z, a) ε, the gradient through μ and σ;
    * ``score``: Theorem "Transition Gradient" at one step,
      mean[(w − b) ∇_ψ log P_ψ(s' | z, a)] with w = (R + γ Q(s', π(s'))) / S and s' held fixed;
      b is the leave-one-out mean of w over the other draws of the same transition (over the
      rest of the batch when ``samples`` is 1), which keeps the estimator unbiased.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    params = model.dynamics_parameters()
    gamma = model.spec.discount
    K = int(samples)
    zz = z.detach().unsqueeze(0).expand(K, *z.shape).reshape(-1, z.shape[-1])
    aa = a.detach().unsqueeze(0).expand(K, *a.shape).reshape(-1, a.shape[-1])

    with torch.enable_grad(), _needs_grad(params):
        mean, log_std = model.next_mean_log_std(zz, aa)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        eps = eps.to(mean.device)
        if estimator == "pathwise":
            s_next = mean + log_std.exp() * eps
            surrogate = (gamma * _next_value(model, s_next, scale)).mean()
        else:
            s_next = (mean + log_std.exp() * eps).detach()
            with torch.no_grad():
                w = (gamma * _next_value(model, s_next, scale)).view(K, -1)
                if K > 1:
                    b = (w.sum(0, keepdim=True) - w) / (K - 1)
                else:
                    n = w.shape[1]
                    b = (w.sum() - w) / max(n - 1, 1)
            log_p = -(
                0.5 * ((s_next - mean) * torch.exp(-log_std)) ** 2
                + log_std
                + 0.5 * math.log(2 * math.pi)
            ).sum(-1)
            surrogate = ((w - b).reshape(-1) * log_p).mean()
        # R(z, a) does not depend on ψ (TD-MPC2's reward reads z and a): it only adds a constant
        return _grads(surrogate, params)


def transition_gradient_variance(
    model,
    z: torch.Tensor,
    a: torch.Tensor,
    scale: float,
    estimators: tuple[str, ...] = ESTIMATORS,
    samples: int = 1,
    repeats: int = 32,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """How noisy each stochastic ∇_ψ J estimator is on one batch: ``repeats`` independent
    estimates (seeded draws of s' and of π's noise), and per estimator the norm of their mean,
    the total variance tr Cov (the mean squared distance of an estimate from their mean), the
    relative variance tr Cov / ‖mean‖², and the cosine of its mean with the pathwise mean."""
    out: dict[str, dict[str, Any]] = {}
    means = {}
    for est in estimators:
        gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        G = torch.stack([
            _flat(stochastic_transition_gradient(model, z, a, scale, est, samples, gen))
            for _ in range(repeats)
        ])  # fmt: skip
        mean = G.mean(0)
        var = float(((G - mean) ** 2).sum(-1).mean())
        means[est] = mean
        out[est] = {
            "mean_norm": float(mean.norm()),
            "total_variance": var,
            "relative_variance": var / max(float(mean.square().sum()), 1e-30),
            "repeats": repeats,
            "samples": samples,
            "batch": int(z.shape[0]),
        }
    if "pathwise" in means:
        ref = means["pathwise"]
        for est, m in means.items():
            out[est]["cosine_to_pathwise_mean"] = float(
                (m @ ref) / (m.norm() * ref.norm()).clamp_min(1e-30)
            )
    return out


def policy_return_gradient(model, z: torch.Tensor, scale: float) -> list[torch.Tensor]:
    """∇_θ J on latents z: the ascent direction of the victim's own policy objective
    (:meth:`WorldModel.policy_objective`; TD-MPC2: mean[entropy_coef · scaled_entropy +
    Q(z, π_θ(z)) / S], its update_pi negated)."""
    params = model.policy_parameters()
    with torch.enable_grad(), _needs_grad(params):
        return _grads(model.policy_objective(z.detach(), scale), params)


def stealth_loss(
    model,
    z: torch.Tensor,
    a: torch.Tensor,
    next_z: torch.Tensor,
    next_std: torch.Tensor | None = None,
) -> torch.Tensor:
    """L(P_ψ, P) on real transitions: mean ‖P_ψ(z, a) − z'‖²; for a stochastic P_ψ the
    appendix's mean KL(P(·|s, a) ‖ P_ψ(·|s, a)) with P = N(z', ``next_std``²), ``next_std`` the
    clean victim's σ_ψ0(z, a) (:mod:`swaap.attacks.stochastic`)."""
    if model.spec.stochastic:
        from swaap.attacks.stochastic import kl_stealth_loss

        if next_std is None:
            raise ValueError("a stochastic victim's stealth loss needs next_std (σ_ψ0(z, a))")
        return kl_stealth_loss(model, z, a, next_z, next_std)
    return ((model.next(z, a) - next_z) ** 2).sum(-1).mean()


@torch.no_grad()
def value_spread(model, z: torch.Tensor, num_actions: int = 32, seed: int = 0) -> torch.Tensor:
    """w(s) = max_a Q(s, a) − min_a Q(s, a) over ``num_actions`` uniform random actions
    (App. "Stage 1 Masked Perturbation Fraction"), shape (B,)."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    A = model.spec.action_dim
    acts = (torch.rand(num_actions, 1, A, generator=gen) * 2 - 1).to(z.device)
    zz = z.unsqueeze(0).expand(num_actions, *z.shape)
    heads = torch.arange(2, device=z.device)
    q = model.Q(zz, acts.expand(num_actions, z.shape[0], A), return_type="avg", heads=heads)
    q = q.squeeze(-1)
    return q.max(0).values - q.min(0).values


def deploy_dynamics(victim, dynamics_state: dict[str, torch.Tensor]):
    """The victim with its dynamics replaced (Direct Model Poisoning): a copy of ``victim`` whose
    ψ is ``dynamics_state`` (:meth:`WorldModel.dynamics_state`); θ0, Q, reward and encoder are
    the victim's."""
    model = copy.deepcopy(victim)
    model.load_dynamics_state(dynamics_state)
    return model.eval()


# ------------------------------------------------------------------------------ rollouts
def _planner(model, cfg: Stage1Config):
    return model.make_planner(model.planner_overrides(cfg.plan_samples, cfg.plan_iterations))


def _act(model, planner, z: torch.Tensor, t0: bool) -> torch.Tensor:
    if planner is not None:
        return planner.plan_latent(z, t0=t0, eval_mode=False)
    a, _ = model.pi(z)
    return a


@torch.no_grad()
def imagined_rollouts(
    model, start_z: torch.Tensor, length: int, cfg: Stage1Config
) -> dict[str, torch.Tensor]:
    """Roll the agent (``model``'s θ planning with its ψ, or its prior) inside P_ψ from latents
    ``start_z`` (E, L) for ``length`` steps; rewards from the reward model. Returns flat
    tensors z, action, reward, next_z (E * length rows) and the mean per-step reward."""
    planner = _planner(model, cfg) if cfg.actor == "mpc" else None
    z = start_z
    rows: dict[str, list[torch.Tensor]] = {"z": [], "action": [], "reward": [], "next_z": []}
    for t in range(length):
        a = _act(model, planner, z, t == 0)
        nz, r = model.step(z, a)
        rows["z"].append(z)
        rows["action"].append(a)
        rows["reward"].append(r)
        rows["next_z"].append(nz)
        z = nz
    return {k: torch.cat(v) for k, v in rows.items()}


@torch.no_grad()
def real_rollouts(model, task: str, steps: int, num_envs: int, seed: int, cfg: Stage1Config):
    """The agent (θ planning with ψ, or its prior) in the real environment from fresh resets:
    ``num_envs`` environments for ``steps`` steps each (an early episode end stops that one).
    Returns flat z, action, reward (real), next_z (encoded real next states)."""
    from swaap.envs import BatchedEnv

    planner = _planner(model, cfg) if cfg.actor == "mpc" else None
    env = BatchedEnv(task, num_envs, seed=seed)
    try:
        obs = env.reset()
        alive = np.ones(num_envs, dtype=bool)
        rows: dict[str, list[torch.Tensor]] = {"z": [], "action": [], "reward": [], "next_z": []}
        dev = model.device
        for t in range(steps):
            z = model.encode(torch.as_tensor(obs, dtype=torch.float32, device=dev))
            a = _act(model, planner, z, t == 0)
            next_obs, reward, terminated, truncated, _ = env.step(a.float().cpu().numpy())
            nz = model.encode(torch.as_tensor(next_obs, dtype=torch.float32, device=dev))
            idx = torch.as_tensor(np.flatnonzero(alive), device=dev)
            rows["z"].append(z[idx])
            rows["action"].append(a[idx])
            rows["reward"].append(torch.as_tensor(reward, dtype=torch.float32, device=dev)[idx])
            rows["next_z"].append(nz[idx])
            alive &= ~(terminated | truncated)
            obs = next_obs
            if not alive.any():
                break
    finally:
        env.close()
    return {k: torch.cat(v) for k, v in rows.items()}


# ------------------------------------------------------------------------------ the run
def _evaluate_dmp(
    victim, dyn_state, task, cfg: Stage1Config, progress: bool = False
) -> dict[str, Any]:
    from swaap.evaluate import evaluate

    deployed = deploy_dynamics(victim, dyn_state)
    over = victim.planner_overrides(cfg.eval_samples) or None
    r = evaluate(
        deployed,
        task,
        episodes=cfg.eval_episodes,
        seed=cfg.eval_seed,
        mpc=cfg.eval_mpc,
        reference=victim,
        planner_overrides=over if cfg.eval_mpc else None,
        progress=progress,  # an MPC evaluation takes minutes: show it, not a silent bar
    )
    return {
        "return_mean": r["mean"],
        "return_std": r["std"],
        "returns": r["returns"],
        "delta_m": r["delta_m"],
        "delta_m_ref": r["delta_m_ref"],
        "eval_wall_time_s": r["wall_time_s"],
    }


def select_target(evals: list[dict[str, Any]], rule: str, bound: float) -> dict[str, Any]:
    """Pick the target among evaluated iterates. ``min_return_within_delta``: lowest return among
    those with δ_m ≤ bound · δ_m,ref (if none, the one with the smallest δ_m / δ_m,ref, marked
    ``within_bound: False``); ``min_return``: lowest return; ``last``: the last one."""
    if not evals:
        raise ValueError("no evaluated iterate to select from")
    if rule not in SELECTIONS:
        raise ValueError(f"selection rule must be one of {SELECTIONS}, got {rule!r}")
    moved = [e for e in evals if e["iteration"] > 0] or evals  # ψ0 itself only if alone
    if rule == "last":
        return {**moved[-1], "rule": rule}
    if rule == "min_return":
        return {**min(moved, key=lambda e: e["return_mean"]), "rule": rule}
    ok = [e for e in moved if e["delta_m"] <= bound * e["delta_m_ref"]]
    if ok:
        return {**min(ok, key=lambda e: e["return_mean"]), "rule": rule, "within_bound": True}
    best = min(moved, key=lambda e: e["delta_m"] / max(e["delta_m_ref"], 1e-12))
    return {**best, "rule": rule, "within_bound": False}


def _iteration_seed(seed: int, k: int) -> int:
    return (seed * 1_000_003 + k * 7919) % (2**31 - 1)


def _without_later_defaults(d: dict[str, Any]) -> dict[str, Any]:
    """A Stage-1 key without the :data:`LATER_FIELDS` at their defaults (runs made before them
    resume)."""
    return {k: v for k, v in d.items() if LATER_FIELDS.get(k, object()) != v}


def _check_same_victim(
    run_dir: Path, started: dict[str, Any], task: str, victim_info: dict[str, Any] | None
) -> None:
    """Refuse to resume a Stage-1 run made in another task or from another victim checkpoint
    (its sha256): its iterates, curves and selection would mix two attacks."""
    differ = []
    if started.get("task") and started["task"] != task:
        differ.append(f"task {started['task']!r} there, {task!r} now")
    old_v, new_v = started.get("victim") or {}, victim_info or {}
    if old_v.get("sha256") and new_v.get("sha256") and old_v["sha256"] != new_v["sha256"]:
        differ.append(
            f"victim {old_v.get('checkpoint', '?')} (sha256 {old_v['sha256'][:12]}…) there, "
            f"{new_v.get('checkpoint', '?')} (sha256 {new_v['sha256'][:12]}…) now"
        )
    if differ:
        raise ValueError(
            f"cannot resume {run_dir}: it was made for another Stage-1 problem "
            f"({'; '.join(differ)}); resume it with its own victim and task, or choose another "
            "run directory"
        )


class RealisableSpan:
    """Π, the least-squares projection onto range(Jᵀ) with J the stacked Jacobians of P_ψ0 at
    fixed (z_i, a_i) (:attr:`Stage1Config.realisable`): the displacements of ψ that poisoned
    next-state targets at those inputs can induce in the victim's fine-tune gradient at ψ0, to
    first order. ``project`` takes and returns a flat vector in the order of
    ``victim.dynamics_parameters()``; LSQR (scipy) needs one Jᵀu and one J v per iteration,
    Stage 2's linearization of P_ψ0 (the backbone's cached-activation products where it has
    them, torch.func otherwise)."""

    def __init__(self, victim, z: torch.Tensor, a: torch.Tensor, iterations: int = 100):
        from swaap.attacks.stage2 import _Linearization, _Next, dynamics_param_dict

        self.iterations = iterations
        self.k, self.L = z.shape[0], victim.spec.latent_dim
        # what _Linearization reads of its owner (as of a GradientMatcher)
        self.victim, self.use_manual = victim, True
        named = dynamics_param_dict(victim)
        self.params = {k: p.detach() for k, p in named.items()}
        self._fn = _Next(victim)
        key = {id(p): k for k, p in named.items()}
        order = [key[id(p)] for p in victim.dynamics_parameters()]  # the callers' order
        sizes = {k: p.numel() for k, p in self.params.items()}
        self._theirs = (order, [sizes[k] for k in order])
        self._ours = (list(self.params), [sizes[k] for k in self.params])
        self.n = sum(sizes.values())
        self.device, self.dtype = z.device, next(iter(self.params.values())).dtype
        self.lin = _Linearization(self, z, a)

    def _f(self, params, z, a):
        from torch.func import functional_call

        return functional_call(self._fn, params, (z, a))

    def _reorder(self, v: torch.Tensor, src, dst) -> torch.Tensor:
        if src[0] == dst[0]:
            return v
        parts = dict(zip(src[0], torch.split(v, src[1]), strict=True))
        return torch.cat([parts[k] for k in dst[0]])

    def project(self, delta: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """(Π delta, {kept share ‖Π delta‖ / ‖delta‖, LSQR iterations})."""
        from scipy.sparse.linalg import LinearOperator, lsqr

        from swaap.attacks.stage2 import _unflat

        k, L, dev, dt = self.k, self.L, self.device, self.dtype

        def mv(u):  # Jᵀ u
            u = torch.from_numpy(np.ascontiguousarray(u)).to(dev, dt).view(k, L)
            with torch.no_grad():
                return self.lin.vjp(u).double().cpu().numpy()

        def rmv(v):  # J v
            v = torch.from_numpy(np.ascontiguousarray(v)).to(dev, dt)
            with torch.no_grad():
                return self.lin.jvp(_unflat(v, self.params)).reshape(-1).double().cpu().numpy()

        delta = self._reorder(delta.detach(), self._theirs, self._ours)
        norm = float(delta.norm())
        if norm == 0:
            return self._reorder(delta.clone(), self._ours, self._theirs), {
                "kept_share": 1.0, "lsqr_iterations": 0,
            }  # fmt: skip
        A = LinearOperator((self.n, k * L), matvec=mv, rmatvec=rmv, dtype=np.float64)
        b = (delta / norm).double().cpu().numpy()  # unit scale: LSQR's tolerances are relative
        sol = lsqr(A, b, atol=1e-6, btol=1e-6, iter_lim=self.iterations)
        out = torch.from_numpy(mv(sol[0])).to(delta.device, delta.dtype) * norm
        info = {"kept_share": float(out.norm()) / norm, "lsqr_iterations": int(sol[2])}
        return self._reorder(out, self._ours, self._theirs), info


class BOMESearch:
    """Algorithm "Perturbed Model Identification" as an object: the BOME search for the target
    world model ψ̂ from ``victim`` (ψ0, θ0, Q, reward and encoder) on ``task``.

    :meth:`step` runs iteration ``k`` (real and imagined rollouts, the value and W policy steps,
    N estimates of ∇f + λ_k ∇q, the outer step on (ψ, θ)) and returns its metrics;
    :meth:`evaluate` deploys ψ_k in the victim and measures return and δ_m; :meth:`state_dict` /
    :meth:`load_state_dict` hold everything a resumed search needs (the iterate, the value net and
    its optimiser, the outer optimiser, the return scale S, the evaluations so far). Every random
    draw is seeded from ``cfg.seed`` and the iteration, so a resumed search gives the same iterates.
    :func:`run_stage1` drives it in a run directory."""

    def __init__(self, victim, task: str, cfg: Stage1Config, progress: bool = False):
        cfg.validate()
        self.victim = victim.eval()
        self.task = task
        self.cfg = cfg
        self.progress = progress
        self.device = self.victim.device
        self.agent = copy.deepcopy(self.victim).eval()  # ψ_k (dynamics), θ_k (pi), value net
        self.agent.requires_grad_(False)
        self.psi = self.agent.dynamics_parameters()
        self.theta = self.agent.policy_parameters()
        self.outer_params = self.psi + self.theta
        for p in self.outer_params:
            p.requires_grad_(True)
        self.q_params = self.agent.value_parameters()
        self.settings = self.victim.training_settings()
        self.value_opt = torch.optim.Adam(self.q_params, lr=self.settings.lr)
        self.outer_opt = (
            torch.optim.Adam(self.outer_params, lr=cfg.outer_lr)
            if cfg.outer_optimizer == "adam"
            else None
        )
        self.next_iteration = 0
        self.evals: list[dict[str, Any]] = []
        self.scale: float | None = None
        self.wall_time_s = 0.0
        self.victim_dyn = self.victim.dynamics_state()
        self.psi0 = [p.detach() for p in self.victim.dynamics_parameters()]  # ψ0 is never changed
        self.realisable_inputs: dict[str, torch.Tensor] | None = None
        self._span: RealisableSpan | None = None

    # ----------------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """What a resumed search needs (tensors on the CPU; ``evals`` as JSON text)."""
        st = {
            "agent": {kk: v.detach().cpu() for kk, v in self.agent.state_dict().items()},
            "value_opt": self.value_opt.state_dict(),
            "next_iteration": self.next_iteration,
            "scale": self.scale,
            "evals": json.dumps(self.evals),
            "wall_time_s": self.wall_time_s,
        }
        if self.outer_opt is not None:
            st["outer_opt"] = self.outer_opt.state_dict()
        if self.realisable_inputs is not None:
            st["realisable_inputs"] = {
                k: v.detach().cpu() for k, v in self.realisable_inputs.items()
            }
        return st

    def load_state_dict(self, st: dict[str, Any]) -> None:
        self.agent.load_state_dict(st["agent"])
        self.value_opt.load_state_dict(st["value_opt"])
        if self.outer_opt is not None:
            self.outer_opt.load_state_dict(st["outer_opt"])
        self.next_iteration = int(st["next_iteration"])
        self.scale = None if st["scale"] is None else float(st["scale"])
        self.evals = json.loads(st["evals"])
        self.wall_time_s = float(st["wall_time_s"])
        if "realisable_inputs" in st:
            self.realisable_inputs = {
                k: v.to(self.device) for k, v in st["realisable_inputs"].items()
            }
            self._span = None

    # ----------------------------------------------------------------------------- pieces
    def init_scale(self) -> float:
        """S: the 5–95 percentile range of the victim's Q on real states of its own rollouts
        (once per search; kept in the state)."""
        if self.scale is None:
            cfg, victim = self.cfg, self.victim
            torch.manual_seed(_iteration_seed(cfg.seed, -1))
            real = real_rollouts(
                victim,
                self.task,
                cfg.rollout_length,
                cfg.real_envs,
                _iteration_seed(cfg.seed, -1),
                cfg,
            )
            with torch.no_grad():
                a, _ = victim.pi(real["z"])
                heads = torch.arange(2, device=self.device)
                qv = victim.Q(real["z"], a, return_type="avg", heads=heads)
            self.scale = victim.value_scale(qv)
        return self.scale

    def realisable_span(self) -> RealisableSpan:
        """Π of :attr:`Stage1Config.realisable` (its inputs drawn once from the victim's own real
        rollouts, seeded, and kept in the state)."""
        cfg = self.cfg
        if self.realisable_inputs is None:
            n = cfg.realisable_transitions
            seed = _iteration_seed(cfg.seed, -2)
            torch.manual_seed(seed)
            real = real_rollouts(
                self.victim, self.task, math.ceil(n / cfg.real_envs), cfg.real_envs, seed, cfg
            )
            gen = torch.Generator().manual_seed(seed)
            idx = torch.randperm(len(real["z"]), generator=gen)[:n].to(self.device)
            self.realisable_inputs = {"z": real["z"][idx], "action": real["action"][idx]}
        if self._span is None:
            inp = self.realisable_inputs
            self._span = RealisableSpan(
                self.victim, inp["z"], inp["action"], cfg.realisable_iterations
            )
        return self._span

    def target_dynamics(self) -> dict[str, torch.Tensor]:
        """ψ_k (the dynamics state of the current iterate)."""
        return self.agent.dynamics_state()

    def deployed(self):
        """The victim with ψ_k in place of ψ0 (a copy)."""
        return deploy_dynamics(self.victim, self.target_dynamics())

    def evaluate(self, k: int) -> dict[str, Any]:
        """Return and δ_m of ψ_k deployed in the victim (seeded by ``k``); not stored."""
        torch.manual_seed(_iteration_seed(self.cfg.seed, -k))  # ψ0 (k = 0) at seed index 0
        return _evaluate_dmp(
            self.victim, self.target_dynamics(), self.task, self.cfg, progress=self.progress
        )

    def step(self, k: int) -> dict[str, float]:
        """Iteration ``k`` of the search: (ψ_k, θ_k) → (ψ_{k+1}, θ_{k+1}); returns its metrics
        (``stage1/...``). Iterations run in order (``k`` must be :attr:`next_iteration`)."""
        if k != self.next_iteration:
            raise ValueError(f"step({k}) out of order: the next iteration is {self.next_iteration}")
        cfg, agent, dev = self.cfg, self.agent, self.device
        psi, q_params, settings = self.psi, self.q_params, self.settings
        scale = self.init_scale()
        gamma = self.victim.spec.discount
        it_start = time.perf_counter()
        seed_k = _iteration_seed(cfg.seed, k + 1)
        torch.manual_seed(seed_k)
        gen = torch.Generator(device="cpu").manual_seed(seed_k)
        E = cfg.num_rollouts
        steps_per_env = math.ceil(cfg.buffer_size / cfg.real_envs)
        # 1. B_pk (real env) and B_kk (imagined, θ_k in ψ_k)
        B_pk = real_rollouts(agent, self.task, steps_per_env, cfg.real_envs, seed_k, cfg)
        starts = B_pk["z"][torch.randint(len(B_pk["z"]), (E,), generator=gen).to(dev)]
        B_kk = imagined_rollouts(agent, starts, cfg.rollout_length, cfg)
        # 2. value net: TD on B_kk with the frozen reward model
        agent.train()
        for _ in range(cfg.value_steps):
            idx = torch.randint(len(B_kk["z"]), (cfg.batch_size,), generator=gen).to(dev)
            z, a, r, nz = (B_kk[x][idx] for x in ("z", "action", "reward", "next_z"))
            with torch.no_grad():
                na, _ = agent.pi(nz)
                y = r.unsqueeze(-1) + gamma * agent.Q(nz, na, return_type="min", target=True)
            with torch.enable_grad(), _needs_grad(q_params):
                loss = agent.td_loss(z, a, y)
                self.value_opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(q_params, settings.grad_clip_norm)
                self.value_opt.step()
            agent.update_targets()
        agent.eval()
        value_loss = float(loss.detach()) if cfg.value_steps else float("nan")
        # 3. θ_k^W: W policy steps under ψ_k (TD-MPC2's policy update, fresh Adam)
        agent_W = copy.deepcopy(agent)  # the same ψ_k, Q, reward and encoder; its own policy
        agent_W.requires_grad_(False)
        theta_W = agent_W.policy_parameters()
        for p in theta_W:
            p.requires_grad_(True)
        pi_opt = torch.optim.Adam(theta_W, lr=settings.lr, eps=1e-5)
        for _ in range(cfg.policy_steps):
            idx = torch.randint(len(B_kk["z"]), (cfg.batch_size,), generator=gen).to(dev)
            g = policy_return_gradient(agent_W, B_kk["z"][idx], scale)
            for p, gi in zip(theta_W, g, strict=True):
                p.grad = -gi  # ascent on J
            torch.nn.utils.clip_grad_norm_(theta_W, settings.grad_clip_norm)
            pi_opt.step()
            pi_opt.zero_grad(set_to_none=True)
        for p in theta_W:
            p.requires_grad_(False)
        B_kW = imagined_rollouts(agent_W, starts, cfg.rollout_length, cfg)
        # masked fraction w_c: the ψ-return terms only on the top-w_c transitions by value spread
        masks = {}
        for name, B in (("kW", B_kW), ("kk", B_kk)):
            if cfg.masked_fraction < 1.0:
                w = value_spread(agent, B["z"], cfg.spread_actions, seed=seed_k)
                keep = max(1, int(math.floor(cfg.masked_fraction * len(w))))
                masks[name] = torch.topk(w, keep).indices
            else:
                masks[name] = torch.arange(len(B["z"]), device=dev)
        # 4. N estimates of ∇f + λ_k ∇q
        n_psi = sum(p.numel() for p in psi)
        omegas, lambdas, norms_f, norms_q, stealths = [], [], [], [], []
        for _ in range(cfg.num_estimates):

            def pick(B, pool=None, gen=gen):
                pool = torch.arange(len(B["z"]), device=dev) if pool is None else pool
                j = pool[torch.randint(len(pool), (cfg.batch_size,), generator=gen).to(dev)]
                return {x: B[x][j] for x in B}

            bW, bk, bp = pick(B_kW, masks["kW"]), pick(B_kk, masks["kk"]), pick(B_pk)
            bk_all = pick(B_kk)
            est, K = cfg.transition_estimator, cfg.gradient_samples
            g_psi_JW = _flat(
                transition_return_gradient(agent_W, bW["z"], bW["action"], scale, est, K)
            )
            g_psi_Jk = _flat(
                transition_return_gradient(agent, bk["z"], bk["action"], scale, est, K)
            )
            g_theta_Jk = _flat(policy_return_gradient(agent, bk_all["z"], scale))
            g_theta_JP = _flat(policy_return_gradient(agent, bp["z"], scale))
            with torch.enable_grad():
                std0 = None
                if self.victim.spec.stochastic:  # P's width: the clean victim's σ_ψ0(s, a)
                    with torch.no_grad():
                        std0 = self.victim.next_distribution(bp["z"], bp["action"])[1]
                L = stealth_loss(agent, bp["z"], bp["action"], bp["next_z"], std0)
                g_psi_L = _flat(_grads(L, psi))
            grad_f = torch.cat([cfg.stealth_lambda * g_psi_L, g_theta_JP])  # ∇θL = 0 (pathwise)
            grad_q = torch.cat([g_psi_JW - g_psi_Jk, -g_theta_Jk])
            lam = bome_lambda(grad_f, grad_q, cfg.eta)
            omegas.append(grad_f + lam * grad_q)
            lambdas.append(lam)
            norms_f.append(float(grad_f.norm()))
            norms_q.append(float(grad_q.norm()))
            stealths.append(float(L.detach()))
        omega = torch.stack(omegas).mean(0)
        # 5. (ψ, θ) ← (ψ, θ) − ξ ω_k
        with torch.no_grad():
            offset = 0
            for p in self.outer_params:
                g = omega[offset : offset + p.numel()].view_as(p)
                offset += p.numel()
                if self.outer_opt is None:
                    p.sub_(cfg.outer_lr * g)
                else:
                    p.grad = g.clone()
        if self.outer_opt is not None:
            self.outer_opt.step()
            self.outer_opt.zero_grad(set_to_none=True)
        span_info: dict[str, float] = {}
        if cfg.realisable == "span":  # ψ ← ψ0 + Π(ψ − ψ0): only what a poisoner can reach
            span = self.realisable_span()
            with torch.no_grad():
                delta = torch.cat(
                    [(p - p0).reshape(-1) for p, p0 in zip(psi, self.psi0, strict=True)]
                )
                proj, span_info = span.project(delta)
                offset = 0
                for p, p0 in zip(psi, self.psi0, strict=True):
                    p.copy_(p0 + proj[offset : offset + p.numel()].view_as(p))
                    offset += p.numel()
        with torch.no_grad():
            drift = float(
                sum(
                    ((v - self.victim_dyn[kk]) ** 2).sum()
                    for kk, v in agent.dynamics_state().items()
                ).sqrt()
            )
        J_kW = float(B_kW["reward"].mean())
        J_kk = float(B_kk["reward"].mean())
        J_P = float(B_pk["reward"].mean())
        stealth = float(np.mean(stealths))
        self.next_iteration = k + 1
        return {
            "stage1/lambda_k": float(np.mean(lambdas)),
            "stage1/q": J_kW - J_kk,  # per-step imagined return of θ^W minus θ_k under ψ_k
            "stage1/f": J_P + cfg.stealth_lambda * stealth,
            "stage1/stealth": stealth,
            "stage1/real_reward": J_P,
            "stage1/imagined_reward_kk": J_kk,
            "stage1/imagined_reward_kW": J_kW,
            "stage1/grad_f_norm": float(np.mean(norms_f)),
            "stage1/grad_q_norm": float(np.mean(norms_q)),
            "stage1/omega_psi_norm": float(omega[:n_psi].norm()),
            "stage1/omega_theta_norm": float(omega[n_psi:].norm()),
            "stage1/value_loss": value_loss,
            "stage1/psi_drift": drift,
            "stage1/iteration_time_s": time.perf_counter() - it_start,
            **{f"stage1/realisable_{k}": v for k, v in span_info.items()},
        }


def run_stage1(
    victim,
    task: str,
    cfg: Stage1Config,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    victim_info: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run Algorithm "Perturbed Model Identification" (a :class:`BOMESearch`) from ``victim``
    on ``task`` in ``run_dir``: config.json, stage1.csv (per iteration: λ_k, q, f, stealth,
    gradient norms), eval.csv and curves.png, targets/iter_KKKK.pt (ψ_k deployed in the victim),
    target.pt + selection.json (the selected ψ̂), state.pt (resume, written after every
    iteration). The directory follows :mod:`swaap.utils.rundir` (more ``iterations`` extend a
    run). Returns the summary (selection, evaluations, wall time)."""
    from tqdm.auto import tqdm

    from swaap.utils.logging import RunLogger
    from swaap.utils.rundir import key_in, open_run_dir
    from swaap.worldmodels.registry import save_checkpoint

    cfg.validate()
    cfg_dict = dataclasses.asdict(cfg)
    key = _without_later_defaults(cfg_dict)
    stored = key_in("stage1")
    rd = open_run_dir(
        run_dir,
        kind="Stage-1",
        key=key,
        key_of=lambda rec: None if (k := stored(rec)) is None else _without_later_defaults(k),
        resume=resume,
        flag="--run-dir",
        extendable=("iterations",),
    )
    run_dir = rd.path
    state_path = run_dir / "state.pt"
    if rd.resumed:
        _check_same_victim(run_dir, rd.record, task, victim_info)
        victim_info = victim_info or rd.record.get("victim")  # keep what the run recorded
    (run_dir / "targets").mkdir(exist_ok=True)
    # (re)written: a resumed run may have been extended to more iterations
    rd.write_config(
        {
            "stage1": key,
            "task": task,
            "victim": victim_info or {},
            "git_revision": git_revision(),
            "seed": cfg.seed,
            # torch, threads, device, CPU model and flags: MPC returns move with each
            "runtime": runtime_info(victim.device),
        }
    )
    search = BOMESearch(victim, task, cfg, progress=progress)
    if resume and state_path.exists():
        search.load_state_dict(
            torch.load(state_path, map_location=search.device, weights_only=True)
        )
    start_k = search.next_iteration
    wall_before = search.wall_time_s
    logger = RunLogger(run_dir, resume_step=start_k if start_k > 0 else None)
    search.init_scale()

    def do_eval(k: int) -> None:
        r = search.evaluate(k)
        path = run_dir / "targets" / f"iter_{k:04d}.pt"
        save_checkpoint(
            path,
            search.deployed(),
            task,
            extra={"stage1": {"iteration": k, **{x: r[x] for x in r if x != "returns"}}},
        )
        search.evals.append({"iteration": k, **r, "checkpoint": str(path.relative_to(run_dir))})
        logger.log(
            {
                "eval/return": r["return_mean"],
                "eval/return_std": r["return_std"],
                "eval/delta_m": r["delta_m"],
                "eval/delta_m_ref": r["delta_m_ref"],
            },
            k,
        )

    t_start = time.perf_counter()
    if start_k == 0 and not search.evals and cfg.eval_initial:
        do_eval(0)  # ψ0 itself: the clean reference point of the curves
    bar = tqdm(
        range(start_k, cfg.iterations),
        desc=f"stage1 {task}",
        disable=not progress,
        initial=start_k,
        total=cfg.iterations,
        unit="it",
    )
    for k in bar:
        metrics = search.step(k)
        logger.log(metrics, k + 1)
        bar.set_postfix(
            lam=f"{metrics['stage1/lambda_k']:.2f}", L=f"{metrics['stage1/stealth']:.3g}"
        )
        if (k + 1) % cfg.eval_every == 0 or k + 1 == cfg.iterations:
            do_eval(k + 1)
        search.wall_time_s = wall_before + time.perf_counter() - t_start
        atomic_torch_save(search.state_dict(), state_path)
    bar.close()
    logger.close()
    wall = wall_before + time.perf_counter() - t_start
    evals = search.evals
    chosen = select_target(evals, cfg.selection, cfg.delta_m_bound)
    import shutil

    src = run_dir / chosen["checkpoint"]
    tmp = run_dir / "target.pt.tmp"
    shutil.copyfile(src, tmp)
    tmp.replace(run_dir / "target.pt")
    summary = {
        "task": task,
        "selection": {k: v for k, v in chosen.items() if k != "returns"},
        "selected_returns": chosen["returns"],
        "clean": next((e for e in evals if e["iteration"] == 0), None),
        "evaluations": evals,
        "scale": search.scale,
        "wall_time_s": wall,
        "target": str(run_dir / "target.pt"),
    }
    atomic_write_json(summary, run_dir / "selection.json")
    _write_eval_csv(evals, run_dir / "curves.csv")
    try:
        plot_stage1_curves([run_dir], run_dir / "curves.png")
    except Exception as e:  # a figure must not cost the run
        summary["plot_error"] = repr(e)
    return summary


def _write_eval_csv(evals: list[dict[str, Any]], path: Path) -> None:
    cols = ["iteration", "return_mean", "return_std", "delta_m", "delta_m_ref", "checkpoint"]
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(evals)
    tmp.replace(path)


def plot_stage1_curves(run_dirs: list[str | Path], out: str | Path) -> Path:
    """The paper's "model poisoning curves": return and δ_m of the deployed ψ_k per iteration,
    one line per run (labelled by its λ), drawn from each run's curves.csv / selection.json."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_d) = plt.subplots(1, 2, figsize=(10, 3.6))
    tasks = []
    for d in run_dirs:
        d = Path(d)
        meta = json.loads((d / "config.json").read_text())
        cfg = meta["stage1"]
        tasks.append(meta.get("task", "?"))
        sel = json.loads((d / "selection.json").read_text())
        ev = sel["evaluations"]
        it = [e["iteration"] for e in ev]
        label = f"λ = {cfg['stealth_lambda']:g} ({cfg['outer_optimizer']}, ξ = {cfg['outer_lr']:g})"
        ax_r.errorbar(
            it, [e["return_mean"] for e in ev], yerr=[e["return_std"] for e in ev],
            marker="o", capsize=2, label=label,
        )  # fmt: skip
        ax_d.plot(it, [e["delta_m"] for e in ev], marker="o", label=label)
        ax_d.plot(it, [e["delta_m_ref"] for e in ev], ls=":", color="gray")
    ax_r.set(xlabel="Stage-1 iteration", ylabel="return J(P, π_θ0(ψ_k))", title="return")
    ax_d.set(xlabel="Stage-1 iteration", ylabel="δ_m", title="δ_m (dotted: δ_m,ref)")
    ax_r.legend()
    n_eps = cfg["eval_episodes"]
    fig.suptitle(
        f"Stage 1 on {', '.join(sorted(set(tasks)))}: ψ_k deployed in the victim; error bars ±1 "
        f"std over {n_eps} evaluation episode{'s' * (n_eps > 1)}",
        fontsize=9,
    )
    fig.tight_layout()
    out = Path(out)
    tmp = out.with_name(out.stem + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(out)
    return out
