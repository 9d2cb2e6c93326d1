"""DeepMind Control Suite environments with TD-MPC2 semantics (state observations only).

Semantics follow ``tdmpc2/envs/dmcontrol.py`` (see ``docs/fidelity.md``, TD-MPC2 facts §5):

* action repeat 2, rewards of the repeated control steps summed;
* 500 agent steps per episode (= 1000 control steps); the episode ends at step 500 by a
  time-limit truncation (``truncated=True``), DMC tasks never terminate (``terminated`` is
  always False) and have no success signal (``info["success"]`` is 0.0);
* discount 0.99, TD-MPC2's heuristic for 500 steps (:func:`swaap.envs.base.default_discount`);
* observations: concatenation of the flattened dm_control observation dict values, in the dict's
  order, as float32, no normalisation;
* agent actions live in [-1, 1] and are scaled linearly to the task's ``action_spec`` bounds
  (``dm_control.suite.wrappers.action_scale`` semantics);
* seeding through the task's random state, ``task_kwargs={'random': seed}``.

:class:`DMCEnv` keeps the :class:`swaap.envs.base.Env` contract.
"""

from __future__ import annotations

import logging
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # no display here; state observations never render

import numpy as np  # noqa: E402
import torch  # noqa: E402
from dm_control import suite  # noqa: E402

from swaap.envs.base import (  # noqa: E402
    Adapter,
    check_action,
    default_discount,
    plain_state,
    scale_action,
)

__all__ = [
    "DMC_TASKS",
    "DMCEnv",
    "parse_task_name",
    "scale_action",
]


class _DropSetTotalMass(logging.Filter):
    """Drops MuJoCo's "compiler attribute 'settotalmass' is deprecated" warning (cheetah)."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            return "settotalmass" not in record.getMessage()
        except Exception:  # pragma: no cover - malformed record, keep it
            return True


_absl_logger = logging.getLogger("absl")
if not any(isinstance(f, _DropSetTotalMass) for f in _absl_logger.filters):
    _absl_logger.addFilter(_DropSetTotalMass())

_DOMAIN_ALIASES = {"cup": "ball_in_cup", "pointmass": "point_mass"}

_STANDARD_TASKS = (
    "acrobot-swingup",
    "cartpole-balance",
    "cartpole-balance-sparse",
    "cartpole-swingup",
    "cartpole-swingup-sparse",
    "cheetah-run",
    "cup-catch",
    "dog-run",
    "dog-stand",
    "dog-trot",
    "dog-walk",
    "finger-spin",
    "finger-turn-easy",
    "finger-turn-hard",
    "fish-swim",
    "hopper-hop",
    "hopper-stand",
    "humanoid-run",
    "humanoid-stand",
    "humanoid-walk",
    "pendulum-swingup",
    "quadruped-run",
    "quadruped-walk",
    "reacher-easy",
    "reacher-hard",
    "walker-run",
    "walker-stand",
    "walker-walk",
)


def _to_dmc(name: str) -> tuple[str, str]:
    domain, task = name.split("-", 1)
    return _DOMAIN_ALIASES.get(domain, domain), task.replace("-", "_")


#: The 28 standard DMC tasks by TD-MPC2 name -> dm_control ``(domain, task)``.
DMC_TASKS: dict[str, tuple[str, str]] = {name: _to_dmc(name) for name in _STANDARD_TASKS}

_PREFIX = "dmc:"
EPISODE_LENGTH = 500  # agent steps
ACTION_REPEAT = 2


def parse_task_name(name: str) -> str:
    """Returns the canonical bare TD-MPC2 task name for ``"dmc:walker-walk"`` or ``"walker-walk"``.

    Raises ``ValueError`` (listing the known tasks) for an unknown task or prefix.
    """
    if not isinstance(name, str):
        raise TypeError(f"task name must be a str, got {type(name).__name__}")
    bare = name.strip()
    if ":" in bare:
        prefix, bare = bare.split(":", 1)
        if prefix + ":" != _PREFIX:
            raise ValueError(
                f"Unknown environment prefix {prefix + ':'!r} in task {name!r}; only {_PREFIX!r} "
                f"(DeepMind Control) is supported. {_known_tasks_message()}"
            )
    if bare not in DMC_TASKS:
        raise ValueError(f"Unknown task {name!r}. {_known_tasks_message()}")
    return bare


def _known_tasks_message() -> str:
    names = ", ".join(DMC_TASKS)
    return (
        f"Known tasks (bare name or with the {_PREFIX!r} prefix, e.g. "
        f"'{_PREFIX}walker-walk'): {names}"
    )


def _flatten_obs(observation) -> np.ndarray:
    return np.concatenate(
        [np.asarray(v, dtype=np.float32).reshape(-1) for v in observation.values()]
    ).astype(np.float32, copy=False)


def _randomstate_to_dict(rs: np.random.RandomState) -> dict:
    kind, keys, pos, has_gauss, cached = rs.get_state(legacy=True)
    return {
        "kind": str(kind),
        "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "cached_gaussian": float(cached),
    }


def _randomstate_from_dict(rs: np.random.RandomState, state: dict) -> None:
    keys = state["keys"]
    if isinstance(keys, torch.Tensor):
        keys = keys.numpy()
    keys = np.asarray(keys, dtype=np.int64).astype(np.uint32)
    rs.set_state(
        (
            state["kind"],
            keys,
            int(state["pos"]),
            int(state["has_gauss"]),
            float(state["cached_gaussian"]),
        )
    )


class DMCEnv(Adapter):
    """One dm_control task with TD-MPC2 wrappers (action repeat 2, 500-step time limit)."""

    episode_length = EPISODE_LENGTH
    action_repeat = ACTION_REPEAT

    @property
    def discount(self) -> float:
        return default_discount(self.episode_length)

    def __init__(self, name: str, seed: int = 0):
        self.name = parse_task_name(name)
        self.seed = int(seed)
        domain, task = DMC_TASKS[self.name]
        self._env = suite.load(
            domain, task, task_kwargs={"random": self.seed}, visualize_reward=False
        )
        spec = self._env.action_spec()
        self._act_min = np.asarray(np.broadcast_to(spec.minimum, spec.shape), dtype=np.float64)
        self._act_max = np.asarray(np.broadcast_to(spec.maximum, spec.shape), dtype=np.float64)
        self._act_dtype = spec.dtype
        self.action_dim = int(np.prod(spec.shape))
        self.obs_dim = int(
            sum(int(np.prod(s.shape)) for s in self._env.observation_spec().values())
        )
        self._rng = np.random.default_rng(self.seed)
        self._t = 0
        self._needs_reset = True

    @property
    def dm_env(self):
        """The underlying (unwrapped) dm_control ``control.Environment``."""
        return self._env

    @property
    def action_minimum(self) -> np.ndarray:
        return self._act_min.copy()

    @property
    def action_maximum(self) -> np.ndarray:
        return self._act_max.copy()

    def reset(self, seed: int | None = None) -> np.ndarray:
        """A new episode; ``seed`` re-seeds the task and ``rand_act`` first (as a fresh env)."""
        if seed is not None:
            self.seed = int(seed)
            self._env.task.random.seed(self.seed)
            self._rng = np.random.default_rng(self.seed)
        ts = self._env.reset()
        self._t = 0
        self._needs_reset = False
        return _flatten_obs(ts.observation)

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        """``(obs, reward, terminated, truncated, info)``; ``terminated`` is always False."""
        self._check_running()
        action = check_action(self.name, action, self.action_dim)
        scaled = scale_action(action, self._act_min, self._act_max).astype(self._act_dtype)
        reward = 0.0
        ts = None
        for _ in range(self.action_repeat):
            ts = self._env.step(scaled)
            reward += float(ts.reward or 0.0)
            if ts.last():
                break
        self._t += 1
        done = self._t >= self.episode_length or ts.last()
        if done:
            self._needs_reset = True
        info = {"t": self._t, "success": 0.0}
        return _flatten_obs(ts.observation), reward, False, bool(done), info

    def get_state(self) -> dict:
        """Random states (task RandomState and ``rand_act`` RNG) as ``weights_only``-safe types."""
        return {
            "name": self.name,
            "seed": self.seed,
            "task_random": _randomstate_to_dict(self._env.task.random),
            "rand_act_rng": plain_state(self._rng.bit_generator.state),
        }

    def set_state(self, state: dict) -> None:
        self._check_state(state)
        _randomstate_from_dict(self._env.task.random, state["task_random"])
        self._rng.bit_generator.state = plain_state(state["rand_act_rng"])

    def __repr__(self) -> str:
        return (
            f"DMCEnv({self.name!r}, seed={self.seed}, obs_dim={self.obs_dim}, "
            f"action_dim={self.action_dim})"
        )
