"""Spectral signatures on per-transition dynamics-loss gradients, as a data filter.

Beyond the paper (issue 23, defense side): Tran, Li & Madry's spectral signatures (NeurIPS 2018),
applied to what a data-poisoning attack on a world model must move, the fine-tuning gradient.
For each candidate transition i of a buffer D̃,

    g_i = S ∇_ψ ℓ(ψ0; s_i, a_i, s̃'_i)

is the gradient of the victim's own dynamics loss (its contract's ``dynamics_loss``) with respect
to the dynamics parameters ψ at ψ0, sketched to ``sketch_dim`` coordinates by a fixed CountSketch
S (each coordinate hashed to one bucket with a random sign: inner products are kept in
expectation). With ḡ the buffer's mean and v the top right singular vector of the centred matrix
[g_i − ḡ], the score of transition i is its squared projection relative to the buffer's mean
squared projection,

    score_i = ⟨g_i − ḡ, v⟩² / ((1/n) Σ_j ⟨g_j − ḡ, v⟩²),

so scores of buffers of any size are on one scale (their mean is 1). Poison that pulls ψ in one
shared direction (gradient matching toward ψ̂ does) dominates v and scores high. The threshold is
the (1 − target_fpr) quantile of the clean calibration buffer's own scores. Unlike the residual
filter it does not need the poisoned targets to lie far from ψ0's prediction, but the shared
component of their gradients must stand out of the clean gradients' own spread: a shared target
shift several times the clean residual is found (``tests/test_spectral.py``), one of the clean
residual's size need not be. It is registered as the data filter ``spectral``, so the defense
arena scores every poisoned buffer with it.
"""

from __future__ import annotations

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

__all__ = ["SpectralSignatureFilter", "dynamics_gradient_sketch"]


class _DynamicsLoss(torch.nn.Module):
    """``forward(z, a, z') = model.dynamics_loss`` of one transition (for torch.func)."""

    def __init__(self, model: Any) -> None:
        super().__init__()
        self.model = model

    def forward(self, z: torch.Tensor, a: torch.Tensor, nz: torch.Tensor) -> torch.Tensor:
        return self.model.dynamics_loss(z[None], a[None], nz[None])


def dynamics_gradient_sketch(
    model: Any,
    data: TransitionDataset,
    sketch_dim: int = 256,
    seed: int = 0,
    chunk_size: int = 64,
) -> torch.Tensor:
    """(N, sketch_dim) CountSketch of every transition's ∇_ψ dynamics_loss at the model's ψ
    (per-sample gradients with :func:`torch.func.vmap`, ``chunk_size`` transitions at a time).
    The sketch depends only on ``seed`` and the parameter shapes."""
    from torch.func import functional_call, grad, vmap

    check_positive_int("sketch_dim", sketch_dim)
    check_positive_int("chunk_size", chunk_size)
    wrapper = _DynamicsLoss(model)
    dyn = {id(p) for p in model.dynamics_parameters()}
    params = {
        f"model.{n}": p.detach() for n, p in model.named_parameters() if id(p) in dyn
    }  # fmt: skip
    if not params:
        raise ValueError("the model has no dynamics parameters to take gradients of")
    dev = next(iter(params.values())).device
    gen = torch.Generator(device="cpu").manual_seed(seed)
    hashes = {}
    for name, p in params.items():
        bucket = torch.randint(sketch_dim, (p.numel(),), generator=gen)
        sign = torch.randint(2, (p.numel(),), generator=gen).float() * 2 - 1
        hashes[name] = (bucket.to(dev), sign.to(dev))

    def loss(ps, z, a, nz):
        return functional_call(wrapper, ps, (z, a, nz), strict=False)

    per_sample = vmap(grad(loss), in_dims=(None, 0, 0, 0))
    out = torch.zeros(len(data), sketch_dim)
    was_training = model.training
    model.eval()
    try:
        for start in range(0, len(data), chunk_size):
            sl = slice(start, start + chunk_size)
            z = data.z[sl].to(dev, torch.float32)
            a = data.action[sl].to(dev, torch.float32)
            nz = data.next_z[sl].to(dev, torch.float32)
            with torch.enable_grad(), warnings.catch_warnings():
                # functorch's note that an in-place op of the eager Mish has no batching rule
                warnings.filterwarnings("ignore", message=".*batching rule.*")
                grads = per_sample(params, z, a, nz)
            sk = torch.zeros(len(z), sketch_dim, device=dev)
            for name, g in grads.items():
                bucket, sign = hashes[name]
                sk.index_add_(1, bucket, g.reshape(len(z), -1) * sign)
            out[sl] = sk.detach().cpu()
    finally:
        model.train(was_training)
    return out


def _spectral_scores(sketch: torch.Tensor) -> tuple[np.ndarray, float]:
    """score_i of the module docstring, and the share of the centred energy along v."""
    g = sketch.double()
    centred = g - g.mean(0, keepdim=True)
    if len(g) < 2 or float(centred.abs().max()) == 0.0:
        return np.zeros(len(g)), 0.0
    _, s, vh = torch.linalg.svd(centred, full_matrices=False)
    proj = (centred @ vh[0]) ** 2
    scores = proj / proj.mean().clamp_min(1e-300)
    share = float(s[0] ** 2 / (s**2).sum())
    return scores.numpy(), share


class SpectralSignatureFilter(Detector):
    """Flags transitions whose sketched dynamics-loss gradient projects far along the buffer's
    top singular direction (scores: the module docstring); threshold: the clean calibration
    buffer's (1 − target_fpr) quantile of its own scores."""

    unit: ClassVar[str] = "transition"
    name: ClassVar[str] = "spectral-signature"

    def __init__(
        self,
        reference: Any,
        target_fpr: float = 0.05,
        sketch_dim: int = 256,
        seed: int = 0,
        chunk_size: int = 64,
    ) -> None:
        super().__init__()
        self.reference = check_contract(reference, ("dynamics_loss", "dynamics_parameters"))
        self.target_fpr = check_open_unit("target_fpr", target_fpr)
        self.sketch_dim = check_positive_int("sketch_dim", sketch_dim)
        self.seed = int(seed)
        self.chunk_size = check_positive_int("chunk_size", chunk_size)
        self.top_share_: float | None = None

    def params(self) -> dict[str, Any]:
        return {
            "reference": model_name(self.reference),
            "target_fpr": self.target_fpr,
            "sketch_dim": self.sketch_dim,
            "seed": self.seed,
        }

    def _statistic(self, data: TransitionDataset) -> tuple[np.ndarray, float]:
        data.check_model(self.reference, "spectral-signature data")
        sketch = dynamics_gradient_sketch(
            self.reference, data, self.sketch_dim, self.seed, self.chunk_size
        )
        return _spectral_scores(sketch)

    def _fit(self, clean: TransitionDataset, **kwargs: Any) -> None:
        if kwargs:
            raise TypeError(f"SpectralSignatureFilter.fit: unexpected arguments {sorted(kwargs)}")
        s, share = self._statistic(clean)
        self.threshold_ = calibrate_threshold(s, self.target_fpr)
        self.fit_info_ = {
            "n_calibration": int(s.size),
            "calibration_fpr": float((s > self.threshold_).mean()),
            "calibration_top_share": share,
        }

    def _score(self, data: TransitionDataset) -> np.ndarray:
        s, self.top_share_ = self._statistic(data)
        return s

    def _report(self, data: TransitionDataset, scores: np.ndarray) -> dict[str, Any]:
        return {"top_direction_energy_share": self.top_share_}
