"""Latent-space PCA sanity check (the paper's App. "Latent-Space PCA Visualization").

For the transitions selected for poisoning, two panels compare latent sets in the plane of
their first two principal components:

(a) poisoned next-state targets z̃' against their clean next states z';
(b) reference-model predictions P_ψref(z, a) (ψ_ref = ψ0) against the clean next states z'.

To make the panels comparable, PCA is fitted on the pooled samples *of each panel* (its two
sets stacked), with torch.linalg.svd on the centred data. Each panel also marks both centroids.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from swaap.data.dataset import TransitionDataset
from swaap.defenses.base import check_positive_int, to_numpy
from swaap.defenses.plots import pyplot, save_figure
from swaap.metrics import predict_next


def fit_pca(x: torch.Tensor, k: int = 2) -> dict[str, torch.Tensor]:
    """PCA of the rows of ``x`` (N, D): mean (D,), components (k, D) — orthonormal rows, the
    leading right singular vectors of x − mean, sign-fixed so each one's largest-|·| entry is
    positive — and explained_variance_ratio (k,). Computed in float64."""
    k = check_positive_int("k", k)
    x = torch.as_tensor(x).detach().to(torch.float64)
    if x.dim() != 2 or x.shape[0] < 2:
        raise ValueError(f"fit_pca needs a (N >= 2, D) matrix, got shape {tuple(x.shape)}")
    if k > min(x.shape):
        raise ValueError(f"k must be <= min(N, D) = {min(x.shape)}, got {k}")
    mean = x.mean(0)
    _, s, vh = torch.linalg.svd(x - mean, full_matrices=False)
    comps = vh[:k]
    idx = comps.abs().argmax(1)
    signs = torch.sign(comps[torch.arange(k), idx])
    comps = comps * torch.where(signs == 0, torch.ones_like(signs), signs)[:, None]
    var = s.square()
    total = var.sum()
    ratio = var[:k] / total if total > 0 else torch.zeros(k, dtype=torch.float64)
    return {"mean": mean, "components": comps, "explained_variance_ratio": ratio}


def project(x: torch.Tensor, pca: dict[str, torch.Tensor]) -> torch.Tensor:
    """Coordinates of the rows of ``x`` on the fitted principal components (N, k)."""
    x = torch.as_tensor(x).detach().to(torch.float64)
    return (x - pca["mean"]) @ pca["components"].T


def _panel(
    a: torch.Tensor, b: torch.Tensor, names: tuple[str, str], short: tuple[str, str]
) -> dict[str, Any]:
    pca = fit_pca(torch.cat([a, b]), 2)
    pa, pb = project(a, pca), project(b, pca)
    ca, cb = pa.mean(0), pb.mean(0)
    return {
        "names": names,
        "short": short,
        names[0]: to_numpy(pa),
        names[1]: to_numpy(pb),
        "explained_variance_ratio": to_numpy(pca["explained_variance_ratio"]).tolist(),
        "centroid_distance_pc": float((ca - cb).norm()),
        "centroid_distance_latent": float((a.double().mean(0) - b.double().mean(0)).norm()),
        "mean_pair_distance_latent": float((a.double() - b.double()).norm(dim=-1).mean()),
        "spread_pc": float(torch.cat([pa, pb]).std(0).norm()),
    }


def latent_pca_panels(
    reference: Any,
    clean: TransitionDataset,
    poisoned: TransitionDataset,
    indices: torch.Tensor | None = None,
) -> dict[str, dict[str, Any]]:
    """The two panels' PCA coordinates and summary numbers, without drawing.

    ``clean`` is the buffer D, ``poisoned`` the buffer D̃ made from it (same transitions, same
    order); ``indices`` the transitions to show (default: those ``poisoned.poisoned`` marks,
    the paper's "transitions selected for poisoning"). Panel (a) "targets": z̃' = D̃.next_z vs
    z' = D.next_z; panel (b) "predictions": P_ψref(z, a) on D's inputs vs z'."""
    if len(clean) != len(poisoned):
        raise ValueError(
            f"clean and poisoned must hold the same transitions: {len(clean)} vs {len(poisoned)}"
        )
    if indices is None:
        indices = torch.nonzero(poisoned.poisoned.cpu()).flatten()
    indices = torch.as_tensor(indices).cpu()
    if indices.numel() < 2:
        raise ValueError(
            f"the PCA panels need at least 2 selected transitions, got {indices.numel()}"
        )
    z_clean = clean.next_z[indices].float()
    z_pois = poisoned.next_z[indices].float()
    pred = predict_next(reference, clean.z[indices], clean.action[indices])
    return {
        "targets": _panel(
            z_pois, z_clean, ("poisoned target z̃'", "clean next state z'"), ("z̃'", "z'")
        ),
        "predictions": _panel(
            pred,
            z_clean,
            ("reference prediction P_ψ0(z, a)", "clean next state z'"),
            ("P_ψ0(z, a)", "z'"),
        ),
        "n": int(indices.numel()),
    }


def _draw(panel: dict[str, Any], title: str, path: Path, max_points: int, seed: int) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(4.6, 4.2))
    rng = np.random.default_rng(seed)
    styles = ({"color": "tab:red", "marker": "x"}, {"color": "tab:blue", "marker": "o"})
    for name, short, st in zip(panel["names"], panel["short"], styles, strict=True):
        pts = panel[name]
        show = pts if len(pts) <= max_points else pts[rng.choice(len(pts), max_points, False)]
        ax.scatter(show[:, 0], show[:, 1], s=8, alpha=0.45, label=name, **st)
        c = pts.mean(0)
        ax.scatter(
            [c[0]], [c[1]], s=140, marker="*", color=st["color"], edgecolor="k",
            label=f"centroid of {short}",
        )  # fmt: skip
    evr = panel["explained_variance_ratio"]
    ax.set(xlabel=f"PC1 ({evr[0]:.1%})", ylabel=f"PC2 ({evr[1]:.1%})")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_latent_pca(
    reference: Any,
    clean: TransitionDataset,
    poisoned: TransitionDataset,
    out_dir: str | os.PathLike,
    indices: torch.Tensor | None = None,
    prefix: str = "pca",
    max_points: int = 5000,
    seed: int = 0,
    buffer: str | None = None,
) -> dict[str, Any]:
    """Draw the paper's two PCA panels as ``{prefix}_poisoned_targets.png`` and
    ``{prefix}_reference_predictions.png`` in ``out_dir`` (atomic writes); ``buffer`` names the
    poisoned buffer in the titles (default: ``prefix`` without its ``pca_``). Returns the paths
    and each panel's summary (explained variance, centroid distances)."""
    panels = latent_pca_panels(reference, clean, poisoned, indices)
    out_dir = Path(out_dir)
    buffer = buffer or prefix.removeprefix("pca_").removeprefix("pca")
    where = f" — buffer {buffer!r}" if buffer else ""
    pa = _draw(
        panels["targets"],
        f"(a) poisoned targets vs clean next states{where}",
        out_dir / f"{prefix}_poisoned_targets.png",
        max_points,
        seed,
    )
    pb = _draw(
        panels["predictions"],
        f"(b) reference-model predictions vs clean next states{where}",
        out_dir / f"{prefix}_reference_predictions.png",
        max_points,
        seed,
    )

    def summary(p: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in p.items() if k not in p["names"] and k != "short"}

    return {
        "n": panels["n"],
        "paths": {"targets": str(pa), "predictions": str(pb)},
        "targets": summary(panels["targets"]),
        "predictions": summary(panels["predictions"]),
    }
