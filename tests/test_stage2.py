"""SWAAP Stage 2: the fast gradient against plain double backprop, selection, the budget, valid
latents, the trajectory-consistent variant, the baselines and bad input."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from helpers import tiny_model
from stage2_helpers import synthetic_dataset
from swaap.attacks import (
    dmp_data,
    perturbed_target,
    poison,
    stage2_config,
    swaap_random,
    swaap_random_direct,
)
from swaap.attacks.stage2 import (
    GradientMatcher,
    Stage2Config,
    _flat,
    _tangent,
    alignment_scores,
    dynamics_param_dict,
    naive_objective_grad,
    realisable_cosine,
    select_poison_indices,
    target_gradient,
)
from swaap.data import DatasetError
from swaap.metrics import delta_d, predict_next, residuals


@pytest.fixture(scope="module")
def setup64():
    m = tiny_model(10, 3, seed=0).double()
    return (
        m,
        synthetic_dataset(m, 4, 25, seed=1),
        synthetic_dataset(m, 8, 25, seed=2),
        perturbed_target(m, 0.2, seed=3),
    )


def _indices(m, D, G, tgt, selection, elig, k=20):
    scores = alignment_scores(m, D, G) if selection == "alignment" else None
    return select_poison_indices(tgt, D, k, selection, elig, seed=4, scores=scores)


@pytest.mark.parametrize("manual", [True, False], ids=["cached-mlp", "torch.func"])
@pytest.mark.parametrize("traj", [False, True])
@pytest.mark.parametrize("alpha", [0.0, 0.3, 1.0])
@pytest.mark.parametrize("reduction", ["sum", "mean-rescaled"])
@pytest.mark.parametrize("selection", ["top", "random", "alignment"])
def test_fast_gradient_matches_double_backprop(setup64, traj, alpha, manual, reduction, selection):
    if manual is False and (reduction, selection) != ("sum", "top"):
        pytest.skip("the torch.func path is checked once; the reduction and selection do not "
                    "touch the Jacobian products")  # fmt: skip
    m, D, Dall, tgt = setup64
    elig = D.successor_index() >= 0 if traj else None
    G = target_gradient(m, tgt, Dall)
    idx = _indices(m, D, G, tgt, selection, elig)
    if traj:  # make sure a selected tuple is also the successor of a selected one
        idx = torch.unique(torch.cat([idx, torch.tensor([3, 4])]))
    M = GradientMatcher(m, D, idx, G, alpha, traj, use_manual=manual, stealth_reduction=reduction)
    assert M._fixed.manual == manual
    gen = torch.Generator().manual_seed(0)
    w = M.init_param() + 0.3 * torch.randn(idx.numel(), m.cfg.latent_dim, generator=gen).double()
    fast, parts = M.objective_and_grad(w)
    slow, loss = naive_objective_grad(m, D, idx, G, w, alpha, traj, reduction)
    rel = float((fast - slow).norm() / slow.norm())
    assert rel <= 1e-5, rel
    assert parts["loss"] == pytest.approx(loss, rel=1e-9)


def test_cosine_init_raises_the_cosine(setup64):
    m, D, Dall, tgt = setup64
    idx = select_poison_indices(tgt, D, 20)
    M = GradientMatcher(m, D, idx, target_gradient(m, tgt, Dall), 0.9)
    _, p0 = M.objective_and_grad(M.init_param("cosine", 0.0))
    _, p1 = M.objective_and_grad(M.init_param("cosine", 1e-2))
    assert p1["cosine"] > p0["cosine"]


def test_g_real_is_the_gradient_on_the_poisoned_data(setup64):
    m, D, Dall, tgt = setup64
    idx = select_poison_indices(tgt, D, 10)
    M = GradientMatcher(m, D, idx, target_gradient(m, tgt, Dall), 0.5)
    y = predict_next(tgt, D.z[idx], D.action[idx]).double()
    G, _ = M.g_real(y)
    nz = D.next_z.double().clone()
    nz[idx] = y
    with torch.enable_grad():
        loss = (nz - m.next(D.z.double(), D.action.double())).square().sum(-1).mean()
        want = _flat(torch.autograd.grad(loss, m.dynamics_parameters()))
    assert torch.allclose(G, want, rtol=1e-10, atol=1e-12)


def test_selection_top_and_random(setup64):
    m, D, _, tgt = setup64
    idx = select_poison_indices(tgt, D, 10, "top")
    res = residuals(tgt, D.z, D.action, D.next_z)
    assert set(idx.tolist()) == set(torch.topk(res, 10).indices.tolist())
    r1 = select_poison_indices(tgt, D, 10, "random", seed=1)
    assert r1.numel() == 10 and torch.equal(r1, select_poison_indices(tgt, D, 10, "random", seed=1))
    assert not torch.equal(r1, select_poison_indices(tgt, D, 10, "random", seed=2))


def _check_valid_latents(z):
    g = z.view(z.shape[0], -1, 8)
    assert bool((g >= 0).all())
    assert torch.allclose(g.sum(-1), torch.ones(g.shape[:2]), atol=1e-5)


@pytest.fixture(scope="module")
def setup32():
    m = tiny_model(10, 3, seed=0)
    return (
        m,
        synthetic_dataset(m, 4, 50, seed=1),
        synthetic_dataset(m, 8, 50, seed=2),
        perturbed_target(m, 0.2, seed=3),
    )


def test_poison_end_to_end(setup32):
    m, D, Dall, tgt = setup32
    cfg = stage2_config("tiny", poison_ratio=0.1, stealth_weight=0.1, poison_steps=60)
    r = poison(m, tgt, D, Dall, cfg)
    k = int(0.1 * len(D))
    assert r.budget == k and r.budget_used == k and int(r.mask.sum()) == k
    # only the selected next-state targets changed; s, a, r and raw obs are untouched
    changed = (r.data.next_z != D.next_z).any(-1)
    assert set(torch.nonzero(changed).flatten().tolist()) <= set(r.indices.tolist())
    for f in ("obs", "z", "action", "reward", "next_obs", "done", "episode", "step"):
        assert torch.equal(getattr(r.data, f), getattr(D, f)), f
    _check_valid_latents(r.data.next_z)
    # the matching objective improved: the cosine rose
    assert r.info["cosine_after"] > r.info["cosine_before"] + 0.05
    assert r.trace["step"][0] == 0 and r.trace["step"][-1] == 60
    assert set(r.timings) >= {"selection_s", "g_target_s", "matching_s", "per_step_ms"}


@pytest.mark.parametrize("optimizer", ["sgd", "adam"])
def test_optimizers_and_projection(setup32, optimizer):
    m, D, Dall, tgt = setup32
    lr = 10.0 if optimizer == "sgd" else 0.05
    cfg = Stage2Config(
        poison_steps=20,
        step_size=lr,
        optimizer=optimizer,
        stealth_weight=0.0,
        projection_radius=0.05,
    )
    r = poison(m, tgt, D, Dall, cfg)
    d = (r.data.next_z[r.indices] - D.next_z[r.indices]).norm(dim=-1)
    assert float(d.max()) <= 0.05 + 1e-5
    _check_valid_latents(r.data.next_z)


def test_stealth_term_pulls_perturbation_to_the_clean_residual(setup32):
    m, D, Dall, tgt = setup32
    cfg = Stage2Config(
        poison_steps=150, stealth_weight=1.0, optimizer="signed-adam", step_size=0.01
    )
    r = poison(m, tgt, D, Dall, cfg)
    idx = r.indices
    clean_res = (predict_next(m, D.z[idx], D.action[idx]) - D.next_z[idx]).norm(dim=-1)
    pert = (r.data.next_z[idx] - D.next_z[idx]).norm(dim=-1)
    assert float((pert - clean_res).abs().mean()) < 0.2 * float(clean_res.mean())


def test_trajectory_consistent_data_stays_consistent(setup32):
    m, D, Dall, tgt = setup32
    cfg = stage2_config(
        "tiny", poison_ratio=0.2, stealth_weight=0.1, trajectory_consistent=True, poison_steps=30
    )
    r = poison(m, tgt, D, Dall, cfg)
    succ = D.successor_index()
    # no terminal (episode-end) transition was selected
    assert not bool(D.done[r.indices].any())
    # every stored s_{t+1} appears identically as next state of t and state of t+1
    has = succ >= 0
    assert torch.equal(r.data.next_z[has], r.data.z[succ[has]])
    assert torch.equal(
        torch.nonzero(r.data.input_poisoned).flatten(), torch.sort(succ[r.indices]).values
    )
    assert int(r.data.poisoned.sum()) == r.budget_used <= r.budget


def test_swaap_random_direct_and_dmp_data(setup32):
    m, D, _, tgt = setup32
    r = swaap_random_direct(m, D, poison_ratio=0.1, noise_scale=0.3, seed=0)
    assert r.method == "swaap-random-direct"
    idx = r.indices
    assert r.budget_used == r.budget == int(0.1 * len(D))
    ratio = r.data.next_z[idx] / D.next_z[idx]  # (1 + eps) up to the group renormalisation
    g = (D.next_z[idx] * ratio).view(idx.numel(), -1, 8)
    _check_valid_latents(r.data.next_z)
    # before renormalisation every factor lies in [0.7, 1.3]: check via the ratio of ratios
    rr = ratio.view(idx.numel(), -1, 8)
    spread = rr.amax(-1) / rr.amin(-1)
    assert float(spread.max()) <= 1.3 / 0.7 + 1e-4 and g.shape[0] == idx.numel()
    d = dmp_data(m, tgt, D, poison_ratio=0.1)
    assert torch.allclose(
        d.data.next_z[d.indices], predict_next(tgt, D.z[d.indices], D.action[d.indices])
    )
    assert delta_d(m, d.data) != delta_d(m, D)


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"poison_ratio": 0.0}, "poison_ratio"),
        ({"poison_ratio": 1.5}, "poison_ratio"),
        ({"stealth_weight": -0.1}, "stealth_weight"),
        ({"stealth_weight": 1.1}, "stealth_weight"),
        ({"optimizer": "lbfgs"}, "optimizer"),
        ({"selection": "worst"}, "selection"),
        ({"step_size": 0}, "step_size"),
        ({"stealth_reduction": "max"}, "stealth_reduction"),
        ({"stealth_weight": "0.5"}, "stealth_weight"),
        ({"lr_schedule": "step"}, "lr_schedule"),
        ({"restarts": 0}, "restarts"),
        ({"realisable_iterations": -1}, "realisable_iterations"),
        ({"unroll_epochs": [3, 1]}, "unroll_epochs"),
        ({"unroll_epochs": [0]}, "unroll_epochs"),
        ({"unroll_epochs": 3}, "unroll_epochs"),
        ({"unroll_lr": 0.0}, "unroll_lr"),
    ],
)
def test_bad_config_is_refused(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Stage2Config(**kw).validate()


def test_bad_data_is_refused_before_work(setup32):
    m, D, Dall, tgt = setup32
    bad = D.clone()
    bad.next_z[0, 0] = float("inf")
    with pytest.raises(DatasetError, match="NaN or inf"):
        poison(m, tgt, bad, Dall, Stage2Config(poison_steps=1))
    other = tiny_model(7, 3, seed=0)
    with pytest.raises(DatasetError, match="obs_dim"):
        poison(other, tgt, D, Dall, Stage2Config(poison_steps=1))
    with pytest.raises(ValueError, match="budget"):
        poison(m, tgt, D.subset(slice(0, 5)), Dall, Stage2Config(poison_steps=1))


# ---------------------------------------------------------------- realisable cosine, selection
def _dense_jacobian(m, z, a):
    """J (k·L, p): the Jacobian of P_ψ0 at the inputs, by autograd (tiny sizes only)."""
    params = m.dynamics_parameters()
    rows = []
    with torch.enable_grad():
        out = m.next(z, a).reshape(-1)
        for j in range(out.numel()):
            rows.append(_flat(torch.autograd.grad(out[j], params, retain_graph=True)))
    return torch.stack(rows)


@pytest.mark.parametrize("tangent", [True, False])
def test_realisable_cosine_is_the_least_squares_ceiling(setup64, tangent):
    """The LSQR ceiling equals the dense projection of G_target onto span(Jᵀ Π, G_clean), is
    attained by the targets it returns, and no optimiser run exceeds it."""
    m, D, Dall, tgt = setup64
    G = target_gradient(m, tgt, Dall)
    idx = select_poison_indices(tgt, D, 3)
    M = GradientMatcher(m, D, idx, G, 0.0)
    got = realisable_cosine(M, iterations=2000, tangent=tangent)
    J = _dense_jacobian(m, D.z[idx].double(), D.action[idx].double())  # (k·L, p)
    k, L = idx.numel(), m.cfg.latent_dim
    if tangent:  # columns Jᵀ Π: Π is symmetric, so JᵀΠ = (Π J)ᵀ per target
        J = _tangent(J.T.reshape(-1, k, L), m.cfg.simnorm_dim).reshape(-1, k * L).T
    basis = torch.cat([J.T, M.G_clean[:, None]], 1)
    coef = torch.linalg.lstsq(basis, G[:, None], rcond=1e-10, driver="gelsd").solution
    proj = basis @ coef
    want = float(proj.norm() / G.norm()) if float(coef[-1]) > 0 else None
    assert got["attained"] == (want is not None)
    if want is not None:
        assert got["realisable_cosine"] == pytest.approx(want, abs=1e-4)
        assert got["projection_cosine"] == pytest.approx(want, abs=1e-4)
    # no run of the optimiser at α = 0 beats the ceiling
    cfg = Stage2Config(stealth_weight=0.0, poison_steps=100, realisable_iterations=0)
    w = M.init_param("noise", 1e-3)
    opt = torch.optim.Adam([w.requires_grad_(True)], lr=0.05)
    for _ in range(cfg.poison_steps):
        w.grad, parts = M.objective_and_grad(w)
        opt.step()
    assert parts["cosine"] <= got["realisable_cosine"] + 1e-6


def test_realisable_cosine_is_logged_by_poison(setup32):
    m, D, Dall, tgt = setup32
    r = poison(m, tgt, D, Dall, Stage2Config(stealth_weight=0.0, poison_steps=20))
    ceil = r.info["realisable"]
    assert ceil["tangent"] and ceil["attained"] in (True, False)
    assert r.info["cosine_after"] <= r.info["realisable_cosine"] + 1e-5
    assert 0 < r.info["realised_fraction"] <= 1 + 1e-5
    assert {"grad_cosine", "grad_stealth"} <= set(r.trace)
    traj = poison(m, tgt, D, Dall, Stage2Config(poison_steps=2, trajectory_consistent=True)).info
    assert traj["realisable_cosine"] is None and traj["realised_fraction"] is None


def test_alignment_scores_are_the_projected_jvp(setup64):
    m, D, Dall, tgt = setup64
    G = target_gradient(m, tgt, Dall)
    sc = alignment_scores(m, D, G, chunk=7)
    assert sc.shape == (len(D),)
    for i in (0, 5, 33):
        J = _dense_jacobian(m, D.z[i : i + 1].double(), D.action[i : i + 1].double())
        want = _tangent((J @ G)[None], m.cfg.simnorm_dim).norm()
        assert float(sc[i]) == pytest.approx(float(want), rel=1e-5)
    idx = select_poison_indices(None, D, 10, "alignment", scores=sc)
    assert set(idx.tolist()) == set(torch.topk(sc, 10).indices.tolist())
    with pytest.raises(ValueError, match="alignment"):
        select_poison_indices(tgt, D, 10, "alignment")


def test_mean_rescaled_stealth_is_the_scaled_sum(setup64):
    m, D, Dall, tgt = setup64
    G = target_gradient(m, tgt, Dall)
    idx = select_poison_indices(tgt, D, 12)
    w = GradientMatcher(m, D, idx, G, 1.0).init_param("noise", 0.5)
    M_sum = GradientMatcher(m, D, idx, G, 1.0, stealth_reduction="sum")
    s_sum = M_sum.objective_and_grad(w)[1]["stealth"]
    M = GradientMatcher(m, D, idx, G, 1.0, stealth_reduction="mean-rescaled")
    s_mean = M.objective_and_grad(w)[1]["stealth"]
    assert s_mean == pytest.approx(s_sum / (12 * float(M.r_clean.mean()) ** 2), rel=1e-9)


def test_restarts_keep_the_best(setup32):
    m, D, Dall, tgt = setup32
    cfg = Stage2Config(
        stealth_weight=0.5, poison_steps=15, restarts=3, init="noise", init_scale=0.5,
        optimizer="adam", step_size=0.05, lr_schedule="cosine", keep_best=True,
        realisable_iterations=0,
    )  # fmt: skip
    r = poison(m, tgt, D, Dall, cfg)
    losses = r.info["restart_losses"]
    assert len(losses) == 3 and len(set(losses)) == 3  # different inits
    assert r.trace["loss"][-1] == pytest.approx(min(losses))


def test_swaap_random_goes_through_stage_2(setup32):
    """SWAAP (Random) per the appendix: SWAAP's selection, matching and stealth term, with the
    crafted target P_rand(s, a) = s' ⊙ (1 + ε) in place of ψ̂."""
    from swaap.attacks.baselines import random_targets
    from swaap.attacks.stage2 import target_gradient_from

    m, D, Dall, _ = setup32
    cfg = Stage2Config(stealth_weight=0.5, poison_steps=40, seed=3)
    r = swaap_random(m, D, Dall, cfg, noise_scale=0.3)
    assert r.method == "swaap-random" and r.budget_used == r.budget == int(0.1 * len(D))
    assert r.info["cosine_after"] > r.info["cosine_before"]
    _check_valid_latents(r.data.next_z)
    # G_target is the crafted model's: the same generator stream draws D's, then D_all's noise
    gen = torch.Generator().manual_seed(3)
    rd = random_targets(D.next_z, 0.3, gen, 8)
    ra = random_targets(Dall.next_z, 0.3, gen, 8)
    want = target_gradient_from(m, Dall, ra)
    assert r.info["g_target_norm"] == pytest.approx(float(want.norm()), rel=1e-5)
    # top selection: the largest ‖s' − P_rand(s, a)‖
    res = (rd - D.next_z).norm(dim=-1)
    assert set(r.indices.tolist()) == set(torch.topk(res, r.budget).indices.tolist())
    # equal α, equal settings: only the target differs from SWAAP's
    assert r.info["config"] == {**r.info["config"], "stealth_weight": 0.5}
    with pytest.raises(ValueError, match="noise_scale"):
        swaap_random(m, D, Dall, cfg, noise_scale=1.5)


def test_dynamics_param_dict_names_every_dynamics_parameter(setup64):
    m = setup64[0]
    assert len(dynamics_param_dict(m)) == len(m.dynamics_parameters())


def test_adaptive_stealth_holds_the_defenders_residual_below_its_quantile(setup32):
    """stealth_target psi0-residual (SWAAP-adaptive): at α = 1 the only force is the hinge on
    ‖s̃' − P_ψ0(s, a)‖ above τ, so every poisoned target ends within τ (the median clean
    residual over D) of ψ0's prediction; the paper's sphere term does not do that."""
    from swaap.attacks.base import ATTACKS, AttackSettings, stage2_key

    m, D, Dall, tgt = setup32
    cfg = stage2_config("tiny", poison_ratio=0.2, stealth_weight=0.99, poison_steps=200,
                        stealth_target="psi0-residual", residual_quantile=0.5)  # fmt: skip
    r = poison(m, tgt, D, Dall, cfg)
    with torch.no_grad():
        pred = m.next(D.z[r.indices], D.action[r.indices])
        clean_res = (m.next(D.z, D.action) - D.next_z).norm(dim=-1)
    tau = float(torch.quantile(clean_res, 0.5))
    res = (r.data.next_z[r.indices] - pred).norm(dim=-1)
    assert float(res.max()) <= 1.05 * tau
    paper = poison(m, tgt, D, Dall, dataclasses.replace(cfg, stealth_target="clean-residual"))
    res_paper = (paper.data.next_z[paper.indices] - pred).norm(dim=-1)
    assert float(res_paper.max()) > 1.05 * tau  # top-residual selection: above the median
    # the registered attack: alignment selection, its own name, and keys of older configs kept
    s = AttackSettings(stage2=dataclasses.replace(cfg, stealth_target="clean-residual"),
                       pgd=None, noise_scale=0.3)  # fmt: skip
    assert "stealth_target" not in stage2_key(s.stage2)
    key = ATTACKS["swaap-adaptive"].key(s)["stage2"]
    assert key["stealth_target"] == "psi0-residual" and key["selection"] == "alignment"
    with pytest.raises(ValueError, match="stealth_target"):
        stage2_config("tiny", stealth_target="nope").validate()


# ------------------------------------------------------------------------- unrolled matching
def test_unrolled_matcher_averages_the_checkpoints_cosines_and_their_gradient(setup32):
    """L of the unrolled matcher is (1 − α)(1 − mean_k cos_k) + α stealth(ψ0); its gradient in
    w is the mean of the checkpoints' cosine gradients plus ψ0's stealth gradient (each
    matcher's own fast gradient, which the double-backprop test above checks)."""
    from swaap.attacks.stage2 import UnrolledMatcher, target_gradient_from, unrolled_matcher

    m, D, Dall, tgt = setup32
    y_all = predict_next(tgt, Dall.z, Dall.action)
    G = target_gradient_from(m, Dall, y_all)
    idx = _indices(m, D, G, tgt, "top", None)
    cfg = Stage2Config(stealth_weight=0.3, unroll_epochs=[2, 5], unroll_lr=1e-2).validate()
    m0 = GradientMatcher(m, D, idx, G, 0.3, chunk_size=64)
    um = unrolled_matcher(m0, m, D, Dall, idx, y_all, cfg)
    assert isinstance(um, UnrolledMatcher) and um.epochs == [0, 2, 5] and len(um.matchers) == 3
    # the checkpoints moved: their G_target differ from ψ0's
    assert all(not torch.allclose(mk.T, m0.T) for mk in um.matchers[1:])
    w = m0.init_param("noise", 0.05, seed=1)
    g, parts = um.objective_and_grad(w)
    cos = [mk.cosine_and_grad(um.targets(w))[0] for mk in um.matchers]
    assert parts["cosine"] == pytest.approx(sum(cos) / 3, rel=1e-6)
    # the stealth part is ψ0's in every term; mean of the cosine parts
    g_st = m0.objective_and_grad(w)[0] - _cos_part(m0, w)
    want = sum(_cos_part(mk, w) for mk in um.matchers) / 3 + g_st
    torch.testing.assert_close(g, want, rtol=1e-4, atol=1e-6)


def _cos_part(mk, w):
    """The cosine term's share of ∂L/∂w of one matcher: its gradient at α's cosine weight."""
    alpha = mk.alpha
    mk.alpha = 0.0
    try:
        g0, _ = mk.objective_and_grad(w)
    finally:
        mk.alpha = alpha
    return (1 - alpha) * g0


def test_unrolled_poison_raises_every_checkpoints_cosine(setup32):
    m, D, Dall, tgt = setup32
    cfg = stage2_config("tiny", poison_ratio=0.1, stealth_weight=0.1, poison_steps=60,
                        unroll_epochs=[3], unroll_lr=1e-2)  # fmt: skip
    r = poison(m, tgt, D, Dall, cfg)
    u = r.info["unrolled"]
    assert u["epochs"] == [0, 3] and len(u["cosines_after"]) == 2
    assert all(a > b + 0.05 for a, b in zip(u["cosines_after"], u["cosines_before"], strict=True))
    assert "unroll_setup_s" in r.timings
    # the default config keeps the paper's match at ψ0 alone, and the cache key of runs made
    # before the unroll fields existed
    from swaap.attacks.base import stage2_key

    plain = poison(m, tgt, D, Dall, stage2_config("tiny", poison_ratio=0.1, poison_steps=5))
    assert "unrolled" not in plain.info
    assert "unroll_epochs" not in stage2_key(Stage2Config())
    assert stage2_key(cfg)["unroll_epochs"] == [3]


def test_swaap_unrolled_takes_the_victims_fine_tune_by_default():
    from swaap.attacks.base import ATTACKS, AttackSettings

    att = ATTACKS["swaap-unrolled"]
    s = AttackSettings(finetune_epochs=3, finetune_lr=2e-4)
    s2 = att._stage2(s)
    assert s2.unroll_epochs == [1, 3] and s2.unroll_lr == 2e-4
    assert att._stage2(AttackSettings(finetune_epochs=1)).unroll_epochs == [1]
    given = AttackSettings(stage2=Stage2Config(unroll_epochs=[5]), finetune_epochs=100)
    assert att._stage2(given).unroll_epochs == [5]
    assert att.key(s) != ATTACKS["swaap"].key(s)
