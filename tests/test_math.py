"""TD-MPC2 maths (facts §2, §3): symlog, two-hot, policy prior, RunningScale, discount."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from swaap.worldmodels.tdmpc2 import math as tdmath
from swaap.worldmodels.tdmpc2.config import TDMPC2Config, make_config
from swaap.worldmodels.tdmpc2.math import (
    RunningScale,
    TwoHot,
    discount_heuristic,
    gaussian_logprob,
    policy_log_std,
    squash,
    symexp,
    symlog,
)

MAX_VALUE = math.exp(10) - 1  # ±(e^10 - 1), the representable range


# ---------------------------------------------------------------- symlog / symexp
def test_symlog_values_and_symexp_inverse():
    x = torch.tensor([-1000.0, -5.0, -1.0, 0.0, 0.5, 1.0, 7.0, 1000.0], dtype=torch.float64)
    expected = torch.sign(x) * torch.log(1 + x.abs())
    torch.testing.assert_close(symlog(x), expected)
    assert symlog(torch.tensor(math.e - 1)).item() == pytest.approx(1.0)
    assert symlog(torch.tensor(-(math.e - 1))).item() == pytest.approx(-1.0)
    torch.testing.assert_close(symexp(symlog(x)), x)
    s = torch.linspace(-10, 10, 201, dtype=torch.float64)
    torch.testing.assert_close(symlog(symexp(s)), s)


# ---------------------------------------------------------------- two-hot
def test_bins_and_bin_size():
    th = TwoHot(101, -10.0, 10.0)
    assert th.bin_size == pytest.approx(0.2)
    bins = th.bins(torch.device("cpu"))
    assert bins.shape == (101,)
    assert bins[0].item() == -10.0 and bins[-1].item() == 10.0
    torch.testing.assert_close(bins[1:] - bins[:-1], torch.full((100,), 0.2), atol=1e-5, rtol=0)


@pytest.mark.parametrize("y", [-1000.0, -3.3, -0.7, 0.0, 0.123, 1.0, 42.0, 999.0])
def test_two_hot_encode_weights(y):
    th = TwoHot()
    yt = torch.tensor([[y]], dtype=torch.float64)
    enc = th.encode(yt)[0]
    assert enc.shape == (101,)
    assert enc.sum().item() == pytest.approx(1.0, abs=1e-12)
    s = math.copysign(math.log1p(abs(y)), y)
    u = (s + 10) / 0.2
    i = math.floor(u)
    frac = u - i
    assert enc[i].item() == pytest.approx(1 - frac, abs=1e-6)
    if frac > 1e-9:
        assert enc[i + 1].item() == pytest.approx(frac, abs=1e-6)
    others = torch.ones(101, dtype=torch.bool)
    others[i] = False
    others[(i + 1) % 101] = False
    assert torch.all(enc[others] == 0)
    # the weighted bin centre is exactly symlog(y)
    centre = (enc * th.bins(torch.device("cpu"), torch.float64)).sum().item()
    assert centre == pytest.approx(s, abs=1e-9)


def test_two_hot_encode_batch_shape_and_nonnegative():
    th = TwoHot()
    y = torch.linspace(-50, 50, 37).view(37, 1)
    enc = th.encode(y)
    assert enc.shape == (37, 101)
    assert torch.all(enc >= 0)
    torch.testing.assert_close(enc.sum(-1), torch.ones(37))
    # exactly two non-zero entries unless the value is right on a bin centre
    assert torch.all((enc > 0).sum(-1) <= 2)


def test_two_hot_decode_roundtrip():
    th = TwoHot()
    y = torch.cat([torch.linspace(-1000, 1000, 2001), torch.tensor([-0.37, 0.01, 3.14159])])
    y = y.view(-1, 1)
    logits = torch.log(th.encode(y))  # log(0) = -inf -> softmax gives exactly the two-hot
    dec = th.decode(logits)
    assert dec.shape == y.shape
    torch.testing.assert_close(dec, y, rtol=1e-4, atol=1e-4)


def test_two_hot_clamps_beyond_range():
    th = TwoHot()
    y = torch.tensor([[1e6], [MAX_VALUE * 3], [-1e6], [-MAX_VALUE * 2]])
    enc = th.encode(y)
    assert enc[0, -1].item() == pytest.approx(1.0) and enc[1, -1].item() == pytest.approx(1.0)
    assert enc[2, 0].item() == pytest.approx(1.0) and enc[3, 0].item() == pytest.approx(1.0)
    dec = th.decode(torch.log(enc))
    expected = torch.tensor([[MAX_VALUE], [MAX_VALUE], [-MAX_VALUE], [-MAX_VALUE]])
    torch.testing.assert_close(dec, expected, rtol=1e-4, atol=0)


def test_decode_uniform_logits_is_zero():
    th = TwoHot()
    assert th.decode(torch.zeros(4, 101)).abs().max().item() < 1e-5


def test_soft_ce_matches_definition():
    torch.manual_seed(0)
    th = TwoHot()
    logits = torch.randn(6, 5, 101)
    y = torch.randn(6, 5, 1) * 30
    ce = th.soft_ce(logits, y)
    assert ce.shape == (6, 5, 1)
    expected = -(th.encode(y) * F.log_softmax(logits, -1)).sum(-1, keepdim=True)
    torch.testing.assert_close(ce, expected)
    # explicit check for one sample with the two-hot built by hand
    s = math.copysign(math.log1p(abs(y[0, 0, 0].item())), y[0, 0, 0].item())
    u = (s + 10) / 0.2
    i = math.floor(u)
    frac = u - i
    lp = F.log_softmax(logits[0, 0], -1)
    manual = -((1 - frac) * lp[i] + frac * lp[i + 1])
    assert ce[0, 0, 0].item() == pytest.approx(manual.item(), rel=1e-5)


def test_soft_ce_minimised_near_two_hot_target():
    torch.manual_seed(0)
    th = TwoHot()
    y = torch.tensor([[12.5], [-0.3]])
    target = th.encode(y)
    logits = torch.zeros(2, 101, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=0.5)
    for _ in range(300):
        opt.zero_grad()
        th.soft_ce(logits, y).sum().backward()
        opt.step()
    probs = F.softmax(logits.detach(), -1)
    assert (probs - target).abs().max().item() < 0.02
    torch.testing.assert_close(th.decode(logits.detach()), y, rtol=0.05, atol=0.05)
    # the optimum's CE is (close to) the target entropy, lower than any random logits
    ce_opt = th.soft_ce(logits.detach(), y)
    ce_rand = th.soft_ce(torch.randn(2, 101), y)
    assert torch.all(ce_opt < ce_rand)


def test_config_two_hot_defaults():
    cfg = TDMPC2Config()
    assert (cfg.num_bins, cfg.vmin, cfg.vmax) == (101, -10.0, 10.0)


# ---------------------------------------------------------------- policy prior maths
def test_policy_log_std_range():
    x = torch.linspace(-50, 50, 1001)
    ls = policy_log_std(x, -10.0, 2.0)
    assert ls.min().item() >= -10.0 and ls.max().item() <= 2.0
    assert ls[0].item() == pytest.approx(-10.0, abs=1e-5)
    assert ls[-1].item() == pytest.approx(2.0, abs=1e-5)
    assert policy_log_std(torch.zeros(1), -10.0, 2.0).item() == pytest.approx(-4.0)
    assert torch.all(ls[1:] >= ls[:-1])  # monotone


def test_gaussian_logprob_matches_normal():
    torch.manual_seed(0)
    mu = torch.randn(7, 5)
    log_std = torch.rand(7, 5) * 4 - 3
    eps = torch.randn(7, 5)
    x = mu + eps * log_std.exp()
    ref = torch.distributions.Normal(mu, log_std.exp()).log_prob(x).sum(-1, keepdim=True)
    lp = gaussian_logprob(eps, log_std)
    assert lp.shape == (7, 1)
    torch.testing.assert_close(lp, ref, rtol=1e-5, atol=1e-4)


def test_squash_correction():
    torch.manual_seed(0)
    mean = torch.randn(9, 4)
    u = torch.randn(9, 4) * 2
    lp = torch.randn(9, 1)
    m2, a2, lp2 = squash(mean, u, lp)
    torch.testing.assert_close(m2, torch.tanh(mean))
    torch.testing.assert_close(a2, torch.tanh(u))
    corr = torch.log(1 - torch.tanh(u) ** 2 + 1e-6).sum(-1, keepdim=True)
    torch.testing.assert_close(lp2, lp - corr)
    # the log-density of tanh(u) agrees with TransformedDistribution (for moderate u)
    base = torch.distributions.Normal(torch.zeros(4), torch.ones(4))
    td = torch.distributions.TransformedDistribution(
        base, [torch.distributions.transforms.TanhTransform()]
    )
    u = torch.randn(9, 4) * 0.5
    lp0 = base.log_prob(u).sum(-1, keepdim=True)
    _, a, lp_sq = squash(torch.zeros_like(u), u, lp0)
    torch.testing.assert_close(lp_sq, td.log_prob(a).sum(-1, keepdim=True), rtol=1e-4, atol=1e-4)
    # saturated actions: relu keeps the correction finite
    _, _, lp_sat = squash(torch.zeros(1, 2), torch.full((1, 2), 50.0), torch.zeros(1, 1))
    assert torch.isfinite(lp_sat).all()
    assert lp_sat.item() == pytest.approx(-2 * math.log(1e-6), rel=1e-4)


# ---------------------------------------------------------------- RunningScale
def test_running_scale_starts_at_one_and_divides():
    s = RunningScale(tau=0.01)
    assert s.value.item() == 1.0
    x = torch.randn(10)
    torch.testing.assert_close(s(x), x)


def test_running_scale_update_matches_numpy_percentiles():
    rng = np.random.default_rng(0)
    s = RunningScale(tau=0.01)
    expected = 1.0
    for scale in [50.0, 0.1, 20.0, 200.0]:
        x = rng.normal(size=(37, 1)).astype(np.float32) * scale
        p5, p95 = np.percentile(x.ravel(), [5, 95], method="linear")
        v = max(p95 - p5, 1.0)
        expected = expected + 0.01 * (v - expected)
        s.update(torch.from_numpy(x))
        assert s.value.item() == pytest.approx(expected, rel=1e-5)
    # small spreads are floored at 1: S stays pulled towards 1
    s2 = RunningScale(tau=0.01)
    s2.update(torch.linspace(0, 0.5, 20))
    assert s2.value.item() == pytest.approx(1.0)
    # explicit linear interpolation at p*(N-1)/100 on a known array
    x = torch.arange(11, dtype=torch.float32) * 10  # 0..100, N=11
    s3 = RunningScale(tau=0.5)
    s3.update(x)  # P5 = 5, P95 = 95 -> v = 90 -> S = 1 + 0.5 * 89
    assert s3.value.item() == pytest.approx(45.5)
    y = torch.tensor([10.0, 20.0])
    torch.testing.assert_close(s3(y), y / 45.5)


def test_running_scale_state_roundtrip():
    s = RunningScale(tau=0.05)
    s.update(torch.randn(100) * 30)
    state = s.state_dict()
    s2 = RunningScale(tau=0.01)
    s2.load_state_dict(state)
    assert s2.value.item() == s.value.item() != 1.0
    assert s2.tau == 0.05
    s.update(torch.arange(50.0))
    s2.update(torch.arange(50.0))
    assert s2.value.item() == s.value.item()


# ---------------------------------------------------------------- discount heuristic
def test_discount_heuristic():
    assert discount_heuristic(500) == pytest.approx(0.99)
    assert discount_heuristic(100) == pytest.approx(0.95)
    assert discount_heuristic(10) == pytest.approx(0.95)  # clipped below
    assert discount_heuristic(100_000) == pytest.approx(0.995)  # clipped above
    assert discount_heuristic(1000) == pytest.approx(0.995)
    assert discount_heuristic(1000, gamma_max=0.99) == pytest.approx(0.99)
    assert make_config(4, 2, preset="tiny").discount == pytest.approx(0.99)
    assert make_config(4, 2, preset="tiny", episode_length=100).discount == pytest.approx(0.95)


def test_module_constant():
    assert tdmath.LOG_2PI == pytest.approx(math.log(2 * math.pi))
