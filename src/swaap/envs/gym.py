"""Any Gymnasium environment as a swaap :class:`~swaap.envs.base.Env`: the ``gym:`` suite.

``make_env("gym:Pendulum-v1")`` takes any id in Gymnasium's registry, and ``gym:my_pkg:MyEnv-v0``
imports ``my_pkg`` first (Gymnasium's ``module:id`` form), so a user brings their own env by
registering it (``gymnasium.register(id=..., entry_point=..., max_episode_steps=...)``).

* actions: the env's ``Box`` action space (finite bounds) is rescaled to [-1, 1], as TD-MPC2
  acts (``swaap.envs.base.scale_action``); other action spaces are refused;
* observations: flattened to float32 (``gymnasium.spaces.flatten``, so Dict / Tuple spaces work);
* ``terminated`` / ``truncated`` are Gymnasium's; ``episode_length`` is the spec's
  ``max_episode_steps`` (required: it sizes buffers and sets the discount), at which the episode
  is truncated; ``info["success"]`` is the env's ``info["success"]`` (or ``info["is_success"]``)
  as a float, 0.0 when it reports none;
* seeding: the first ``reset`` seeds the env with the constructor's seed, later ones continue its
  stream (as DMC); ``rand_act`` draws from the adapter's own generator;
* ``get_state`` / ``set_state`` save and restore the env's ``np_random`` (Gymnasium's seeding
  API, which built-in envs draw their resets from) and ``rand_act``'s generator. An env whose
  randomness lives elsewhere is not restored by them: a resumed ``swaap pretrain`` run then
  differs from an uninterrupted one. An env without ``np_random`` raises NotImplementedError.

This module imports Gymnasium, and is imported only when a ``gym:`` task is used.
"""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np

from swaap.envs.base import (
    Adapter,
    check_action,
    default_discount,
    plain_state,
    scale_action,
)

__all__ = ["GymEnv", "GymnasiumMissing", "is_registered", "max_episode_steps", "registered_ids"]


class GymnasiumMissing(ImportError, ValueError):
    """Gymnasium is not installed (a ValueError too: the CLI reports it in one line)."""


def _gymnasium():
    try:
        import gymnasium
    except ImportError as e:
        raise GymnasiumMissing(
            "gym: tasks need Gymnasium, which is not installed: pip install 'swaap[gym]'"
        ) from e
    return gymnasium


def _spec(env_id: str):
    """Gymnasium's spec of ``env_id`` (``module:id`` imports the module first), or None."""
    gym = _gymnasium()
    if ":" in env_id:
        module, env_id = env_id.split(":", 1)
        try:
            importlib.import_module(module)
        except ImportError as e:
            raise ValueError(f"gym:{module}:{env_id}: cannot import module {module!r}: {e}") from e
    return gym.envs.registry.get(env_id)


def registered_ids() -> tuple[str, ...]:
    """The ids in Gymnasium's registry now."""
    return tuple(_gymnasium().envs.registry)


def is_registered(env_id: str) -> bool:
    return _spec(env_id) is not None


def max_episode_steps(env_id: str) -> int:
    """The episode length of ``env_id``: its spec's ``max_episode_steps``."""
    spec = _spec(env_id)
    if spec is None:
        raise ValueError(f"gym:{env_id} is not a registered Gymnasium id")
    if spec.max_episode_steps is None or spec.max_episode_steps < 1:
        raise ValueError(
            f"gym:{env_id} has no max_episode_steps; register it with one (the episode length "
            "sizes the replay buffer and sets the discount)"
        )
    return int(spec.max_episode_steps)


class GymEnv(Adapter):
    """One Gymnasium env behind the :class:`~swaap.envs.base.Env` contract (see the module)."""

    def __init__(self, env_id: str, seed: int = 0):
        gym = _gymnasium()
        self.episode_length = max_episode_steps(env_id)
        self.name = f"gym:{env_id}"
        self.seed = int(seed)
        self._env = gym.make(env_id, max_episode_steps=self.episode_length)
        space = self._env.action_space
        if not isinstance(space, gym.spaces.Box):
            self._env.close()
            raise ValueError(
                f"{self.name} has a {type(space).__name__} action space; the gym: suite takes "
                "continuous Box action spaces (TD-MPC2 acts in [-1, 1])"
            )
        low = np.asarray(space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(space.high, dtype=np.float64).reshape(-1)
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            self._env.close()
            raise ValueError(
                f"{self.name} has an unbounded action space (low {low}, high {high}); the gym: "
                "suite rescales [-1, 1] onto finite bounds"
            )
        self._act_low, self._act_high = low, high
        self._act_shape, self._act_dtype = space.shape, space.dtype
        self.action_dim = int(low.size)
        self._obs_space = self._env.observation_space
        self._flatten = gym.spaces.flatten
        self.obs_dim = int(gym.spaces.flatdim(self._obs_space))
        self.discount = default_discount(self.episode_length)
        self._rng = np.random.default_rng(self.seed)
        self._seed_next_reset = True
        self._t = 0
        self._needs_reset = True

    @property
    def gym_env(self):
        """The wrapped Gymnasium env (as ``gymnasium.make`` returned it)."""
        return self._env

    def _obs(self, obs) -> np.ndarray:
        return np.asarray(self._flatten(self._obs_space, obs), dtype=np.float32).reshape(-1)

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
        return self._obs(obs)

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._check_running()
        action = check_action(self.name, action, self.action_dim)
        scaled = scale_action(action, self._act_low, self._act_high)
        obs, reward, terminated, truncated, env_info = self._env.step(
            scaled.astype(self._act_dtype).reshape(self._act_shape)
        )
        self._t += 1
        terminated = bool(terminated)
        truncated = bool(truncated) or (not terminated and self._t >= self.episode_length)
        if terminated or truncated:
            self._needs_reset = True
        success = env_info.get("success", env_info.get("is_success", 0.0))
        info = {"t": self._t, "success": float(success)}
        return self._obs(obs), float(reward), terminated, truncated, info

    def _np_random(self):
        unwrapped = self._env.unwrapped
        if not hasattr(unwrapped, "np_random"):
            raise NotImplementedError(
                f"{self.name} has no np_random (not a gymnasium.Env): its random state cannot "
                "be saved, so a pretrain run on it cannot resume"
            )
        return unwrapped.np_random

    def get_state(self) -> dict:
        """The env's ``np_random`` and ``rand_act``'s generator (``weights_only``-safe)."""
        return {
            "name": self.name,
            "seed": self.seed,
            "seed_next_reset": self._seed_next_reset,
            "np_random": plain_state(self._np_random().bit_generator.state),
            "rand_act_rng": plain_state(self._rng.bit_generator.state),
        }

    def set_state(self, state: dict) -> None:
        self._check_state(state)
        self._np_random().bit_generator.state = plain_state(state["np_random"])
        self._rng.bit_generator.state = plain_state(state["rand_act_rng"])
        self._seed_next_reset = bool(state["seed_next_reset"])
        self.seed = int(state["seed"])

    def __repr__(self) -> str:
        return (
            f"GymEnv({self.name!r}, seed={self.seed}, obs_dim={self.obs_dim}, "
            f"action_dim={self.action_dim}, episode_length={self.episode_length})"
        )
