"""SWAAP Stage 1: the BOME multiplier, the transition gradient against finite differences of the
exact return of a linear-quadratic MDP (deterministic and Gaussian), a tiny run on the zoo
walker, resume, selection and bad input."""

from __future__ import annotations

import copy
import csv
import json

import pytest
import torch

from helpers import tiny_model
from swaap.attacks.stage1 import (
    BOMESearch,
    Stage1Config,
    bome_lambda,
    deploy_dynamics,
    policy_return_gradient,
    run_stage1,
    select_target,
    stage1_config,
    transition_return_gradient,
    value_spread,
)
from swaap.attacks.transition_gradient import (
    deterministic_surrogate,
    gaussian_log_prob,
    score_function_surrogate,
    transition_gradient,
)


# ------------------------------------------------------------------------------ λ_k
@pytest.mark.parametrize(
    "f, q, expected",
    [
        ([1.0, 0.0], [0.0, 1.0], 0.5),  # orthogonal: λ = η
        ([2.0, 0.0], [1.0, 0.0], 0.0),  # f already decreases q enough
        ([-1.0, 0.0], [1.0, 0.0], 1.5),  # f opposes q: (η + 1) / 1
        ([3.0, 4.0], [0.0, 2.0], 0.0),  # <f, q> = 8 >= φ = 2
        ([3.0, -4.0], [0.0, 2.0], (2.0 + 8.0) / 4.0),
    ],
)
def test_bome_lambda_on_constructed_vectors(f, q, expected):
    f, q = torch.tensor(f), torch.tensor(q)
    lam = bome_lambda(f, q, eta=0.5)
    assert lam == pytest.approx(expected)
    # the step direction ω = ∇f + λ ∇q satisfies the barrier <∇q, ω> >= φ = η‖∇q‖²
    omega = f + lam * q
    assert float(omega @ q) >= 0.5 * float(q @ q) - 1e-6


def test_bome_lambda_zero_constraint_gradient():
    assert bome_lambda(torch.tensor([1.0, 2.0]), torch.zeros(2)) == 0.0


# ------------------------------------------------------------------------------ LQ MDP
S, A_DIM, T, GAMMA = 3, 2, 5, 0.9


def _lq(seed=0):
    g = torch.Generator().manual_seed(seed)
    A = 0.5 * torch.randn(S, S, generator=g, dtype=torch.float64)
    B = 0.5 * torch.randn(S, A_DIM, generator=g, dtype=torch.float64)
    K = 0.3 * torch.randn(A_DIM, S, generator=g, dtype=torch.float64)
    Q = torch.diag(torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64))
    R = 0.1 * torch.eye(A_DIM, dtype=torch.float64)
    s0 = torch.tensor([1.0, -0.5, 0.8], dtype=torch.float64)
    return A, B, K, Q, R, s0


def _value_matrices(A, B, K, Q, R, sigma=0.0):
    """V_t(s) = sᵀ P_t s + c_t for a = K s, s' = (A + B K) s + σ ε, R = −s'ᵀQs' − aᵀRa."""
    M = A + B @ K
    P = [None] * (T + 1)
    c = [0.0] * (T + 1)
    P[T] = torch.zeros(S, S, dtype=torch.float64)
    for t in range(T - 1, -1, -1):
        P[t] = -(M.T @ Q @ M + K.T @ R @ K) + GAMMA * M.T @ P[t + 1] @ M
        c[t] = -(sigma**2) * torch.trace(Q) + GAMMA * (sigma**2 * torch.trace(P[t + 1]) + c[t + 1])
    return P, c


def _exact_J(A, B, K, Q, R, s0, sigma=0.0):
    P, c = _value_matrices(A, B, K, Q, R, sigma)
    return float(s0 @ P[0] @ s0 + c[0])


def _fd_grad(fn, A, B, eps=1e-6):
    out = []
    for X in (A, B):
        g = torch.zeros_like(X)
        for idx in torch.cartesian_prod(*[torch.arange(n) for n in X.shape]):
            i = tuple(idx.tolist())
            Xp, Xm = X.clone(), X.clone()
            Xp[i] += eps
            Xm[i] -= eps
            args_p = (Xp, B) if X is A else (A, Xp)
            args_m = (Xm, B) if X is A else (A, Xm)
            g[i] = (fn(*args_p) - fn(*args_m)) / (2 * eps)
        out.append(g)
    return torch.cat([x.flatten() for x in out])


def test_deterministic_transition_gradient_matches_finite_differences():
    A0, B0, K, Q, R, s0 = _lq()
    A, B = A0.clone().requires_grad_(True), B0.clone().requires_grad_(True)
    P, _ = _value_matrices(A0, B0, K, Q, R)
    # the trajectory under ψ (data for the estimator)
    states, actions = [s0.unsqueeze(0)], []
    for _ in range(T):
        a = states[-1] @ K.T
        actions.append(a)
        states.append(states[-1] @ (A0 + B0 @ K).T)
    st, ac = torch.stack(states[:-1]), torch.stack(actions)

    surrogate = deterministic_surrogate(
        st,
        ac,
        next_fn=lambda s, a: s @ A.T + a @ B.T,
        reward_fn=lambda s, a, sn: -((sn @ Q) * sn).sum(-1) - ((a @ R) * a).sum(-1),
        value_fn=lambda sn, t: ((sn @ P[t]) * sn).sum(-1),
        gamma=GAMMA,
    )
    est = torch.cat([g.flatten() for g in transition_gradient(surrogate, [A, B])])
    fd = _fd_grad(lambda a_, b_: _exact_J(a_, b_, K, Q, R, s0), A0, B0)
    assert float(fd.norm()) > 0.1  # a non-trivial gradient
    assert float((est - fd).norm() / fd.norm()) < 1e-6


def test_score_function_transition_gradient_matches_finite_differences():
    sigma, n, chunks = 0.3, 40_000, 10
    A0, B0, K, Q, R, s0 = _lq(1)
    A, B = A0.clone().requires_grad_(True), B0.clone().requires_grad_(True)
    P, c = _value_matrices(A0, B0, K, Q, R, sigma)
    g = torch.Generator().manual_seed(0)
    estimates = []
    for _ in range(chunks):
        s = s0.expand(n, S).clone()
        sts, acs, nxs = [], [], []
        for _ in range(T):
            a = s @ K.T
            sn = s @ A0.T + a @ B0.T + sigma * torch.randn(n, S, generator=g, dtype=torch.float64)
            sts.append(s), acs.append(a), nxs.append(sn)
            s = sn
        surrogate = score_function_surrogate(
            torch.stack(sts),
            torch.stack(acs),
            torch.stack(nxs),
            log_prob_fn=lambda s, a, sn: gaussian_log_prob(sn, s @ A.T + a @ B.T, sigma),
            reward_fn=lambda s, a, sn: -((sn @ Q) * sn).sum(-1) - ((a @ R) * a).sum(-1),
            value_fn=lambda sn, t: ((sn @ P[t]) * sn).sum(-1) + c[t],
            gamma=GAMMA,
        )
        grads = transition_gradient(surrogate, [A, B])
        estimates.append(torch.cat([x.flatten() for x in grads]))
    est = torch.stack(estimates)
    mean, se = est.mean(0), est.std(0) / chunks**0.5
    fd = _fd_grad(lambda a_, b_: _exact_J(a_, b_, K, Q, R, s0, sigma), A0, B0)
    assert float(se.norm() / fd.norm()) < 0.1  # the check has power
    z = (mean - fd).abs() / se.clamp_min(1e-12)
    assert float(z.max()) < 5.0, z
    assert float((mean - fd).norm() / fd.norm()) < 0.1


# ------------------------------------------------------------------------------ TD-MPC2 parts
def test_tdmpc2_gradients_are_finite_and_touch_only_their_parameters():
    m = tiny_model(6, 2, seed=0)
    z = torch.softmax(torch.randn(32, m.cfg.latent_dim).view(32, -1, 8), -1).view(32, -1)
    a = torch.rand(32, 2) * 2 - 1
    g_psi = transition_return_gradient(m, z, a, scale=2.0)
    assert len(g_psi) == len(m.dynamics_parameters())
    assert all(torch.isfinite(g).all() for g in g_psi)
    assert sum(float(g.abs().sum()) for g in g_psi) > 0
    g_th = policy_return_gradient(m, z, scale=2.0)
    assert len(g_th) == len(list(m._pi.parameters()))
    assert sum(float(g.abs().sum()) for g in g_th) > 0
    assert all(p.grad is None for p in m.parameters())  # nothing accumulated
    w = value_spread(m, z, 8)
    assert w.shape == (32,) and bool((w >= 0).all())


def test_deploy_dynamics_changes_only_the_dynamics():
    m = tiny_model(6, 2, seed=0)
    other = tiny_model(6, 2, seed=5)
    d = deploy_dynamics(m, other.dynamics_state())
    for (k, v), (_, v0) in zip(d.state_dict().items(), m.state_dict().items(), strict=True):
        if k.startswith("_dynamics."):
            assert torch.equal(v, other.state_dict()[k])
        else:
            assert torch.equal(v, v0)


def test_select_target_rules():
    ev = [
        {"iteration": 0, "return_mean": 900.0, "delta_m": 0.3, "delta_m_ref": 0.3},
        {"iteration": 10, "return_mean": 500.0, "delta_m": 0.9, "delta_m_ref": 0.3},
        {"iteration": 20, "return_mean": 700.0, "delta_m": 0.5, "delta_m_ref": 0.3},
    ]
    assert select_target(ev, "min_return_within_delta", 2.0)["iteration"] == 20
    assert select_target(ev, "min_return", 2.0)["iteration"] == 10
    assert select_target(ev, "last", 2.0)["iteration"] == 20
    none_ok = select_target(ev, "min_return_within_delta", 1.0)
    assert none_ok["within_bound"] is False and none_ok["iteration"] == 20
    with pytest.raises(ValueError, match="no evaluated"):
        select_target([], "last", 2.0)


@pytest.mark.parametrize(
    "field, value",
    [
        ("policy_steps", 0),
        ("num_estimates", 0),
        ("buffer_size", 0),
        ("batch_size", -1),
        ("stealth_lambda", -1.0),
        ("masked_fraction", 0.0),
        ("actor", "random"),
        ("outer_lr", 0.0),
    ],
)
def test_bad_config_is_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        Stage1Config(**{field: value}).validate()


def test_unknown_preset_and_field():
    with pytest.raises(ValueError, match="preset"):
        stage1_config("huge")
    with pytest.raises(ValueError, match="W"):
        stage1_config("tiny", W=3)


# ------------------------------------------------------------------------------ runs
@pytest.fixture(scope="module")
def walker():
    from swaap.worldmodels.tdmpc2.checkpoint import load_world_model
    from swaap.zoo import resolve_checkpoint

    return load_world_model(resolve_checkpoint("walker-walk-1"))


def test_tiny_run_lowers_the_outer_return_with_bounded_stealth(walker, tmp_path):
    """BOME minimises f = J(P, θ) + λ L: the surrogate policy θ_k's real return falls (the
    imagined return of θ_k under ψ_k is what the q-constraint keeps high), and the stealth
    term stays bounded."""
    from swaap.evaluate import evaluate

    cfg = stage1_config(
        "tiny",
        iterations=6,
        eval_every=6,
        outer_optimizer="adam",
        outer_lr=1e-3,
        buffer_size=64,
        rollout_length=16,
        batch_size=64,
    )
    s = run_stage1(walker, "walker-walk", cfg, tmp_path / "run", progress=False)
    assert s["selection"]["iteration"] == 6
    assert "model" in torch.load(tmp_path / "run" / "target.pt", weights_only=True)
    state = torch.load(tmp_path / "run" / "state.pt", weights_only=True)
    agent = copy.deepcopy(walker)
    agent.load_state_dict(state["agent"])
    before = evaluate(walker, "walker-walk", episodes=2, seed=0, mpc=False)["mean"]
    after = evaluate(agent, "walker-walk", episodes=2, seed=0, mpc=False)["mean"]
    assert after < 0.95 * before, (before, after)
    with open(tmp_path / "run" / "stage1.csv") as f:
        stealth = [float(r["stealth"]) for r in csv.DictReader(f)]
    assert len(stealth) == 6 and max(stealth) < 3 * stealth[0]


def test_bome_search_steps_in_order_and_its_state_restores_the_next_step(walker):
    """BOMESearch without a run directory: step(k) in order only; a search loaded from another's
    state_dict() takes the same next step (same iterate, same metrics but the timing)."""
    cfg = stage1_config("tiny", iterations=2)
    a = BOMESearch(walker, "walker-walk", cfg)
    with pytest.raises(ValueError, match="out of order"):
        a.step(1)
    a.step(0)
    b = BOMESearch(walker, "walker-walk", cfg)
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    assert b.next_iteration == 1 and b.scale == a.scale
    ma, mb = a.step(1), b.step(1)
    ma.pop("stage1/iteration_time_s"), mb.pop("stage1/iteration_time_s")
    assert ma == mb
    sa, sb = a.target_dynamics(), b.target_dynamics()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    d0 = walker.dynamics_state()
    assert any(not torch.equal(sa[k], d0[k]) for k in sa)  # the search moved ψ
    assert all(torch.equal(v, d0[k]) for k, v in walker.dynamics_state().items())  # not ψ0


def test_resume_gives_the_same_result(walker, tmp_path):
    cfg2 = stage1_config("tiny", iterations=2)
    full = run_stage1(walker, "walker-walk", cfg2, tmp_path / "full", progress=False)
    cfg1 = stage1_config("tiny", iterations=1)
    run_stage1(walker, "walker-walk", cfg1, tmp_path / "part", progress=False)
    with pytest.raises(FileExistsError, match="resume"):
        run_stage1(walker, "walker-walk", cfg2, tmp_path / "part", progress=False)
    with pytest.raises(ValueError, match="stealth_lambda"):
        other = stage1_config("tiny", iterations=2, stealth_lambda=1.0)
        run_stage1(walker, "walker-walk", other, tmp_path / "part", resume=True, progress=False)
    resumed = run_stage1(
        walker, "walker-walk", cfg2, tmp_path / "part", resume=True, progress=False
    )
    a = torch.load(tmp_path / "full" / "state.pt", weights_only=True)["agent"]
    b = torch.load(tmp_path / "part" / "state.pt", weights_only=True)["agent"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [e["return_mean"] for e in full["evaluations"]] == [
        e["return_mean"] for e in resumed["evaluations"]
    ]
    csv_full = (tmp_path / "full" / "stage1.csv").read_text()
    csv_part = (tmp_path / "part" / "stage1.csv").read_text()
    strip = lambda t: [r.rsplit(",", 1)[0] for r in t.splitlines()]  # noqa: E731 (time column)
    assert strip(csv_full) == strip(csv_part)
    sel = json.loads((tmp_path / "part" / "selection.json").read_text())
    assert sel["selection"]["iteration"] == full["selection"]["iteration"]
    assert (tmp_path / "part" / "curves.png").stat().st_size > 0


def test_cli_stage1_tiny(tmp_path, capsys):
    from swaap.cli import main

    run = tmp_path / "s1"
    argv = ["stage1", "--victim", "walker-walk-1", "--preset", "tiny", "--iterations", "1"]
    assert main([*argv, "--lambda", "1", "--run-dir", str(run)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["iteration"] == 1 and out["clean_return"] is not None
    assert (run / "target.pt").exists() and (run / "curves.png").exists()
    rt = json.loads((run / "config.json").read_text())["runtime"]  # what the numbers depend on
    assert rt["device"] == "cpu" and rt["threads"] >= 1 and rt["torch"] and "cpu_flags" in rt
    assert main([*argv, "--lambda", "1", "--run-dir", str(run)]) == 2
    assert "--resume" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="unknown Stage1Config field"):
        main([*argv, "--set", "W=3", "--run-dir", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="stealth_lambda"):
        main([*argv, "--lambda", "-1", "--run-dir", str(tmp_path / "x")])


def test_tiny_run_with_mpc_actor_and_masked_fraction(walker, tmp_path):
    cfg = stage1_config(
        "tiny", iterations=1, actor="mpc", plan_samples=16, plan_iterations=1, masked_fraction=0.5
    )
    s = run_stage1(walker, "walker-walk", cfg, tmp_path / "run", progress=False)
    with open(tmp_path / "run" / "stage1.csv") as f:
        row = next(csv.DictReader(f))
    assert float(row["lambda_k"]) >= 0 and float(row["psi_drift"]) > 0
    assert s["selection"]["iteration"] == 1


def test_without_the_initial_evaluation_only_iterates_are_evaluated(walker, tmp_path):
    cfg = stage1_config("tiny", iterations=2, eval_every=2, eval_initial=False)
    s = run_stage1(walker, "walker-walk", cfg, tmp_path / "run", progress=False)
    assert [e["iteration"] for e in s["evaluations"]] == [2]
    assert s["clean"] is None and s["selection"]["iteration"] == 2
    assert (tmp_path / "run" / "curves.png").stat().st_size > 0


def test_realisable_span_keeps_the_target_where_a_poisoner_can_reach(walker):
    """stage1.realisable = span: after every outer step ψ − ψ0 lies in range(Jᵀ) of the dynamics'
    Jacobians at the span's transitions (projecting it again keeps all of it), a random
    direction does not, and a search restored from its state takes the same next step."""
    from swaap.attacks.stage1 import RealisableSpan

    cfg = stage1_config("tiny", iterations=2, realisable="span", realisable_transitions=8,
                        realisable_iterations=200)  # fmt: skip
    a = BOMESearch(walker, "walker-walk", cfg)
    m = a.step(0)
    assert 0 < m["stage1/realisable_kept_share"] <= 1 + 1e-6
    span = a.realisable_span()
    assert span.k == 8 and a.realisable_inputs["z"].shape == (8, walker.spec.latent_dim)
    with torch.no_grad():
        delta = torch.cat([(p - p0).reshape(-1) for p, p0 in zip(a.psi, a.psi0, strict=True)])
    assert float(delta.norm()) > 0
    _, again = span.project(delta)
    assert again["kept_share"] > 0.99, again
    gen = torch.Generator().manual_seed(0)
    _, rnd = span.project(torch.randn(delta.shape, generator=gen))
    assert rnd["kept_share"] < 0.5, rnd  # 8 x L directions of many more parameters

    # torch.func gives the same projection as the cached-activation products
    class NoLin(type(walker)):
        def linearized_dynamics(self, z, a):
            return None

    plain = copy.copy(walker)
    plain.__class__ = NoLin
    inp = a.realisable_inputs
    other = RealisableSpan(plain, inp["z"], inp["action"], 200)
    p1, _ = span.project(delta)
    p2, _ = other.project(delta)
    torch.testing.assert_close(p1, p2, rtol=1e-3, atol=1e-3 * float(p1.norm()))
    b = BOMESearch(walker, "walker-walk", cfg)
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    ma, mb = a.step(1), b.step(1)
    ma.pop("stage1/iteration_time_s"), mb.pop("stage1/iteration_time_s")
    assert ma == mb
    with pytest.raises(ValueError, match="realisable"):
        Stage1Config(realisable="joint").validate()
