"""δ_d, δ_m and return statistics, against hand computations."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from helpers import tiny_model
from stage2_helpers import synthetic_dataset
from swaap.metrics import delta_d, delta_m, mean_std_ci, model_distance, residuals


def test_deltas_match_the_paper_formulas():
    m = tiny_model(6, 2, seed=1)
    d = synthetic_dataset(m, episodes=2, length=10, seed=0)
    with torch.no_grad():
        p = m.next(d.z, d.action)
    want_d = ((p - d.next_z).norm(dim=-1) / p.norm(dim=-1)).mean()
    want_m = ((d.next_z - p).norm(dim=-1) / d.next_z.norm(dim=-1)).mean()
    assert delta_d(m, d) == pytest.approx(float(want_d), rel=1e-6)
    assert delta_m(m, d.z, d.action, d.next_z) == pytest.approx(float(want_m), rel=1e-6)
    assert torch.allclose(residuals(m, d.z, d.action, d.next_z), (d.next_z - p).norm(dim=-1))
    assert model_distance(m, m, d.z, d.action) == 0.0
    # a data set that matches the model's predictions has delta_d = 0
    exact = d.clone()
    exact.next_z = p.clone()
    assert delta_d(m, exact) == pytest.approx(0.0, abs=1e-7)


def test_mean_std_ci():
    r = mean_std_ci([1.0, 2.0, 3.0, 4.0])
    assert r["mean"] == 2.5 and r["std"] == pytest.approx(math.sqrt(1.25))
    # t_{0.975, 3} = 3.182446; sem = std(ddof=1)/2
    half = 3.182446305 * (math.sqrt(5 / 3) / 2)
    assert r["ci_halfwidth"] == pytest.approx(half, rel=1e-6)
    assert mean_std_ci([5.0])["ci_halfwidth"] == 0.0
    with pytest.raises(ValueError, match="at least one"):
        mean_std_ci([])
    with pytest.raises(ValueError, match="confidence"):
        mean_std_ci([1.0], confidence=1.5)


def test_mean_std_ci_levels_and_no_spread():
    # t_{0.995, 9} = 3.249836; the interval is symmetric about the mean
    x = [3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0, 5.0, 3.0]
    r = mean_std_ci(x, confidence=0.99)
    sem = float(np.std(x, ddof=1)) / math.sqrt(10)
    assert r["ci_halfwidth"] == pytest.approx(3.249835541 * sem, rel=1e-8)
    assert r["ci_high"] - r["mean"] == pytest.approx(r["mean"] - r["ci_low"], rel=1e-12)
    # no spread: a zero-width interval at the mean, where scipy's t.interval gives nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        flat = mean_std_ci([5.0, 5.0, 5.0, 5.0])
    assert (flat["ci_low"], flat["ci_high"], flat["ci_halfwidth"]) == (5.0, 5.0, 0.0)


def test_paired_difference_against_scipy():
    from scipy import stats

    from swaap.metrics import paired_difference

    a, b = [10.0, 12.0, 9.0, 14.0], [11.0, 15.0, 10.0, 18.0]
    d = paired_difference(a, b)
    assert d["mean"] == pytest.approx(-2.25)
    assert d["p_value"] == pytest.approx(stats.ttest_rel(a, b).pvalue)
    lo, hi = stats.t.interval(0.95, 3, loc=-2.25, scale=stats.sem([-1, -3, -1, -4]))
    assert (d["ci_low"], d["ci_high"]) == (pytest.approx(lo), pytest.approx(hi))
    assert d["relative"] == pytest.approx(-2.25 / 13.5)
    assert math.isnan(paired_difference([1.0, 2.0], [0.0, 1.0])["p_value"])  # no spread
    with pytest.raises(ValueError, match="equal-length"):
        paired_difference([1.0], [1.0, 2.0])
