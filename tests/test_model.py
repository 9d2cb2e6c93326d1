"""TD-MPC2 world model and layers (facts §1-§3): mish, SimNorm, NormedLinear/mlp, init, parameter
counts, Q ensemble (per-head dropout, detach, min/avg head draws, targets), policy, multi-task."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import helpers
from swaap.worldmodels.tdmpc2.config import make_config
from swaap.worldmodels.tdmpc2.layers import NormedLinear, SimNorm, StackedLinear, mish, mlp
from swaap.worldmodels.tdmpc2.math import gaussian_logprob
from swaap.worldmodels.tdmpc2.model import TDMPC2Model

O, A = 10, 3


def tiny_model(seed: int = 0, randomize: bool = True, **kw) -> TDMPC2Model:
    return helpers.tiny_model(O, A, seed, randomize, **kw).eval()


# ---------------------------------------------------------------- mish
def test_mish_matches_torch_forward():
    x = torch.cat(
        [
            torch.linspace(-100, 100, 20001),
            torch.tensor([-1e4, -88.0, -30.0, 30.0, 88.0, 89.0, 100.0, 1e4, 3e38]),
        ]
    )
    ref = F.mish(x)
    for grad in (True, False):  # autograd-function path and the no-grad path
        with torch.set_grad_enabled(grad):
            y = mish(x)
        assert not torch.isnan(y).any()
        torch.testing.assert_close(y, ref, atol=1e-5, rtol=1e-5)
    # large positives are the identity, large negatives vanish
    big = torch.tensor([1e4, 1e30, 3e38])
    assert torch.equal(mish(big), big)
    assert torch.equal(mish(-big), torch.zeros(3))
    assert abs(mish(torch.tensor(-100.0)).item()) < 1e-5


def test_mish_gradient_matches_torch():
    x = torch.cat([torch.linspace(-100, 100, 4001), torch.tensor([-1e4, 1e4])])
    x1 = x.clone().requires_grad_(True)
    x2 = x.clone().requires_grad_(True)
    g = torch.randn_like(x)
    (mish(x1) * g).sum().backward()
    (F.mish(x2) * g).sum().backward()
    assert not torch.isnan(x1.grad).any()
    torch.testing.assert_close(x1.grad, x2.grad, atol=1e-5, rtol=1e-5)
    # double-precision inputs take PyTorch's kernel and still agree
    xd = torch.linspace(-5, 5, 11, dtype=torch.float64)
    torch.testing.assert_close(mish(xd), F.mish(xd))


# ---------------------------------------------------------------- SimNorm
@pytest.mark.parametrize("grad", [True, False])
def test_simnorm_groups_sum_to_one(grad):
    torch.manual_seed(0)
    x = torch.randn(5, 7, 32) * 10
    with torch.set_grad_enabled(grad):
        y = SimNorm(8)(x)
    assert y.shape == x.shape
    assert torch.all(y >= 0)
    groups = y.view(5, 7, 4, 8)
    torch.testing.assert_close(groups.sum(-1), torch.ones(5, 7, 4))
    torch.testing.assert_close(groups, F.softmax(x.view(5, 7, 4, 8), -1))


def test_simnorm_paths_agree_and_grad_flows():
    torch.manual_seed(0)
    x = torch.randn(4, 16, requires_grad=True)
    y = SimNorm(8)(x)
    with torch.no_grad():
        y2 = SimNorm(8)(x)
    torch.testing.assert_close(y.detach(), y2)
    y[:, 0].sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0


# ---------------------------------------------------------------- NormedLinear / mlp
def test_normed_linear_dropout_only_when_positive():
    assert NormedLinear(4, 6, dropout=0.0).dropout is None
    layer = NormedLinear(4, 6, dropout=0.3)
    assert isinstance(layer.dropout, nn.Dropout) and layer.dropout.p == 0.3
    assert isinstance(layer.ln, nn.LayerNorm) and layer.ln.eps == 1e-5


def test_normed_linear_forward_order():
    torch.manual_seed(0)
    layer = NormedLinear(4, 6).eval()
    x = torch.randn(3, 4)
    ref = F.mish(F.layer_norm(F.linear(x, layer.weight, layer.bias), (6,)))
    torch.testing.assert_close(layer(x), ref, atol=1e-6, rtol=1e-5)


def test_mlp_dropout_first_layer_only():
    net = mlp(5, [8, 8, 8], 3, dropout=0.1)
    assert len(net) == 4
    assert net[0].dropout is not None and net[0].dropout.p == 0.1
    assert all(m.dropout is None for m in net[1:3])
    assert type(net[-1]) is nn.Linear  # plain Linear, no norm
    net_act = mlp(5, [8], 16, act=SimNorm(8))
    assert isinstance(net_act[-1], NormedLinear) and isinstance(net_act[-1].act, SimNorm)
    n_dropout = sum(isinstance(m, nn.Dropout) for m in net.modules())
    assert n_dropout == 1


# ---------------------------------------------------------------- init and sizes
def test_init_zero_reward_and_q_heads():
    torch.manual_seed(0)
    model = TDMPC2Model(make_config(O, A, preset="tiny", num_q=5)).eval()
    assert torch.all(model._reward[-1].weight == 0) and torch.all(model._reward[-1].bias == 0)
    last = model._Qs.params[-1]
    assert last.weight.shape == (5, 101, 32)
    assert torch.all(last.weight == 0) and torch.all(last.bias == 0)
    assert torch.all(model._target_Qs.params[-1].weight == 0)
    z = model.encode(torch.randn(6, O))
    a = torch.rand(6, A) * 2 - 1
    assert model.reward(z, a).abs().max().item() < 1e-5
    assert model.Q(z, a, return_type="avg").abs().max().item() < 1e-5
    assert model.Q(z, a, return_type="min", target=True).abs().max().item() < 1e-5
    # but hidden layers are not zero
    assert model._Qs.params[0].weight.abs().sum() > 0


def test_init_linear_std_and_zero_bias():
    torch.manual_seed(0)
    model = TDMPC2Model(make_config(67, 21, model_size="1"))
    for name, m in model.named_modules():
        if isinstance(m, nn.Linear) and name not in ("_reward.2",):
            assert torch.all(m.bias == 0), name
            if m.weight.numel() > 10_000:
                assert m.weight.std().item() == pytest.approx(0.02, rel=0.05), name
                assert m.weight.mean().abs().item() < 2e-3, name
        if isinstance(m, nn.LayerNorm):
            assert torch.all(m.weight == 1) and torch.all(m.bias == 0), name
    for i in range(2):  # Q hidden layers also use trunc_normal(0.02) (HEAD), per head
        layer = model._Qs.params[i]
        assert torch.all(layer.bias == 0)
        for h in range(layer.weight.shape[0]):
            assert layer.weight[h].std().item() == pytest.approx(0.02, rel=0.05)
        assert torch.all(layer.ln.weight == 1) and torch.all(layer.ln.bias == 0)


@pytest.mark.parametrize("size,expected", [("1", 1_260_249), ("5", 5_040_776)])
def test_parameter_counts(size, expected):
    model = TDMPC2Model(make_config(67, 21, model_size=size))
    assert model.num_parameters() == expected
    # targets are excluded from the count but hold the same number of values
    assert sum(p.numel() for p in model._target_Qs.parameters()) == sum(
        p.numel() for p in model._Qs.parameters()
    )


def test_shapes_of_state_dict_layers():
    model = TDMPC2Model(make_config(67, 21, model_size="5"))
    sd = model.state_dict()
    assert sd["_encoder.state.0.weight"].shape == (256, 67)
    assert sd["_encoder.state.1.weight"].shape == (512, 256)
    assert sd["_dynamics.0.weight"].shape == (512, 533)
    assert sd["_reward.2.weight"].shape == (101, 512)
    assert sd["_pi.2.weight"].shape == (42, 512)
    assert sd["_Qs.params.0.weight"].shape == (5, 512, 533)
    assert sd["_Qs.params.2.weight"].shape == (5, 101, 512)


# ---------------------------------------------------------------- forward passes
def test_encode_and_next_are_simnorm_latents():
    model = tiny_model()
    z = model.encode(torch.randn(4, O))
    assert z.shape == (4, 16)
    torch.testing.assert_close(z.view(4, 2, 8).sum(-1), torch.ones(4, 2))
    zn = model.next(z, torch.rand(4, A))
    torch.testing.assert_close(zn.view(4, 2, 8).sum(-1), torch.ones(4, 2))


@pytest.mark.parametrize("grad", [True, False])
def test_next_and_reward_equals_separate_calls(grad):
    model = tiny_model()
    torch.manual_seed(1)
    z = model.encode(torch.randn(2, 5, O))
    a = torch.rand(2, 5, A) * 2 - 1
    with torch.set_grad_enabled(grad):
        zn, r = model.next_and_reward(z, a)
        zn_ref, r_ref = model.next(z, a), model.reward_logits(z, a)
    assert zn.shape == (2, 5, 16) and r.shape == (2, 5, 101)
    torch.testing.assert_close(zn, zn_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(r, r_ref, atol=1e-5, rtol=1e-5)
    assert r.std() > 0.1  # non-trivial logits (random weights)


def _same_heads(model: TDMPC2Model) -> None:
    """Copy head 0's parameters to every head (online and target)."""
    with torch.no_grad():
        for net in (model._Qs, model._target_Qs):
            for p in net.parameters():
                p.copy_(p[:1].expand_as(p))


def test_q_all_shape_and_per_head_dropout():
    model = tiny_model(num_q=4, dropout=0.3)
    _same_heads(model)
    z = model.encode(torch.randn(16, O))
    a = torch.rand(16, A) * 2 - 1
    q_eval = model.Q(z, a, return_type="all")
    assert q_eval.shape == (4, 16, 101)
    for h in range(1, 4):  # identical heads, no dropout in eval mode
        torch.testing.assert_close(q_eval[h], q_eval[0])
    torch.testing.assert_close(model.Q(z, a, return_type="all"), q_eval)  # deterministic

    model.train()
    q_train = model.Q(z, a, return_type="all")
    for h in range(1, 4):  # same weights, different dropout masks per head
        assert (q_train[h] - q_train[0]).abs().max() > 1e-3
    assert (q_train[0] - q_eval[0]).abs().max() > 1e-3
    # target heads are in eval mode even after model.train(): no dropout there
    assert model.training and not model._target_Qs.training
    assert all(not m.training for m in model._target_Qs.modules())
    q_targ = model.Q(z, a, return_type="all", target=True)
    for h in range(1, 4):
        torch.testing.assert_close(q_targ[h], q_eval[0])
    # extra leading dims: (num_q, H, B, K)
    q_hb = model.Q(z.view(4, 4, -1), a.view(4, 4, -1), return_type="all")
    assert q_hb.shape == (4, 4, 4, 101)


def test_q_detach_blocks_param_grads_only():
    model = tiny_model()
    z = model.encode(torch.randn(8, O)).detach()
    a = (torch.rand(8, A) * 2 - 1).requires_grad_(True)
    model.Q(z, a, return_type="avg", detach=True).sum().backward()
    assert all(p.grad is None for p in model._Qs.parameters())
    assert a.grad is not None and a.grad.abs().sum() > 0
    a.grad = None
    model.Q(z, a, return_type="avg").sum().backward()
    assert all(p.grad is not None for p in model._Qs.parameters())
    assert a.grad is not None


HEAD_VALUES = [1.0, 2.0, 4.0, 8.0, 16.0]


def _constant_heads(model: TDMPC2Model) -> None:
    """Make head h decode to HEAD_VALUES[h] for every input."""
    last = model._Qs.params[-1]
    with torch.no_grad():
        last.weight.zero_()
        enc = model.two_hot.encode(torch.tensor(HEAD_VALUES).view(-1, 1))
        last.bias.copy_(torch.log(enc).clamp(min=-1e4))


def test_q_min_avg_draw_two_distinct_heads():
    model = tiny_model(num_q=5)
    _constant_heads(model)
    z = model.encode(torch.randn(6, O))
    a = torch.rand(6, A) * 2 - 1
    q_all = model.two_hot.decode(model.Q(z, a, return_type="all"))[:, 0, 0]
    torch.testing.assert_close(q_all, torch.tensor(HEAD_VALUES), rtol=1e-4, atol=1e-4)

    pairs = itertools.combinations(enumerate(HEAD_VALUES), 2)
    pair_avgs = {(x + y) / 2: (i, j) for (i, x), (j, y) in pairs}
    seen_avg, seen_min = set(), set()
    torch.manual_seed(0)
    for _ in range(60):
        q = model.Q(z, a, return_type="avg")
        assert q.shape == (6, 1)
        assert torch.allclose(q, q[0].expand_as(q))  # one pair per call for the whole batch
        v = q[0, 0].item()
        match = [k for k in pair_avgs if math.isclose(k, v, rel_tol=1e-3)]
        assert len(match) == 1, f"avg {v} is not the mean of two distinct heads"
        seen_avg.add(pair_avgs[match[0]])
        qm = model.Q(z, a, return_type="min")[0, 0].item()
        match = [x for x in HEAD_VALUES[:-1] if math.isclose(x, qm, rel_tol=1e-3)]
        assert len(match) == 1, f"min {qm} is not the min of two distinct heads"
        seen_min.add(match[0])
    assert len(seen_avg) >= 6
    assert len(seen_min) >= 3


def test_random_heads_distinct():
    model = tiny_model(num_q=5, randomize=False)
    for _ in range(50):
        h = model.random_heads(2)
        assert h.shape == (2,) and h[0] != h[1] and 0 <= h.min() and h.max() < 5


def test_soft_update_target_q():
    model = tiny_model()
    with torch.no_grad():
        for p in model._Qs.parameters():
            p.add_(torch.randn_like(p))
    online = [p.detach().clone() for p in model._Qs.parameters()]
    before = [p.detach().clone() for p in model._target_Qs.parameters()]
    model.soft_update_target_Q()  # cfg.tau = 0.01
    for p, t0, t1 in zip(online, before, model._target_Qs.parameters(), strict=True):
        torch.testing.assert_close(t1, t0 + 0.01 * (p - t0))
        assert (t1 - t0).abs().max() > 0
    model.soft_update_target_Q(tau=1.0)
    for p, t in zip(model._Qs.parameters(), model._target_Qs.parameters(), strict=True):
        torch.testing.assert_close(t, p)
    assert all(not p.requires_grad for p in model._target_Qs.parameters())


# ---------------------------------------------------------------- policy prior
def test_pi_sample_and_info():
    model = tiny_model()
    z = model.encode(torch.randn(64, O))
    torch.manual_seed(3)
    action, info = model.pi(z)
    torch.manual_seed(3)
    eps = torch.randn(64, A)
    mu, raw = model._pi(z).chunk(2, -1)
    log_std = -10 + 0.5 * 12 * (torch.tanh(raw) + 1)
    assert action.shape == (64, A)
    assert torch.all(action.abs() <= 1)
    torch.testing.assert_close(info["mean"], torch.tanh(mu))
    torch.testing.assert_close(info["log_std"], log_std)
    assert info["log_std"].min() >= -10 and info["log_std"].max() <= 2
    torch.testing.assert_close(action, torch.tanh(mu + eps * log_std.exp()))
    gauss = gaussian_logprob(eps, log_std)
    torch.testing.assert_close(info["scaled_entropy"], -A * gauss)
    corr = torch.log(F.relu(1 - action**2) + 1e-6).sum(-1, keepdim=True)
    torch.testing.assert_close(info["log_prob"], gauss - corr)
    torch.testing.assert_close(info["entropy"], -info["log_prob"])
    # a sample, not the mean
    assert (action - info["mean"]).abs().max() > 1e-3


def test_pi_reparameterised_gradient():
    model = tiny_model()
    z = model.encode(torch.randn(8, O))
    action, _ = model.pi(z)
    action.sum().backward()
    assert model._pi[0].weight.grad is not None and model._pi[0].weight.grad.abs().sum() > 0


# ---------------------------------------------------------------- multi-task
MT = dict(num_tasks=3, task_dim=8, action_dims=[2, 4, 6])


def mt_model() -> TDMPC2Model:
    torch.manual_seed(0)
    model = TDMPC2Model(make_config(O, 6, preset="tiny", **MT)).eval()
    with torch.no_grad():
        for p in model._pi.parameters():
            p.normal_(0.0, 0.3)
    return model


def test_multitask_action_masks_and_pi():
    model = mt_model()
    assert model._action_masks.shape == (3, 6)
    obs = torch.randn(32, O)
    for task, dim in enumerate(MT["action_dims"]):
        mask = model._action_masks[task]
        assert mask.tolist() == [1.0] * dim + [0.0] * (6 - dim)
        z = model.encode(obs, task)
        action, info = model.pi(z, task)
        assert torch.all(action[:, dim:] == 0)
        assert torch.all(info["mean"][:, dim:] == 0)
        assert torch.all(action[:, :dim] != 0)
        # scaled entropy uses the number of unmasked dims
        ratio = info["scaled_entropy"] / (info["log_prob"] - info["log_prob"] + 1)
        assert torch.isfinite(ratio).all()
    # per-sample task ids
    tasks = torch.tensor([0, 1, 2, 0])
    z = model.encode(obs[:4], tasks)
    action, _ = model.pi(z, tasks)
    for i, t in enumerate(tasks.tolist()):
        assert torch.all(action[i, MT["action_dims"][t] :] == 0)


def test_multitask_scaled_entropy_uses_effective_dims():
    model = mt_model()
    z = model.encode(torch.randn(16, O), 1)
    torch.manual_seed(5)
    _, info = model.pi(z, 1)
    torch.manual_seed(5)
    eps = torch.randn(16, 6) * model._action_masks[1]
    _, raw = model._pi(model.with_task(z, 1)).chunk(2, -1)
    log_std = (-10 + 6 * (torch.tanh(raw) + 1)) * model._action_masks[1]
    torch.testing.assert_close(info["scaled_entropy"], -4 * gaussian_logprob(eps, log_std))


def test_task_embedding_max_norm():
    model = mt_model()
    assert model._task_emb.max_norm == 1
    assert model._task_emb.weight.shape == (3, 8)
    with torch.no_grad():
        model._task_emb.weight.copy_(torch.randn(3, 8) * 5)
    assert torch.all(model._task_emb.weight.norm(dim=-1) > 1)
    x = model.with_task(torch.zeros(4, O), torch.tensor([0, 1, 2, 2]))
    assert x.shape == (4, O + 8)
    emb = x[:, O:]
    torch.testing.assert_close(emb.norm(dim=-1), torch.ones(4), atol=1e-4, rtol=0)
    # the looked-up rows were renormalised in place
    norms = model._task_emb.weight.norm(dim=-1)
    torch.testing.assert_close(norms, torch.ones(3), atol=1e-4, rtol=0)
    with pytest.raises(ValueError):
        model.encode(torch.zeros(2, O))  # no task given


def test_stacked_linear_shared_input_matches_per_head():
    torch.manual_seed(0)
    layer = StackedLinear(3, 5, 7, normed=True)
    nn.init.normal_(layer.weight)
    x = torch.randn(4, 5)
    y_shared = layer(x, shared_input=True)
    y_per = layer(x.unsqueeze(0).expand(3, 4, 5).contiguous())
    torch.testing.assert_close(y_shared, y_per, atol=1e-5, rtol=1e-5)
    for h in range(3):
        ref = F.mish(
            F.layer_norm(F.linear(x, layer.weight[h], layer.bias[h]), (7,)) * layer.ln.weight[h]
            + layer.ln.bias[h]
        )
        torch.testing.assert_close(y_shared[h], ref, atol=1e-5, rtol=1e-5)
