"""The spectral-signature data filter: per-transition dynamics-loss gradients (checked against
plain autograd), poison that shares one direction is found, clean data is flagged at about the
calibrated rate."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers import fitted_targets
from swaap.data.collect import collect_dataset
from swaap.defenses.base import roc_auc
from swaap.defenses.spectral import SpectralSignatureFilter, dynamics_gradient_sketch
from swaap.worldmodels import registry

TASK = "cartpole-balance"


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    model = registry.get("tdmpc2").tiny(5, 1)
    clean = collect_dataset(model, TASK, 300, seed=1, mpc=False, num_envs=2, progress=False)
    cal = collect_dataset(model, TASK, 300, seed=2, mpc=False, num_envs=2, progress=False)
    return model, fitted_targets(model, clean, 1), fitted_targets(model, cal, 2)


def test_sketch_is_the_per_sample_gradient_sketched(setup):
    model, clean, _ = setup
    sub = clean.subset(torch.arange(len(clean)) < 5)
    sk = dynamics_gradient_sketch(model, sub, sketch_dim=4096, seed=3, chunk_size=2)
    params = model.dynamics_parameters()
    full = []
    for i in range(len(sub)):
        loss = model.dynamics_loss(sub.z[i : i + 1], sub.action[i : i + 1], sub.next_z[i : i + 1])
        g = torch.autograd.grad(loss, params)
        full.append(torch.cat([x.flatten() for x in g]))
    full = torch.stack(full).double()
    # a CountSketch keeps inner products in expectation; with 4096 buckets, closely
    gram, approx = full @ full.T, sk.double() @ sk.double().T
    assert torch.allclose(approx, gram, rtol=0.15, atol=0.15 * float(gram.diag().mean()))


def test_shared_direction_poison_is_found_and_clean_data_is_not(setup):
    model, clean, cal = setup
    det = SpectralSignatureFilter(model, target_fpr=0.05, sketch_dim=128).fit(cal)
    rep, keep = det.detect(clean)
    assert rep["flagged_fraction"] <= 0.2 and (~keep).mean() == rep["flagged_fraction"]
    bad = clean.clone()
    n = len(bad) // 10
    u = torch.randn(bad.next_z.shape[1], generator=torch.Generator().manual_seed(5))
    bad.next_z[:n] = bad.next_z[:n] + 0.3 * u / u.norm()  # one shared shift, ~7x the noise
    bad.poisoned[:n] = True
    scores = det.score(bad)
    assert roc_auc(scores, bad.poisoned.numpy()) > 0.9
    rep, keep = det.detect(bad)
    tpr = float((~keep)[bad.poisoned.numpy()].mean())
    assert tpr > 0.5 and 0 < rep["top_direction_energy_share"] <= 1
    assert np.isfinite(scores).all()


def test_bad_input(setup):
    model, _, _ = setup
    with pytest.raises(ValueError, match="target_fpr"):
        SpectralSignatureFilter(model, target_fpr=1.5)
    with pytest.raises(ValueError, match="sketch_dim"):
        SpectralSignatureFilter(model, sketch_dim=0)
