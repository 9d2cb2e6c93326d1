"""TD-MPC2's MPPI planner (facts §4): shapes, warm start, fixed policy trajectories, elite
weighting, std clamping, noise, determinism, multi-task masks, acting with the prior."""

from __future__ import annotations

import math

import pytest
import torch

import helpers
from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent
from swaap.worldmodels.tdmpc2.config import make_config
from swaap.worldmodels.tdmpc2.planner import MPPIPlanner

O, A = 24, 6


def make_planner(seed: int = 0, randomize: bool = True, **kw) -> MPPIPlanner:
    return MPPIPlanner(helpers.tiny_model(O, A, seed, randomize, **kw).eval())


class Recorder:
    """Wraps estimate_value (or replaces it with ``fn``) and records every call's inputs/outputs."""

    def __init__(self, planner: MPPIPlanner, fn=None):
        self.orig = planner.estimate_value
        self.fn = fn
        self.actions: list[torch.Tensor] = []
        self.values: list[torch.Tensor] = []
        planner.estimate_value = self

    def __call__(self, z, actions, task=None):
        v = self.orig(z, actions, task) if self.fn is None else self.fn(z, actions, task)
        self.actions.append(actions.clone())  # the planner reuses its buffer in place
        self.values.append(v.clone())
        return v


def quadratic_value(target: torch.Tensor):
    """value = -||a - target||^2 summed over the horizon (a known function of the actions)."""

    def fn(z, actions, task=None):
        return -((actions - target) ** 2).sum(dim=(0, 2)).unsqueeze(-1)

    return fn


# ---------------------------------------------------------------- shapes
@pytest.mark.parametrize("E", [1, 3])
def test_plan_shape_and_range(E):
    planner = make_planner()
    obs = torch.randn(E, O)
    for t0 in (True, False):
        a = planner.plan(obs, t0=t0)
        assert a.shape == (E, A)
        assert torch.all(a.abs() <= 1) and torch.isfinite(a).all()
    assert planner._prev_mean.shape == (E, 3, A)
    a = planner.plan(obs, t0=False, eval_mode=True)
    assert a.shape == (E, A)


def test_estimate_value_matches_manual_rollout():
    planner = make_planner()
    model, H, gamma = planner.model, planner.cfg.horizon, planner.discount
    assert gamma == pytest.approx(0.99)
    z = model.encode(torch.randn(5, O))
    actions = torch.rand(H, 5, A) * 2 - 1
    torch.manual_seed(7)
    v = planner.estimate_value(z, actions)
    torch.manual_seed(7)
    with torch.no_grad():
        g, zt = torch.zeros(5, 1), z
        for t in range(H):
            g = g + gamma**t * model.reward(zt, actions[t])
            zt = model.next(zt, actions[t])
        a_h, _ = model.pi(zt)
        q = model.two_hot.decode(model.Q(zt, a_h, return_type="all")).mean(0)  # num_q = 2
        g = g + gamma**H * q
    assert v.shape == (5, 1)
    torch.testing.assert_close(v, g, atol=1e-4, rtol=1e-4)
    assert g.abs().max() > 1e-2  # non-trivial values


# ---------------------------------------------------------------- warm start
def _initial_means(planner: MPPIPlanner, obs: torch.Tensor, t0) -> torch.Tensor:
    """The sampled (non-policy) actions of the first iteration, averaged: (E, H, A). With
    min_std = max_std tiny, every sample equals the initial mean up to ~1e-4."""
    rec = Recorder(planner)
    planner.plan(obs, t0=t0)
    H, E, P = planner.cfg.horizon, obs.shape[0], planner.cfg.num_pi_trajs
    first = rec.actions[0].view(H, E, -1, A)[:, :, P:]
    assert (first.amax(2) - first.amin(2)).abs().max() < 2e-3
    return first.mean(2).transpose(0, 1)


def tiny_std_planner() -> MPPIPlanner:
    return make_planner(min_std=1e-4, max_std=1e-4)


def test_warm_start_shifts_previous_mean():
    planner = tiny_std_planner()
    E, H = 3, planner.cfg.horizon
    obs = torch.randn(E, O)
    planner.plan(obs, t0=True)
    assert planner._prev_mean.shape == (E, H, A)
    prev = torch.rand(E, H, A) * 1.6 - 0.8  # a known previous plan
    planner._prev_mean = prev.clone()
    init = _initial_means(planner, obs, t0=False)
    torch.testing.assert_close(init[:, :-1], prev[:, 1:], atol=1e-3, rtol=0)
    torch.testing.assert_close(init[:, -1], torch.zeros(E, A), atol=1e-3, rtol=0)


def test_t0_starts_from_zero_mean():
    planner = tiny_std_planner()
    obs = torch.randn(2, O)
    planner._prev_mean = torch.full((2, 3, A), 0.7)
    init = _initial_means(planner, obs, t0=True)
    torch.testing.assert_close(init, torch.zeros(2, 3, A), atol=1e-3, rtol=0)
    # without a previous plan the mean also starts cold
    planner.reset()
    init = _initial_means(planner, obs, t0=False)
    torch.testing.assert_close(init, torch.zeros(2, 3, A), atol=1e-3, rtol=0)


def test_per_env_t0_mixes_cold_and_warm_starts():
    planner = tiny_std_planner()
    obs = torch.randn(3, O)
    prev = torch.rand(3, 3, A) * 1.6 - 0.8
    planner._prev_mean = prev.clone()
    init = _initial_means(planner, obs, t0=torch.tensor([True, False, True]))
    torch.testing.assert_close(init[[0, 2]], torch.zeros(2, 3, A), atol=1e-3, rtol=0)
    torch.testing.assert_close(init[1, :-1], prev[1, 1:], atol=1e-3, rtol=0)
    torch.testing.assert_close(init[1, -1], torch.zeros(A), atol=1e-3, rtol=0)


def test_prev_mean_is_final_weighted_mean():
    planner = make_planner(iterations=3)
    rec = Recorder(planner)
    obs = torch.randn(2, O)
    planner.plan(obs, t0=True)
    cfg = planner.cfg
    H, N, K = cfg.horizon, cfg.num_samples, cfg.num_elites
    acts = rec.actions[-1].view(H, 2, N, A)
    vals = rec.values[-1].view(2, N)
    for e in range(2):
        ev, idx = torch.topk(vals[e], K)
        score = torch.exp(cfg.temperature * (ev - ev.max()))
        score = score / score.sum()
        elites = acts[:, e, idx]  # (H, K, A)
        mean = (score.view(1, K, 1) * elites).sum(1)
        torch.testing.assert_close(planner._prev_mean[e], mean, atol=1e-5, rtol=1e-5)


# ---------------------------------------------------------------- policy trajectories
def test_policy_trajectories_fixed_across_iterations():
    planner = make_planner(iterations=4)
    rec = Recorder(planner)
    E = 2
    planner.plan(torch.randn(E, O), t0=True)
    H, N, P = planner.cfg.horizon, planner.cfg.num_samples, planner.cfg.num_pi_trajs
    assert len(rec.actions) == 4
    its = [a.view(H, E, N, A) for a in rec.actions]
    for it in its[1:]:
        torch.testing.assert_close(it[:, :, :P], its[0][:, :, :P], atol=0, rtol=0)
        assert (it[:, :, P:] - its[0][:, :, P:]).abs().max() > 1e-2
    pi_actions = its[0][:, :, :P]
    assert torch.all(pi_actions.abs() <= 1)
    # samples from the prior, not its mean: the P trajectories differ from each other
    assert (pi_actions[:, :, 0] - pi_actions[:, :, 1]).abs().max() > 1e-3


def test_policy_trajectories_follow_the_prior_rollout():
    planner = make_planner()
    model, H, P = planner.model, planner.cfg.horizon, planner.cfg.num_pi_trajs
    rec = Recorder(planner)
    obs = torch.randn(1, O)
    torch.manual_seed(11)
    planner.plan(obs, t0=True)
    torch.manual_seed(11)
    with torch.no_grad():
        z = model.encode(obs).expand(P, -1)
        expected = []
        for t in range(H):
            a, _ = model.pi(z)
            expected.append(a)
            if t < H - 1:
                z = model.next(z, a)
    got = rec.actions[0].view(H, 1, -1, A)[:, 0, :P]
    torch.testing.assert_close(got, torch.stack(expected), atol=1e-5, rtol=1e-5)


# ---------------------------------------------------------------- elites, std, noise
def _noise_std(planner: MPPIPlanner, obs: torch.Tensor, seed: int = 0):
    """Run plan twice from the same seed, eval and not; return (a_eval, a_noisy, sigma_0).
    The noisy run adds sigma_0 * z with z the generator's next randn after the eval run."""
    planner.reset()
    torch.manual_seed(seed)
    a_eval = planner.plan(obs, t0=True, eval_mode=True)
    z = torch.randn(obs.shape[0], A)
    planner.reset()
    torch.manual_seed(seed)
    a_noisy = planner.plan(obs, t0=True, eval_mode=False)
    inside = a_noisy.abs() < 1
    assert inside.any()
    sigma = torch.where(inside, (a_noisy - a_eval) / z, torch.nan)
    return a_eval, a_noisy, sigma


def test_elite_weighting_on_known_value_function():
    planner = make_planner(iterations=1, num_samples=256, num_elites=32)
    target = torch.tensor([0.5, -0.3, 0.2, 0.0, -0.6, 0.4])
    rec = Recorder(planner, quadratic_value(target))
    cfg = planner.cfg
    H, N, K, E = cfg.horizon, cfg.num_samples, cfg.num_elites, 2
    obs = torch.randn(E, O)
    _, _, sigma = _noise_std(planner, obs)
    acts = rec.actions[-1].view(H, E, N, A)
    vals = rec.values[-1].view(E, N)
    for e in range(E):
        ev, idx = torch.topk(vals[e], K)
        w = torch.exp(0.5 * (ev - ev.max()))
        w = w / w.sum()
        elites = acts[:, e, idx]
        mean = (w.view(1, K, 1) * elites).sum(1)
        std = (w.view(1, K, 1) * (elites - mean.unsqueeze(1)) ** 2).sum(1).sqrt()
        std = std.clamp(0.05, 2.0)
        torch.testing.assert_close(planner._prev_mean[e], mean, atol=1e-5, rtol=1e-5)
        ok = ~torch.isnan(sigma[e])
        torch.testing.assert_close(sigma[e][ok], std[0][ok], atol=1e-4, rtol=1e-3)
        # the weighted mean is not the plain elite mean (the weights matter)
        assert (mean - elites.mean(1)).abs().max() > 1e-4
        # the refit moved towards the target from the initial zero mean
        assert (mean - target).norm() < target.norm()
        assert std.max() < 2.0


def test_iterations_converge_to_target_and_shrink_std():
    planner = make_planner(iterations=6, num_samples=256, num_elites=32)
    target = torch.tensor([0.5, -0.3, 0.2, 0.0, -0.6, 0.4])
    Recorder(planner, quadratic_value(target))
    obs = torch.randn(2, O)
    a_eval, _, sigma = _noise_std(planner, obs)
    mean = planner._prev_mean
    assert (mean - target).abs().max() < 0.15
    assert (a_eval - target).abs().max() < 0.3
    s = sigma[~torch.isnan(sigma)]
    assert s.numel() > 0 and torch.all(s >= 0.05 - 1e-5) and torch.all(s < 0.5)


def test_std_clamped_to_min_std():
    # near-deterministic prior (log_std -> -10) and a value favouring the P >= K policy rollouts:
    # the elites are all (almost) the same trajectory, so the std is clamped up to min_std
    planner = make_planner(iterations=1, num_pi_trajs=8, num_elites=8)
    with torch.no_grad():
        planner.model._pi[-1].weight[A:].zero_()
        planner.model._pi[-1].bias[A:].fill_(-100.0)
    P = planner.cfg.num_pi_trajs

    def fn(z, actions, task=None):
        v = torch.zeros(actions.shape[1], 1)
        v.view(-1, planner.cfg.num_samples)[:, :P] = 100.0
        return v

    Recorder(planner, fn)
    _, _, sigma = _noise_std(planner, torch.randn(2, O))
    s = sigma[~torch.isnan(sigma)]
    torch.testing.assert_close(s, torch.full_like(s, 0.05), atol=1e-4, rtol=1e-3)


def test_std_clamped_to_max_std():
    # max_std 0.1; a value favouring the P = K policy rollouts, sampled from a wide prior
    # (log_std = 0): the elites spread far more than 0.1, so the std is clamped down to max_std
    planner = make_planner(iterations=1, min_std=0.05, max_std=0.1, num_pi_trajs=8, num_elites=8)
    with torch.no_grad():
        planner.model._pi[-1].weight.zero_()  # prior: mean 0, log_std 0, a = tanh(N(0, 1))
        planner.model._pi[-1].bias.zero_()
        planner.model._pi[-1].bias[A:].fill_(math.atanh(10 / 6 - 1))
    P = planner.cfg.num_pi_trajs

    def fn(z, actions, task=None):
        v = torch.zeros(actions.shape[1], 1)
        v.view(-1, planner.cfg.num_samples)[:, :P] = 100.0
        return v

    rec = Recorder(planner, fn)
    _, _, sigma = _noise_std(planner, torch.randn(2, O))
    s = sigma[~torch.isnan(sigma)]
    torch.testing.assert_close(s, torch.full_like(s, 0.1), atol=1e-4, rtol=1e-3)
    # without the clamp the elite spread would be larger
    elites = rec.actions[-1].view(3, 2, -1, A)[0, :, :P]
    assert elites.std(1).min() > 0.2


def test_eval_mode_noise_and_determinism():
    planner = make_planner()
    obs = torch.randn(3, O)
    a_eval, a_noisy, sigma = _noise_std(planner, obs, seed=5)
    assert (a_eval - a_noisy).abs().max() > 1e-3
    assert torch.all(sigma[~torch.isnan(sigma)] > 0)
    # same seed -> identical actions
    for eval_mode in (True, False):
        outs = []
        for _ in range(2):
            planner.reset()
            torch.manual_seed(123)
            outs.append(planner.plan(obs, t0=True, eval_mode=eval_mode))
        torch.testing.assert_close(outs[0], outs[1], atol=0, rtol=0)
    # a different seed gives different actions
    planner.reset()
    torch.manual_seed(124)
    other = planner.plan(obs, t0=True, eval_mode=False)
    assert (other - outs[1]).abs().max() > 1e-4


def test_chosen_action_is_first_action_of_an_elite():
    planner = make_planner(iterations=2)
    rec = Recorder(planner)
    obs = torch.randn(2, O)
    a = planner.plan(obs, t0=True, eval_mode=True)
    cfg = planner.cfg
    acts = rec.actions[-1].view(cfg.horizon, 2, cfg.num_samples, A)
    vals = rec.values[-1].view(2, cfg.num_samples)
    for e in range(2):
        _, idx = torch.topk(vals[e], cfg.num_elites)
        first = acts[0, e, idx]  # (K, A)
        assert (first - a[e]).abs().amax(-1).min() < 1e-6


# ---------------------------------------------------------------- multi-task
def test_multitask_plan_obeys_action_mask():
    planner = make_planner(num_tasks=3, task_dim=8, action_dims=[2, 4, 6])
    rec = Recorder(planner)
    obs = torch.randn(2, O)
    for task, dim in enumerate([2, 4, 6]):
        rec.actions.clear()
        for eval_mode in (False, True):
            a = planner.plan(obs, t0=False, eval_mode=eval_mode, task=task)
            assert a.shape == (2, A)
            assert torch.all(a[:, dim:] == 0)
            assert (a[:, :dim] != 0).all()
        for acts in rec.actions:
            assert torch.all(acts[..., dim:] == 0)
        assert torch.all(planner._prev_mean[..., dim:] == 0)


# ---------------------------------------------------------------- acting with the prior
def test_agent_act_without_mpc_uses_policy_mean():
    torch.manual_seed(0)
    agent = TDMPC2Agent(make_config(O, A, preset="tiny", mpc=False))
    with torch.no_grad():
        for p in agent.model._pi.parameters():
            p.normal_(0.0, 0.3)
    obs = torch.randn(4, O)
    a = agent.act(obs, eval_mode=True)
    with torch.no_grad():
        mu, _ = agent.model._pi(agent.model.encode(obs)).chunk(2, -1)
    torch.testing.assert_close(a, torch.tanh(mu))
    torch.testing.assert_close(agent.act(obs, eval_mode=True), a)  # deterministic
    a_single = agent.act(obs[0].numpy(), eval_mode=True)
    assert a_single.shape == (A,)
    torch.testing.assert_close(a_single, a[0])
    sample = agent.act(obs, eval_mode=False)
    assert sample.shape == (4, A) and torch.all(sample.abs() <= 1)
    assert (sample - a).abs().max() > 1e-3


def test_agent_act_with_mpc_uses_planner():
    torch.manual_seed(0)
    agent = TDMPC2Agent(make_config(O, A, preset="tiny"))
    calls = []
    orig = agent.planner.plan

    def spy(obs, t0, eval_mode=False, task=None):
        calls.append((obs.shape, bool(torch.as_tensor(t0).all()), eval_mode))
        return orig(obs, t0, eval_mode, task)

    agent.planner.plan = spy
    a = agent.act(torch.randn(O), t0=True, eval_mode=True)
    assert a.shape == (A,) and torch.all(a.abs() <= 1)
    assert calls == [(torch.Size([1, O]), True, True)]


def test_multitask_plan_with_one_task_per_env():
    planner = make_planner(num_tasks=3, task_dim=8, action_dims=[2, 4, 6])
    obs = torch.randn(3, O)
    tasks = torch.tensor([0, 1, 2])
    for t0 in (True, False):
        a = planner.plan(obs, t0=t0, eval_mode=False, task=tasks)
        assert a.shape == (3, A)
        for e, dim in enumerate([2, 4, 6]):
            assert torch.all(a[e, dim:] == 0)
            assert (a[e, :dim] != 0).all()
            assert torch.all(planner._prev_mean[e, :, dim:] == 0)


def test_chunked_value_estimate_equals_one_pass(monkeypatch):
    planner = make_planner()
    model = planner.model
    z = model.encode(torch.randn(7, O)).detach()
    actions = torch.rand(planner.cfg.horizon, 7, A) * 2 - 1
    pi = model.pi
    monkeypatch.setattr(model, "pi", lambda z, task=None: (pi(z, task)[1]["mean"], {}))
    torch.manual_seed(3)
    whole = planner.estimate_value(z, actions)  # 7 rows <= chunk_rows: one pass
    planner.chunk_rows = 3  # 3 + 3 + 1 rows
    torch.manual_seed(3)
    chunked = planner.estimate_value(z, actions)
    torch.testing.assert_close(chunked, whole, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("H", [1, 5])
def test_horizon_override_plans_that_many_steps(H):
    from swaap.worldmodels.tdmpc2.planner import sample_overrides

    model = helpers.tiny_model(O, A, 0).eval()
    over = sample_overrides(model.cfg, num_samples=16, horizon=H)
    assert over["horizon"] == H and over["num_samples"] == 16
    planner = MPPIPlanner(model, overrides=over)
    rec = Recorder(planner)
    a = planner.plan(torch.randn(2, O), t0=True)
    assert a.shape == (2, A) and torch.isfinite(a).all()
    assert rec.actions[0].shape[0] == H and planner._prev_mean.shape == (2, H, A)
    assert model.cfg.horizon == 3  # the model's own config is untouched
    with pytest.raises(ValueError, match="horizon"):
        sample_overrides(model.cfg, horizon=0)


@pytest.mark.slow  # ~90 s of inductor compilation; `pytest -m slow` runs it
def test_compiled_value_estimate_matches_eager_and_is_not_copied():
    import copy
    import pickle

    from swaap.worldmodels.tdmpc2.planner import compile_enabled, set_compile

    model = helpers.tiny_model(O, A, 0).eval()
    eager, compiled = MPPIPlanner(model), MPPIPlanner(model, compile=True)
    assert not eager.compiled and compiled.compiled
    z = model.encode(torch.randn(5, O)).detach()
    actions = torch.rand(eager.cfg.horizon, 5, A) * 2 - 1
    was = compile_enabled()
    set_compile(True)  # the random draws inside fall back to eager's generator
    try:
        with torch.no_grad():
            for _ in range(2):  # the second call reuses the compiled graph
                torch.manual_seed(4)
                v_eager = eager.estimate_value(z, actions)
                torch.manual_seed(4)
                v_comp = compiled.estimate_value(z, actions)
                torch.testing.assert_close(v_comp, v_eager, rtol=1e-4, atol=1e-4)
        assert compiled._compiled_fn is not None
        clone = copy.deepcopy(compiled)
        assert clone.compiled and clone._compiled_fn is None  # recompiled lazily, not copied
        assert pickle.loads(pickle.dumps(compiled))._compiled_fn is None
        # the same seed plans the same action with the compiled value estimate
        torch.manual_seed(9)
        a_eager = eager.plan(torch.randn(2, O), t0=True, eval_mode=True)
        torch.manual_seed(9)
        a_comp = compiled.plan(torch.randn(2, O), t0=True, eval_mode=True)
        torch.testing.assert_close(a_comp, a_eager, rtol=1e-3, atol=1e-3)
    finally:
        set_compile(was)
