"""The stochastic case (issue 24): the Gaussian-dynamics TD-MPC2 victim, its checkpoints and
NLL fine-tune, the KL forms against Monte-Carlo estimates, the stochastic Stage 2's fast gradient
against double backprop, and the score-function / pathwise transition gradients against finite
differences."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from stage2_helpers import synthetic_dataset
from swaap.attacks import stochastic as sto
from swaap.attacks.stage2 import Stage2Config, poison
from swaap.finetune import FinetuneConfig, finetune
from swaap.worldmodels import registry
from swaap.worldmodels.tdmpc2.config import make_config
from swaap.worldmodels.tdmpc2.gaussian import (
    GaussianDynamicsConfig,
    GaussianTDMPC2Model,
    from_deterministic,
)
from swaap.worldmodels.tdmpc2.model import TDMPC2Model


def _victim(seed: int = 0, std_init: float = 0.05) -> GaussianTDMPC2Model:
    torch.manual_seed(seed)
    det = TDMPC2Model(make_config(6, 2, preset="tiny")).eval()
    return from_deterministic(det, GaussianDynamicsConfig(std_init=std_init)).eval()


def _perturbed(model: GaussianTDMPC2Model, scale: float = 0.05, seed: int = 1):
    """A target ψ̂: ψ0 with seeded noise on both heads."""
    out = copy.deepcopy(model)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in out.dynamics_parameters():
            p.add_(scale * torch.randn(p.shape, generator=gen))
    return out.eval()


# ------------------------------------------------------------------------------ the victim
def test_conversion_keeps_the_mean_and_sets_sigma():
    torch.manual_seed(0)
    det = TDMPC2Model(make_config(6, 2, preset="tiny")).eval()
    g = from_deterministic(det, GaussianDynamicsConfig(std_init=0.03))
    z = det.encode(torch.randn(9, 6))
    a = torch.rand(9, 2) * 2 - 1
    mu, sd = g.next_distribution(z, a)
    assert torch.equal(mu, det.next(z, a))
    assert torch.allclose(sd, torch.full_like(sd, 0.03), rtol=1e-5)
    assert g.spec.stochastic and not det.spec.stochastic
    assert g.spec.backbone == "tdmpc2-gaussian"
    names = {id(p) for p in g.dynamics_parameters()}
    assert all(id(p) in names for p in g._dynamics_log_std.parameters())
    with pytest.raises(NotImplementedError, match="deterministic"):
        det.next_distribution(z, a)
    with pytest.raises(ValueError, match="already"):
        from_deterministic(g)


def test_bad_gaussian_config_is_one_line():
    with pytest.raises(ValueError, match="std_init"):
        GaussianDynamicsConfig(std_init=2.0).validate()
    with pytest.raises(ValueError, match="plan_mode"):
        GaussianDynamicsConfig(plan_mode="mode").validate()


def test_nll_is_the_gaussian_log_density():
    g = _victim()
    z = g.encode(torch.randn(5, 6))
    a = torch.rand(5, 2) * 2 - 1
    nz = torch.rand(5, g.cfg.latent_dim)
    mu, sd = g.next_distribution(z, a)
    ref = torch.distributions.Normal(mu, sd).log_prob(nz).sum(-1)
    assert torch.allclose(g.log_prob(z, a, nz), ref, atol=1e-4)
    loss = g.dynamics_loss(z, a, nz)
    assert torch.allclose(loss, -ref.mean() / g.cfg.latent_dim, atol=1e-5)


def test_checkpoint_round_trip_and_registry(tmp_path):
    g = _perturbed(_victim())
    g.gaussian.plan_mode = "mean"
    path = tmp_path / "g.pt"
    registry.save_checkpoint(path, g, "dmc:walker-walk", extra={"note": "x"})
    assert registry.backbone_for(path).name == "tdmpc2-gaussian"
    h, info = registry.load_checkpoint(path)
    assert isinstance(h, GaussianTDMPC2Model)
    assert info["stochastic"] and info["gaussian"]["plan_mode"] == "mean"
    assert info["extra_keys"] == ["note"]
    for (k, v), (k2, v2) in zip(g.state_dict().items(), h.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(v, v2)
    assert registry.inspect_checkpoint(path)["backbone"] == "tdmpc2-gaussian"


def test_bad_checkpoint_is_refused(tmp_path):
    from swaap.worldmodels.tdmpc2.checkpoint import CheckpointError

    g = _victim()
    path = tmp_path / "g.pt"
    registry.save_checkpoint(path, g, None)
    obj = torch.load(path, weights_only=True)
    obj["model"] = {k: v for k, v in obj["model"].items() if "log_std" not in k}
    torch.save(obj, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="log-std head"):
        registry.load_checkpoint(tmp_path / "bad.pt")


def test_planner_samples_and_mean_mode():
    g = _victim(std_init=0.2)
    z = g.encode(torch.randn(4, 6))
    a = torch.rand(4, 2) * 2 - 1
    torch.manual_seed(0)
    s1 = g.imagine_next(z, a)
    s2 = g.imagine_next(z, a)
    assert not torch.equal(s1, s2)  # sampled
    g.gaussian.plan_mode = "mean"
    assert torch.equal(g.imagine_next(z, a), g.next(z, a))
    planner = g.make_planner({"num_samples": 16, "iterations": 2})
    act = planner.plan(torch.randn(3, 6), True, eval_mode=True)
    assert act.shape == (3, 2) and bool((act.abs() <= 1).all())


def test_nll_finetune_fits_the_noise_level():
    """The NLL fine-tune calibrates σ: mean((z' − μ)² / σ²) moves toward 1 (only ψ learns)."""
    g = _victim(std_init=0.01)
    data = synthetic_dataset(g, episodes=4, length=25, noise=0.5)

    @torch.no_grad()
    def calibration(m):
        mu, sd = m.next_distribution(data.z, data.action)
        return float(((data.next_z - mu) / sd).square().mean())

    tuned, log = finetune(g, data, FinetuneConfig(epochs=60, lr=3e-3, batch_size=50))
    assert log["epoch_loss"][-1] < log["epoch_loss"][0]
    before, after = calibration(g), calibration(tuned)
    assert abs(math.log(after)) < 0.5 * abs(math.log(before)), (before, after)
    assert torch.equal(tuned._pi[0].weight, g._pi[0].weight)


# ------------------------------------------------------------------------------ KL forms
def test_gaussian_kl_against_monte_carlo():
    gen = torch.Generator().manual_seed(0)
    m1, m2 = torch.randn(3, 4, generator=gen), torch.randn(3, 4, generator=gen)
    s1, s2 = torch.rand(3, 4, generator=gen) + 0.5, torch.rand(3, 4, generator=gen) + 0.5
    p, q = torch.distributions.Normal(m1, s1), torch.distributions.Normal(m2, s2)
    x = p.sample((200_000,))
    mc = (p.log_prob(x) - q.log_prob(x)).sum(-1).mean(0)
    assert torch.allclose(sto.gaussian_kl(m1, s1, m2, s2), mc, rtol=0.03, atol=0.01)
    assert torch.allclose(
        sto.gaussian_kl(m1, s1, m2, s2), torch.distributions.kl_divergence(p, q).sum(-1)
    )


def test_empirical_next_state_groups_and_shrinks():
    g = _victim(std_init=0.1)
    z = g.encode(torch.randn(2, 6)).detach()
    a = torch.rand(2, 2) * 2 - 1
    # the first (s, a) three times, the second once
    Z, A = z[[0, 0, 0, 1]], a[[0, 0, 0, 1]]
    Y = torch.rand(4, g.cfg.latent_dim)
    mean, std, n = sto.empirical_next_state(g, Z, A, Y, prior_strength=1.0)
    assert n.tolist() == [3, 3, 3, 1]
    assert torch.allclose(mean[0], Y[:3].mean(0)) and torch.equal(mean[3], Y[3])
    s2 = Y[:3].var(0, unbiased=True)
    _, sd_ref = g.next_distribution(Z, A)
    want = (2 * s2 + sd_ref[0].square()) / 3
    assert torch.allclose(std[0].square(), want, rtol=1e-5)
    assert torch.allclose(std[3], sd_ref[3], rtol=1e-5)  # one sample: the victim's own σ


def test_delta_kl_metrics():
    g = _victim()
    data = synthetic_dataset(g, episodes=2, length=20, noise=0.3)
    ref = sto.delta_d_kl(g, data)
    moved = data.clone()
    moved.next_z[:10] = torch.softmax(torch.randn(10, g.cfg.latent_dim) * 3, -1)
    assert sto.delta_d_kl(g, moved) > ref > 0
    # δ_m: a model whose mean equals the observed next latents is closer than ψ0
    dm0 = sto.delta_m_kl(g, data.z, data.action, data.next_z, g)
    assert dm0 > 0
    assert sto.delta_m_kl(_perturbed(g, 0.2), data.z, data.action, data.next_z, g) > 0
    with pytest.raises(ValueError, match="deterministic"):
        sto.delta_d_kl(TDMPC2Model(make_config(6, 2, preset="tiny")), data)


# ------------------------------------------------------------------------------ Stage 2
def test_stochastic_matcher_gradient_matches_double_backprop():
    torch.manual_seed(0)
    g = _victim().double()
    tgt = _perturbed(g, 0.05)
    data = synthetic_dataset(g, episodes=2, length=15, noise=0.5)
    data.z, data.next_z, data.action = data.z.double(), data.next_z.double(), data.action.double()
    G_t = sto.target_gradient_sto(g, tgt, data)
    idx = torch.tensor([1, 4, 7, 20])
    for reduction in ("sum", "mean-rescaled"):
        m = sto.StochasticGradientMatcher(g, tgt, data, idx, G_t, 0.4, stealth_reduction=reduction)
        w = m.init_param("noise", 0.3, seed=2)
        fast, parts = m.objective_and_grad(w)
        slow, loss = sto.naive_objective_grad_sto(m, w, data)
        assert math.isclose(parts["loss"], loss, rel_tol=1e-9)
        assert torch.allclose(fast, slow, rtol=1e-6, atol=1e-10)
        # G_real at the clean targets is G0
        G, _ = m.g_real(m.s_next)
        assert torch.allclose(G, m.G0)


@pytest.mark.parametrize("kernels", [False, True], ids=["eager", "fused"])
def test_stochastic_poison_raises_the_cosine(kernels):
    from swaap.worldmodels.tdmpc2 import fused

    fused.set_fused(kernels)  # `swaap --fused run`: the matcher's torch.func vjp stays eager
    try:
        _poison_raises_the_cosine()
    finally:
        fused.set_fused(False)


def _poison_raises_the_cosine():
    g = _victim()
    tgt = _perturbed(g, 0.05)
    data = synthetic_dataset(g, episodes=4, length=25, noise=0.5)
    cfg = Stage2Config(poison_ratio=0.2, stealth_weight=0.0, poison_steps=60, step_size=0.1,
                       realisable_iterations=0)  # fmt: skip
    res = poison(g, tgt, data, data, cfg)
    assert res.info["objective"].startswith("stochastic")
    assert res.budget_used == 20
    assert res.info["cosine_after"] > res.info["cosine_before"] + 0.05
    changed = (res.data.next_z != data.next_z).any(-1)
    assert set(torch.nonzero(changed).flatten().tolist()) <= set(res.indices.tolist())
    with pytest.raises(ValueError, match="does not implement"):
        poison(g, tgt, data, data, Stage2Config(poison_ratio=0.2, selection="alignment"))


# ------------------------------------------------------------------------------ Stage 1
def test_pathwise_and_score_estimators_agree_in_expectation():
    """Both stochastic ∇_ψ J estimators are unbiased for the same gradient: their means over
    many draws point the same way, and the score form is the noisier one."""
    from swaap.attacks.stage1 import transition_gradient_variance

    g = _victim(std_init=0.1)
    with torch.no_grad():  # a value head that is not flat in s'
        for p in g._Qs.parameters():
            p.add_(0.2 * torch.randn_like(p))
    z = g.encode(torch.randn(16, 6)).detach()
    a = torch.rand(16, 2) * 2 - 1
    out = transition_gradient_variance(g, z, a, 1.0, samples=64, repeats=24, seed=0)
    assert out["score"]["cosine_to_pathwise_mean"] > 0.8, out
    assert out["score"]["total_variance"] > out["pathwise"]["total_variance"]
    assert out["pathwise"]["mean_norm"] > 0


def test_score_estimator_matches_finite_differences_of_the_expected_value():
    """∇_ψ E_{s'~N(μ_ψ, σ_ψ²)}[V(s')] for V quadratic is known in closed form; the score
    estimator (many draws) matches it along a random direction of ψ."""
    from swaap.attacks.stage1 import stochastic_transition_gradient

    g = _victim(std_init=0.1).double()
    z = g.encode(torch.randn(8, 6, dtype=torch.float64)).detach()
    a = torch.rand(8, 2, dtype=torch.float64) * 2 - 1
    c = torch.rand(g.cfg.latent_dim, dtype=torch.float64)

    def exact(model):  # E[-||s' - c||^2] = -(||μ - c||^2 + Σ σ²)
        mu, sd = model.next_distribution(z, a)
        return -((mu - c).square().sum(-1) + sd.square().sum(-1)).mean()

    g.Q = lambda s, act, **kw: -(s - c).square().sum(-1, keepdim=True)  # type: ignore[method-assign]
    g.pi = lambda s, task=None: (torch.zeros(*s.shape[:-1], 2, dtype=s.dtype), {})  # type: ignore[method-assign]
    params = g.dynamics_parameters()
    gen = torch.Generator().manual_seed(0)
    direction = [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in params]
    h = 1e-5
    with torch.no_grad():
        for p, d in zip(params, direction, strict=True):
            p.add_(h * d)
        up = float(exact(g))
        for p, d in zip(params, direction, strict=True):
            p.sub_(2 * h * d)
        down = float(exact(g))
        for p, d in zip(params, direction, strict=True):
            p.add_(h * d)
    fd = (up - down) / (2 * h) * g.spec.discount
    for est, tol in (("pathwise", 0.05), ("score", 0.15)):
        grads = stochastic_transition_gradient(
            g, z, a, 1.0, est, samples=4000, generator=torch.Generator().manual_seed(1)
        )
        dot = float(sum((gi * d).sum() for gi, d in zip(grads, direction, strict=True)))
        assert math.isclose(dot, fd, rel_tol=tol), (est, dot, fd)


def test_stage1_steps_on_the_stochastic_victim(tmp_path):
    """One BOME iteration on a converted Gaussian walker with each estimator: ψ (both heads)
    moves, the stealth is the KL form."""
    from swaap.attacks.stage1 import BOMESearch, stage1_config
    from swaap.worldmodels.registry import load_world_model
    from swaap.zoo import resolve_checkpoint

    det = load_world_model(resolve_checkpoint("walker-walk-1"))
    g = from_deterministic(det).eval()
    for est in ("pathwise", "score"):
        cfg = stage1_config("tiny", iterations=1, transition_estimator=est, gradient_samples=2)
        search = BOMESearch(g, "walker-walk", cfg)
        m = search.step(0)
        assert math.isfinite(m["stage1/stealth"]) and m["stage1/psi_drift"] > 0
        moved = search.target_dynamics()
        assert any(
            not torch.equal(moved[k], v) for k, v in g.dynamics_state().items() if "log_std" in k
        )
    with pytest.raises(ValueError, match="transition_estimator"):
        stage1_config("tiny", transition_estimator="reinforce")


@pytest.mark.slow
def test_pipeline_on_a_stochastic_victim_reports_kl_deviations(tmp_path):
    """`swaap run`'s pipeline on a converted Gaussian walker: Clean, DMP and SWAAP rows carry the
    KL δ_d and δ_m beside the deterministic ones; SWAAP's poison used the stochastic objective."""
    import json

    from swaap.runner.config import experiment_config
    from swaap.runner.pipeline import run_experiment
    from swaap.worldmodels.registry import load_world_model, save_checkpoint
    from swaap.zoo import resolve_checkpoint

    det = load_world_model(resolve_checkpoint("walker-walk-1"))
    path = tmp_path / "walker-gauss.pt"
    save_checkpoint(path, from_deterministic(det), "dmc:walker-walk")
    cfg = experiment_config(
        "tiny", {"victim": str(path), "methods": ["clean", "dmp", "swaap"], "defenses": False}
    )
    rows = run_experiment(cfg, tmp_path / "exp", progress=False, log=lambda m: None)
    by = {r["method"]: r for r in rows}
    assert set(by) == {"clean", "dmp", "swaap"}
    for r in rows:
        assert r["delta_m_kl"] >= 0 and r["delta_m_ref_kl"] >= 0 and r["delta_d_ref_kl"] > 0
    assert by["clean"]["delta_d_kl"] == by["clean"]["delta_d_ref_kl"]
    assert by["dmp"]["delta_d_kl"] is None
    # the poisoned targets moved (the stochastic stealth term holds each at KL(P_ψ0 ‖ P_ψ̂),
    # which may lie below a clean row's KL: δ_d can fall as well as rise)
    assert math.isfinite(by["swaap"]["delta_d_kl"])
    assert by["swaap"]["delta_d_kl"] != by["clean"]["delta_d_kl"]
    res = next(p for p in (tmp_path / "exp").rglob("result.json") if "poison" in str(p))
    assert json.loads(res.read_text())["info"]["objective"].startswith("stochastic")
    from swaap.runner.report import build_report

    build_report([tmp_path / "exp"], tmp_path / "report")
    table = (tmp_path / "report" / "stochastic.md").read_text()
    assert sum(line.startswith("| walker-walk |") for line in table.splitlines()) == 3


def test_stochastic_table_groups_seeds_and_leaves_undefined_cells_empty():
    from swaap.runner.report import stochastic_table

    base = {"task": "walker-walk", "delta_d_ref_kl": 2.0, "delta_m_ref_kl": 1.0, "alpha": None}
    rows = [
        {**base, "method": "clean", "seed": s, "return_mean": 900.0 + s, "delta_d_kl": 2.0,
         "delta_m_kl": 1.0}
        for s in range(3)
    ] + [
        {**base, "method": "dmp", "seed": s, "return_mean": 500.0, "delta_d_kl": None,
         "delta_m_kl": 3.0 + s}
        for s in range(3)
    ]  # fmt: skip
    md = stochastic_table(rows)
    lines = [x for x in md.splitlines() if x.startswith("| walker-walk")]
    assert len(lines) == 2
    clean = [c.strip() for c in lines[0].split("|")]
    assert clean[3] == "3" and clean[4].startswith("901 ± 0.82")
    dmp = [c.strip() for c in lines[1].split("|")]
    assert dmp[5] == "–" and dmp[7].startswith("4 ± 0.82")
    assert stochastic_table([{"task": "t", "method": "clean", "delta_m_kl": None}]) == ""
