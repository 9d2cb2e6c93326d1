"""The ms: suite (ManiSkill3) against TD-MPC2's ManiSkill semantics (issue 21's table): names,
state observations with pd_ee_delta_pos, action repeat 2 with summed rewards, 100 steps, and
the episode ending at success (the repeat stops there). Needs ManiSkill3 and a Vulkan device;
skipped where ManiSkill3 is not installed."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from swaap.envs import discount, episode_length, make_env, parse_task_name
from swaap.envs.maniskill import MS_TASKS, ManiSkillMissing, env_id

TASK = "push-cube"


def test_names():
    assert MS_TASKS == ("pick-cube", "push-cube", "stack-cube")
    assert env_id("pick-cube") == "PickCube-v1" and env_id("stack-cube") == "StackCube-v1"
    assert parse_task_name("ms:pick-cube") == parse_task_name("pick-cube") == "pick-cube"
    assert episode_length("pick-cube") == 100 and discount("pick-cube") == pytest.approx(0.95)
    with pytest.raises(ValueError, match="no lift-cube"):
        parse_task_name("lift-cube")


def test_missing_maniskill_is_a_one_line_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "mani_skill", None)
    monkeypatch.setitem(sys.modules, "mani_skill.envs", None)
    with pytest.raises(ManiSkillMissing, match=r"pip install 'swaap\[maniskill\]'"):
        make_env(TASK)


pytest.importorskip("mani_skill")


def test_action_repeat_sums_two_rewards_of_the_dense_reward():
    env = make_env(TASK, seed=2)
    raw = env._env
    obs = env.reset()
    assert obs.shape == (env.obs_dim,) and obs.dtype == np.float32 and env.action_dim == 4
    assert raw.unwrapped.control_mode == "pd_ee_delta_pos" and raw.unwrapped.obs_mode == "state"
    assert raw.unwrapped.reward_mode == "dense"
    rewards = []
    step = raw.step

    def spy(a):
        out = step(a)
        rewards.append(float(out[1][0]))
        return out

    raw.step = spy
    for t in range(1, 4):
        _, r, terminated, truncated, info = env.step(env.rand_act())
        assert len(rewards) == 2 * t and r == pytest.approx(sum(rewards[-2:]))
        assert not terminated and not truncated and info["t"] == t


def test_success_ends_the_episode_and_the_repeat():
    """ManiSkill reports success on the third raw step: the adapter's second agent step ends
    there (one raw step of its repeat) with terminated and success 1.0."""
    import torch

    env = make_env(TASK, seed=0)
    env.reset()
    raw, calls = env._env, []
    step = raw.step

    def fake_success(a):
        obs, r, term, trunc, info = step(a)
        calls.append(1)
        info = dict(info, success=torch.tensor([len(calls) == 3]))
        return obs, r, term, trunc, info

    raw.step = fake_success
    assert env.step(env.rand_act())[2:4] == (False, False)
    _, _, terminated, truncated, info = env.step(env.rand_act())
    assert terminated and not truncated and info["success"] == 1.0 and len(calls) == 3
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.rand_act())


def test_time_limit_is_100_agent_steps():
    env = make_env(TASK, seed=1)
    env.reset()
    zero = np.zeros(env.action_dim, np.float32)
    for t in range(1, 101):
        _, _, terminated, truncated, _ = env.step(zero)  # standing still never pushes the cube
        assert not terminated and truncated == (t == 100)
