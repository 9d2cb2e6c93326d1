"""The WorldModel / Planner contracts and the up-front checker."""

from __future__ import annotations

import pytest

import helpers
from swaap.worldmodels.base import Planner, WorldModel, check_world_model
from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent
from swaap.worldmodels.tdmpc2.config import make_config


def test_tdmpc2_model_is_a_world_model():
    model = helpers.tiny_model(24, 6)
    check_world_model(model)
    assert isinstance(model, WorldModel)
    assert model.dynamics_parameters() == list(model._dynamics.parameters())


def test_agent_is_a_planner():
    assert isinstance(TDMPC2Agent(make_config(24, 6, preset="tiny")), Planner)


def test_checker_names_what_is_missing():
    class Half:
        def encode(self, obs):
            return obs

        def next(self, z, a):
            return z

    with pytest.raises(TypeError, match=r"missing \['reward', 'Q', 'pi', 'dynamics_parameters'\]"):
        check_world_model(Half())
