"""Figures of the defenses: ROC curves (the paper's Fig. "CUSUM ROC") and atomic PNG writes."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Write ``fig`` as a PNG to a temporary file next to ``path``, then os.replace it into
    place (a reader never sees a half-written figure); closes the figure."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp.png")
    os.close(fd)
    try:
        fig.savefig(tmp, format="png", dpi=dpi)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    finally:
        pyplot().close(fig)
    return path


def plot_roc(
    curves: Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike,
    title: str | None = None,
    panels: bool = True,
) -> Path:
    """Draw ROC curves to a PNG. ``curves`` maps a label (e.g. "α = 0.1") to a mapping with
    ``fpr``, ``tpr`` and optionally ``auc`` — the ``roc`` entry of
    :meth:`swaap.defenses.CUSUMDetector.roc_report`. ``panels``: one panel per curve side by
    side (as the paper's figure), else all curves on one axes. The chance diagonal is dashed."""
    if not curves:
        raise ValueError("plot_roc needs at least one curve")
    plt = pyplot()
    n = len(curves) if panels else 1
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 3.6), squeeze=False)
    for i, (label, c) in enumerate(curves.items()):
        if "fpr" not in c or "tpr" not in c:
            raise ValueError(f"curve {label!r} needs 'fpr' and 'tpr'")
        ax = axes[0, i if panels else 0]
        auc = c.get("auc")
        name = label if auc is None else f"{label} (AUC {auc:.3f})"
        ax.plot(c["fpr"], c["tpr"], lw=1.6, label=name)  # linear: ties are diagonal segments
        if panels or i == 0:
            ax.plot([0, 1], [0, 1], ls="--", color="gray", lw=0.8)
            ax.set(xlim=(0, 1), ylim=(0, 1.02), xlabel="false-positive rate")
            ax.set_ylabel("true-positive rate")
        if panels:
            ax.set_title(name, fontsize=9)
    if not panels:
        axes[0, 0].legend(fontsize=8, loc="lower right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)
