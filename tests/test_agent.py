"""TD-MPC2 agent updates (facts §3): loss values and weighting, learning on a linear system,
gradient clipping, optimiser groups, state round trip, and TD targets from the target Qs."""

from __future__ import annotations

import io
import math

import pytest
import torch
import torch.nn.functional as F

from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent
from swaap.worldmodels.tdmpc2.config import make_config

O, A, H, B = 6, 2, 3, 32
KEYS = {
    "consistency_loss",
    "reward_loss",
    "value_loss",
    "termination_loss",
    "total_loss",
    "grad_norm",
    "pi_loss",
    "pi_grad_norm",
    "pi_entropy",
    "pi_scale",
}


def linear_system_batch(seed: int = 0, batch: int = B):
    """Sub-trajectories of x' = M x + N a with reward -||x||^2: obs (H+1, B, O), action (H, B, A),
    reward (H, B, 1)."""
    g = torch.Generator().manual_seed(seed)
    m = torch.eye(O) * 0.9 + 0.05 * torch.randn(O, O, generator=g)
    n = torch.randn(O, A, generator=g) * 0.3
    x = torch.randn(batch, O, generator=g)
    obs, actions, rewards = [x], [], []
    for _ in range(H):
        a = torch.rand(batch, A, generator=g) * 2 - 1
        actions.append(a)
        rewards.append(-(x**2).sum(-1, keepdim=True))
        x = x @ m.T + a @ n.T
        obs.append(x)
    return torch.stack(obs), torch.stack(actions), torch.stack(rewards)


def make_agent(seed: int = 0, **kw) -> TDMPC2Agent:
    torch.manual_seed(seed)
    return TDMPC2Agent(make_config(O, A, preset="tiny", **kw))


def randomize(agent: TDMPC2Agent, std: float = 0.3) -> None:
    with torch.no_grad():
        for name, p in agent.model.named_parameters():
            if not (".ln." in name and name.endswith("weight")):
                p.normal_(0.0, std)
        agent.model._target_Qs.load_state_dict(agent.model._Qs.state_dict())


# ---------------------------------------------------------------- one update
def test_update_returns_finite_losses():
    agent = make_agent()
    out = agent.update(*linear_system_batch())
    assert set(out) == KEYS
    assert all(isinstance(v, float) and math.isfinite(v) for v in out.values())
    assert out["termination_loss"] == 0.0
    # zero-initialised reward / Q heads: uniform logits, CE = log(101), weighted by rho^t / H
    expected_ce = math.log(101) * (1 + 0.5 + 0.25) / 3
    assert out["reward_loss"] == pytest.approx(expected_ce, rel=1e-4)
    assert out["value_loss"] == pytest.approx(expected_ce, rel=1e-4)
    assert out["total_loss"] == pytest.approx(
        20 * out["consistency_loss"] + 0.1 * out["reward_loss"] + 0.1 * out["value_loss"],
        rel=1e-5,
    )
    assert not agent.model.training  # back in eval mode for acting
    assert all(p.grad is None for p in agent.model.parameters())


def test_update_losses_match_manual_computation():
    agent = make_agent(dropout=0.0)
    randomize(agent)
    model, cfg = agent.model, agent.cfg
    obs, action, reward = linear_system_batch(1)
    reward = reward / 10
    rho, gamma = cfg.rho, agent.discount
    torch.manual_seed(42)
    with torch.no_grad():
        next_z = model.encode(obs[1:])
        a_next, _ = model.pi(next_z)
        heads = model.random_heads(2)
        q_t = model.two_hot.decode(model._target_Qs(torch.cat([next_z, a_next], -1), heads))
        y = reward + gamma * torch.min(q_t[0], q_t[1])
        z = model.encode(obs[0])
        cons, rew, val = 0.0, 0.0, 0.0
        for t in range(H):
            q_logits = model.Q(z, action[t], return_type="all")  # (num_q, B, K)
            r_logits = model.reward_logits(z, action[t])
            rew += rho**t * model.two_hot.soft_ce(r_logits, reward[t]).mean()
            for q in range(cfg.num_q):
                val += rho**t * model.two_hot.soft_ce(q_logits[q], y[t]).mean()
            z = model.next(z, action[t])
            cons += rho**t * ((z - next_z[t]) ** 2).mean()
    torch.manual_seed(42)
    out = agent.update(obs, action, reward)
    assert out["consistency_loss"] == pytest.approx(float(cons) / H, rel=1e-4)
    assert out["reward_loss"] == pytest.approx(float(rew) / H, rel=1e-4)
    assert out["value_loss"] == pytest.approx(float(val) / (H * cfg.num_q), rel=1e-4)
    assert out["consistency_loss"] > 1e-3 and out["value_loss"] != out["reward_loss"]


def test_episodic_update_has_termination_loss():
    agent = make_agent(episodic=True)
    model = agent.model
    obs, action, reward = linear_system_batch()
    terminated = torch.zeros_like(reward)
    terminated[-1, :4] = 1.0
    with torch.no_grad():  # BCE on the termination logits of the rollout latents z_1..z_H
        z, logits = model.encode(obs[0]), []
        for t in range(H):
            z = model.next(z, action[t])
            logits.append(model.termination(z, unnormalized=True))
        logits = torch.stack(logits)
        bce = -(terminated * F.logsigmoid(logits) + (1 - terminated) * F.logsigmoid(-logits))
    out = agent.update(obs, action, reward, terminated)
    assert out["termination_loss"] == pytest.approx(float(bce.mean()), rel=1e-4)
    assert out["total_loss"] == pytest.approx(
        20 * out["consistency_loss"]
        + 0.1 * (out["reward_loss"] + out["value_loss"])
        + out["termination_loss"],
        rel=1e-5,
    )


# ---------------------------------------------------------------- learning
def test_repeated_updates_learn_the_linear_system():
    agent = make_agent()
    batch = linear_system_batch()
    first = agent.update(*batch)
    for _ in range(299):
        last = agent.update(*batch)
    assert last["consistency_loss"] < 0.5 * first["consistency_loss"]
    assert last["reward_loss"] < 0.8 * first["reward_loss"]
    assert last["value_loss"] < 0.8 * first["value_loss"]
    # not by collapsing the latents: encodings of different states stay different
    z = agent.model.encode(batch[0][0])
    assert z.std(0).mean() > 1e-3
    # the reward head moved from 0 towards the (negative) mean reward of the batch
    with torch.no_grad():
        r_pred = agent.model.reward(z, batch[1][0])
    assert r_pred.mean() < -1.0 and batch[2][0].mean() < r_pred.mean()
    # targets moved towards the online Qs
    diff = sum(
        (p - pt).abs().sum()
        for p, pt in zip(
            agent.model._Qs.parameters(), agent.model._target_Qs.parameters(), strict=True
        )
    )
    assert diff > 0


# ---------------------------------------------------------------- gradient clipping
def test_grad_clipping_at_20():
    assert make_config(O, A).grad_clip_norm == 20.0
    # huge loss weights make the gradients far larger than the clip norm
    agent = make_agent(consistency_coef=1e5, reward_coef=1e4, value_coef=1e4, entropy_coef=1e4)
    randomize(agent)
    norms = {}

    def spy(opt, name, params):
        orig = opt.step

        def step(*a, **k):
            grads = [p.grad.norm() for p in params() if p.grad is not None]
            norms[name] = float(torch.stack(grads).norm())
            return orig(*a, **k)

        opt.step = step

    spy(agent.optim, "model", agent.model.parameters)
    spy(agent.pi_optim, "pi", agent.model._pi.parameters)
    out = agent.update(*linear_system_batch())
    assert out["grad_norm"] > 20 and out["pi_grad_norm"] > 20  # pre-clip norms are reported
    assert norms["model"] == pytest.approx(20.0, rel=1e-3)
    assert norms["pi"] == pytest.approx(20.0, rel=1e-3)
    # with a norm below the threshold nothing is clipped
    agent2 = make_agent()
    spy(agent2.optim, "model2", agent2.model.parameters)
    out2 = agent2.update(*linear_system_batch())
    assert out2["grad_norm"] < 20
    assert norms["model2"] == pytest.approx(out2["grad_norm"], rel=1e-4)


# ---------------------------------------------------------------- optimisers
def test_optimiser_groups_and_eps():
    agent = make_agent()
    m, cfg = agent.model, agent.cfg
    groups = agent.optim.param_groups
    enc = {id(p) for p in m._encoder.parameters()}
    enc_groups = [g for g in groups if {id(p) for p in g["params"]} == enc]
    assert len(enc_groups) == 1
    assert enc_groups[0]["lr"] == pytest.approx(3e-4 * 0.3)
    assert all(g["lr"] == pytest.approx(3e-4) for g in groups if g is not enc_groups[0])
    # every model parameter except the policy (own optimiser) is optimised exactly once
    in_optim = [id(p) for g in groups for p in g["params"]]
    assert len(in_optim) == len(set(in_optim))
    pi = {id(p) for p in m._pi.parameters()}
    expected = {id(p) for p in m.parameters() if p.requires_grad} - pi
    assert set(in_optim) == expected
    assert not ({id(p) for p in m._target_Qs.parameters()} & set(in_optim))
    pg = agent.pi_optim.param_groups
    assert len(pg) == 1 and {id(p) for p in pg[0]["params"]} == pi
    assert pg[0]["eps"] == 1e-5 and pg[0]["lr"] == pytest.approx(cfg.lr)
    assert groups[0]["eps"] == 1e-8  # default Adam eps for the model


def test_multitask_optimiser_includes_task_embedding():
    torch.manual_seed(0)
    cfg = make_config(O, 4, preset="tiny", num_tasks=3, task_dim=8, action_dims=[2, 3, 4])
    agent = TDMPC2Agent(cfg)
    in_optim = {id(p) for g in agent.optim.param_groups for p in g["params"]}
    assert id(agent.model._task_emb.weight) in in_optim
    obs, _, reward = linear_system_batch()
    action = torch.rand(H, B, 4) * 2 - 1
    out = agent.update(obs, action, reward, task=1)
    assert all(math.isfinite(v) for v in out.values())


# ---------------------------------------------------------------- state round trip
def test_state_dict_round_trip_reproduces_updates():
    batch = linear_system_batch()
    agent = make_agent(seed=0)
    for _ in range(5):
        agent.update(*batch)
    buf = io.BytesIO()
    torch.save(agent.state_dict(), buf)
    buf.seek(0)
    clone = make_agent(seed=1)  # different initial weights
    clone.load_state_dict(torch.load(buf, weights_only=True))
    for (k, v), v2 in zip(
        agent.model.state_dict().items(), clone.model.state_dict().values(), strict=True
    ):
        assert torch.equal(v, v2), k
    assert clone.scale.value.item() == agent.scale.value.item()
    results = []
    for a in (agent, clone):
        torch.manual_seed(99)
        results.append([a.update(*batch) for _ in range(3)])
    assert results[0] == results[1]
    # a freshly initialised agent (no load) does not reproduce them
    other = make_agent(seed=1)
    torch.manual_seed(99)
    assert other.update(*batch) != results[0][0]


def test_optimiser_state_is_part_of_round_trip():
    batch = linear_system_batch()
    agent = make_agent(seed=0)
    for _ in range(3):
        agent.update(*batch)
    state = agent.state_dict()
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=True)
    # model weights only, with fresh optimisers: Adam moments differ, so updates differ
    fresh = make_agent(seed=1)
    fresh.model.load_state_dict(loaded["model"])
    full = make_agent(seed=1)
    full.load_state_dict(loaded)
    outs = []
    for a in (fresh, full, agent):
        torch.manual_seed(5)
        a.update(*batch)
        outs.append(a.model._reward[0].weight.detach().clone())
    assert torch.equal(outs[1], outs[2])
    assert not torch.equal(outs[0], outs[2])


# ---------------------------------------------------------------- TD target
def test_td_target_uses_target_qs():
    agent = make_agent()
    randomize(agent)
    model = agent.model
    obs, _, reward = linear_system_batch()
    next_z = model.encode(obs[1:])
    term = torch.zeros_like(reward)

    def td():
        torch.manual_seed(3)
        return agent.td_target(next_z, reward, term)

    y0 = td()
    assert y0.shape == reward.shape
    with torch.no_grad():
        for p in model._Qs.parameters():
            p.add_(torch.randn_like(p))
    torch.testing.assert_close(td(), y0, atol=0, rtol=0)  # online Qs don't matter
    with torch.no_grad():
        for p in model._target_Qs.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    y1 = td()
    assert (y1 - y0).abs().max() > 1e-3
    # y = r + gamma * (1 - term) * min over two target heads of Q(z', a' ~ pi(z'))
    torch.manual_seed(3)
    with torch.no_grad():
        a_next, _ = model.pi(next_z)
        q = model.two_hot.decode(model.Q(next_z, a_next, return_type="all", target=True))
    torch.testing.assert_close(y1, reward + 0.99 * q.min(0).values, atol=1e-4, rtol=1e-4)
    # terminated transitions keep only the reward
    torch.testing.assert_close(
        agent.td_target(next_z, reward, torch.ones_like(reward)), reward, atol=0, rtol=0
    )


def test_policy_update_only_changes_the_policy():
    agent = make_agent()
    randomize(agent)
    zs = agent.model.encode(linear_system_batch()[0]).detach()
    before = {k: v.clone() for k, v in agent.model.state_dict().items()}
    out = agent.update_pi(zs)
    after = agent.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("_pi.") for k in changed)
    assert math.isfinite(out["pi_loss"])
    # the running scale was updated from the first step's Q values
    assert agent.scale.value.item() >= 1.0


def test_policy_loss_value():
    agent = make_agent()
    randomize(agent)
    model, cfg = agent.model, agent.cfg
    zs = model.encode(linear_system_batch()[0]).detach()  # (H+1, B, L)
    torch.manual_seed(8)
    with torch.no_grad():
        action, info = model.pi(zs)
        q = model.Q(zs, action, return_type="avg", detach=True)
    scale = 1.0 + 0.01 * (
        max(float(torch.quantile(q[0].flatten(), 0.95) - torch.quantile(q[0].flatten(), 0.05)), 1)
        - 1.0
    )
    per_t = -(cfg.entropy_coef * info["scaled_entropy"] + q / scale).mean(dim=(1, 2))
    rho = cfg.rho ** torch.arange(H + 1, dtype=torch.float32)
    expected = float((per_t * rho).sum() / (H + 1))
    torch.manual_seed(8)
    out = agent.update_pi(zs)
    assert out["pi_loss"] == pytest.approx(expected, rel=1e-4)
    assert out["pi_scale"] == pytest.approx(scale, rel=1e-6)
    assert scale > 1.0  # the Q spread of the randomised model exceeds 1
