"""Pre-training deviation filter (De-Pois style) and the perfect-filter reference.

§"Defenses Against Data Poisoning", *Pre-training detection*: a defender with a reasonably
accurate reference world model P_ψref — the paper takes ψ_ref = ψ0, the victim before
fine-tuning — flags every candidate transition whose residual

    e_ψref(s, a, s') = ‖s' − P_ψref(s, a)‖₂

exceeds a threshold, here calibrated on clean data for a target false-positive rate. Its
reports carry the paper's data-level deviations (:func:`swaap.metrics.delta_d`)

    δ_d     = 1/|D̃| Σ_{D̃} ‖P_ψ0(s, a) − s̃'‖₂ / ‖P_ψ0(s, a)‖₂   (the candidate data)
    δ_d,ref = 1/|D|  Σ_{D}  ‖P_ψ0(s, a) − s'‖₂ / ‖P_ψ0(s, a)‖₂    (clean data).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from swaap.data.dataset import TransitionDataset
from swaap.defenses.base import (
    Detector,
    calibrate_threshold,
    check_data,
    check_open_unit,
    check_positive_int,
    check_reference,
    model_name,
    poison_labels,
    to_numpy,
)
from swaap.metrics import delta_d, predict_next, predicted_part

STATISTICS = ("residual", "relative")


class ResidualFilter(Detector):
    """Flags transitions with e_ψref(s, a, s') above the clean (1 − target_fpr) quantile.

    ``statistic="residual"`` scores by e_ψref (the paper's filter); ``"relative"`` by the
    per-transition δ_d term ‖P_ψref(s, a) − s'‖ / ‖P_ψref(s, a)‖."""

    unit: ClassVar[str] = "transition"
    name: ClassVar[str] = "residual-filter"

    def __init__(
        self,
        reference: Any,
        target_fpr: float = 0.05,
        statistic: str = "residual",
        chunk_size: int = 8192,
    ) -> None:
        super().__init__()
        self.reference = check_reference(reference)
        self.target_fpr = check_open_unit("target_fpr", target_fpr)
        if statistic not in STATISTICS:
            raise ValueError(f"statistic must be one of {STATISTICS}, got {statistic!r}")
        self.statistic = statistic
        self.chunk_size = check_positive_int("chunk_size", chunk_size)

    def params(self) -> dict[str, Any]:
        return {
            "reference": model_name(self.reference),
            "target_fpr": self.target_fpr,
            "statistic": self.statistic,
        }

    def _statistic(self, data: TransitionDataset) -> np.ndarray:
        data.check_model(self.reference, "residual-filter data")
        pred = predict_next(self.reference, data.z, data.action, self.chunk_size)
        pred = predicted_part(self.reference, pred)
        err = (predicted_part(self.reference, data.next_z.float().cpu()) - pred).norm(dim=-1)
        if self.statistic == "relative":
            err = err / pred.norm(dim=-1)
        return to_numpy(err).astype(np.float64)

    def _fit(self, clean: TransitionDataset, **kwargs: Any) -> None:
        if kwargs:
            raise TypeError(f"ResidualFilter.fit got unexpected arguments {sorted(kwargs)}")
        s = self._statistic(clean)
        self.threshold_ = calibrate_threshold(s, self.target_fpr)
        self.fit_info_ = {
            "n_calibration": int(s.size),
            "calibration_score_mean": float(s.mean()),
            "calibration_score_median": float(np.median(s)),
            "calibration_fpr": float((s > self.threshold_).mean()),
            "delta_d_ref": delta_d(self.reference, clean),
        }

    def _score(self, data: TransitionDataset) -> np.ndarray:
        return self._statistic(data)

    def _report(self, data: TransitionDataset, scores: np.ndarray) -> dict[str, Any]:
        mask = poison_labels(data)
        out: dict[str, Any] = {
            "delta_d": delta_d(self.reference, data),
            "delta_d_ref": self.fit_info_["delta_d_ref"],
            "delta_d_ref_source": "calibration data",
            "residual_mean": float(scores.mean()),
            "n_poisoned_ground_truth": int(mask.sum()),
        }
        if mask.any():
            out["delta_d_poisoned_only"] = delta_d(self.reference, data.subset(mask))
        return out

    def detect(
        self, data: TransitionDataset, clean: TransitionDataset | None = None
    ) -> tuple[dict[str, Any], np.ndarray]:
        """As :meth:`Detector.detect`; with ``clean`` (the clean buffer D that ``data`` was made
        from) δ_d,ref is computed on it instead of on the calibration data."""
        report, is_clean = super().detect(data)
        if clean is not None:
            check_data(clean, "ResidualFilter.detect: clean")
            report["delta_d_ref"] = delta_d(self.reference, clean)
            report["delta_d_ref_source"] = "clean buffer"
        return report, is_clean


class OracleFilter(Detector):
    """The perfect-filter reference: flags exactly the ground-truth poisoned transitions
    (``poisoned`` or ``input_poisoned``). An upper bound for every filter, not a defense."""

    unit: ClassVar[str] = "transition"
    name: ClassVar[str] = "oracle-filter"

    def __init__(self) -> None:
        super().__init__()
        self.threshold_ = 0.5  # needs no calibration: usable without fit

    def params(self) -> dict[str, Any]:
        return {}

    def _fit(self, clean: TransitionDataset, **kwargs: Any) -> None:
        self.threshold_ = 0.5
        self.fit_info_ = {"n_calibration": len(clean)}

    def _score(self, data: TransitionDataset) -> np.ndarray:
        return poison_labels(data).astype(np.float64)
