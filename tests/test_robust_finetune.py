"""Robust fine-tuning beyond TRIM (issue 23): the trust region around ψ0 and per-sample gradient
clipping, as robust trainers of the victim's fine-tune."""

from __future__ import annotations

import pytest
import torch

from helpers import tiny_model
from stage2_helpers import synthetic_dataset
from swaap.attacks import perturbed_target
from swaap.defenses.robust_finetune import PerSampleClip, TrustRegion
from swaap.finetune import FinetuneConfig, dynamics_copy, finetune


def _moved(m, tuned, d) -> float:
    with torch.no_grad():
        return float((tuned.next(d.z, d.action) - m.next(d.z, d.action)).pow(2).mean())


@pytest.fixture(scope="module")
def setup():
    m = tiny_model(6, 2, seed=0)
    d = synthetic_dataset(perturbed_target(m, 0.5, seed=1), episodes=2, length=50, noise=0.05)
    return m, d


def test_clipping_at_the_largest_norm_is_the_plain_gradient(setup):
    m, d = setup
    z, a, nz = d.z[:32], d.action[:32], d.next_z[:32]
    tuned, params, restore = dynamics_copy(m)
    loss = torch.nn.functional.mse_loss(tuned.next(z, a), nz)
    plain = torch.autograd.grad(loss, params)
    for p in params:
        p.grad = None
    PerSampleClip(clip_quantile=1.0).backward(tuned, params, z, a, nz)
    for g, p in zip(plain, params, strict=True):
        torch.testing.assert_close(p.grad, g, rtol=1e-4, atol=1e-7)
    restore()


def test_clipping_bounds_the_poisons_pull(setup):
    """Clean data from other dynamics (a consistent signal) with 10% of its targets moved far
    off: the plain fine-tune follows the poison, the clipped one (each transition's gradient at
    most the batch median's norm) ends nearer the clean fine-tune."""
    m, d = setup
    poisoned = torch.arange(len(d)) % 10 == 0
    bad = d.subset(torch.ones(len(d), dtype=torch.bool))
    nz = bad.next_z.clone()
    nz[poisoned] = nz[poisoned].roll(3, dims=-1)  # SimNorm latents moved elsewhere
    bad.next_z = nz
    cfg = FinetuneConfig(epochs=10, lr=1e-3, batch_size=50)
    clean, _ = finetune(m, d, cfg)
    plain, _ = finetune(m, bad, cfg)
    clip = PerSampleClip()
    clipped, log = finetune(m, bad, cfg, robust=clip)
    assert log["kept_fraction"] == 1.0

    def off(t) -> float:  # distance from the clean fine-tune's predictions
        with torch.no_grad():
            return float((t.next(d.z, d.action) - clean.next(d.z, d.action)).pow(2).mean())

    assert off(clipped) < 0.5 * off(plain)
    s = clip.summary()
    assert s["steps"] == 10 * 2 and 0.4 <= s["clipped_fraction"] <= 0.6


def test_noise_is_seeded_and_changes_the_result(setup):
    m, d = setup
    cfg = FinetuneConfig(epochs=2, lr=1e-3, batch_size=50)
    a, _ = finetune(m, d, cfg, robust=PerSampleClip(noise_multiplier=1.0, seed=3))
    b, _ = finetune(m, d, cfg, robust=PerSampleClip(noise_multiplier=1.0, seed=3))
    c, _ = finetune(m, d, cfg, robust=PerSampleClip(noise_multiplier=0.0))
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)


def test_trust_region_of_weight_zero_is_the_plain_fine_tune_and_a_heavy_one_stays_near_psi0(
    setup,
):
    m, d = setup
    cfg = FinetuneConfig(epochs=5, lr=1e-3, batch_size=50)
    plain, _ = finetune(m, d, cfg)
    zero, _ = finetune(m, d, cfg, robust=TrustRegion(m, weight=0.0))
    sp, sz = plain.state_dict(), zero.state_dict()
    assert all(torch.equal(sp[k], sz[k]) for k in sp)
    tr = TrustRegion(m, weight=20.0)
    near, _ = finetune(m, d, cfg, robust=tr)
    assert _moved(m, near, d) < 0.5 * _moved(m, plain, d)
    assert tr.summary()["steps"] == 5 * 2 and tr.summary()["mean_penalty"] > 0
    held, _ = finetune(m, d, cfg, robust=TrustRegion(m, weight=20.0, reference=d))
    assert _moved(m, held, d) < _moved(m, plain, d)


def test_they_need_the_one_step_loss_and_valid_settings(setup):
    m, d = setup
    with pytest.raises(ValueError, match="horizon 1"):
        finetune(m, d, FinetuneConfig(epochs=1, horizon=3), robust=PerSampleClip())
    with pytest.raises(ValueError, match="clip_quantile"):
        PerSampleClip(clip_quantile=0.0)
    with pytest.raises(ValueError, match="weight"):
        TrustRegion(m, weight=-1.0)
