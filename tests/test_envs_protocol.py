"""The Env contract over every registered suite (SB3-style: one check, every implementation)."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from swaap.envs import SUITES, Env, check_env, discount, episode_length, make_env

#: one task per registered suite: a new suite adds its own, and the contract runs over it
EXAMPLE_TASKS = {
    "dmc": "dmc:cartpole-balance",
    "mw": "mw-drawer-close",
    "myo": "myo-reach",
    "ms": "ms:push-cube",
    "gym": "gym:Pendulum-v1",
    "pusht": "pusht:pusht-16",
}
NEEDS = {
    "gym": "gymnasium",
    "mw": "metaworld",
    "myo": "myosuite",
    "ms": "mani_skill",
    "pusht": "gym_pusht",
}


def test_every_suite_has_an_example_task():
    assert set(SUITES) == set(EXAMPLE_TASKS)


@pytest.mark.parametrize("prefix", list(EXAMPLE_TASKS))
def test_contract_holds(prefix):
    if prefix in NEEDS:
        pytest.importorskip(NEEDS[prefix])
    task = EXAMPLE_TASKS[prefix]
    env = make_env(task, seed=0)
    try:
        assert isinstance(env, Env)
        assert env.episode_length == episode_length(task)
        assert env.discount == discount(task)
        check_env(env)  # a whole episode: it ends by truncation at episode_length
        assert env.t == env.episode_length
        with pytest.raises(RuntimeError, match="reset"):
            env.step(env.rand_act())
        env.reset()
        with pytest.raises(ValueError, match="shape"):
            env.step(np.zeros(env.action_dim + 1))
        # reset(seed) re-seeds as a fresh env would be
        a = make_env(task, seed=5).reset()
        np.testing.assert_array_equal(env.reset(seed=5), a)
        state = _roundtrip(env.get_state())
        first = [env.reset() for _ in range(2)], env.rand_act()
        other = make_env(task, seed=9)
        other.set_state(state)
        np.testing.assert_array_equal(np.stack(first[0]), np.stack([other.reset() for _ in "ab"]))
        np.testing.assert_array_equal(first[1], other.rand_act())
        other.close()
    finally:
        env.close()


def _roundtrip(state):
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def test_dmc_discount_and_names():
    assert discount("walker-walk") == pytest.approx(0.99)
    assert make_env("walker-walk").discount == pytest.approx(0.99)
