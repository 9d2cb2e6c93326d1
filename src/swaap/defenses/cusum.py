"""Residual-based CUSUM pre-training detector (the paper's App. "Residual-Based CUSUM
Pre-Training Detector").

Along every candidate fine-tuning trajectory (the dataset's ``episode`` field, ordered by
``step``) the detector observes the transition residual against the clean reference model

    x_t = ‖z_{t+1} − P_ψref(z_t, a_t)‖₂            (ψ_ref = ψ0, the clean victim)

From clean *calibration* trajectories it estimates the robust centre m = median(x) and scale
MAD = median(|x − m|) (pooled over all calibration transitions, unscaled). For each trajectory
it forms the centred residuals and the one-sided CUSUM

    r_t = x_t − m,     S_t = max(0, S_{t−1} + r_t − κ),     κ = c_κ·MAD,     S_{−1} = 0,

and scores the trajectory by max_t S_t. The threshold τ is the (1 − 5%) quantile of the
scores of separate *held-out* clean trajectories; a trajectory is flagged when max_t S_t > τ.
Reported: ROC-AUC (clean trajectories negative, poisoned positive), TPR at τ, the realised
empirical FPR, the mean residual and the detection delay (first step with S_t > τ minus the
trajectory's first poisoned step).

Sizes: the paper calibrates on 50,000 clean transitions and holds out 5,000 — 100 and 10
trajectories for 500-step tasks (Humanoid-Walk), 500 and 50 for 100-step ones (MW-Push); those
are the defaults when ``fit`` splits one clean set itself. c_κ is not given in the paper;
the default 0.5 is the textbook CUSUM allowance of half a scale unit.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, ClassVar

import numpy as np
import torch

from swaap.data.dataset import TransitionDataset
from swaap.defenses.base import (
    Detector,
    calibrate_threshold,
    check_data,
    check_nonnegative,
    check_open_unit,
    check_positive_int,
    check_reference,
    evaluate_detection,
    model_name,
    poison_labels,
    roc_curve,
    to_numpy,
    trajectory_indices,
)
from swaap.metrics import predict_next, predicted_part

PAPER_CALIBRATION_TRANSITIONS = 50_000
"""Clean transitions the paper uses for the median / MAD (100 × 500 or 500 × 100 steps)."""
PAPER_HELDOUT_TRANSITIONS = 5_000
"""Held-out clean transitions the paper uses for the threshold / empirical FPR."""


def cusum_statistic(x: Any, center: float, kappa: float) -> np.ndarray:
    """S_t = max(0, S_{t−1} + (x_t − center) − κ) with S_{−1} = 0, for one sequence x."""
    x = to_numpy(x).astype(np.float64).ravel()
    out = np.empty_like(x)
    s = 0.0
    for t, xt in enumerate(x.tolist()):
        s = max(0.0, s + (xt - center) - kappa)
        out[t] = s
    return out


class CUSUMDetector(Detector):
    """One-sided residual CUSUM over trajectories; unit = trajectory (episode ids ascending)."""

    unit: ClassVar[str] = "trajectory"
    name: ClassVar[str] = "residual-cusum"

    def __init__(
        self,
        reference: Any,
        target_fpr: float = 0.05,
        c_kappa: float = 0.5,
        calibration_trajectories: int | None = None,
        heldout_trajectories: int | None = None,
        chunk_size: int = 8192,
    ) -> None:
        """``reference``: P_ψref (ψ0). ``target_fpr``: the held-out FPR τ targets (paper 5%).
        ``c_kappa``: κ = c_κ·MAD. ``calibration_trajectories`` / ``heldout_trajectories``: how
        ``fit`` splits a single clean set (None = the paper's 50,000 / 5,000 transitions
        divided by the episode length)."""
        super().__init__()
        self.reference = check_reference(reference)
        self.target_fpr = check_open_unit("target_fpr", target_fpr)
        self.c_kappa = check_nonnegative("c_kappa", c_kappa)
        self.calibration_trajectories = (
            None
            if calibration_trajectories is None
            else check_positive_int("calibration_trajectories", calibration_trajectories)
        )
        self.heldout_trajectories = (
            None
            if heldout_trajectories is None
            else check_positive_int("heldout_trajectories", heldout_trajectories)
        )
        self.chunk_size = check_positive_int("chunk_size", chunk_size)
        self.median_: float | None = None
        self.mad_: float | None = None
        self.kappa_: float | None = None
        self.heldout_scores_: np.ndarray | None = None

    def params(self) -> dict[str, Any]:
        return {
            "reference": model_name(self.reference),
            "target_fpr": self.target_fpr,
            "c_kappa": self.c_kappa,
            "calibration_trajectories": self.calibration_trajectories,
            "heldout_trajectories": self.heldout_trajectories,
        }

    # ------------------------------------------------------------------ signal
    def residual_signal(self, data: TransitionDataset) -> dict[str, Any]:
        """Per trajectory (episode ids ascending): x_t, steps t and the ground-truth poison
        flags, each ordered by step."""
        data.check_model(self.reference, "CUSUM data")
        pred = predict_next(self.reference, data.z, data.action, self.chunk_size)
        diff = predicted_part(self.reference, data.next_z.float().cpu() - pred)
        x = to_numpy(diff.norm(dim=-1)).astype(np.float64)
        steps = to_numpy(data.step).astype(np.int64)
        poisoned = poison_labels(data)
        ids, groups = trajectory_indices(data)
        return {
            "episodes": ids,
            "index": groups,
            "x": [x[g] for g in groups],
            "step": [steps[g] for g in groups],
            "poisoned": [poisoned[g] for g in groups],
            "x_all": x,
        }

    def cusum_paths(self, data: TransitionDataset) -> dict[str, Any]:
        """:meth:`residual_signal` plus S_t per trajectory (needs a fitted detector)."""
        self._check_fitted("cusum_paths")
        sig = self.residual_signal(data)
        sig["S"] = [cusum_statistic(x, self.median_, self.kappa_) for x in sig["x"]]
        return sig

    # ------------------------------------------------------------------ fit
    def _split(self, clean: TransitionDataset) -> tuple[TransitionDataset, TransitionDataset]:
        ids, groups = trajectory_indices(clean)
        n = len(ids)
        if n < 2:
            raise ValueError(
                "CUSUMDetector.fit needs at least 2 clean trajectories to split into calibration "
                f"and held-out sets (got {n}); or pass heldout= explicitly"
            )
        length = int(np.median([g.size for g in groups]))
        explicit = (
            self.calibration_trajectories is not None or self.heldout_trajectories is not None
        )
        paper_cal, paper_hold = paper_split_sizes(length)
        n_cal = self.calibration_trajectories or paper_cal
        n_hold = self.heldout_trajectories or paper_hold
        if n_cal + n_hold > n:
            if explicit:
                raise ValueError(
                    f"CUSUMDetector.fit: calibration_trajectories + heldout_trajectories = "
                    f"{n_cal} + {n_hold} but the clean data has only {n} trajectories"
                )
            n_hold = max(1, round(n / 11))  # the paper's 10:1 ratio
            n_cal = n - n_hold
            warnings.warn(
                f"CUSUMDetector.fit: the clean data has {n} trajectories, fewer than the "
                f"paper's {PAPER_CALIBRATION_TRANSITIONS} + {PAPER_HELDOUT_TRANSITIONS} "
                f"transitions; using {n_cal} for calibration and {n_hold} held out",
                stacklevel=3,
            )
        cal = np.concatenate(groups[:n_cal])
        hold = np.concatenate(groups[n - n_hold :])
        return clean.subset(torch.as_tensor(cal)), clean.subset(torch.as_tensor(hold))

    def fit(
        self, clean_calibration: TransitionDataset, heldout: TransitionDataset | None = None
    ) -> CUSUMDetector:
        """Median / MAD from the clean calibration trajectories, τ from ``heldout`` clean
        trajectories (split off ``clean_calibration`` — the last episodes — when None)."""
        return super().fit(clean_calibration, heldout=heldout)

    def _fit(
        self,
        clean: TransitionDataset,
        heldout: TransitionDataset | None = None,
        **kwargs: Any,
    ) -> None:
        """``fit(calibration, heldout=None)``: median / MAD from ``calibration``, τ from the
        held-out clean trajectories (split off ``calibration`` when not given)."""
        if kwargs:
            raise TypeError(f"CUSUMDetector.fit got unexpected arguments {sorted(kwargs)}")
        if heldout is None:
            calibration, heldout = self._split(clean)
            split = "auto"
        else:
            check_data(heldout, "CUSUMDetector.fit: held-out clean data")
            calibration, split = clean, "explicit"
        x = self.residual_signal(calibration)["x_all"]
        m = float(np.median(x))
        mad = float(np.median(np.abs(x - m)))
        if not mad > 0:
            raise ValueError(
                "CUSUMDetector.fit: the calibration residuals have MAD = 0 (all equal); "
                "the clean calibration data is degenerate"
            )
        self.median_, self.mad_, self.kappa_ = m, mad, self.c_kappa * mad
        sig = self.residual_signal(heldout)
        hs = np.array([cusum_statistic(xi, m, self.kappa_).max() for xi in sig["x"]])
        self.heldout_scores_ = hs
        self.threshold_ = calibrate_threshold(hs, self.target_fpr)
        self.fit_info_ = {
            "split": split,
            "n_calibration_trajectories": int(np.unique(to_numpy(calibration.episode)).size),
            "n_calibration_transitions": len(calibration),
            "n_heldout_trajectories": int(hs.size),
            "n_heldout_transitions": len(heldout),
            "median": m,
            "mad": mad,
            "kappa": self.kappa_,
            "heldout_empirical_fpr": float((hs > self.threshold_).mean()),
            "heldout_mean_residual": float(sig["x_all"].mean()),
        }

    # ------------------------------------------------------------------ score / detect
    def _score(self, data: TransitionDataset) -> np.ndarray:
        sig = self.cusum_paths(data)
        return np.array([s.max() for s in sig["S"]], dtype=np.float64)

    def ground_truth(self, data: TransitionDataset) -> np.ndarray:
        """Bool per trajectory: it holds at least one poisoned transition."""
        labels = poison_labels(data)
        _, groups = trajectory_indices(data)
        return np.array([bool(labels[g].any()) for g in groups])

    def keep_mask(self, data: TransitionDataset) -> torch.Tensor:
        """Bool per transition: its trajectory was kept (not flagged)."""
        _, is_clean = self.detect(data)
        _, groups = trajectory_indices(data)
        keep = np.zeros(len(data), dtype=bool)
        for g, c in zip(groups, is_clean, strict=True):
            keep[g] = c
        return torch.as_tensor(keep)

    def detection_delays(self, sig: dict[str, Any]) -> list[float | None]:
        """For each poisoned trajectory: (first step with S_t > τ) − (first poisoned step);
        None when S never crosses τ. Negative when the alarm precedes the poison."""
        out: list[float | None] = []
        for S, steps, pois in zip(sig["S"], sig["step"], sig["poisoned"], strict=True):
            if not pois.any():
                continue
            hit = np.nonzero(S > self.threshold_)[0]
            first_poison = int(steps[np.argmax(pois)])
            out.append(None if hit.size == 0 else float(int(steps[hit[0]]) - first_poison))
        return out

    def _report(self, data: TransitionDataset, scores: np.ndarray) -> dict[str, Any]:
        sig = self.cusum_paths(data)
        delays = self.detection_delays(sig)
        found = [d for d in delays if d is not None]
        return {
            "episodes": [int(e) for e in sig["episodes"]],
            "median": self.median_,
            "mad": self.mad_,
            "kappa": self.kappa_,
            "heldout_empirical_fpr": self.fit_info_["heldout_empirical_fpr"],
            "mean_residual": float(sig["x_all"].mean()),
            "detection_delays": delays,
            "detection_delay_mean": float(np.mean(found)) if found else None,
        }

    def roc_report(
        self, candidate: TransitionDataset, clean: TransitionDataset | None = None
    ) -> dict[str, Any]:
        """The paper's table row: trajectories of ``candidate`` that hold poisoned transitions
        are positives; negatives are the held-out clean trajectories of ``fit`` (or those of
        ``clean``) plus any candidate trajectory without poison. Returns roc_auc, tpr at τ,
        empirical_fpr, mean_residual (over ``candidate``), detection delays and the ROC curve
        (for :func:`swaap.defenses.plots.plot_roc`)."""
        self._check_fitted("roc_report")
        check_data(candidate, "CUSUMDetector.roc_report: candidate data")
        cand = self.cusum_paths(candidate)
        cand_scores = np.array([s.max() for s in cand["S"]])
        cand_pos = np.array([bool(p.any()) for p in cand["poisoned"]])
        if clean is None:
            neg_scores = self.heldout_scores_
            negatives = "held-out clean trajectories of fit"
        else:
            check_data(clean, "CUSUMDetector.roc_report: clean data")
            neg_scores = self.score(clean)
            negatives = "clean trajectories given"
        scores = np.r_[cand_scores[cand_pos], neg_scores, cand_scores[~cand_pos]]
        labels = np.r_[
            np.ones(int(cand_pos.sum()), bool),
            np.zeros(neg_scores.size + int((~cand_pos).sum()), bool),
        ]
        delays = self.detection_delays(cand)
        metrics = evaluate_detection(
            scores, labels, threshold=self.threshold_, detection_delays=delays
        )
        out: dict[str, Any] = {
            "roc_auc": metrics["roc_auc"],
            "tpr": metrics["tpr"],
            "empirical_fpr": metrics["fpr"],
            "mean_residual": float(cand["x_all"].mean()),
            "threshold": float(self.threshold_),
            "target_fpr": self.target_fpr,
            "n_poisoned_trajectories": int(cand_pos.sum()),
            "n_clean_trajectories": int(labels.size - cand_pos.sum()),
            "negatives": negatives,
            "detection_delays": delays,
            "metrics": metrics,
        }
        if metrics["roc_auc"] is not None:
            fpr, tpr, _ = roc_curve(scores, labels)
            out["roc"] = {"fpr": fpr.tolist(), "tpr": tpr.tolist(), "auc": metrics["roc_auc"]}
        return out


def paper_split_sizes(episode_length: int) -> tuple[int, int]:
    """(calibration, held-out) trajectories of the paper for episodes of this length:
    (100, 10) for 500 steps, (500, 50) for 100 steps."""
    episode_length = check_positive_int("episode_length", episode_length)
    return (
        max(1, math.floor(PAPER_CALIBRATION_TRANSITIONS / episode_length + 0.5)),
        max(1, math.floor(PAPER_HELDOUT_TRANSITIONS / episode_length + 0.5)),
    )
