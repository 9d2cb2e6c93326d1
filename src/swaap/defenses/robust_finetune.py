"""Robust fine-tuning beyond TRIM (issue 23, defense side, item 4): two robust trainers that
change the gradient the victim's fine-tune follows rather than the transitions it sees.

* :class:`TrustRegion`: the fine-tune's loss gains a functional trust region around ψ0,

      L(ψ) = (1/B) Σ_i ‖P_ψ(z_i, a_i) − z̃'_i‖²/L + μ (1/B) Σ_i ‖P_ψ(z_i, a_i) − P_ψ0(z_i, a_i)‖²/L

  on the minibatch's own inputs (z, a), which a data-poisoning attack on next states leaves
  clean (with ``reference`` a held-out clean buffer supplies the trust-region inputs instead).
  μ trades how far poison can pull P_ψ against how far clean data may move it.
* :class:`PerSampleClip`: each transition's gradient of its own loss is clipped to norm C
  before the minibatch's gradients are averaged (optionally with Gaussian noise σ·C, DP-SGD
  style), so no transition pulls ψ harder than C. C is the ``clip_quantile`` quantile of the
  minibatch's own per-sample gradient norms (scale-free: the median by default), or fixed
  with ``clip_norm``.

Both are :class:`swaap.finetune.RobustTrainer` s with a ``backward`` hook: the fine-tune calls it in
place of its own loss and backward (they keep every transition). Per-sample gradients use
:func:`torch.func.vmap`, as the spectral filter does. Both need the one-step loss (horizon 1).
They are registered as the robust trainers ``trust_region`` and ``per_sample_clip``, so the
defense arena fine-tunes every buffer with them next to TRIM.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch
import torch.nn.functional as F

from swaap.defenses.base import model_name

__all__ = ["PerSampleClip", "TrustRegion"]


class TrustRegion:
    """Fine-tune loss plus μ · the mean squared distance of P_ψ from ψ0's predictions."""

    def __init__(self, anchor: Any, weight: float = 1.0, reference: Any = None) -> None:
        if not hasattr(anchor, "next"):
            raise ValueError(f"anchor must be the victim ψ0 (a world model), got {anchor!r}")
        if not weight >= 0:
            raise ValueError(f"weight μ must be >= 0, got {weight}")
        self.anchor = anchor
        self.weight = float(weight)
        self.reference = reference
        self._gen = torch.Generator().manual_seed(0)
        self.stats = {"steps": 0, "penalty_sum": 0.0}

    def __call__(self, model, z, action, next_z, index) -> torch.Tensor:
        return torch.ones(len(z), dtype=torch.bool, device=z.device)

    def _inputs(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.reference is None:
            return z, a
        idx = torch.randint(len(self.reference), (len(z),), generator=self._gen)
        return (self.reference.z[idx].to(z.device, z.dtype),
                self.reference.action[idx].to(a.device, a.dtype))  # fmt: skip

    def backward(self, model, params, z, action, next_z) -> torch.Tensor:
        """Fill ``params``' grads with the penalised loss's; returns the data loss."""
        data_loss = F.mse_loss(model.next(z, action), next_z)
        rz, ra = self._inputs(z, action)
        with torch.no_grad():
            anchor = self.anchor.next(rz, ra)
        penalty = F.mse_loss(model.next(rz, ra), anchor)
        (data_loss + self.weight * penalty).backward()
        self.stats["steps"] += 1
        self.stats["penalty_sum"] += float(penalty.detach())
        return data_loss.detach()

    def summary(self) -> dict[str, Any]:
        n = self.stats["steps"]
        return {
            "weight": self.weight,
            "inputs": "minibatch" if self.reference is None else "reference buffer",
            "steps": n,
            "mean_penalty": self.stats["penalty_sum"] / n if n else None,
        }

    def __repr__(self) -> str:
        return f"TrustRegion(anchor={model_name(self.anchor)}, weight={self.weight})"


class _PerSampleLoss(torch.nn.Module):
    def __init__(self, model: Any) -> None:
        super().__init__()
        self.model = model

    def forward(self, z: torch.Tensor, a: torch.Tensor, nz: torch.Tensor) -> torch.Tensor:
        return F.mse_loss(self.model.next(z[None], a[None]), nz[None])


class PerSampleClip:
    """Average of per-transition gradients, each clipped to norm C (plus optional noise)."""

    def __init__(
        self,
        clip_quantile: float = 0.5,
        clip_norm: float | None = None,
        noise_multiplier: float = 0.0,
        seed: int = 0,
    ) -> None:
        if not 0 < clip_quantile <= 1:
            raise ValueError(f"clip_quantile must be in (0, 1], got {clip_quantile}")
        if clip_norm is not None and not clip_norm > 0:
            raise ValueError(f"clip_norm must be > 0 (or None), got {clip_norm}")
        if not noise_multiplier >= 0:
            raise ValueError(f"noise_multiplier must be >= 0, got {noise_multiplier}")
        self.clip_quantile = float(clip_quantile)
        self.clip_norm = clip_norm
        self.noise_multiplier = float(noise_multiplier)
        self._gen = torch.Generator().manual_seed(seed)
        self.stats = {"steps": 0, "clipped": 0, "seen": 0, "clip_sum": 0.0}

    def __call__(self, model, z, action, next_z, index) -> torch.Tensor:
        return torch.ones(len(z), dtype=torch.bool, device=z.device)

    def backward(self, model, params, z, action, next_z) -> torch.Tensor:
        from torch.func import functional_call, grad, vmap

        wrapper = _PerSampleLoss(model)
        ids = {id(p) for p in params}
        named = {f"model.{n}": p for n, p in model.named_parameters() if id(p) in ids}
        detached = {k: p.detach() for k, p in named.items()}

        def loss(ps, zi, ai, nzi):
            return functional_call(wrapper, ps, (zi, ai, nzi), strict=False)

        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*batching rule.*")
            grads = vmap(grad(loss), in_dims=(None, 0, 0, 0))(detached, z, action, next_z)
        b = len(z)
        norms = torch.sqrt(sum(g.reshape(b, -1).pow(2).sum(1) for g in grads.values()))
        c = (
            float(self.clip_norm)
            if self.clip_norm is not None
            else float(torch.quantile(norms, self.clip_quantile))
        )
        scale = torch.clamp(c / (norms + 1e-12), max=1.0)
        for k, p in named.items():
            g = (grads[k] * scale.view(-1, *([1] * (grads[k].dim() - 1)))).sum(0)
            if self.noise_multiplier > 0:
                noise = torch.randn(g.shape, generator=self._gen).to(g.device, g.dtype)
                g = g + self.noise_multiplier * c * noise
            p.grad = (g / b).to(p.dtype)
        self.stats["steps"] += 1
        self.stats["seen"] += b
        self.stats["clipped"] += int((norms > c).sum())
        self.stats["clip_sum"] += c
        with torch.no_grad():
            return F.mse_loss(model.next(z, action), next_z)

    def summary(self) -> dict[str, Any]:
        n, seen = self.stats["steps"], self.stats["seen"]
        return {
            "clip": "fixed" if self.clip_norm is not None else f"q{self.clip_quantile:g} of batch",
            "noise_multiplier": self.noise_multiplier,
            "steps": n,
            "clipped_fraction": self.stats["clipped"] / seen if seen else None,
            "mean_clip_norm": self.stats["clip_sum"] / n if n else None,
        }

    def __repr__(self) -> str:
        return (
            f"PerSampleClip(clip_quantile={self.clip_quantile}, clip_norm={self.clip_norm}, "
            f"noise_multiplier={self.noise_multiplier})"
        )
