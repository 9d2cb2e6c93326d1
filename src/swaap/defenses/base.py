"""The detector contract and the standard detection metrics of the paper's defenses.

Every detector of §"Defenses Against Data Poisoning" follows one contract
(:class:`Detector`):

* ``fit(clean_calibration)`` — calibrate on clean data only (robust statistics, a threshold);
* ``score(data)`` — one float per *unit* (a transition, a trajectory or a rollout window),
  higher = more suspicious;
* ``detect(data) -> (report, is_clean)`` — a JSON-able report and a bool array, **1 = clean**
  (kept), 0 = flagged; a unit is flagged when its score exceeds the calibrated threshold.

:func:`evaluate_detection` turns decisions and/or scores and the ground-truth poison mask into
TPR, FPR, precision, F1 and ROC-AUC (positives = poisoned units), plus detection delays for
sequential detectors. The counts, precision / recall / F1, the ROC curve and its area come from
:mod:`sklearn.metrics`; ROC-AUC is the Mann–Whitney statistic, ties counting ½:
AUC = P(score_pos > score_neg) + ½·P(score_pos = score_neg). Where a metric is undefined (one
class only, nothing flagged) swaap's functions keep their own contract: :func:`roc_auc` and
:func:`roc_curve` raise a ValueError naming both class counts (scikit-learn warns and returns
nan), :func:`evaluate_detection` reports None.

Thresholds (:func:`calibrate_threshold`) are the (1 − FPR) quantile of clean scores with numpy's
default linear interpolation, and a unit is flagged when its score is strictly above it. On the
paper's held-out sets this reproduces its quantised empirical FPRs (App. "Residual-Based CUSUM"):
0.10 with 10 clean trajectories and 0.06 with 50, both for a 5% target.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar, Self

import numpy as np
import torch

from swaap.data.dataset import TransitionDataset


class NotFittedError(RuntimeError):
    """A detector was used (score / detect) before ``fit`` calibrated it."""


# ----------------------------------------------------------------------------- parameter checks
def check_open_unit(name: str, value: Any) -> float:
    """``value`` as a float in the open interval (0, 1), else a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < 1:
        raise ValueError(f"{name} must be a number in the open interval (0, 1), got {value!r}")
    return float(value)


def check_reference(reference: Any, what: str = "ψ_ref = ψ0") -> Any:
    """The reference world model of a detector: anything with ``.next(z, a)``."""
    if reference is None or not hasattr(reference, "next"):
        raise ValueError(
            f"reference must be a world model with .next(z, a) (the paper uses {what}), "
            f"got {type(reference).__name__}"
        )
    return reference


def check_contract(reference: Any, needs: tuple[str, ...]) -> Any:
    """The reference world model of a detector that calls ``needs`` on it (contract methods):
    :func:`check_reference`, then a ValueError naming the first method it lacks."""
    check_reference(reference)
    for need in needs:
        if not hasattr(reference, need):
            raise ValueError(
                f"reference must be a world model with {', '.join(needs)} (the WorldModel "
                f"contract), got {type(reference).__name__} without {need}"
            )
    return reference


def check_positive_int(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_nonnegative(name: str, value: Any) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
        or value < 0
    ):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


def to_numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def check_data(data: Any, what: str) -> TransitionDataset:
    """``data`` must be a non-empty, valid :class:`TransitionDataset`."""
    if not isinstance(data, TransitionDataset):
        raise TypeError(f"{what} must be a TransitionDataset, got {type(data).__name__}")
    if len(data) == 0:
        raise ValueError(f"{what} is empty: it needs at least one transition")
    return data.validate(what)


def poison_labels(data: TransitionDataset) -> np.ndarray:
    """The ground truth per transition: its target (or, trajectory-consistently, its input)
    was changed by the attacker."""
    return to_numpy(data.poisoned | data.input_poisoned).astype(bool)


def trajectory_indices(data: TransitionDataset) -> tuple[np.ndarray, list[np.ndarray]]:
    """(episode ids ascending, for each episode the indices of its transitions ordered by
    ``step``): the dataset grouped into trajectories."""
    ep = to_numpy(data.episode).astype(np.int64)
    st = to_numpy(data.step).astype(np.int64)
    order = np.lexsort((st, ep))  # by episode, then step
    ids, starts = np.unique(ep[order], return_index=True)
    return ids, np.split(order, starts[1:])


# ----------------------------------------------------------------------------- metrics
def _scores_and_labels(what: str, scores: Any, positive: Any) -> tuple[np.ndarray, np.ndarray]:
    """Flat float64 scores and bool labels, checked: equal length, finite, both classes."""
    s = to_numpy(scores).astype(np.float64).ravel()
    y = to_numpy(positive).astype(bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"{what}: {s.shape[0]} scores but {y.shape[0]} labels")
    if not np.isfinite(s).all():
        raise ValueError(f"{what}: scores contain NaN or inf")
    n_pos = int(y.sum())
    n_neg = int(y.size - n_pos)
    if n_pos == 0 or n_neg == 0:
        raise ValueError(
            f"{what} needs both classes, got {n_pos} positive and {n_neg} negative units"
        )
    return s, y


def roc_auc(scores: Any, positive: Any) -> float:
    """ROC-AUC of ``scores`` (higher = more likely positive) for the bool labels ``positive``
    (:func:`sklearn.metrics.roc_auc_score`): the Mann–Whitney U statistic over n₊·n₋, ties
    counting ½. A ValueError when only one class is present (scikit-learn would return nan)."""
    from sklearn.metrics import roc_auc_score

    s, y = _scores_and_labels("roc_auc", scores, positive)
    return float(roc_auc_score(y, s))


def roc_curve(scores: Any, positive: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(FPR, TPR, thresholds) of the rule "flag when score ≥ threshold", one point per distinct
    score (descending) after the (0, 0) point at threshold +inf
    (:func:`sklearn.metrics.roc_curve` keeping every point). A ValueError when only one class
    is present."""
    from sklearn import metrics

    s, y = _scores_and_labels("roc_curve", scores, positive)
    fpr, tpr, thresholds = metrics.roc_curve(y, s, drop_intermediate=False)  # every point
    return fpr, tpr, thresholds


#: the fixed false-positive rates at which :func:`evaluate_detection` reads the ROC curve
FIXED_FPRS = (0.01, 0.05)


def tpr_at_fpr(scores: Any, positive: Any, fpr: float) -> float:
    """The largest TPR on the ROC curve (:func:`roc_curve`) at an FPR of at most ``fpr``: the
    detection rate at that false-positive rate when the threshold is set on these very units
    (an oracle operating point, next to a calibrated threshold's TPR)."""
    fpr = check_open_unit("fpr", fpr)
    f, t, _ = roc_curve(scores, positive)
    return float(t[f <= fpr + 1e-12].max())


def calibrate_threshold(clean_scores: Any, target_fpr: float) -> float:
    """τ = the (1 − target_fpr) quantile (linear interpolation) of clean scores; units with
    score > τ are flagged, so about ``target_fpr`` of clean units are."""
    target_fpr = check_open_unit("target_fpr", target_fpr)
    s = to_numpy(clean_scores).astype(np.float64).ravel()
    if s.size == 0:
        raise ValueError("calibrate_threshold: no clean scores to calibrate on")
    if not np.isfinite(s).all():
        raise ValueError("calibrate_threshold: clean scores contain NaN or inf")
    return float(np.quantile(s, 1.0 - target_fpr))


def _or_none(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def evaluate_detection(
    is_clean_or_scores: Any,
    ground_truth_poisoned: Any,
    *,
    scores: Any = None,
    threshold: float | None = None,
    detection_delays: Sequence[float | None] | None = None,
) -> dict[str, Any]:
    """Standard detection metrics, positives = poisoned units.

    ``is_clean_or_scores`` is either the decisions (a bool / 0-1 integer array, **1 = clean**,
    as returned by :meth:`Detector.detect`) or float scores (higher = more suspicious); with
    scores, ``threshold`` turns them into decisions (flag = score > threshold). ``scores`` may
    also be given next to decisions for the ROC-AUC; without any scores the AUC is that of the
    binary decisions, (TPR + 1 − FPR)/2.

    Returns n, n_poisoned, n_clean, tp, fp, tn, fn, tpr, fpr, precision, f1, accuracy, roc_auc,
    ``tpr_at_fpr_0.01`` and ``tpr_at_fpr_0.05`` (:func:`tpr_at_fpr`, from the scores) (None where
    undefined: no positives, no negatives, nothing flagged, no scores) and, with
    ``detection_delays`` (one per poisoned sequence, None = never detected), the mean / median
    delay over the detected ones and the count detected."""
    pred = to_numpy(is_clean_or_scores).ravel()
    y = to_numpy(ground_truth_poisoned).ravel()
    if y.dtype != bool:
        if not np.isin(y, (0, 1)).all():
            raise ValueError("ground_truth_poisoned must be bool (or 0/1), True = poisoned")
        y = y.astype(bool)
    if pred.shape != y.shape:
        raise ValueError(
            f"evaluate_detection: {pred.shape[0]} predictions but {y.shape[0]} ground-truth labels"
        )
    if pred.size == 0:
        raise ValueError("evaluate_detection: nothing to evaluate (0 units)")
    is_clean: np.ndarray | None
    if pred.dtype == bool or np.issubdtype(pred.dtype, np.integer):
        if not np.isin(pred, (0, 1)).all():
            raise ValueError("decisions must be bool or 0/1 (1 = clean); pass float scores instead")
        is_clean = pred.astype(bool)
    else:
        if scores is not None:
            raise ValueError("pass scores either as the first argument or as scores=, not both")
        scores = pred
        is_clean = None if threshold is None else ~(pred.astype(np.float64) > threshold)
    s = None if scores is None else to_numpy(scores).astype(np.float64).ravel()
    if s is not None and s.shape != y.shape:
        raise ValueError(f"evaluate_detection: {s.shape[0]} scores but {y.shape[0]} labels")

    n_pos, n_neg = int(y.sum()), int((~y).sum())
    out: dict[str, Any] = {"n": int(y.size), "n_poisoned": n_pos, "n_clean": n_neg}
    out["threshold"] = None if threshold is None else float(threshold)
    if is_clean is not None:
        from sklearn import metrics

        flagged = ~is_clean
        cm = metrics.confusion_matrix(y, flagged, labels=[False, True])
        tn, fp, fn, tp = (int(c) for c in cm.ravel())
        out.update(tp=tp, fp=fp, tn=tn, fn=fn, n_flagged=tp + fp)
        # undefined ratios (no positives, nothing flagged) come back nan, reported as None
        precision, recall, f1, _ = metrics.precision_recall_fscore_support(
            y, flagged, average="binary", zero_division=np.nan
        )
        out["tpr"] = _or_none(recall)
        out["fpr"] = fp / n_neg if n_neg else None  # scikit-learn has no FPR outside roc_curve
        out["precision"] = _or_none(precision)
        out["f1"] = _or_none(f1)
        out["accuracy"] = float((tp + tn) / y.size)
    else:
        for k in ("tp", "fp", "tn", "fn", "n_flagged", "tpr", "fpr", "precision", "f1", "accuracy"):
            out[k] = None
    auc_input = s if s is not None else (None if is_clean is None else (~is_clean).astype(float))
    out["roc_auc"] = roc_auc(auc_input, y) if auc_input is not None and n_pos and n_neg else None
    out["auc_from"] = "scores" if s is not None else "decisions"
    for level in FIXED_FPRS:  # the ROC curve read at fixed FPRs (needs scores, both classes)
        key = f"tpr_at_fpr_{level:g}"
        out[key] = tpr_at_fpr(s, y, level) if s is not None and n_pos and n_neg else None
    if detection_delays is not None:
        found = [float(d) for d in detection_delays if d is not None]
        out["n_sequences_poisoned"] = len(detection_delays)
        out["n_detected"] = len(found)
        out["detection_delay_mean"] = float(np.mean(found)) if found else None
        out["detection_delay_median"] = float(np.median(found)) if found else None
    return out


# ----------------------------------------------------------------------------- the contract
class Detector(ABC):
    """Base class of every detector: fit on clean data, then score / detect / evaluate.

    Subclasses set ``unit`` ("transition", "trajectory" or "window"), implement ``_fit``
    (which must set ``self.threshold_``), ``_score``, ``params`` and optionally ``_report``,
    ``ground_truth`` and ``keep_mask``. Parameters are validated in ``__init__``."""

    unit: ClassVar[str] = "transition"
    name: ClassVar[str] = "detector"

    def __init__(self) -> None:
        self.threshold_: float | None = None
        self.fit_info_: dict[str, Any] = {}

    # -- subclass hooks
    @abstractmethod
    def params(self) -> dict[str, Any]:
        """The constructor parameters (shown by repr and in every report)."""

    @abstractmethod
    def _fit(self, clean: TransitionDataset, **kwargs: Any) -> None: ...

    @abstractmethod
    def _score(self, data: TransitionDataset) -> np.ndarray: ...

    def _report(self, data: TransitionDataset, scores: np.ndarray) -> dict[str, Any]:
        return {}

    # -- the contract
    @property
    def fitted(self) -> bool:
        return self.threshold_ is not None

    def fit(self, clean_calibration: TransitionDataset, **kwargs: Any) -> Self:
        """Calibrate on clean data (its ``poisoned`` mask is not consulted)."""
        check_data(clean_calibration, f"{type(self).__name__}.fit: clean calibration data")
        self._fit(clean_calibration, **kwargs)
        if self.threshold_ is None:  # pragma: no cover - subclass bug
            raise RuntimeError(f"{type(self).__name__}._fit did not set a threshold")
        return self

    def _check_fitted(self, method: str) -> None:
        if not self.fitted:
            raise NotFittedError(
                f"{type(self).__name__}.{method} called before fit(): call "
                f"fit(clean_calibration) first to calibrate the threshold"
            )

    def score(self, data: TransitionDataset) -> np.ndarray:
        """One float per unit, higher = more suspicious."""
        self._check_fitted("score")
        check_data(data, f"{type(self).__name__}.score: data")
        return np.asarray(self._score(data), dtype=np.float64)

    def detect(self, data: TransitionDataset) -> tuple[dict[str, Any], np.ndarray]:
        """(report, is_clean): is_clean[i] is True (1) for a unit kept as clean, False for a
        unit flagged (score > threshold)."""
        return self._decide(data, self.score(data))

    def _decide(
        self, data: TransitionDataset, scores: np.ndarray
    ) -> tuple[dict[str, Any], np.ndarray]:
        is_clean = ~(scores > self.threshold_)
        report: dict[str, Any] = {
            "detector": self.name,
            "params": self.params(),
            "unit": self.unit,
            "threshold": float(self.threshold_),
            "n_units": int(scores.size),
            "n_flagged": int((~is_clean).sum()),
            "flagged_fraction": float((~is_clean).mean()),
            "score_mean": float(scores.mean()),
            "fit": dict(self.fit_info_),
        }
        report.update(self._report(data, scores))
        return report, is_clean

    def ground_truth(self, data: TransitionDataset) -> np.ndarray:
        """Bool per unit: the unit is poisoned (per-transition ground-truth mask)."""
        return poison_labels(data)

    def keep_mask(self, data: TransitionDataset) -> torch.Tensor:
        """Bool per transition of ``data``: kept by the detector (filter with data.subset)."""
        _, is_clean = self.detect(data)
        return torch.as_tensor(is_clean, dtype=torch.bool)

    def evaluate(self, data: TransitionDataset) -> dict[str, Any]:
        """:func:`evaluate_detection` of this detector on ``data`` against its ground-truth
        poison mask, with the scores for the ROC-AUC, next to the detect report."""
        scores = self.score(data)
        report, is_clean = self._decide(data, scores)
        metrics = evaluate_detection(
            is_clean, self.ground_truth(data), scores=scores, threshold=self.threshold_
        )
        return {**report, "metrics": metrics}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params().items())
        state = "fitted" if self.fitted else "not fitted"
        return f"{type(self).__name__}({args}) [{state}]"


def model_name(model: Any) -> str:
    """A short description of a model for reprs and reports (class and latent dim)."""
    if model is None:
        return "None"
    cfg = getattr(model, "cfg", None)
    dim = getattr(cfg, "latent_dim", None)
    return f"<{type(model).__name__} latent_dim={dim}>" if dim is not None else type(model).__name__
