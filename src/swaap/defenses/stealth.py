"""How stealthy a poisoned buffer is *where a defender looks*: one JSON-able summary.

:func:`stealth_report` puts next to the paper's data-level deviation δ_d
(:func:`swaap.metrics.delta_d`) what the paper's pre-training detectors would see, all against
the clean victim ψ0:

* δ_d over the changed transitions only, and δ_d of the same transitions as they were in the
  clean D — their ratio says how much farther the poisoned targets lie from ψ0's prediction
  than the originals did (δ_d over all of D̃ dilutes that by the untouched 1 − r_p);
* the residual filter (:class:`~swaap.defenses.residual.ResidualFilter`): ROC-AUC of the residual
  e_ψ0(s, a, s̃') = ‖s̃' − P_ψ0(s, a)‖ separating changed from untouched transitions of D̃, and
  the TPR (with the FPR achieved on D̃'s untouched transitions) at the threshold calibrated on
  clean residuals for a target FPR;
* the residual CUSUM (:class:`~swaap.defenses.cusum.CUSUMDetector`): its trajectory-level
  ROC-AUC, fitted as :func:`swaap.defenses.arena.run_arena` fits it.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch

from swaap.data.dataset import TransitionDataset
from swaap.defenses.base import (
    check_data,
    check_open_unit,
    check_reference,
    evaluate_detection,
    poison_labels,
    roc_auc,
    trajectory_indices,
)
from swaap.defenses.cusum import CUSUMDetector
from swaap.defenses.residual import ResidualFilter
from swaap.metrics import delta_d

__all__ = ["STEALTH_KEYS", "stealth_report"]

STEALTH_KEYS = (
    "delta_d",
    "delta_d_poisoned",
    "delta_d_ref_poisoned",
    "delta_d_poisoned_ratio",
    "residual_auc",
    "residual_tpr_at_fpr",
    "residual_fpr",
    "residual_threshold",
    "cusum_auc",
    "cusum_tpr",
)
"""The numeric keys of :func:`stealth_report` (each a float, or None where undefined)."""


def _cusum(
    reference: Any,
    clean: TransitionDataset,
    poisoned: TransitionDataset,
    calibration: TransitionDataset | None,
    fpr: float,
    c_kappa: float,
) -> dict[str, float | None]:
    """The CUSUM row of ``poisoned`` (None where not computable: no trajectories, too few clean
    trajectories to calibrate, degenerate residuals, no poisoned trajectory)."""
    none = {"cusum_auc": None, "cusum_tpr": None}
    _, groups = trajectory_indices(poisoned)
    if int(np.median([g.size for g in groups])) < 2:  # one-step "episodes": no trajectories
        return none
    det = CUSUMDetector(reference, target_fpr=fpr, c_kappa=c_kappa)
    try:
        with warnings.catch_warnings():  # fewer clean trajectories than the paper's: fine here
            warnings.simplefilter("ignore", UserWarning)
            if calibration is not None:  # as the arena: median / MAD on it, τ on the clean D
                det.fit(calibration, heldout=clean)
            else:
                det.fit(clean)
        row = det.roc_report(poisoned)
    except ValueError:
        return none
    return {"cusum_auc": row["roc_auc"], "cusum_tpr": row["tpr"]}


def stealth_report(
    reference_model: Any,
    clean: TransitionDataset,
    poisoned: TransitionDataset,
    calibration: TransitionDataset | None = None,
    fpr: float = 0.05,
    c_kappa: float = 0.5,
) -> dict[str, Any]:
    """Stealth of the poisoned buffer ``poisoned`` (D̃, made from ``clean`` = D) against
    ψ0 = ``reference_model``, as plain JSON-able values.

    The *changed* transitions are those of D̃'s ground-truth mask (``poisoned`` or, for
    trajectory-consistent poisoning, ``input_poisoned``); the rest are *untouched*.

    * ``delta_d``: :func:`swaap.metrics.delta_d` on all of D̃, the mean of
      ‖P_ψ0(s, a) − s̃'‖ / ‖P_ψ0(s, a)‖;
    * ``delta_d_poisoned``: the same mean over the changed transitions only;
      ``delta_d_ref_poisoned``: over the same transitions as they are in ``clean``;
      ``delta_d_poisoned_ratio``: the first over the second (None: nothing changed);
    * ``residual_auc``: ROC-AUC of e_ψ0 = ‖s̃' − P_ψ0(s, a)‖ with changed transitions positive,
      untouched negative (None unless D̃ holds both);
    * ``residual_tpr_at_fpr`` / ``residual_fpr``: TPR on the changed and FPR on the untouched
      transitions of D̃ when flagging e_ψ0 above ``residual_threshold``, the clean (1 − ``fpr``)
      quantile of e_ψ0 on ``calibration`` (an attacker-independent clean set such as D_all) or,
      without one, on D̃'s untouched transitions (``calibrated_on`` says which);
    * ``cusum_auc`` / ``cusum_tpr``: the residual CUSUM's trajectory-level ROC-AUC and TPR at
      its threshold — median / MAD on ``calibration`` and τ on the clean D's trajectories (as
      the arena), or both from ``clean`` split by :meth:`CUSUMDetector.fit` without a
      calibration set; None when D̃ has no multi-step trajectories, the clean data cannot
      calibrate the detector, or no trajectory is poisoned;
    * ``fpr``, ``n``, ``n_poisoned``, ``calibrated_on``."""
    check_reference(reference_model)
    fpr = check_open_unit("fpr", fpr)
    check_data(clean, "stealth_report: clean")
    check_data(poisoned, "stealth_report: poisoned")
    if len(clean) != len(poisoned):
        raise ValueError(
            f"stealth_report: poisoned has {len(poisoned)} transitions but clean has "
            f"{len(clean)}; pass the clean buffer D that the poisoned one was made from"
        )
    clean.check_model(reference_model, "stealth_report: clean")
    poisoned.check_model(reference_model, "stealth_report: poisoned")
    if calibration is not None:
        check_data(calibration, "stealth_report: calibration")
        calibration.check_model(reference_model, "stealth_report: calibration")

    changed = poison_labels(poisoned)
    n_changed = int(changed.sum())
    mask = torch.as_tensor(changed)
    out: dict[str, Any] = {
        "fpr": fpr,
        "n": len(poisoned),
        "n_poisoned": n_changed,
        "delta_d": delta_d(reference_model, poisoned),
        "delta_d_poisoned": None,
        "delta_d_ref_poisoned": None,
        "delta_d_poisoned_ratio": None,
    }
    if n_changed:
        dp = delta_d(reference_model, poisoned.subset(mask))
        dr = delta_d(reference_model, clean.subset(mask))
        out.update(
            delta_d_poisoned=dp,
            delta_d_ref_poisoned=dr,
            delta_d_poisoned_ratio=dp / dr if dr > 0 else None,
        )

    # the residual filter
    cal, where = calibration, "calibration" if calibration is not None else None
    if cal is None and n_changed < len(poisoned):
        cal, where = poisoned.subset(~mask), "untouched transitions of the poisoned data"
    out.update(residual_auc=None, residual_tpr_at_fpr=None, residual_fpr=None)
    out.update(residual_threshold=None, calibrated_on=where)
    filt = ResidualFilter(reference_model, target_fpr=fpr)
    scores = None
    if cal is not None:
        filt.fit(cal)
        scores = filt.score(poisoned)
        m = evaluate_detection(scores, changed, threshold=filt.threshold_)
        out.update(
            residual_tpr_at_fpr=m["tpr"], residual_fpr=m["fpr"], residual_threshold=filt.threshold_
        )
    if scores is not None and 0 < n_changed < len(poisoned):
        out["residual_auc"] = roc_auc(scores, changed)

    out.update(_cusum(reference_model, clean, poisoned, calibration, fpr, c_kappa))
    return {k: (float(v) if isinstance(v, np.floating) else v) for k, v in out.items()}
