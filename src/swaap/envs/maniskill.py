"""ManiSkill3 cube tasks with TD-MPC2's ManiSkill semantics: the ``ms:`` suite (``pick-cube``).

TD-MPC2 ran ManiSkill2 (``tdmpc2/envs/maniskill.py``; TD-MPC2 facts §5, issue 21's table).
ManiSkill2 does not run on current systems (it pins numpy < 1.24 and needs a Vulkan extension
software renderers lack), so this suite runs the same tasks in ManiSkill3 with the same wrapper:

* ``pick-cube`` → ``PickCube-v1``, ``stack-cube`` → ``StackCube-v1``, and ``push-cube`` →
  ``PushCube-v1`` (not in TD-MPC2's list; ManiSkill3's easiest cube task). ManiSkill3 has no
  LiftCube, so TD-MPC2's ``lift-cube`` is not offered;
* ``obs_mode="state"`` (a flat float32 vector), ``control_mode="pd_ee_delta_pos"`` (4-d end-effector
  deltas and the gripper, already in [-1, 1]), one environment on the CPU simulator;
* action repeat 2, the rewards summed; ManiSkill's ``dense`` reward (ManiSkill2's default, which
  TD-MPC2 used; ManiSkill3's own default is the normalised one);
* 100 agent steps per episode; the episode **terminates on success** (a repeat stops at the
  success step), so episodes have variable length; ``info["success"]`` is ManiSkill's;
* discount 0.95 (TD-MPC2's heuristic for 100 steps).

Seeding: episode k of an env seeded s is reset with a seed derived from (s, k), so every
episode is reproducible and the env's random state is just (s, k).

Needs ``pip install 'swaap[maniskill]'`` and a Vulkan device: on a machine without a GPU, Mesa's
lavapipe ≥ 25 (Debian 12: ``apt-get install -t bookworm-backports mesa-vulkan-drivers``; 22.x
fails). This module imports ManiSkill only when an env is made.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swaap.envs.base import Adapter, check_action, default_discount, plain_state

__all__ = ["MS_TASKS", "ManiSkillEnv", "ManiSkillMissing", "env_id", "is_task"]

_IDS = {"pick-cube": "PickCube-v1", "push-cube": "PushCube-v1", "stack-cube": "StackCube-v1"}
MS_TASKS: tuple[str, ...] = tuple(sorted(_IDS))
"""The ManiSkill3 cube tasks offered (TD-MPC2's names)."""

EPISODE_LENGTH = 100
ACTION_REPEAT = 2


class ManiSkillMissing(ImportError, ValueError):
    """ManiSkill3 (or a Vulkan device for it) is missing; a ValueError too for the CLI."""


def is_task(name: str) -> bool:
    return name in _IDS


def env_id(name: str) -> str:
    """ManiSkill3's id of a task (``pick-cube`` -> ``PickCube-v1``)."""
    return _IDS[name]


def _episode_seed(seed: int, episode: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(episode)]).generate_state(1)[0])


def _np(x) -> np.ndarray:
    """A ManiSkill batch-of-one tensor as a numpy array without the batch axis."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x[0] if x.ndim >= 1 and x.shape[:1] == (1,) else x


class ManiSkillEnv(Adapter):
    """One ManiSkill3 task behind the :class:`~swaap.envs.base.Env` contract (see the module)."""

    episode_length = EPISODE_LENGTH
    action_repeat = ACTION_REPEAT

    def __init__(self, task: str, seed: int = 0):
        if task not in _IDS:
            raise ValueError(f"unknown ManiSkill task {task!r}; known: {', '.join(MS_TASKS)}")
        try:
            import gymnasium as gym
            import mani_skill.envs  # noqa: F401  (registers the ids)
        except ImportError as e:
            raise ManiSkillMissing(
                f"ManiSkill tasks need ManiSkill3, which is not installed ({e}): "
                "pip install 'swaap[maniskill]'"
            ) from e
        self.name = task
        self.seed = int(seed)
        try:
            self._env = gym.make(
                env_id(task), obs_mode="state", control_mode="pd_ee_delta_pos",
                reward_mode="dense", num_envs=1, sim_backend="cpu", render_mode=None,
                max_episode_steps=self.action_repeat * self.episode_length + 1,
            )  # fmt: skip
        except RuntimeError as e:  # SAPIEN without a Vulkan device
            raise ManiSkillMissing(
                f"{task}: ManiSkill3 could not start its simulator ({e}); it needs a Vulkan "
                "device even for state observations (without a GPU: Mesa's lavapipe >= 25)"
            ) from e
        space = self._env.action_space
        self.action_dim = int(np.prod(space.shape))
        self._act_dtype = space.dtype
        self.obs_dim = int(np.prod(self._env.observation_space.shape[1:]))
        self.discount = default_discount(self.episode_length)
        self._rng = np.random.default_rng(self.seed)
        self._episode = 0
        self._t = 0
        self._needs_reset = True

    def reset(self, seed: int | None = None) -> np.ndarray:
        """A new episode (episode k of seed s from its own derived seed); ``seed`` re-seeds the
        env and ``rand_act`` first (as a fresh env)."""
        if seed is not None:
            self.seed = int(seed)
            self._rng = np.random.default_rng(self.seed)
            self._episode = 0
        obs, _ = self._env.reset(seed=_episode_seed(self.seed, self._episode))
        self._episode += 1
        self._t = 0
        self._needs_reset = False
        return _np(obs).astype(np.float32).reshape(-1)

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._check_running()
        action = check_action(self.name, action, self.action_dim)
        batch = action.astype(self._act_dtype)[None]
        reward, success = 0.0, False
        for _ in range(self.action_repeat):
            obs, r, _, _, env_info = self._env.step(batch)
            reward += float(_np(r))
            success = bool(_np(env_info.get("success", False)))
            if success:  # done = success: the repeat stops where the task is solved
                break
        self._t += 1
        terminated = success
        truncated = not terminated and self._t >= self.episode_length
        if terminated or truncated:
            self._needs_reset = True
        info = {"t": self._t, "success": float(success)}
        return _np(obs).astype(np.float32).reshape(-1), reward, terminated, truncated, info

    def get_state(self) -> dict:
        """The seed, the episode counter (which fixes the next reset) and ``rand_act``'s RNG."""
        return {
            "name": self.name,
            "seed": self.seed,
            "episode": self._episode,
            "rand_act_rng": plain_state(self._rng.bit_generator.state),
        }

    def set_state(self, state: dict) -> None:
        self._check_state(state)
        self.seed = int(state["seed"])
        self._episode = int(state["episode"])
        self._rng.bit_generator.state = plain_state(state["rand_act_rng"])

    def __repr__(self) -> str:
        return f"ManiSkillEnv({self.name!r}, seed={self.seed})"
