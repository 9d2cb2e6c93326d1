"""The myo: suite against TD-MPC2's MyoSuite semantics (issue 21's table, one test per row):
names and ids, no action repeat, 100 steps with the env's own ends ignored, success from
``info["solved"]``, the discount; and the seeding TD-MPC2 lacks."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from swaap.envs import discount, episode_length, make_env, parse_task_name
from swaap.envs.myosuite import MYO_TASKS, MyoSuiteMissing, env_id

TASK = "myo-reach"


def test_names_map_to_fixed_and_random_ids():
    assert len(MYO_TASKS) == 10
    assert env_id("myo-reach") == "myoHandReachFixed-v0"
    assert env_id("myo-reach-hard") == "myoHandReachRandom-v0"
    assert env_id("myo-obj-hold") == "myoHandObjHoldFixed-v0"
    assert env_id("myo-key-turn-hard") == "myoHandKeyTurnRandom-v0"
    assert env_id("myo-pen-twirl") == "myoHandPenTwirlFixed-v0"
    assert env_id("myo-pose-hard") == "myoHandPoseRandom-v0"
    assert parse_task_name("myo:reach") == parse_task_name("myo-reach") == "myo-reach"
    assert episode_length("myo-pose") == 100
    assert discount("myo-pose") == pytest.approx(0.95)
    for bad in ("reach", "myo-run", "myo:reach-harder"):
        with pytest.raises(ValueError, match="Unknown task"):
            parse_task_name(bad)


def test_missing_myosuite_is_a_one_line_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "myosuite", None)
    with pytest.raises(MyoSuiteMissing, match=r"pip install 'swaap\[myosuite\]'"):
        make_env(TASK)


pytest.importorskip("myosuite")


def _raw(seed: int):
    import gymnasium as gym

    env = gym.make(env_id(TASK)).unwrapped
    obs, _ = env.reset(seed=seed)
    return env, obs


def test_one_env_step_per_agent_step_and_success_is_solved():
    env = make_env(TASK, seed=4)
    raw, ref = _raw(4)
    np.testing.assert_array_equal(env.reset(), np.asarray(ref, dtype=np.float32))
    assert env.action_repeat == 1
    low, high = raw.action_space.low, raw.action_space.high
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, env.action_dim).astype(np.float32)
        o_ref, r_ref, _, _, info_ref = raw.step((low + (high - low) / 2 * (a + 1)).astype(a.dtype))
        o, r, terminated, truncated, info = env.step(a)
        np.testing.assert_allclose(o, np.asarray(o_ref, dtype=np.float32), rtol=0, atol=1e-6)
        assert r == pytest.approx(float(r_ref))
        assert info["success"] == float(bool(info_ref["solved"]))
        assert not terminated and not truncated


def test_episode_is_100_steps_whatever_the_env_says():
    """All-ones actions fling the hand away: the bare env terminates from step 10 on, the
    adapter keeps going to its 100-step limit, as TD-MPC2's wrapper (done always False)."""
    env = make_env(TASK, seed=0)
    raw, _ = _raw(0)
    assert env.episode_length == 100
    env.reset()
    raw_ends = 0
    ones = np.ones(env.action_dim, np.float32)
    for t in range(1, 101):
        _, _, terminated, truncated, info = env.step(ones)
        assert not terminated and truncated == (t == 100) and info["t"] == t
        _, _, raw_term, raw_trunc, _ = raw.step(ones)
        raw_ends += bool(raw_term or raw_trunc)
    assert raw_ends > 50
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.rand_act())


def test_seeded_episodes_repeat():
    a, b = make_env(TASK, seed=7), make_env(TASK, seed=7)
    np.testing.assert_array_equal(a.reset(), b.reset())
    act = a.rand_act()
    np.testing.assert_array_equal(b.rand_act(), act)
    np.testing.assert_array_equal(a.step(act)[0], b.step(act)[0])
