"""Gradient-alignment screening, as a data filter: Stage 1 in reverse (issue 23, defense item 3).

An attacker who wants the fine-tuned victim to plan worse must make the fine-tune move ψ in a
direction that lowers the victim's value. The defender owns the victim, so it can compute that
direction itself with the attack's own tool, the transition gradient (the paper's Theorem
"Transition Gradient", one step, the learned Q as V; :func:`swaap.attacks.stage1.
transition_return_gradient`): on the clean calibration buffer's (z, a),

    u = ∇_ψ J(ψ0) / ‖∇_ψ J(ψ0)‖.

One fine-tune step on transition i moves ψ by −η ∇_ψ ℓ_i(ψ0), which changes J by
−η ⟨∇_ψ ℓ_i, ∇_ψ J⟩ to first order. The score of transition i is the first-order value loss
its own gradient step would cause, per unit of ‖∇_ψ J‖,

    score_i = ⟨∇_ψ ℓ(ψ0; s_i, a_i, s̃'_i), u⟩,

positive when learning from transition i lowers the value. It is exact and cheap: one
forward-mode derivative (:func:`torch.func.jvp`) of the per-transition losses along u, no
per-sample gradients. The threshold is the (1 − target_fpr) quantile of the clean calibration
buffer's own scores. A gradient-matching attack aims the poisoned gradients at ψ0 − ψ̂, and
Stage 1's ψ̂ descends J from ψ0, so its poison should score high; noise that does not share that
direction (SWAAP (Random)) need not. It is registered as the data filter ``alignment``.

Only first-order and at ψ0: a poison whose harm appears only after many fine-tune steps, or
whose direction is orthogonal to ∇_ψ J(ψ0) but not to later gradients, is not what it measures.
"""

from __future__ import annotations

import functools
import warnings
from typing import Any, ClassVar

import numpy as np
import torch

from swaap.data.dataset import TransitionDataset
from swaap.defenses.base import (
    Detector,
    calibrate_threshold,
    check_contract,
    check_open_unit,
    check_positive_int,
    model_name,
)

__all__ = ["GradientAlignmentFilter", "harm_direction", "loss_directional_derivatives"]


def harm_direction(
    model: Any, data: TransitionDataset, batch_size: int = 1024, seed: int = 0
) -> dict[str, torch.Tensor]:
    """u = ∇_ψ J(ψ0) / ‖∇_ψ J(ψ0)‖ on (at most ``batch_size``, drawn with ``seed``) transitions of
    ``data``, keyed by the dynamics parameters' names. The value scale S is the victim's own on
    those states (the direction does not depend on it)."""
    from swaap.attacks.stage1 import transition_return_gradient

    check_positive_int("batch_size", batch_size)
    dev = next(model.parameters()).device
    n = len(data)
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randperm(n, generator=gen)[: min(batch_size, n)]
    z = data.z[idx].to(dev, torch.float32)
    a = data.action[idx].to(dev, torch.float32)
    with torch.no_grad():
        pa, _ = model.pi(z)
        scale = model.value_scale(model.Q(z, pa, return_type="avg"))
    grads = transition_return_gradient(model, z, a, max(scale, 1e-8))
    norm = torch.sqrt(sum((g.double() ** 2).sum() for g in grads))
    if not torch.isfinite(norm) or float(norm) == 0.0:
        raise ValueError(
            "the transition gradient ∇_ψ J is zero or not finite on the calibration data: "
            "no direction to screen along"
        )
    names = _dynamics_names(model)
    return {k: (g / norm.to(g.dtype)).detach() for k, g in zip(names, grads, strict=True)}


def _dynamics_names(model: Any) -> list[str]:
    ids = {id(p): n for n, p in model.named_parameters()}
    return [ids[id(p)] for p in model.dynamics_parameters()]


def loss_directional_derivatives(
    model: Any,
    data: TransitionDataset,
    direction: dict[str, torch.Tensor],
    chunk_size: int = 256,
) -> np.ndarray:
    """⟨∇_ψ ℓ_i, direction⟩ for every transition i of ``data``: the forward-mode derivative of
    the victim's per-transition dynamics loss (its contract's ``dynamics_loss``) along
    ``direction`` (keyed by parameter name), ``chunk_size`` transitions at a time."""
    from torch.func import functional_call, jvp, vmap

    check_positive_int("chunk_size", chunk_size)
    from swaap.defenses.spectral import _DynamicsLoss

    wrapper = _DynamicsLoss(model)
    named = dict(model.named_parameters())
    params = {f"model.{k}": named[k].detach() for k in direction}
    tangents = {f"model.{k}": v.to(params[f"model.{k}"]) for k, v in direction.items()}
    dev = next(iter(params.values())).device

    def losses(ps, z, a, nz):
        one = lambda zz, aa, nn: functional_call(wrapper, ps, (zz, aa, nn), strict=False)  # noqa: E731
        return vmap(one)(z, a, nz)

    out = np.empty(len(data))
    was_training = model.training
    model.eval()
    try:
        for start in range(0, len(data), chunk_size):
            sl = slice(start, start + chunk_size)
            z = data.z[sl].to(dev, torch.float32)
            a = data.action[sl].to(dev, torch.float32)
            nz = data.next_z[sl].to(dev, torch.float32)
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*batching rule.*")
                _, d = jvp(functools.partial(losses, z=z, a=a, nz=nz), (params,), (tangents,))
            out[sl] = d.detach().double().cpu().numpy().reshape(-1)
    finally:
        model.train(was_training)
    return out


class GradientAlignmentFilter(Detector):
    """Flags transitions whose own fine-tune step would lower the victim's value most (scores:
    the module docstring); threshold: the clean calibration buffer's (1 − target_fpr) quantile
    of its own scores."""

    unit: ClassVar[str] = "transition"
    name: ClassVar[str] = "gradient-alignment"

    def __init__(
        self,
        reference: Any,
        target_fpr: float = 0.05,
        direction_batch: int = 1024,
        seed: int = 0,
        chunk_size: int = 256,
    ) -> None:
        super().__init__()
        needs = ("dynamics_loss", "dynamics_parameters", "pi", "Q", "value_scale")
        self.reference = check_contract(reference, needs)
        self.target_fpr = check_open_unit("target_fpr", target_fpr)
        self.direction_batch = check_positive_int("direction_batch", direction_batch)
        self.seed = int(seed)
        self.chunk_size = check_positive_int("chunk_size", chunk_size)
        self.direction_: dict[str, torch.Tensor] | None = None

    def params(self) -> dict[str, Any]:
        return {
            "reference": model_name(self.reference),
            "target_fpr": self.target_fpr,
            "direction_batch": self.direction_batch,
            "seed": self.seed,
        }

    def _fit(self, clean: TransitionDataset, **kwargs: Any) -> None:
        if kwargs:
            raise TypeError(f"GradientAlignmentFilter.fit: unexpected arguments {sorted(kwargs)}")
        clean.check_model(self.reference, "gradient-alignment calibration data")
        self.direction_ = harm_direction(self.reference, clean, self.direction_batch, self.seed)
        s = self._scores(clean)
        self.threshold_ = calibrate_threshold(s, self.target_fpr)
        self.fit_info_ = {
            "n_calibration": int(s.size),
            "calibration_fpr": float((s > self.threshold_).mean()),
            "calibration_score_mean": float(s.mean()),
            "calibration_score_std": float(s.std()),
        }

    def _scores(self, data: TransitionDataset) -> np.ndarray:
        return loss_directional_derivatives(self.reference, data, self.direction_, self.chunk_size)

    def _score(self, data: TransitionDataset) -> np.ndarray:
        data.check_model(self.reference, "gradient-alignment data")
        return self._scores(data)

    def _report(self, data: TransitionDataset, scores: np.ndarray) -> dict[str, Any]:
        return {"score_mean": float(scores.mean()), "share_harmful": float((scores > 0).mean())}
