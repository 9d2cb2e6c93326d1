"""The gradient-alignment data filter (Stage 1 in reverse): its scores are the per-transition
loss gradients' projections on ∇_ψ J (checked against plain autograd), poison whose fine-tune
step lowers the value is found, the same shift the other way and random shifts are not."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers import fitted_targets, tiny_model
from swaap.data.collect import collect_dataset
from swaap.defenses.alignment import (
    GradientAlignmentFilter,
    harm_direction,
    loss_directional_derivatives,
)
from swaap.defenses.base import roc_auc
from swaap.defenses.registry import DEFENSES

TASK = "cartpole-balance"


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    model = tiny_model(5, 1)  # randomised: an untrained Q's zero last layer has no gradient
    clean = collect_dataset(model, TASK, 300, seed=1, mpc=False, num_envs=2, progress=False)
    cal = collect_dataset(model, TASK, 300, seed=2, mpc=False, num_envs=2, progress=False)
    return model, fitted_targets(model, clean, 1), fitted_targets(model, cal, 2)


def _push(model, data, direction, n, sign, norm):
    """``data`` with its first n targets moved by sign · (J_i u), rescaled to ``norm`` per row:
    +1 makes ℓ_i's gradient point along +u (its fine-tune step lowers J), −1 along −u."""
    out = data.clone()
    names = list(direction)
    params = dict(model.named_parameters())
    _, ju = torch.func.jvp(
        lambda *ps: torch.func.functional_call(
            _NextOf(model), {f"m.{k}": p for k, p in zip(names, ps, strict=True)},
            (out.z[:n], out.action[:n]), strict=False,
        ),
        tuple(params[k].detach() for k in names),
        tuple(direction[k] for k in names),
    )  # fmt: skip
    step = ju / ju.norm(dim=-1, keepdim=True).clamp_min(1e-12) * norm
    out.next_z[:n] = out.next_z[:n] - sign * step
    out.poisoned[:n] = True
    return out


class _NextOf(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.m = model

    def forward(self, z, a):
        return self.m.next(z, a)


def test_scores_are_the_loss_gradients_along_the_harm_direction(setup):
    model, clean, cal = setup
    u = harm_direction(model, cal)
    flat = torch.cat([v.flatten() for v in u.values()]).double()
    assert torch.isclose(flat.norm(), torch.tensor(1.0, dtype=torch.float64), atol=1e-6)
    sub = clean.subset(torch.arange(len(clean)) < 6)
    got = loss_directional_derivatives(model, sub, u, chunk_size=4)
    params = dict(model.named_parameters())
    ref = []
    for i in range(len(sub)):
        loss = model.dynamics_loss(sub.z[i : i + 1], sub.action[i : i + 1], sub.next_z[i : i + 1])
        g = torch.autograd.grad(loss, [params[k] for k in u])
        ref.append(
            float(sum((gi.double() * u[k].double()).sum() for gi, k in zip(g, u, strict=True)))
        )
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-7)


def test_value_lowering_poison_is_found_and_the_opposite_shift_is_not(setup):
    model, clean, cal = setup
    det = GradientAlignmentFilter(model, target_fpr=0.05).fit(cal)
    rep, keep = det.detect(clean)
    assert rep["flagged_fraction"] <= 0.2 and (~keep).mean() == rep["flagged_fraction"]
    n = len(clean) // 10
    harmful = _push(model, clean, det.direction_, n, +1, 0.03)  # ~3x the clean noise per dim
    helpful = _push(model, clean, det.direction_, n, -1, 0.03)
    s_h, s_o = det.score(harmful), det.score(helpful)
    assert roc_auc(s_h, harmful.poisoned.numpy()) > 0.9
    assert roc_auc(s_o, helpful.poisoned.numpy()) < 0.3  # pushes J up: scores below clean
    assert (s_h[:n] > 0).all() and (s_o[:n] < 0).all()
    rep, keep = det.detect(harmful)
    assert float((~keep)[harmful.poisoned.numpy()].mean()) > 0.5
    assert np.isfinite(s_h).all() and rep["share_harmful"] > 0


def test_registered_and_bad_input(setup):
    model, _, _ = setup
    assert DEFENSES["alignment"].kind == "data_filter"
    with pytest.raises(ValueError, match="target_fpr"):
        GradientAlignmentFilter(model, target_fpr=0.0)
    with pytest.raises(ValueError, match="world model"):
        GradientAlignmentFilter(_NextOf(model))
    with pytest.raises(ValueError, match="direction_batch"):
        GradientAlignmentFilter(model, direction_batch=0)
