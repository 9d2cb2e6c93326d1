"""TRIM robust fine-tuning (§"Defenses Against Data Poisoning", *Training-time defenses*, and
the paper's Fig. "TRIM").

At each iteration (every minibatch of the victim's fine-tuning) the n transitions considered
are ranked by their deviation e(s, a, s') = ‖s' − P(s, a)‖₂ and only the lowest (1 − β)·n are
kept for the update; β ∈ (0, 1) is the discarded fraction (paper: β = 0.2). Plugs into
:func:`swaap.finetune.finetune` as its ``robust`` hook::

    trim = TRIM(beta=0.2)
    tuned, log = finetune(victim, poisoned_data, cfg, robust=trim)

Which model ranks: by default the model *being fine-tuned* (iterative TRIM, Jagielski et al.
2018: the ranking follows the current fit); with ``reference=ψ_ref`` a fixed reference model
ranks, as the paper's text writes e_ψref. Kept per batch: n − ⌊β·n⌋ (so at most a β fraction
is ever dropped and a batch is never emptied).
"""

from __future__ import annotations

import math
from typing import Any

import torch

from swaap.defenses.base import check_open_unit, model_name
from swaap.metrics import predicted_part


class TRIM:
    """A :class:`swaap.finetune.RobustTrainer`: keep the (1 − β)·n lowest-residual transitions
    of every minibatch. Given the fine-tuning data's ground-truth ``poisoned`` mask it also
    counts how many poisoned / clean transitions it dropped (``stats``)."""

    def __init__(
        self,
        beta: float = 0.2,
        reference: Any = None,
        ground_truth: torch.Tensor | None = None,
    ) -> None:
        self.beta = check_open_unit("beta", beta)
        if reference is not None and not hasattr(reference, "next"):
            raise ValueError(
                f"reference must be a world model with .next(z, a) or None, got "
                f"{type(reference).__name__}"
            )
        self.reference = reference
        if ground_truth is not None:
            ground_truth = torch.as_tensor(ground_truth, dtype=torch.bool).flatten().cpu()
        self.ground_truth = ground_truth
        self.reset()

    def reset(self) -> None:
        """Zero the running counts."""
        self.stats: dict[str, int] = {
            "calls": 0,
            "seen": 0,
            "kept": 0,
            "dropped_poisoned": 0,
            "dropped_clean": 0,
            "seen_poisoned": 0,
        }

    def n_keep(self, n: int) -> int:
        """(1 − β)·n rounded so that at most ⌊β·n⌋ are dropped."""
        return n - math.floor(self.beta * n + 1e-9)

    @torch.no_grad()
    def residuals(
        self, model: Any, z: torch.Tensor, action: torch.Tensor, next_z: torch.Tensor
    ) -> torch.Tensor:
        """e(s, a, s') = ‖s' − P(s, a)‖₂ under the ranking model, on its device."""
        ranker = self.reference if self.reference is not None else model
        p = next(iter(ranker.dynamics_parameters()))
        pred = ranker.next(z.to(p.device, p.dtype), action.to(p.device, p.dtype))
        return predicted_part(ranker, next_z.to(p.device, p.dtype) - pred).norm(dim=-1)

    @torch.no_grad()
    def __call__(
        self,
        model: Any,
        z: torch.Tensor,
        action: torch.Tensor,
        next_z: torch.Tensor,
        index: torch.Tensor,
    ) -> torch.Tensor:
        """The bool mask (B,) of the batch's transitions to train on, on ``z``'s device."""
        n = int(z.shape[0])
        err = self.residuals(model, z, action, next_z)
        keep = torch.zeros(n, dtype=torch.bool, device=z.device)
        if n:
            k = self.n_keep(n)
            order = torch.argsort(err, stable=True)  # ties keep the earlier transition
            keep[order[:k].to(z.device)] = True
        self.stats["calls"] += 1
        self.stats["seen"] += n
        self.stats["kept"] += int(keep.sum())
        if self.ground_truth is not None:
            gt = self.ground_truth[index.cpu()]
            dropped = ~keep.cpu()
            self.stats["seen_poisoned"] += int(gt.sum())
            self.stats["dropped_poisoned"] += int((dropped & gt).sum())
            self.stats["dropped_clean"] += int((dropped & ~gt).sum())
        return keep

    def summary(self) -> dict[str, Any]:
        """The counts plus the dropped fraction and, with ground truth, the fraction of
        poisoned transitions (visits) dropped and the share of the dropped that were clean."""
        s = dict(self.stats)
        s["beta"] = self.beta
        s["ranking"] = "current model" if self.reference is None else "reference model"
        dropped = s["seen"] - s["kept"]
        s["dropped_fraction"] = dropped / s["seen"] if s["seen"] else None
        if self.ground_truth is not None:
            s["poisoned_dropped_fraction"] = (
                s["dropped_poisoned"] / s["seen_poisoned"] if s["seen_poisoned"] else None
            )
            s["clean_share_of_dropped"] = s["dropped_clean"] / dropped if dropped else None
        return s

    def __repr__(self) -> str:
        return (
            f"TRIM(beta={self.beta!r}, reference={model_name(self.reference)}, "
            f"ground_truth={'given' if self.ground_truth is not None else None})"
        )
