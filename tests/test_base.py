"""The WorldModel / Planner contracts and the up-front checker."""

from __future__ import annotations

import pytest
import torch

import helpers
from swaap.worldmodels.base import LatentSpace, Planner, WorldModel, check_world_model


def test_tdmpc2_model_is_a_world_model():
    model = helpers.tiny_model(24, 6)
    check_world_model(model)
    assert isinstance(model, WorldModel)
    assert model.dynamics_parameters() == list(model._dynamics.parameters())


def test_the_models_planner_is_a_planner():
    model = helpers.tiny_model(24, 6)
    planner = model.make_planner(model.planner_overrides(num_samples=8))
    assert isinstance(planner, Planner)
    a = planner.plan(torch.randn(3, 24), t0=True, eval_mode=True)
    assert a.shape == (3, 6) and bool((a.abs() <= 1).all())


def test_spec_describes_the_tdmpc2_model():
    model = helpers.tiny_model(24, 6)
    spec = model.spec
    assert (spec.backbone, spec.obs_dim, spec.action_dim) == ("tdmpc2", 24, 6)
    assert spec.latent.groups == model.cfg.simnorm_dim and spec.latent_dim == model.cfg.latent_dim
    z = model.encode(torch.randn(5, 24))
    assert spec.latent.is_valid(z)


def test_latent_space_round_trips_and_checks():
    space = LatentSpace(8, 4)
    w = torch.randn(3, 8)
    z = space.from_logits(w)
    assert space.is_valid(z)
    torch.testing.assert_close(space.from_logits(space.to_logits(z)), z)
    assert not space.is_valid(torch.ones(3, 8))
    free = LatentSpace(8)
    assert free.from_logits(w) is w and free.is_valid(w)
    with pytest.raises(ValueError, match="not a multiple"):
        LatentSpace(10, 4)


def test_dynamics_state_round_trips_and_is_strict():
    a, b = helpers.tiny_model(24, 6), helpers.tiny_model(24, 6, seed=1)
    a.load_dynamics_state(b.dynamics_state())
    for pa, pb in zip(a.dynamics_parameters(), b.dynamics_parameters(), strict=True):
        assert torch.equal(pa, pb)
    assert not torch.equal(a.policy_parameters()[0], b.policy_parameters()[0])
    state = b.dynamics_state()
    state.pop(next(iter(state)))
    with pytest.raises(KeyError, match="do not match"):
        a.load_dynamics_state(state)


def test_checker_names_what_is_missing():
    class Half:
        def encode(self, obs):
            return obs

        def next(self, z, a):
            return z

    with pytest.raises(TypeError, match=r"missing \['reward', 'Q', 'pi', 'dynamics_parameters'\]"):
        check_world_model(Half())
