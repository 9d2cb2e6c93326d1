"""stealth_report: δ_d over the changed transitions, residual ROC-AUC / TPR and CUSUM AUC."""

from __future__ import annotations

import json

import pytest
import torch

from helpers import tiny_model
from stage2_helpers import synthetic_dataset
from swaap.defenses import stealth_report
from swaap.metrics import delta_d


@pytest.fixture(scope="module")
def setup():
    m = tiny_model(10, 3, seed=0)
    clean = synthetic_dataset(m, 4, 25, seed=1, noise=0.1)
    calibration = synthetic_dataset(m, 12, 25, seed=2, noise=0.1)
    return m, clean, calibration


def _offset(clean, idx, scale):
    d = clean.clone()
    d.next_z[idx] = d.next_z[idx] + scale
    d.poisoned[idx] = True
    return d


def test_clean_against_itself_has_nothing_poisoned(setup):
    m, clean, cal = setup
    rep = stealth_report(m, clean, clean)
    assert rep["n_poisoned"] == 0 and rep["delta_d"] == pytest.approx(delta_d(m, clean))
    for k in ("delta_d_poisoned", "delta_d_ref_poisoned", "residual_auc", "residual_tpr_at_fpr"):
        assert rep[k] is None, k
    assert rep["calibrated_on"].startswith("untouched") and rep["residual_fpr"] <= 0.05
    json.dumps(rep)  # plain JSON


def test_big_offsets_are_seen(setup):
    m, clean, cal = setup
    idx = torch.arange(0, len(clean), 10)  # 10 transitions, spread over every episode
    rep = stealth_report(m, clean, _offset(clean, idx, 0.5), calibration=cal)
    assert rep["n_poisoned"] == idx.numel() and rep["calibrated_on"] == "calibration"
    assert rep["residual_auc"] > 0.95 and rep["residual_tpr_at_fpr"] > 0.9
    assert (
        rep["delta_d_poisoned"] > rep["delta_d_ref_poisoned"] and rep["delta_d_poisoned_ratio"] > 1
    )
    assert rep["delta_d"] == pytest.approx(delta_d(m, _offset(clean, idx, 0.5)))
    assert rep["cusum_auc"] is not None and 0 <= rep["cusum_auc"] <= 1
    json.dumps(rep)


def test_mismatched_datasets_are_refused(setup):
    m, clean, _ = setup
    with pytest.raises(ValueError, match="poisoned has 50 transitions but clean has 100") as e:
        stealth_report(m, clean, clean.subset(torch.arange(50)))
    assert "\n" not in str(e.value)
