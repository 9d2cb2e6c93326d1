"""MyoSuite hand tasks with TD-MPC2's semantics: the ``myo:`` suite (``myo-reach``, ``myo:pose``).

Semantics follow ``tdmpc2/envs/myosuite.py`` (TD-MPC2 facts §5, issue 21's table):

* ``myo-X`` is ``myoHand<X>Fixed-v0`` and ``myo-X-hard`` is ``myoHand<X>Random-v0``, for X in
  reach, pose, obj-hold, key-turn and pen-twirl;
* no action repeat (the env's own ``frame_skip`` is its control step);
* 100 agent steps per episode, then a time-limit truncation; the env's own ends (its
  ``terminated``, ``truncated`` and time limit) are ignored, so nothing terminates;
* success: the env's ``info["solved"]`` on each step, as a float; an episode's success is its
  last step's;
* observations: the env's state vector, float32; actions in [-1, 1] are mapped linearly onto the
  env's action box (MyoSuite's own is already [-1, 1]: the map is the identity);
* discount 0.95, TD-MPC2's heuristic for 100-step episodes.

**Seeding, where TD-MPC2 differs.** TD-MPC2 never seeds a MyoSuite env (its reset draws come
from an unseeded generator). Here the env is seeded at construction with the given seed and each
reset continues that stream, as for the other suites, so an episode is reproducible from the seed.

Needs ``pip install 'swaap[myosuite]'``; this module imports MyoSuite only when an env is made.
"""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # no display here; state observations never render

import numpy as np  # noqa: E402

from swaap.envs.base import (  # noqa: E402
    Adapter,
    check_action,
    default_discount,
    plain_state,
    scale_action,
)

__all__ = ["MYO_TASKS", "MyoSuiteEnv", "MyoSuiteMissing", "canonical", "env_id", "is_task"]

_BASE = {
    "reach": "Reach",
    "pose": "Pose",
    "obj-hold": "ObjHold",
    "key-turn": "KeyTurn",
    "pen-twirl": "PenTwirl",
}
_IDS = {f"myo-{k}": f"myoHand{v}Fixed-v0" for k, v in _BASE.items()} | {
    f"myo-{k}-hard": f"myoHand{v}Random-v0" for k, v in _BASE.items()
}
MYO_TASKS: tuple[str, ...] = tuple(sorted(_IDS))
"""TD-MPC2's names of the 10 MyoSuite tasks (``myo-reach``, ``myo-reach-hard``, ...)."""

EPISODE_LENGTH = 100


class MyoSuiteMissing(ImportError, ValueError):
    """MyoSuite is not installed (a ValueError too: the CLI reports it in one line)."""


def canonical(name: str) -> str:
    """``myo-reach`` for ``myo-reach`` and ``reach`` (the part after ``myo:``)."""
    return name if name.startswith("myo-") else f"myo-{name}"


def is_task(name: str) -> bool:
    return canonical(name) in _IDS


def env_id(name: str) -> str:
    """MyoSuite's Gymnasium id of a task (``myo-reach`` -> ``myoHandReachFixed-v0``)."""
    return _IDS[canonical(name)]


def _gymnasium_with_myosuite():
    try:
        import gymnasium
        import myosuite  # noqa: F401  (registers the myo* ids with Gymnasium)
    except ImportError as e:
        raise MyoSuiteMissing(
            f"myo- tasks need MyoSuite, which is not installed ({e}): pip install 'swaap[myosuite]'"
        ) from e
    return gymnasium


class MyoSuiteEnv(Adapter):
    """One MyoSuite task behind the :class:`~swaap.envs.base.Env` contract (see the module)."""

    episode_length = EPISODE_LENGTH
    action_repeat = 1

    def __init__(self, task: str, seed: int = 0):
        self.name = canonical(task)
        if self.name not in _IDS:
            raise ValueError(f"unknown MyoSuite task {task!r}; known: {', '.join(MYO_TASKS)}")
        gym = _gymnasium_with_myosuite()
        self.seed = int(seed)
        # the bare env: its own time limit and end-of-episode checks are not applied
        self._env = gym.make(env_id(self.name)).unwrapped
        space = self._env.action_space
        self._act_low = np.asarray(space.low, dtype=np.float64).reshape(-1)
        self._act_high = np.asarray(space.high, dtype=np.float64).reshape(-1)
        self._act_dtype = space.dtype
        self.action_dim = int(self._act_low.size)
        self.obs_dim = int(np.prod(self._env.observation_space.shape))
        self.discount = default_discount(self.episode_length)
        self._rng = np.random.default_rng(self.seed)
        self._seed_next_reset = True
        self._t = 0
        self._needs_reset = True

    @property
    def myo_env(self):
        """The wrapped (bare) MyoSuite env."""
        return self._env

    def reset(self, seed: int | None = None) -> np.ndarray:
        """A new episode; ``seed`` re-seeds the env and ``rand_act`` first (as a fresh env)."""
        if seed is not None:
            self.seed = int(seed)
            self._rng = np.random.default_rng(self.seed)
            self._seed_next_reset = True
        if self._seed_next_reset:
            obs, _ = self._env.reset(seed=self.seed)
            self._seed_next_reset = False
        else:
            obs, _ = self._env.reset()
        self._t = 0
        self._needs_reset = False
        return np.asarray(obs, dtype=np.float32).reshape(-1)

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._check_running()
        action = check_action(self.name, action, self.action_dim)
        scaled = scale_action(action, self._act_low, self._act_high).astype(self._act_dtype)
        obs, reward, _, _, env_info = self._env.step(scaled)
        self._t += 1
        truncated = self._t >= self.episode_length
        if truncated:
            self._needs_reset = True
        info = {"t": self._t, "success": float(bool(env_info.get("solved", False)))}
        return np.asarray(obs, dtype=np.float32).reshape(-1), float(reward), False, truncated, info

    def get_state(self) -> dict:
        """The env's ``np_random`` (its reset draws) and ``rand_act``'s generator."""
        return {
            "name": self.name,
            "seed": self.seed,
            "seed_next_reset": self._seed_next_reset,
            "np_random": plain_state(self._env.np_random.bit_generator.state),
            "rand_act_rng": plain_state(self._rng.bit_generator.state),
        }

    def set_state(self, state: dict) -> None:
        self._check_state(state)
        self._env.np_random.bit_generator.state = plain_state(state["np_random"])
        self._rng.bit_generator.state = plain_state(state["rand_act_rng"])
        self._seed_next_reset = bool(state["seed_next_reset"])
        self.seed = int(state["seed"])

    def __repr__(self) -> str:
        return f"MyoSuiteEnv({self.name!r}, seed={self.seed})"
