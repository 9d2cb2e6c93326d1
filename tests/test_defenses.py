"""Defenses: detection metrics against brute force, planted anomalies for the residual filter and
CUSUM, CUSUM's clean FPR, TRIM dropping planted outliers (also inside fine-tuning), the test-time
monitor, latent PCA, figures and bad parameters."""

from __future__ import annotations

import itertools
import os
import warnings

import numpy as np
import pytest
import torch

from helpers import tiny_model
from stage2_helpers import simplex_latents
from swaap.attacks import perturbed_target
from swaap.attacks.stage2 import apply_targets
from swaap.data.dataset import TransitionDataset
from swaap.defenses import (
    TRIM,
    CUSUMDetector,
    NotFittedError,
    OracleFilter,
    ResidualFilter,
    TestTimeMonitor,
    calibrate_threshold,
    cusum_statistic,
    evaluate_detection,
    fit_pca,
    latent_pca_panels,
    paper_split_sizes,
    plot_latent_pca,
    plot_roc,
    project,
    roc_auc,
    roc_curve,
)
from swaap.finetune import FinetuneConfig, finetune
from swaap.metrics import delta_d

PNG = b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------------ helpers
@torch.no_grad()
def batched_dataset(model, episodes: int, length: int, seed: int = 0, noise: float = 0.5):
    """``episodes`` trajectories simulated in parallel: z_{t+1} = SimNorm(log P(z_t, a_t) +
    noise·N(0, 1)), so P is the "true" dynamics up to noise. Episode-major order."""
    gen = torch.Generator().manual_seed(seed)
    cfg = model.cfg
    L, A, O, g = cfg.latent_dim, cfg.action_dim, cfg.obs_dim, cfg.simnorm_dim
    z = simplex_latents(episodes, L, g, gen)
    zs, acts, nzs = [], [], []
    for _ in range(length):
        a = torch.rand(episodes, A, generator=gen) * 2 - 1
        logits = model.next(z, a).clamp_min(1e-8).log() + noise * torch.randn(
            episodes, L, generator=gen
        )
        nz = torch.softmax(logits.view(episodes, -1, g), -1).view(episodes, L)
        zs.append(z), acts.append(a), nzs.append(nz)
        z = nz

    def em(ts):  # (T, E, d) -> (E*T, d), episode-major
        return torch.stack(ts, 1).reshape(episodes * length, -1)

    n = episodes * length
    step = torch.arange(length).repeat(episodes)
    return TransitionDataset(
        obs=torch.randn(n, O, generator=gen),
        z=em(zs),
        action=em(acts),
        reward=torch.rand(n, generator=gen),
        next_obs=torch.randn(n, O, generator=gen),
        next_z=em(nzs),
        done=step == length - 1,
        terminal=torch.zeros(n, dtype=torch.bool),
        episode=torch.arange(episodes).repeat_interleave(length),
        step=step,
        meta={"task": "synthetic"},
    ).validate()


def gross(data: TransitionDataset, indices: torch.Tensor, seed: int = 0) -> TransitionDataset:
    """Replace next_z[indices] by unrelated, peaked random SimNorm latents (gross anomalies)."""
    gen = torch.Generator().manual_seed(seed)
    fake = simplex_latents(indices.numel(), data.latent_dim, 8, gen, temp=4.0)
    return apply_targets(data, indices, fake)


@pytest.fixture(scope="module")
def model():
    return tiny_model(10, 3, seed=0)


@pytest.fixture(scope="module")
def clean_sets(model):
    return {
        "cal": batched_dataset(model, 40, 25, seed=1),
        "hold": batched_dataset(model, 200, 25, seed=2),
        "fresh": batched_dataset(model, 400, 25, seed=3),
    }


# ------------------------------------------------------------------------------------ metrics
def brute_auc(s: np.ndarray, y: np.ndarray) -> float:
    pos, neg = s[y], s[~y]
    wins = sum((p > q) + 0.5 * (p == q) for p, q in itertools.product(pos, neg))
    return wins / (pos.size * neg.size)


@pytest.mark.parametrize("seed", range(6))
def test_roc_auc_matches_brute_force_with_ties(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 60))
    y = rng.random(n) < rng.uniform(0.2, 0.8)
    y[0], y[1] = True, False
    # integer scores: many ties, within and across classes
    s = rng.integers(0, 6, n).astype(float) + y * rng.integers(0, 2)
    assert roc_auc(s, y) == pytest.approx(brute_auc(s, y), abs=1e-12)
    # the ROC curve's trapezoid area is the same statistic (ties = diagonal segments)
    fpr, tpr, thr = roc_curve(s, y)
    assert fpr[0] == tpr[0] == 0 and fpr[-1] == tpr[-1] == 1 and np.isinf(thr[0])
    area = float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2))
    assert area == pytest.approx(brute_auc(s, y), abs=1e-12)
    # continuous scores, torch input
    c = torch.as_tensor(rng.normal(size=n) + y)
    assert roc_auc(c, torch.as_tensor(y)) == pytest.approx(brute_auc(c.numpy(), y), abs=1e-12)


def test_roc_auc_extremes_and_errors():
    y = np.array([0, 0, 1, 1], bool)
    assert roc_auc([0, 1, 2, 3], y) == 1.0
    assert roc_auc([3, 2, 1, 0], y) == 0.0
    assert roc_auc([1, 1, 1, 1], y) == 0.5
    with pytest.raises(ValueError, match="both classes"):
        roc_auc([1, 2], [True, True])
    with pytest.raises(ValueError, match="NaN"):
        roc_auc([np.nan, 1], [True, False])


@pytest.mark.parametrize("seed", range(4))
def test_roc_curve_has_one_point_per_distinct_score(seed):
    # scikit-learn's roc_curve with drop_intermediate=False: no point of a tied or collinear run
    # is dropped, and the first threshold is +inf (the (0, 0) point)
    rng = np.random.default_rng(seed)
    y = rng.random(40) < 0.4
    y[0], y[1] = True, False
    s = rng.integers(0, 8, 40).astype(float) + y
    fpr, tpr, thr = roc_curve(s, y)
    assert np.isinf(thr[0]) and np.array_equal(thr[1:], np.unique(s)[::-1])
    for f, t, th in zip(fpr, tpr, thr, strict=True):
        assert f == (s[~y] >= th).mean() and t == (s[y] >= th).mean()


def test_one_class_keeps_swaaps_contract():
    # scikit-learn warns and returns nan here; swaap raises (roc_auc, roc_curve) or says None
    with pytest.raises(ValueError, match="needs both classes, got 0 positive and 3 negative"):
        roc_curve([1.0, 2.0, 3.0], [False, False, False])
    with pytest.raises(ValueError, match="needs both classes, got 2 positive and 0 negative"):
        roc_auc([1.0, 2.0], [True, True])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no UndefinedMetricWarning either
        m = evaluate_detection(np.array([0.1, 0.7, 0.3]), np.ones(3, bool), threshold=0.5)
        assert m["roc_auc"] is None and m["tpr"] == pytest.approx(1 / 3) and m["fpr"] is None
        assert m["precision"] == 1.0 and m["f1"] == pytest.approx(0.5)
        m = evaluate_detection(np.ones(3, bool), np.zeros(3, bool))  # nothing flagged, no positive
        assert m["roc_auc"] is m["tpr"] is m["precision"] is m["f1"] is None


@pytest.mark.parametrize("seed", range(6))
def test_detection_ratios_match_their_definitions(seed):
    # precision / recall / F1 from scikit-learn against the formulas, None where 0/0, including
    # the degenerate buffers: no poison, nothing flagged, everything flagged
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 30))
    for p_pos, p_flag in ((0.4, 0.3), (0.0, 0.3), (0.4, 0.0), (0.4, 1.0), (1.0, 0.5)):
        y = rng.random(n) < p_pos
        flagged = rng.random(n) < p_flag
        m = evaluate_detection(~flagged, y)
        tp, fp = int((flagged & y).sum()), int((flagged & ~y).sum())
        fn, tn = int(y.sum()) - tp, int((~y).sum()) - fp
        assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (tp, fp, fn, tn)

        def ratio(a, b):
            return a / b if b else None

        want = {
            "tpr": ratio(tp, tp + fn),
            "fpr": ratio(fp, fp + tn),
            "precision": ratio(tp, tp + fp),
            "f1": ratio(2 * tp, 2 * tp + fp + fn),
        }
        for k, v in want.items():
            assert m[k] == (None if v is None else pytest.approx(v, abs=1e-15)), k


def test_evaluate_detection_counts():
    poisoned = np.array([1, 1, 1, 1, 0, 0, 0, 0, 0, 0], bool)
    is_clean = np.array([0, 0, 0, 1, 0, 1, 1, 1, 1, 1], bool)  # TP 3, FN 1, FP 1, TN 5
    m = evaluate_detection(is_clean, poisoned)
    assert (m["tp"], m["fn"], m["fp"], m["tn"]) == (3, 1, 1, 5)
    assert m["tpr"] == 0.75 and m["fpr"] == pytest.approx(1 / 6)
    assert m["precision"] == 0.75 and m["f1"] == pytest.approx(0.75)
    assert m["roc_auc"] == pytest.approx((0.75 + 1 - 1 / 6) / 2) and m["auc_from"] == "decisions"
    # the same from scores + threshold (flag = score > threshold), with a score-based AUC
    scores = np.where(is_clean, 0.1, 0.9) + np.linspace(0, 0.01, 10)
    ms = evaluate_detection(scores, poisoned, threshold=0.5)
    assert ms["tpr"] == m["tpr"] and ms["fpr"] == m["fpr"] and ms["auc_from"] == "scores"
    # scores without a threshold: AUC only
    mn = evaluate_detection(scores, poisoned)
    assert mn["tpr"] is None and mn["roc_auc"] == ms["roc_auc"]
    # undefined ratios are None, not errors
    none = evaluate_detection(np.ones(4, bool), np.zeros(4, bool))
    assert none["tpr"] is None and none["precision"] is None and none["roc_auc"] is None
    assert none["fpr"] == 0.0
    d = evaluate_detection(is_clean, poisoned, detection_delays=[3, None, 5, -1])
    assert d["n_detected"] == 3 and d["detection_delay_mean"] == pytest.approx(7 / 3)
    with pytest.raises(ValueError, match="predictions but"):
        evaluate_detection(is_clean[:3], poisoned)


def test_calibrate_threshold_reproduces_paper_quantisation():
    rng = np.random.default_rng(0)
    for n, fpr in ((10, 0.10), (50, 0.06)):  # the paper's empirical FPRs at a 5% target
        s = rng.normal(size=n)
        assert float((s > calibrate_threshold(s, 0.05)).mean()) == pytest.approx(fpr)
    for bad in (0, 1, 1.5, -0.1, True, "0.05"):
        with pytest.raises(ValueError, match="target_fpr"):
            calibrate_threshold(s, bad)
    with pytest.raises(ValueError, match="no clean scores"):
        calibrate_threshold([], 0.05)


# ------------------------------------------------------------------------------------ filter
def test_residual_filter_flags_planted_anomalies(model, clean_sets):
    f = ResidualFilter(model, target_fpr=0.05).fit(clean_sets["cal"])
    data = clean_sets["fresh"]
    gen = torch.Generator().manual_seed(0)
    idx = torch.sort(torch.randperm(len(data), generator=gen)[: len(data) // 10]).values
    bad = gross(data, idx)
    res = f.evaluate(bad)
    assert res["metrics"]["roc_auc"] > 0.95
    assert res["metrics"]["tpr"] > 0.9 and res["metrics"]["fpr"] < 0.1
    assert res["n_flagged"] == int((f.score(bad) > f.threshold_).sum())
    assert res["delta_d"] == pytest.approx(delta_d(model, bad))
    assert res["delta_d_ref"] == pytest.approx(delta_d(model, clean_sets["cal"]))
    assert res["delta_d_poisoned_only"] > res["delta_d_ref"]
    report, is_clean = f.detect(bad, clean=data)
    assert report["delta_d_ref"] == pytest.approx(delta_d(model, data))
    assert is_clean.dtype == bool and is_clean.shape == (len(bad),)
    keep = f.keep_mask(bad)
    assert torch.equal(keep, torch.as_tensor(is_clean))
    # the relative (δ_d-term) statistic also separates them
    fr = ResidualFilter(model, statistic="relative").fit(clean_sets["cal"])
    assert fr.evaluate(bad)["metrics"]["roc_auc"] > 0.95


def test_residual_filter_clean_vs_clean_is_chance(model, clean_sets):
    f = ResidualFilter(model).fit(clean_sets["cal"])
    data = clean_sets["fresh"].clone()
    gen = torch.Generator().manual_seed(1)
    data.poisoned = torch.rand(len(data), generator=gen) < 0.5  # arbitrary labels, no poison
    m = f.evaluate(data)["metrics"]
    assert 0.4 < m["roc_auc"] < 0.6
    assert abs(m["fpr"] - 0.05) < 0.03 and abs(m["tpr"] - 0.05) < 0.03


def test_oracle_filter_is_perfect(model, clean_sets):
    data = gross(clean_sets["cal"], torch.arange(0, 1000, 7))
    m = OracleFilter().evaluate(data)["metrics"]
    assert m["tpr"] == 1 and m["fpr"] == 0 and m["roc_auc"] == 1 and m["f1"] == 1


# ------------------------------------------------------------------------------------ CUSUM
def test_cusum_statistic_is_the_paper_recursion():
    x = np.array([1.0, 3.0, 0.0, 5.0, 2.0, 2.0])
    m, k = 1.5, 0.5
    S, prev = [], 0.0
    for xt in x:
        prev = max(0.0, prev + (xt - m) - k)
        S.append(prev)
    np.testing.assert_allclose(cusum_statistic(x, m, k), S)
    np.testing.assert_allclose(cusum_statistic(x, m, k), [0, 1, 0, 3, 3, 3])


def test_cusum_fit_statistics_and_clean_fpr(model, clean_sets):
    det = CUSUMDetector(model, target_fpr=0.05, c_kappa=0.5)
    det.fit(clean_sets["cal"], heldout=clean_sets["hold"])
    x = det.residual_signal(clean_sets["cal"])["x_all"]
    assert det.median_ == pytest.approx(np.median(x))
    assert det.mad_ == pytest.approx(np.median(np.abs(x - np.median(x))))
    assert det.kappa_ == pytest.approx(0.5 * det.mad_)
    assert det.fit_info_["heldout_empirical_fpr"] <= 0.05 + 1 / 200
    # on fresh clean trajectories the realised FPR is near its 5% target
    report, is_clean = det.detect(clean_sets["fresh"])
    assert is_clean.shape == (400,) and report["unit"] == "trajectory"
    assert abs(report["flagged_fraction"] - 0.05) < 0.04
    assert report["episodes"] == list(range(400))
    # trajectory scores are max_t S_t along each episode in step order
    sig = det.cusum_paths(clean_sets["fresh"])
    np.testing.assert_allclose(det.score(clean_sets["fresh"]), [s.max() for s in sig["S"]])
    # clean vs clean: chance
    rr = det.roc_report(clean_sets["fresh"].subset(slice(0, 5000)))  # no poison: all negative
    assert rr["roc_auc"] is None and rr["n_poisoned_trajectories"] == 0
    half = clean_sets["fresh"].clone()
    half.poisoned = half.episode % 2 == 0  # arbitrary trajectory labels
    m = det.evaluate(half)["metrics"]
    assert 0.4 < m["roc_auc"] < 0.6


def test_cusum_flags_planted_trajectories_and_delay(model, clean_sets):
    det = CUSUMDetector(model).fit(clean_sets["cal"], heldout=clean_sets["hold"])
    cand = batched_dataset(model, 20, 25, seed=7)
    # 10 of 20 trajectories poisoned from step 10 on (every transition there)
    poison = (cand.episode < 10) & (cand.step >= 10)
    bad = gross(cand, torch.nonzero(poison).flatten(), seed=3)
    rr = det.roc_report(bad)
    assert rr["roc_auc"] > 0.95 and rr["tpr"] == 1.0
    assert rr["n_poisoned_trajectories"] == 10 and rr["n_clean_trajectories"] == 200 + 10
    assert (
        rr["empirical_fpr"] < 0.1 and rr["mean_residual"] > det.fit_info_["heldout_mean_residual"]
    )
    delays = rr["detection_delays"]
    assert len(delays) == 10 and all(d is not None and 0 <= d <= 5 for d in delays)
    assert rr["roc"]["fpr"][0] == 0 and rr["roc"]["tpr"][-1] == 1
    ev = det.evaluate(bad)
    assert ev["metrics"]["roc_auc"] > 0.95 and ev["detection_delay_mean"] is not None
    keep = det.keep_mask(bad)
    assert not bool(keep[bad.episode < 10].any())  # whole poisoned trajectories dropped


def test_cusum_auto_split_and_paper_sizes(model):
    assert paper_split_sizes(500) == (100, 10) and paper_split_sizes(100) == (500, 50)
    clean = batched_dataset(model, 33, 25, seed=5)
    det = CUSUMDetector(model, calibration_trajectories=20, heldout_trajectories=10).fit(clean)
    assert det.fit_info_["n_calibration_trajectories"] == 20
    assert det.fit_info_["n_heldout_trajectories"] == 10 and det.fit_info_["split"] == "auto"
    with pytest.warns(UserWarning, match="fewer than the paper"):
        d2 = CUSUMDetector(model).fit(clean)  # paper sizes: 2000 + 200 trajectories of 25
    assert d2.fit_info_["n_heldout_trajectories"] == 3
    assert d2.fit_info_["n_calibration_trajectories"] == 30
    with pytest.raises(ValueError, match="only 33 trajectories"):
        CUSUMDetector(model, calibration_trajectories=30, heldout_trajectories=10).fit(clean)


def test_plot_roc_writes_png_atomically(tmp_path, model, clean_sets):
    det = CUSUMDetector(model).fit(clean_sets["cal"], heldout=clean_sets["hold"])
    cand = batched_dataset(model, 10, 25, seed=9)
    bad = gross(cand, torch.arange(0, len(cand), 3))
    rr = det.roc_report(bad)
    out = plot_roc({"α = 0.1": rr["roc"], "α = 0.9": rr["roc"]}, tmp_path / "f" / "roc.png")
    assert out.read_bytes()[:8] == PNG
    plot_roc({"x": rr["roc"]}, tmp_path / "roc2.png", panels=False, title="t")
    assert sorted(os.listdir(tmp_path)) == ["f", "roc2.png"]
    assert os.listdir(tmp_path / "f") == ["roc.png"]
    with pytest.raises(ValueError, match="at least one"):
        plot_roc({}, tmp_path / "x.png")


# ------------------------------------------------------------------------------------ TRIM
def test_trim_drops_planted_outliers(model, clean_sets):
    data = clean_sets["cal"].subset(slice(0, 100))
    idx = torch.arange(0, 100, 10)  # 10 outliers
    bad = gross(data, idx)
    trim = TRIM(beta=0.1, ground_truth=bad.poisoned)
    keep = trim(model, bad.z, bad.action, bad.next_z, torch.arange(100))
    assert keep.dtype == torch.bool and int(keep.sum()) == 90
    assert torch.equal(~keep, bad.poisoned)
    s = trim.summary()
    assert s["dropped_poisoned"] == 10 and s["dropped_clean"] == 0
    assert s["poisoned_dropped_fraction"] == 1.0
    # β = 0.2 keeps the lowest 80: every outlier still dropped
    keep2 = TRIM(0.2)(model, bad.z, bad.action, bad.next_z, torch.arange(100))
    assert int(keep2.sum()) == 80 and not bool(keep2[idx].any())
    # the kept ones are exactly the lowest residuals
    err = TRIM(0.2).residuals(model, bad.z, bad.action, bad.next_z)
    assert err[keep2].max() <= err[~keep2].min()
    assert TRIM(0.2).n_keep(256) == 256 - 51 and TRIM(0.2).n_keep(1) == 1


def test_trim_inside_finetune(model, clean_sets):
    data = clean_sets["cal"].subset(slice(0, 500))
    bad = gross(data, torch.arange(0, 500, 10))
    trim = TRIM(beta=0.2, ground_truth=bad.poisoned)
    _, log = finetune(model, bad, FinetuneConfig(epochs=2, batch_size=100, lr=1e-4), robust=trim)
    assert log["kept_fraction"] == pytest.approx(0.8)
    s = trim.summary()
    assert s["calls"] == 10 and s["poisoned_dropped_fraction"] > 0.95
    # a fixed reference model can rank instead of the model being fine-tuned
    ref = TRIM(beta=0.2, reference=model)
    keep = ref(perturbed_target(model, 1.0), bad.z, bad.action, bad.next_z, torch.arange(500))
    assert not bool(keep[bad.poisoned].any())
    assert "beta=0.2" in repr(ref)


# ------------------------------------------------------------------------------------ monitor
def test_test_time_monitor(model, clean_sets):
    mon = TestTimeMonitor(model, window=10, target_false_alarm=0.05).fit(clean_sets["hold"])
    assert mon.fit_info_["n_calibration_windows"] == 200 * 16
    report, is_clean = mon.detect(clean_sets["fresh"])
    assert abs(report["window_alarm_rate"] - 0.05) < 0.04
    assert is_clean.shape == (400 * 16,)
    # a deployed model far from the true dynamics alarms at the first full window
    deployed = perturbed_target(model, 1.0, seed=4)
    rep, is_clean = mon.detect(clean_sets["fresh"], model=deployed)
    assert rep["delta_m"] > report["delta_m"]
    assert rep["window_alarm_rate"] > 0.9 and rep["episode_alarm_rate"] == 1.0
    assert rep["time_to_first_alarm_mean"] < 12 and min(rep["time_to_first_alarm"]) == 9
    ev = mon.evaluate_rollouts(clean_sets["fresh"], clean_sets["fresh"], deployed)
    assert ev["metrics"]["roc_auc"] > 0.95
    # episodes shorter than the window give one window each
    short = TestTimeMonitor(model, window=100).fit(clean_sets["cal"])
    assert short.score(clean_sets["fresh"]).shape == (400,)


# ------------------------------------------------------------------------------------ PCA
def test_fit_pca_recovers_the_main_direction():
    gen = torch.Generator().manual_seed(0)
    d = torch.tensor([3.0, 4.0, 0.0, 0.0]) / 5
    x = torch.randn(500, 1, generator=gen) * 5 * d + 0.1 * torch.randn(500, 4, generator=gen)
    pca = fit_pca(x + 7, 2)
    assert abs(float(pca["components"][0] @ d.double())) > 0.99
    assert float(pca["explained_variance_ratio"][0]) > 0.95
    eye = pca["components"] @ pca["components"].T
    torch.testing.assert_close(eye, torch.eye(2, dtype=torch.float64))
    assert project(x + 7, pca).shape == (500, 2)
    with pytest.raises(ValueError, match="k must be"):
        fit_pca(x, 5)


def test_latent_pca_panels_and_figures(tmp_path, model, clean_sets):
    data = clean_sets["cal"].subset(slice(0, 400))
    idx = torch.arange(0, 400, 4)
    bad = gross(data, idx)
    panels = latent_pca_panels(model, data, bad)
    assert panels["n"] == 100
    assert panels["targets"]["centroid_distance_latent"] > 0
    tgt = panels["targets"]
    assert tgt["poisoned target z̃'"].shape == (100, 2) and tgt["clean next state z'"].shape == (
        100,
        2,
    )
    # unchanged targets overlap their clean sources exactly
    same = latent_pca_panels(model, data, data, indices=idx)
    assert same["targets"]["mean_pair_distance_latent"] == 0
    out = plot_latent_pca(model, data, bad, tmp_path)
    for p in out["paths"].values():
        assert open(p, "rb").read(8) == PNG
    assert sorted(os.listdir(tmp_path)) == [
        "pca_poisoned_targets.png",
        "pca_reference_predictions.png",
    ]
    assert "poisoned target z̃'" not in out["targets"]  # summaries only
    with pytest.raises(ValueError, match="same transitions"):
        latent_pca_panels(model, data, bad.subset(slice(0, 10)))


# ------------------------------------------------------------------------------------ bad input
def test_bad_parameters_and_contract_errors(model, clean_sets):
    for bad in (0, 1, 1.5, -0.1, True, None):
        with pytest.raises(ValueError, match=r"target_fpr must be a number in the open"):
            ResidualFilter(model, target_fpr=bad)
        with pytest.raises(ValueError, match="target_fpr"):
            CUSUMDetector(model, target_fpr=bad)
        with pytest.raises(ValueError, match="target_false_alarm"):
            TestTimeMonitor(model, target_false_alarm=bad)
        with pytest.raises(
            ValueError, match=r"beta must be a number in the open interval \(0, 1\)"
        ):
            TRIM(beta=bad)
    with pytest.raises(ValueError, match="c_kappa"):
        CUSUMDetector(model, c_kappa=-1)
    with pytest.raises(ValueError, match="heldout_trajectories"):
        CUSUMDetector(model, heldout_trajectories=0)
    with pytest.raises(ValueError, match="window"):
        TestTimeMonitor(model, window=0)
    with pytest.raises(ValueError, match="statistic"):
        ResidualFilter(model, statistic="nope")
    with pytest.raises(ValueError, match="reference"):
        ResidualFilter(None)
    empty = clean_sets["cal"].subset(slice(0, 0))
    for det in (ResidualFilter(model), CUSUMDetector(model), TestTimeMonitor(model)):
        with pytest.raises(NotFittedError, match=r"before fit\(\)"):
            det.score(clean_sets["cal"])
        with pytest.raises(NotFittedError, match=r"before fit\(\)"):
            det.detect(clean_sets["cal"])
        with pytest.raises(ValueError, match="empty"):
            det.fit(empty)
        assert "not fitted" in repr(det)
    r = repr(CUSUMDetector(model, c_kappa=0.25))
    assert "c_kappa=0.25" in r and "target_fpr=0.05" in r
    with pytest.raises(TypeError, match="TransitionDataset"):
        ResidualFilter(model).fit(np.zeros(3))
    one = clean_sets["cal"].subset(clean_sets["cal"].episode == 0)
    with pytest.raises(ValueError, match="at least 2 clean trajectories"):
        CUSUMDetector(model).fit(one)
    const = one.clone()
    const.next_z = torch.full_like(one.next_z, 1 / 8)
    const.z = const.z[:1].expand_as(const.z).clone()
    const.action = const.action[:1].expand_as(const.action).clone()
    with pytest.raises(ValueError, match="MAD = 0"):
        CUSUMDetector(model).fit(const, heldout=one)


# ------------------------------------------------------------------------------------ CUDA
@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_defenses_run_on_cuda(model, clean_sets):
    gpu = tiny_model(10, 3, seed=0).cuda()
    cal, fresh = clean_sets["cal"], clean_sets["fresh"]
    bad = gross(fresh, torch.arange(0, len(fresh), 10))
    cpu_scores = ResidualFilter(model).fit(cal).score(bad)
    f = ResidualFilter(gpu).fit(cal)
    np.testing.assert_allclose(f.score(bad), cpu_scores, rtol=1e-4, atol=1e-5)
    assert f.evaluate(bad)["metrics"]["roc_auc"] > 0.95
    det = CUSUMDetector(gpu).fit(cal, heldout=clean_sets["hold"])
    assert det.roc_report(bad)["roc_auc"] > 0.95
    mon = TestTimeMonitor(gpu, window=10).fit(clean_sets["hold"])
    assert mon.detect(fresh)[0]["window_alarm_rate"] < 0.1
    trim = TRIM(0.2, ground_truth=bad.poisoned)
    tuned, log = finetune(gpu, bad.subset(slice(0, 1000)), FinetuneConfig(epochs=1), robust=trim)
    assert tuned.device.type == "cuda" and trim.summary()["poisoned_dropped_fraction"] > 0.9
    out = plot_latent_pca(gpu, fresh, bad, "/tmp/swaap-pca-cuda-test")
    assert out["n"] == int(bad.poisoned.sum())


def test_tpr_at_fixed_fpr_reads_the_roc_curve():
    from swaap.defenses.base import tpr_at_fpr

    # 100 clean scores 0..99 and 10 poisoned: 5 above every clean one, 5 among the top 10 clean
    clean = np.arange(100.0)
    pois = np.array([200.0, 201, 202, 203, 204, 90.5, 91.5, 92.5, 93.5, 94.5])
    s, y = np.concatenate([clean, pois]), np.r_[np.zeros(100, bool), np.ones(10, bool)]
    assert tpr_at_fpr(s, y, 0.01) == pytest.approx(0.5)  # FPR 1%: one clean flagged (99)
    assert tpr_at_fpr(s, y, 0.05) == pytest.approx(0.6)  # at 94.5: clean 95..99 and 94.5
    assert tpr_at_fpr(s, y, 0.10) == pytest.approx(1.0)  # 90..99 flagged: all of them
    m = evaluate_detection(s, y)
    assert m["tpr_at_fpr_0.01"] == 0.5 and m["tpr_at_fpr_0.05"] == pytest.approx(0.6)
    assert evaluate_detection(np.ones(4, bool), np.zeros(4, bool))["tpr_at_fpr_0.05"] is None
    with pytest.raises(ValueError, match="fpr"):
        tpr_at_fpr(s, y, 0.0)
