"""Test-time monitoring of the deployed world model (§"Defenses Against Data Poisoning",
*Test-time monitoring*).

The defender watches real rollout transitions (z_t, a_t, z'_t) of the deployed model P_ψ and
computes the paper's model-level deviation over sliding windows of W consecutive steps of an
episode,

    δ_m(window ending at t) = 1/W Σ_{i=t−W+1}^{t} ‖z'_i − P_ψ(z_i, a_i)‖₂ / ‖z'_i‖₂,

raising an alarm when it exceeds a threshold calibrated on *clean* rollouts: the
(1 − target_false_alarm) quantile of the same window statistic of the clean model
P_ψ0 (δ_m,ref) on rollouts of the clean agent. An episode shorter than W gives one window
over the whole episode. Reported: the window alarm rate, the share of episodes with an alarm
and the time to first alarm (the step t at which the first alarming window ends).

As the paper stresses, this is a late-stage defense: the poisoned model has already been
trained and deployed when it can fire.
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
    evaluate_detection,
    model_name,
    to_numpy,
    trajectory_indices,
)
from swaap.metrics import delta_m, predict_next, predicted_part


class TestTimeMonitor(Detector):
    """Windowed δ_m alarm; unit = rollout window (episodes ascending, windows in time order)."""

    __test__ = False  # not a pytest test class despite the name
    unit: ClassVar[str] = "window"
    name: ClassVar[str] = "test-time-monitor"

    def __init__(
        self,
        reference: Any,
        window: int = 50,
        target_false_alarm: float = 0.05,
        chunk_size: int = 8192,
    ) -> None:
        """``reference``: the clean model ψ0 (calibration, and the default model to monitor).
        ``window``: W steps per window. ``target_false_alarm``: the window false-alarm rate
        the threshold targets on clean rollouts."""
        super().__init__()
        self.reference = check_reference(reference, "the clean ψ0")
        self.window = check_positive_int("window", window)
        self.target_false_alarm = check_open_unit("target_false_alarm", target_false_alarm)
        self.chunk_size = check_positive_int("chunk_size", chunk_size)

    def params(self) -> dict[str, Any]:
        return {
            "reference": model_name(self.reference),
            "window": self.window,
            "target_false_alarm": self.target_false_alarm,
        }

    # ------------------------------------------------------------------ statistic
    def windows(self, data: TransitionDataset, model: Any = None) -> dict[str, Any]:
        """Per window: its episode id, the step it ends at and its δ_m under ``model``
        (default: the reference)."""
        model = self.reference if model is None else model
        data.check_model(model, "monitored rollouts")
        pred = predict_next(model, data.z, data.action, self.chunk_size)
        pred = predicted_part(model, pred)
        nz = predicted_part(model, data.next_z.float().cpu())
        d = to_numpy((nz - pred).norm(dim=-1) / nz.norm(dim=-1)).astype(np.float64)
        steps = to_numpy(data.step).astype(np.int64)
        ids, groups = trajectory_indices(data)
        stat, ep, end = [], [], []
        W = self.window
        for e, g in zip(ids, groups, strict=True):
            de, se = d[g], steps[g]
            if de.size < W:
                stat.append(np.array([de.mean()]))
                end.append(se[-1:])
            else:
                c = np.r_[0.0, np.cumsum(de)]
                stat.append((c[W:] - c[:-W]) / W)
                end.append(se[W - 1 :])
            ep.append(np.full(stat[-1].size, e))
        return {
            "delta_m": np.concatenate(stat),
            "episode": np.concatenate(ep),
            "end_step": np.concatenate(end),
            "per_transition": d,
        }

    # ------------------------------------------------------------------ contract
    def _fit(self, clean: TransitionDataset, **kwargs: Any) -> None:
        if kwargs:
            raise TypeError(f"TestTimeMonitor.fit got unexpected arguments {sorted(kwargs)}")
        w = self.windows(clean)
        self.threshold_ = calibrate_threshold(w["delta_m"], self.target_false_alarm)
        self.fit_info_ = {
            "n_calibration_episodes": int(np.unique(w["episode"]).size),
            "n_calibration_windows": int(w["delta_m"].size),
            "delta_m_ref": float(w["per_transition"].mean()),
            "calibration_false_alarm_rate": float((w["delta_m"] > self.threshold_).mean()),
        }

    def _score(self, data: TransitionDataset) -> np.ndarray:
        return self.windows(data)["delta_m"]

    def score(self, data: TransitionDataset, model: Any = None) -> np.ndarray:
        """Window δ_m of ``model`` (default: the reference) on the rollouts ``data``."""
        self._check_fitted("score")
        check_data(data, "TestTimeMonitor.score: rollouts")
        return self.windows(data, model)["delta_m"]

    def detect(
        self, data: TransitionDataset, model: Any = None
    ) -> tuple[dict[str, Any], np.ndarray]:
        """(report, is_clean per window) for the deployed ``model`` on its rollouts ``data``."""
        self._check_fitted("detect")
        check_data(data, "TestTimeMonitor.detect: rollouts")
        model = self.reference if model is None else model
        w = self.windows(data, model)
        alarm = w["delta_m"] > self.threshold_
        first: list[int | None] = []
        for e in np.unique(w["episode"]):
            hit = np.nonzero(alarm & (w["episode"] == e))[0]
            first.append(int(w["end_step"][hit[0]]) if hit.size else None)
        found = [f for f in first if f is not None]
        report = {
            "detector": self.name,
            "params": self.params(),
            "unit": self.unit,
            "model": model_name(model),
            "threshold": float(self.threshold_),
            "n_units": int(alarm.size),
            "n_flagged": int(alarm.sum()),
            "flagged_fraction": float(alarm.mean()),
            "window_alarm_rate": float(alarm.mean()),
            "n_episodes": len(first),
            "episode_alarm_rate": len(found) / len(first),
            "time_to_first_alarm": first,
            "time_to_first_alarm_mean": float(np.mean(found)) if found else None,
            "delta_m": delta_m(model, data.z, data.action, data.next_z),
            "window_delta_m_mean": float(w["delta_m"].mean()),
            "fit": dict(self.fit_info_),
        }
        return report, ~alarm

    def evaluate_rollouts(
        self,
        clean_rollouts: TransitionDataset,
        attacked_rollouts: TransitionDataset,
        attacked_model: Any,
        clean_model: Any = None,
    ) -> dict[str, Any]:
        """Window-level detection metrics: windows of ``clean_model`` (default: the reference)
        on its clean rollouts are negatives, windows of the deployed ``attacked_model`` on its
        own rollouts positives; plus both detect reports."""
        neg = self.score(clean_rollouts, clean_model)
        pos = self.score(attacked_rollouts, attacked_model)
        labels = np.r_[np.zeros(neg.size, bool), np.ones(pos.size, bool)]
        metrics = evaluate_detection(np.r_[neg, pos], labels, threshold=self.threshold_)
        return {
            "metrics": metrics,
            "clean": self.detect(clean_rollouts, clean_model)[0],
            "attacked": self.detect(attacked_rollouts, attacked_model)[0],
        }

    def keep_mask(self, data: TransitionDataset) -> Any:  # pragma: no cover - not a filter
        raise TypeError("TestTimeMonitor raises alarms on rollouts; it does not filter data")

    def ground_truth(self, data: TransitionDataset) -> np.ndarray:
        """Rollouts carry no poison mask: label windows yourself (e.g. clean-model rollouts
        negative, poisoned-model rollouts positive) and call evaluate_detection."""
        raise TypeError(
            "TestTimeMonitor windows have no ground truth in the data: score clean-model and "
            "poisoned-model rollouts and pass the labels to evaluate_detection"
        )
