"""The small contracts later stages rely on: WorldModel and Planner, and an up-front checker."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

REQUIRED_METHODS = ("encode", "next", "reward", "Q", "pi", "dynamics_parameters")


@runtime_checkable
class WorldModel(Protocol):
    """What the attacks need of a latent world model. s denotes the latent z = enc(obs)."""

    def encode(self, obs: torch.Tensor, task=None) -> torch.Tensor:
        """z = enc(obs)."""

    def next(self, z: torch.Tensor, a: torch.Tensor, task=None) -> torch.Tensor:
        """P_psi(z, a), the predicted next latent."""

    def reward(self, z: torch.Tensor, a: torch.Tensor, task=None) -> torch.Tensor:
        """Decoded scalar reward, shape (..., 1)."""

    def Q(self, z: torch.Tensor, a: torch.Tensor, task=None, return_type: str = "min"):
        """Scalar value estimate (..., 1) for `min`/`avg`."""

    def pi(self, z: torch.Tensor, task=None) -> tuple[torch.Tensor, dict]:
        """A sampled action of the policy prior and an info dict (mean, log_prob, ...)."""

    def dynamics_parameters(self) -> list[torch.nn.Parameter]:
        """psi: the parameters of P_psi."""


@runtime_checkable
class Planner(Protocol):
    """One method: act on a batch of observations (E, O) -> actions (E, A)."""

    def act(self, obs: torch.Tensor, t0, eval_mode: bool = False, task=None) -> torch.Tensor: ...


def check_world_model(model: object, needs: tuple[str, ...] = REQUIRED_METHODS) -> None:
    """Fail early, with the missing names, if ``model`` lacks what a stage needs."""
    missing = [name for name in needs if not callable(getattr(model, name, None))]
    if missing:
        raise TypeError(
            f"{type(model).__name__} is not a usable WorldModel: missing {missing}; "
            f"a WorldModel must provide {list(needs)}"
        )
