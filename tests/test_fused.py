"""The fused CPU inference kernels (``swaap --fused``) compute the eager function: LayerNorm +
affine + Mish / SimNorm per row, the stacked Q heads, and so the world model's outputs and a
plan step. Results match eager up to float rounding, not bitwise. With the kernels off (the
default) nothing changes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from helpers import tiny_model
from swaap.worldmodels.tdmpc2 import fused
from swaap.worldmodels.tdmpc2.layers import mish
from swaap.worldmodels.tdmpc2.planner import MPPIPlanner


@pytest.fixture
def kernels_on():
    fused.set_fused(True)  # builds on first use (about 30 s), then loads from the cache
    yield
    fused.set_fused(False)


def test_ln_mish_matches_eager_including_extremes(kernels_on):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(300, 384, generator=g) * 4
    x[0, :4] = torch.tensor([1e4, -1e4, 60.0, -60.0])  # huge and tiny activations after LN
    w, b = torch.randn(384, generator=g), torch.randn(384, generator=g) * 3
    ref = mish(F.layer_norm(x, (384,), w, b))
    out = fused.ln_mish_(x.clone(), w, b, 1e-5)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)


def test_ln_simnorm_matches_eager(kernels_on):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(257, 64, generator=g) * 10
    w, b = torch.randn(64, generator=g), torch.randn(64, generator=g)
    y = F.layer_norm(x, (64,), w, b).view(257, 8, 8)
    ref = F.softmax(y, -1).view(257, 64)
    out = fused.ln_simnorm_(x.clone(), w, b, 1e-5, 8)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out.view(257, 8, 8).sum(-1), torch.ones(257, 8))


def test_per_head_parameters(kernels_on):
    g = torch.Generator().manual_seed(2)
    y = torch.randn(3, 50, 32, generator=g)
    w, b = torch.randn(3, 32, generator=g), torch.randn(3, 32, generator=g)
    ref = mish(F.layer_norm(y, (32,)) * w.unsqueeze(1) + b.unsqueeze(1))
    out = fused.ln_mish_(y.clone(), w, b, 1e-5, rows_per_head=50)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)


def _outputs(model, obs, a):
    torch.manual_seed(0)
    with torch.no_grad():
        z = model.encode(obs)
        nz, r = model.next_and_reward(z, a)
        pi, _ = model.pi(z)
        q = model.Q(z, a, return_type="all")
    return z, nz, r, pi, q


def test_model_outputs_plan_and_double_backward_match_eager(kernels_on):
    model = tiny_model(5, 2, seed=3).eval()
    g = torch.Generator().manual_seed(4)
    obs, a = torch.randn(64, 5, generator=g), torch.rand(64, 2, generator=g) * 2 - 1
    fused.set_fused(False)
    ref = _outputs(model, obs, a)
    planner = MPPIPlanner(model)
    torch.manual_seed(5)
    plan_ref = planner.plan(obs[:3], t0=True, eval_mode=True)
    fused.set_fused(True)
    got = _outputs(model, obs, a)
    for r, o in zip(ref, got, strict=True):
        torch.testing.assert_close(o, r, rtol=1e-4, atol=1e-5)
    planner.reset()
    torch.manual_seed(5)
    plan = planner.plan(obs[:3], t0=True, eval_mode=True)
    assert (plan - plan_ref).abs().max() < 1e-3  # elites and weights agree

    # with autograd on (outside first_order) the gradients are eager's up to rounding, and a
    # double backward (Stage 2 differentiates the fine-tune's gradient) still works
    grads = []
    for on in (False, True):
        fused.set_fused(on)
        model.zero_grad()
        loss = model.next(model.encode(obs), a).square().sum()
        (g1,) = torch.autograd.grad(loss, model._dynamics[0].weight, create_graph=True)
        g1.square().sum().backward()
        grads.append((g1.detach(), model._dynamics[0].bias.grad.clone()))
    for got, want in zip(grads[1], grads[0], strict=True):
        torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-3 * float(want.abs().max()))


def test_off_by_default():
    assert not fused.fused_enabled()
    assert not fused.applies(torch.zeros(2, 2))


def test_training_ln_mish_forward_and_backward_match_eager(kernels_on):
    g = torch.Generator().manual_seed(6)
    y = (torch.randn(2, 100, 48, generator=g) * 3).requires_grad_()
    w = torch.randn(2, 48, generator=g).requires_grad_()
    b = torch.randn(2, 48, generator=g).requires_grad_()
    go = torch.randn(2, 100, 48, generator=g)
    ref = mish(F.layer_norm(y, (48,)) * w.unsqueeze(1) + b.unsqueeze(1))
    ref_grads = torch.autograd.grad(ref, (y, w, b), go)
    assert not fused.applies_train(y)  # outside first_order(): eager
    with fused.first_order():
        assert fused.applies_train(y)
        out = fused.ln_mish(y, w, b, 1e-5, rows_per_head=100)
    grads = torch.autograd.grad(out, (y, w, b), go)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    for got, want in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def test_agent_update_with_kernels_matches_eager(kernels_on):
    """One TD-MPC2 update from the same state and batch: the losses and the updated parameters
    agree with eager's (up to rounding), so the fused training path is the same update."""
    from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent
    from swaap.worldmodels.tdmpc2.config import make_config

    cfg = make_config(5, 2, model_size="tiny", preset="tiny")
    g = torch.Generator().manual_seed(7)
    H, B = cfg.horizon, 32
    batch = (
        torch.randn(H + 1, B, 5, generator=g),
        torch.rand(H, B, 2, generator=g) * 2 - 1,
        torch.rand(H, B, 1, generator=g),
    )
    results = []
    for on in (False, True):
        fused.set_fused(on)
        torch.manual_seed(8)
        agent = TDMPC2Agent(cfg)
        torch.manual_seed(9)  # the same dropout masks and Q heads
        info = agent.update(*batch)
        results.append((info, [p.detach().clone() for p in agent.model.parameters()]))
    (i0, p0), (i1, p1) = results
    for k in ("consistency_loss", "reward_loss", "value_loss", "pi_loss"):
        assert abs(i0[k] - i1[k]) <= 1e-4 * max(1.0, abs(i0[k])), k
    for a, b in zip(p0, p1, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)


def test_cli_fused_flag_reports_a_failed_build_in_one_line(monkeypatch, capsys):
    from swaap.cli import main

    def broken(verbose=False):
        raise fused.FusedKernelError("the fused kernels could not be built here (no g++)")

    monkeypatch.setattr(fused, "build", broken)
    rc = main(["--fused", "zoo"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: the fused kernels could not")
    assert not fused.fused_enabled()


def test_evaluate_refuses_zero_workers():
    from swaap.cli import main

    with pytest.raises(SystemExit, match="--workers must be >= 1"):
        main(["evaluate", "walker-walk-1", "--workers", "0"])


def test_fast_path_off_is_bitwise_eager():
    """Turning the kernels on and off again leaves nothing behind: an MPC rollout with them off
    equals, bitwise, the same rollout before they were ever turned on (same process)."""
    from swaap.data.collect import rollout
    from swaap.envs import make_env

    env = make_env("walker-walk")
    model = tiny_model(env.obs_dim, env.action_dim, seed=11)
    kw = dict(num_envs=2, mpc=True, eval_mode=True, record=True, max_steps=8)
    before = rollout(model, "walker-walk", 2, seed=3, **kw)
    fused.set_fused(True)
    try:
        rollout(model, "walker-walk", 2, seed=3, **kw)
    finally:
        fused.set_fused(False)
    after = rollout(model, "walker-walk", 2, seed=3, **kw)
    assert after["returns"] == before["returns"]
    np.testing.assert_array_equal(after["transitions"]["action"], before["transitions"]["action"])


def test_bf16_planning_keeps_eager_layers(kernels_on):
    """Under CPU autocast (plan_bf16) the GEMMs return bf16, so the fp32 kernels stay out."""
    model = tiny_model(5, 2, seed=12).eval()
    model.cfg.plan_bf16 = True
    planner = MPPIPlanner(model)
    a = planner.plan(torch.randn(2, 5), t0=True, eval_mode=True)
    assert a.shape == (2, 2) and torch.isfinite(a).all()


def test_mish_under_torch_func_transforms_with_grad_off(kernels_on):
    """torch.func.vjp's pullback (as Stage 2's stochastic matcher calls it, grad disabled) and
    vmap hand the Mish backward wrapped tensors with no storage: the kernels must step aside."""
    g = torch.Generator().manual_seed(0)
    x, u = torch.randn(5, 7, generator=g), torch.randn(5, 7, generator=g)
    _, pull = torch.func.vjp(mish, x)
    with torch.no_grad():
        (got,) = pull(u)
    xr = x.clone().requires_grad_()
    (ref,) = torch.autograd.grad(F.mish(xr), xr, u)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    per_row = torch.func.vmap(lambda r: torch.func.grad(lambda t: mish(t).sum())(r))(x)
    torch.testing.assert_close(per_row, torch.autograd.grad(F.mish(xr).sum(), xr)[0])


def test_model_forward_under_vmap_without_grad(kernels_on):
    """A no-grad vmap over the world model (per-sample evaluation) keeps to eager layers."""
    model = tiny_model(6, 2).eval()
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(3, 4, 6, generator=g)
    with torch.no_grad():
        got = torch.func.vmap(model.encode)(obs)
        ref = torch.stack([model.encode(o) for o in obs])
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
