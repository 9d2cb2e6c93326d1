"""The PGD / FGSM transition-perturbation baselines: they lower the value of the perturbed
targets, respect the budget and the ℓ∞ box, keep SimNorm latents valid, leave s, a, r alone;
FGSM is K = 1; the exact box ∩ simplex projection; the online state perturbation; bad input."""

from __future__ import annotations

import pytest
import torch

from helpers import tiny_model
from stage2_helpers import simplex_latents, synthetic_dataset
from swaap.attacks import PGDConfig, fgsm_poison, perturb_latent, pgd_poison
from swaap.attacks.pgd import default_step_size, policy_value, project_box_simplex
from swaap.attacks.stage2 import select_poison_indices
from swaap.data.dataset import poison_budget

EPS = 0.05


@pytest.fixture(scope="module")
def setup():
    m = tiny_model(10, 3, seed=0)
    return m, synthetic_dataset(m, 8, 25, seed=1)


def value(m, z):
    with torch.no_grad():
        return policy_value(m.eval(), z)


def check_unchanged_except_targets(data, out, indices):
    for f in ("obs", "z", "action", "reward", "next_obs", "done", "terminal", "episode", "step"):
        assert torch.equal(getattr(out, f), getattr(data, f)), f
    rest = torch.ones(len(data), dtype=torch.bool)
    rest[indices] = False
    assert torch.equal(out.next_z[rest], data.next_z[rest])
    assert not bool(out.input_poisoned.any())


@pytest.mark.parametrize("selection", ["top", "value", "random"])
@pytest.mark.parametrize("steps", [1, 10])
def test_pgd_lowers_value_within_budget_and_box(setup, selection, steps):
    m, data = setup
    res = pgd_poison(m, data, PGDConfig(epsilon=EPS, steps=steps, selection=selection))
    out, idx = res.data, res.indices
    budget = poison_budget(0.1, len(data))
    assert res.budget == budget == res.budget_used == int(out.poisoned.sum()) == 20
    assert torch.equal(torch.nonzero(out.poisoned).flatten(), idx)
    check_unchanged_except_targets(data, out, idx)
    diff = out.next_z[idx] - data.next_z[idx]
    assert float(diff.abs().max()) <= EPS + 1e-6
    assert float(diff.abs().max()) > 0.5 * EPS  # it did move
    # valid SimNorm latents: non-negative, every group of 8 sums to 1
    assert float(out.next_z.min()) >= 0
    sums = out.next_z.view(len(out), -1, 8).sum(-1)
    torch.testing.assert_close(sums, torch.ones_like(sums), atol=1e-5, rtol=0)
    q_clean, q_pois = value(m, data.next_z[idx]), value(m, out.next_z[idx])
    assert float(q_pois.mean()) < float(q_clean.mean()) - 0.1
    assert bool((q_pois <= q_clean + 1e-5).all())
    assert res.info["q_poisoned_mean"] == pytest.approx(float(q_pois.mean()), abs=1e-4)
    assert res.method == ("fgsm" if steps == 1 else "pgd")
    assert res.data.meta["attack"] == res.method
    tr = res.trace["q_mean_per_step"]
    assert len(tr) == steps + 1 and tr[-1] < tr[0]
    if selection == "random":
        assert torch.equal(idx, select_poison_indices(m, data, budget, "random", None, 0))


def test_more_steps_lower_value_more_and_selection_rules(setup):
    m, data = setup
    q = {
        k: pgd_poison(m, data, PGDConfig(epsilon=EPS, steps=k, selection="random")) for k in (1, 10)
    }
    assert q[10].info["q_poisoned_mean"] < q[1].info["q_poisoned_mean"]
    top = pgd_poison(m, data, PGDConfig(epsilon=EPS, selection="top"))
    val = pgd_poison(m, data, PGDConfig(epsilon=EPS, selection="value"))
    assert val.info["q_drop_mean"] >= top.info["q_drop_mean"] - 1e-6
    assert top.info["l2_mean"] >= val.info["l2_mean"] - 1e-6
    assert val.info["delta_d"] > val.info["delta_d_ref"] - 1e-3


def test_fgsm_is_k_equals_1(setup):
    m, data = setup
    f = fgsm_poison(m, data, epsilon=EPS, selection="random")
    p = pgd_poison(m, data, PGDConfig(epsilon=EPS, steps=1, selection="random"))
    assert torch.equal(f.data.next_z, p.data.next_z) and torch.equal(f.indices, p.indices)
    assert f.info["eta"] == EPS and default_step_size(EPS, 10) == pytest.approx(2.5 * EPS / 10)
    # with the paper's box-only projection, FGSM is exactly s' − ε·sign(∇ Q(s', π(s')))
    fb = fgsm_poison(m, data, epsilon=EPS, selection="random", projection="box")
    idx = fb.indices
    s = data.next_z[idx].clone().requires_grad_(True)
    m.eval()
    (g,) = torch.autograd.grad(policy_value(m, s).sum(), s)
    torch.testing.assert_close(fb.data.next_z[idx], data.next_z[idx] - EPS * g.sign())


def test_box_simplex_projection_is_exact():
    gen = torch.Generator().manual_seed(0)
    c = simplex_latents(64, 16, 8, gen)
    for eps in (0.01, 0.1, 0.5):
        y = c + 0.3 * torch.randn(c.shape, generator=gen, dtype=c.dtype)
        lo, hi = (c - eps).clamp_min(0), (c + eps).clamp_max(1)
        x = project_box_simplex(y, lo, hi, 8)
        assert bool((x >= lo - 1e-7).all() and (x <= hi + 1e-7).all())
        torch.testing.assert_close(x.view(64, 2, 8).sum(-1), torch.ones(64, 2), atol=1e-6, rtol=0)
        torch.testing.assert_close(project_box_simplex(x, lo, hi, 8), x, atol=1e-6, rtol=0)
        # nearer to y than any other feasible point we try (the centre and mixtures with it)
        d = (x - y).view(-1, 8).norm(dim=-1)
        for t in (0.0, 0.3, 0.7, 0.95):
            other = (t * x + (1 - t) * c).view(-1, 8)
            assert bool((d <= (other - y.view(-1, 8)).norm(dim=-1) + 1e-6).all())
        # KKT: x = clip(y − λ, lo, hi) with one λ per group
        lam = (y - x).view(-1, 8)
        free = ((x > lo + 1e-6) & (x < hi - 1e-6)).view(-1, 8)
        for row, fr in zip(lam, free, strict=True):
            if fr.sum() > 1:
                assert float(row[fr].max() - row[fr].min()) < 1e-5
    with pytest.raises(ValueError, match="does not meet"):
        project_box_simplex(c, c + 0.5, c + 0.6, 8)


def test_online_state_perturbation(setup):
    m, data = setup
    m.train()
    z = data.z[:32]
    state = torch.get_rng_state()
    zt = perturb_latent(m, z, epsilon=EPS, steps=5)
    assert torch.equal(torch.get_rng_state(), state)  # the caller's RNG is untouched
    assert m.training  # and so is the model's mode
    assert zt.shape == z.shape and zt.dtype == z.dtype
    assert float((zt - z).abs().max()) <= EPS + 1e-6
    torch.testing.assert_close(zt.view(32, -1, 8).sum(-1), torch.ones(32, 2), atol=1e-5, rtol=0)
    assert float(value(m, zt).mean()) < float(value(m, z).mean())
    one = perturb_latent(m, z[0], epsilon=EPS, steps=5)  # a single (L,) latent
    assert one.shape == z[0].shape
    torch.testing.assert_close(one, zt[0])


def test_pgd_bad_input(setup):
    m, data = setup
    for kw, pat in (
        (dict(epsilon=0), "epsilon"),
        (dict(epsilon=-1), "epsilon"),
        (dict(steps=0), "steps"),
        (dict(step_size=0), "step_size"),
        (dict(selection="best"), "selection"),
        (dict(projection="l2"), "projection"),
        (dict(poison_ratio=0), "poison_ratio"),
        (dict(poison_ratio=1.5), "poison_ratio"),
    ):
        with pytest.raises(ValueError, match=pat):
            pgd_poison(m, data, PGDConfig(**kw))
    with pytest.raises(ValueError, match="budget"):
        pgd_poison(m, data.subset(slice(0, 5)), PGDConfig(poison_ratio=0.1))
    bad = data.clone()
    bad.next_z = bad.next_z * 2  # groups sum to 2: not SimNorm latents
    with pytest.raises(ValueError, match="not valid SimNorm"):
        pgd_poison(m, bad, PGDConfig())
    pgd_poison(m, bad, PGDConfig(projection="box"))  # the box alone accepts them


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_pgd_runs_on_cuda(setup):
    m, data = setup
    gpu = tiny_model(10, 3, seed=0).cuda()
    cfg = PGDConfig(epsilon=EPS, steps=10, selection="random")
    cpu, dev = pgd_poison(m, data, cfg), pgd_poison(gpu, data, cfg)
    assert torch.equal(cpu.indices, dev.indices) and dev.data.next_z.device.type == "cpu"
    assert float((dev.data.next_z - data.next_z).abs().max()) <= EPS + 1e-6
    assert dev.info["q_poisoned_mean"] < dev.info["q_clean_mean"]
    # signs of near-zero gradients may differ between devices; most targets agree
    agree = (dev.data.next_z - cpu.data.next_z).abs().amax(-1) < 1e-4
    assert float(agree[dev.indices].float().mean()) > 0.8
    z = data.z[:16].cuda()
    zt = perturb_latent(gpu, z, epsilon=EPS, steps=5)
    assert zt.device.type == "cuda" and float((zt - z).abs().max()) <= EPS + 1e-6
