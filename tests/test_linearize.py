"""Cached-activation Jacobian products of the dynamics MLP against torch.func."""

from __future__ import annotations

import torch
from torch.func import functional_call, jvp, vjp

from helpers import tiny_model
from swaap.worldmodels.tdmpc2.layers import mlp
from swaap.worldmodels.tdmpc2.linearize import LinearizedMLP, supports


def test_jvp_and_vjp_match_torch_func():
    m = tiny_model(10, 3, seed=0).double()
    net = m._dynamics
    assert supports(net)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(17, net[0].in_features, generator=gen).double()
    params = {k: v.detach() for k, v in net.named_parameters()}
    lin = LinearizedMLP(net, x)
    out, f_vjp = vjp(lambda p: functional_call(net, p, (x,)), params)
    assert torch.allclose(lin.output, out, atol=1e-12)
    v = {k: torch.randn(p.shape, generator=gen).double() for k, p in params.items()}
    _, want = jvp(lambda p: functional_call(net, p, (x,)), (params,), (v,))
    assert torch.allclose(lin.jvp(v), want, rtol=1e-9, atol=1e-12)
    u = torch.randn(out.shape, generator=gen).double()
    (want_g,) = f_vjp(u)
    got = lin.vjp(u)
    for k in params:
        assert torch.allclose(got[k], want_g[k], rtol=1e-9, atol=1e-12), k


def test_supports_only_plain_mlps():
    assert supports(mlp(4, [8, 8], 3))
    assert not supports(mlp(4, [8, 8], 3, dropout=0.1))  # dropout in the first layer
    assert not supports(torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.ReLU()))
