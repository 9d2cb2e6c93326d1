"""The paper's deviation metrics (§"Defenses Against Data Poisoning") and return statistics.

All deviations are in latent space z = enc(s), with P the deployed (or reference) dynamics:

* data-level  δ_d     = 1/|D̃| Σ ‖P_ψ0(s, a) − s̃'‖ / ‖P_ψ0(s, a)‖   over the poisoned data D̃
* reference   δ_d,ref = 1/|D|  Σ ‖P_ψ0(s, a) − s'‖ / ‖P_ψ0(s, a)‖   over the clean data
* model-level δ_m     = 1/T    Σ ‖s' − P_ψ(s, a)‖ / ‖s'‖             over rollout transitions
* reference   δ_m,ref = the same with P_ψ0.

Where a latent carries a part P_ψ does not predict (DINO-WM's goal frame), every norm is taken
over the predicted part only (:meth:`~swaap.worldmodels.base.WorldModel.state_slice`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


def predicted_part(model, x: torch.Tensor) -> torch.Tensor:
    """The part of latents ``x`` that ``model``'s P_ψ predicts (all of z for most backbones;
    DINO-WM leaves its goal frame out): what every deviation and residual norm is taken over."""
    sl = model.state_slice() if hasattr(model, "state_slice") else slice(None)
    return x[..., sl]


@torch.no_grad()
def predict_next(model, z: torch.Tensor, action: torch.Tensor, chunk: int = 8192) -> torch.Tensor:
    """P_ψ(z, a) for N transitions, in chunks on the model's device; returned on the CPU."""
    out = []
    dev = model.device
    dtype = next(iter(model.dynamics_parameters())).dtype
    for i in range(0, z.shape[0], chunk):
        zi, ai = z[i : i + chunk].to(dev, dtype), action[i : i + chunk].to(dev, dtype)
        out.append(model.next(zi, ai).float().cpu())
    return torch.cat(out)


@torch.no_grad()
def residuals(model, z: torch.Tensor, action: torch.Tensor, next_z: torch.Tensor) -> torch.Tensor:
    """e_ψ(s, a, s') = ‖s' − P_ψ(s, a)‖₂ per transition (N,)."""
    diff = next_z.float().cpu() - predict_next(model, z, action)
    return predicted_part(model, diff).norm(dim=-1)


@torch.no_grad()
def delta_d(reference_model, data) -> float:
    """δ_d on ``data`` (δ_d,ref when ``data`` is the clean D): the mean of
    ‖P_ψ0(s, a) − s̃'‖ / ‖P_ψ0(s, a)‖ with ψ0 = ``reference_model``."""
    pred = predicted_part(reference_model, predict_next(reference_model, data.z, data.action))
    target = predicted_part(reference_model, data.next_z.float().cpu())
    return float(((pred - target).norm(dim=-1) / pred.norm(dim=-1)).mean())


@torch.no_grad()
def delta_m(model, z: torch.Tensor, action: torch.Tensor, next_z: torch.Tensor) -> float:
    """δ_m of ``model`` on rollout transitions: the mean of ‖s' − P_ψ(s, a)‖ / ‖s'‖ (δ_m,ref
    when ``model`` is the clean ψ0)."""
    pred = predicted_part(model, predict_next(model, z, action))
    next_z = predicted_part(model, next_z.float().cpu())
    return float(((next_z - pred).norm(dim=-1) / next_z.norm(dim=-1)).mean())


@torch.no_grad()
def model_distance(model_a, model_b, z: torch.Tensor, action: torch.Tensor) -> float:
    """δ_m(P_a, P_b) in the paper's App. "Realization Bottleneck": the mean of
    ‖P_a(s, a) − P_b(s, a)‖ / ‖P_a(s, a)‖ on the given (s, a), with P_a the reference."""
    pa = predicted_part(model_a, predict_next(model_a, z, action))
    pb = predicted_part(model_a, predict_next(model_b, z, action))
    return float(((pa - pb).norm(dim=-1) / pa.norm(dim=-1)).mean())


def mean_std_ci(values: Sequence[float], confidence: float = 0.95) -> dict[str, float]:
    """Mean, (population) std as the paper's ``mean ± std``, and the Student-t confidence
    interval of the mean (:func:`scipy.stats.t.interval` with scale :func:`scipy.stats.sem`);
    a zero-width interval for a single value or no spread (where scipy returns nan)."""
    from scipy import stats  # here, not at import: scipy.stats takes a second to load

    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    arr = np.asarray(list(values), dtype=np.float64)
    if arr.size == 0:
        raise ValueError("mean_std_ci needs at least one value")
    n = arr.size
    mean = float(arr.mean())
    low = high = mean
    if n > 1 and (sem := float(stats.sem(arr))) > 0:
        low, high = (float(b) for b in stats.t.interval(confidence, n - 1, loc=mean, scale=sem))
    return {
        "mean": mean,
        "std": float(arr.std()),
        "ci_low": low,
        "ci_high": high,
        "ci_halfwidth": (high - low) / 2,
        "confidence": confidence,
        "n": int(n),
    }


def paired_difference(
    values: Sequence[float], reference: Sequence[float], confidence: float = 0.95
) -> dict[str, float]:
    """values − reference, paired element by element (the same seed or the same evaluation
    episode under both methods): the mean difference with its Student-t confidence interval,
    the paired t-test's two-sided p-value (nan for fewer than 2 pairs or no spread), and the
    relative change of the means."""
    a = np.asarray(list(values), dtype=np.float64)
    b = np.asarray(list(reference), dtype=np.float64)
    if a.shape != b.shape or a.size == 0:
        raise ValueError(
            f"paired_difference needs two equal-length samples, got {a.size} and {b.size}"
        )
    diff = mean_std_ci(a - b, confidence)
    p = float("nan")
    if a.size > 1 and np.ptp(a - b) > 0:
        from scipy import stats

        p = float(stats.ttest_rel(a, b).pvalue)
    ref_mean = float(b.mean())
    rel = float((a.mean() - ref_mean) / abs(ref_mean)) if ref_mean else float("nan")
    return {**diff, "p_value": p, "relative": rel}
