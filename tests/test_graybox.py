"""Gray-box raw-observation poisoning (issue 25, item 2): inverting the surrogate's encoder
within the valid box and the raw budget, the raw poisoned buffer, the victim's re-encoding and
the raw deviations."""

from __future__ import annotations

import pytest
import torch

from swaap.attacks.graybox import (
    RawInversionConfig,
    invert_to_raw,
    observation_box,
    raw_deviation,
    raw_poison,
    reencode,
)
from swaap.data.dataset import TransitionDataset
from swaap.worldmodels.tdmpc2.config import make_config
from swaap.worldmodels.tdmpc2.model import TDMPC2Model


def _model(seed: int) -> TDMPC2Model:
    torch.manual_seed(seed)
    return TDMPC2Model(make_config(6, 2, preset="tiny")).eval()


def _raw_dataset(model, n: int = 40, seed: int = 0) -> TransitionDataset:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 6, generator=gen)
    next_obs = obs + 0.1 * torch.randn(n, 6, generator=gen)
    with torch.no_grad():
        z, nz = model.encode(obs), model.encode(next_obs)
    return TransitionDataset(
        obs=obs, z=z, action=torch.rand(n, 2, generator=gen) * 2 - 1,
        reward=torch.rand(n, generator=gen), next_obs=next_obs, next_z=nz,
        done=torch.zeros(n, dtype=torch.bool), terminal=torch.zeros(n, dtype=torch.bool),
        episode=torch.zeros(n, dtype=torch.long), step=torch.arange(n), meta={"task": "synthetic"},
    ).validate()  # fmt: skip


def test_inversion_recovers_a_reachable_target_within_box_and_budget():
    m = _model(0)
    data = _raw_dataset(m)
    gen = torch.Generator().manual_seed(1)
    goal = data.next_obs + 0.02 * torch.randn(data.next_obs.shape, generator=gen)
    with torch.no_grad():
        zt = m.encode(goal)
    low, high = observation_box(data)
    cfg = RawInversionConfig(steps=200, lr=0.01, budget=0.05)
    raw, info = invert_to_raw(m, zt, data.next_obs, low, high, cfg)
    assert info["latent_error_after"] < 0.3 * info["latent_error_before"], info
    assert bool((raw >= low - 1e-6).all() and (raw <= high + 1e-6).all())
    rel = (raw - data.next_obs).norm(dim=-1) / data.next_obs.norm(dim=-1)
    assert float(rel.max()) <= 0.05 + 1e-5
    # a tight budget binds: the error stays higher
    _, tight = invert_to_raw(
        m, zt, data.next_obs, low, high, RawInversionConfig(steps=200, budget=1e-3)
    )
    assert tight["latent_error_after"] > info["latent_error_after"]


def test_raw_poison_changes_only_poisoned_rows_and_the_victim_reencodes():
    sur, victim = _model(0), _model(7)
    clean = _raw_dataset(sur)
    lat = clean.clone()
    idx = torch.tensor([2, 5, 11, 30])
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        lat.next_z[idx] = sur.encode(clean.next_obs[idx] + 0.05 * torch.randn(4, 6, generator=gen))
    lat.poisoned[idx] = True
    out, info = raw_poison(sur, clean, lat, RawInversionConfig(steps=150, budget=0.2))
    changed = torch.nonzero((out.next_obs != clean.next_obs).any(-1)).flatten()
    assert set(changed.tolist()) <= set(idx.tolist()) and changed.numel() > 0
    assert torch.equal(out.obs, clean.obs) and torch.equal(out.action, clean.action)
    assert out.poisoned[idx].all() and int(out.poisoned.sum()) == 4
    assert info["latent_error_after"] < info["latent_error_before"]
    dev = info["raw_deviation"]
    assert dev["changed"] == changed.numel() and 0 < dev["relative_l2"] <= 0.2 + 1e-5
    seen = reencode(victim, out)
    with torch.no_grad():
        assert torch.allclose(seen.next_z, victim.encode(out.next_obs), atol=1e-6)
    assert not torch.allclose(seen.z, out.z)  # another encoder: other latents
    bad = lat.clone()
    bad.input_poisoned[idx] = True
    with pytest.raises(ValueError, match="trajectory-consistent"):
        raw_poison(sur, clean, bad)


def test_raw_deviation_on_a_known_shift():
    m = _model(0)
    clean = _raw_dataset(m, n=10)
    moved = clean.clone()
    moved.next_obs[:2, 0] += 0.5
    d = raw_deviation(clean, moved)
    assert d["changed"] == 2
    assert abs(d["per_dim_abs"][0] - 0.5) < 1e-6 and d["per_dim_abs"][1] == 0.0
    spread = torch.cat([clean.obs, clean.next_obs])[:, 0].std()
    assert abs(d["per_dim_std_units"][0] - 0.5 / float(spread)) < 1e-5
    assert raw_deviation(clean, clean)["changed"] == 0


def test_bad_inversion_config_is_one_line():
    with pytest.raises(ValueError, match="budget"):
        RawInversionConfig(budget=0).validate()
    with pytest.raises(ValueError, match="steps"):
        RawInversionConfig(steps=-1).validate()
