"""The environment contract every suite fills in (:class:`Env`), and what the suites share.

An environment is one task instance, seeded at construction, acting in [-1, 1]:

* ``reset(seed=None) -> obs``: a new episode's first observation (float32, ``(obs_dim,)``).
  It returns the observation alone, as TD-MPC2's wrappers do (not Gymnasium's ``(obs, info)``).
  Without ``seed`` each reset continues the random stream the constructor's seed started, so
  episode k of an environment seeded s is reproducible; with ``seed`` the env is re-seeded
  first (as if constructed with that seed).
* ``step(action) -> (obs, reward, terminated, truncated, info)``, Gymnasium's five-tuple:
  ``terminated`` is a true end of the task (a fall, a goal reached: no bootstrapping past it),
  ``truncated`` the time limit at ``episode_length`` agent steps (or an end the suite cannot tell
  apart from one). ``info["success"]`` is a float, 1.0 on a step where the task counts as
  solved; suites without a notion of success (DMC) report 0.0. ``info["t"]`` is the number of
  agent steps taken in the episode. Stepping a finished episode raises ``RuntimeError``.
* ``obs_dim``, ``action_dim``, ``episode_length`` (the most agent steps of an episode) and
  ``discount`` (the task's γ, see :func:`default_discount`);
* ``rand_act()``: a uniform action in [-1, 1] from the env's own seeded generator;
* ``get_state()`` / ``set_state(state)``: the env's random state between episodes, as
  ``torch.load(weights_only=True)``-safe types (a resumed pretrain run restores it);
* ``close()``.

:func:`check_env` runs the contract over an environment (tests run it over every suite).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "Adapter",
    "Env",
    "check_action",
    "check_env",
    "default_discount",
    "plain_state",
    "scale_action",
]


@runtime_checkable
class Env(Protocol):
    """One task instance (see the module docstring for the semantics)."""

    name: str
    obs_dim: int
    action_dim: int
    episode_length: int
    discount: float

    def reset(self, seed: int | None = None) -> np.ndarray: ...

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]: ...

    def rand_act(self) -> np.ndarray: ...

    def get_state(self) -> dict: ...

    def set_state(self, state: dict) -> None: ...

    def close(self) -> None: ...


class Adapter:
    """What every suite's adapter shares: the step count ``t``, the finished-episode guard of
    ``step``, ``rand_act`` from the adapter's own generator, the task check of a saved state and
    ``close``. A subclass sets ``name``, ``action_dim``, ``_rng`` (a numpy Generator seeded by its
    seed), ``_t``, ``_needs_reset`` and ``_env`` (what ``close`` closes)."""

    name: str
    action_dim: int
    _rng: np.random.Generator
    _t: int
    _needs_reset: bool
    _env: Any

    @property
    def t(self) -> int:
        """Agent steps taken in the current episode."""
        return self._t

    def _check_running(self) -> None:
        """``RuntimeError`` when the episode has ended (or was never reset)."""
        if self._needs_reset:
            raise RuntimeError(
                f"{self.name}: step() called on a finished (or never reset) episode; "
                "call reset() first."
            )

    def rand_act(self) -> np.ndarray:
        """A uniform random action in [-1, 1] from the adapter's own RNG (seeded by ``seed``)."""
        return self._rng.uniform(-1.0, 1.0, size=self.action_dim).astype(np.float32)

    def _check_state(self, state: dict) -> None:
        """``ValueError`` when a saved state is another task's."""
        if state.get("name", self.name) != self.name:
            raise ValueError(f"state is for task {state['name']!r}, not {self.name!r}")

    def close(self) -> None:
        self._env.close()


def default_discount(
    episode_length: int, denom: float = 5.0, gamma_min: float = 0.95, gamma_max: float = 0.995
) -> float:
    """TD-MPC2's discount heuristic, a property of the task: γ = clip((f - 1) / f, 0.95, 0.995)
    with f = episode_length / 5 (0.99 for DMC's 500 agent steps). TD-MPC2 victims derive
    their own γ from the episode length the same way (``TDMPC2Config.discount``)."""
    frac = episode_length / denom
    return float(min(max((frac - 1) / frac, gamma_min), gamma_max))


def scale_action(action: np.ndarray, minimum: np.ndarray, maximum: np.ndarray) -> np.ndarray:
    """Maps an action in [-1, 1] linearly onto ``[minimum, maximum]`` (float64).

    Same affine map as ``action_scale.Wrapper(env, minimum=-1, maximum=1)``:
    ``orig_min + (orig_max - orig_min) / 2 * (action + 1)``.
    """
    action = np.asarray(action, dtype=np.float64)
    minimum = np.asarray(minimum, dtype=np.float64)
    maximum = np.asarray(maximum, dtype=np.float64)
    return minimum + (maximum - minimum) / 2.0 * (action + 1.0)


def plain_state(obj: Any) -> Any:
    """A generator's ``bit_generator.state`` (nested dicts) with numpy integers as ints, so it
    survives ``torch.load(weights_only=True)``."""
    if isinstance(obj, dict):
        return {k: plain_state(v) for k, v in obj.items()}
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def check_action(name: str, action: Any, action_dim: int) -> np.ndarray:
    """``action`` as float32 of shape ``(action_dim,)``, clipped to [-1, 1]; a wrong shape or a
    NaN is a ``ValueError`` naming the task."""
    action = np.asarray(action, dtype=np.float32)
    if action.shape != (action_dim,):
        raise ValueError(f"{name}: expected action of shape ({action_dim},), got {action.shape}")
    if np.isnan(action).any():
        raise ValueError(f"{name}: action contains NaN: {action}")
    return np.clip(action, -1.0, 1.0)


def check_env(env: Env, steps: int | None = None) -> None:
    """Raise ``AssertionError`` (saying what is wrong) unless ``env`` keeps the contract: the
    attributes, the shapes and dtypes of reset / step / rand_act, the types of terminated,
    truncated and ``info["success"]``, and that an episode ends by ``episode_length`` steps
    (``steps`` caps how many are taken; None: a whole episode)."""
    assert isinstance(env, Env), f"{type(env).__name__} lacks members of the Env protocol"
    for attr in ("obs_dim", "action_dim", "episode_length"):
        value = getattr(env, attr)
        assert isinstance(value, int) and value >= 1, f"{attr} must be an int >= 1, got {value!r}"
    assert 0 < env.discount <= 1, f"discount must be in (0, 1], got {env.discount!r}"
    obs = env.reset()
    assert isinstance(obs, np.ndarray), f"reset() returned a {type(obs).__name__}"
    assert obs.shape == (env.obs_dim,) and obs.dtype == np.float32, (obs.shape, obs.dtype)
    limit = env.episode_length if steps is None else min(steps, env.episode_length)
    for t in range(1, limit + 1):
        a = env.rand_act()
        assert a.shape == (env.action_dim,) and a.dtype == np.float32, (a.shape, a.dtype)
        assert np.all(np.abs(a) <= 1), "rand_act() left [-1, 1]"
        obs, reward, terminated, truncated, info = env.step(a)
        assert obs.shape == (env.obs_dim,) and obs.dtype == np.float32, (obs.shape, obs.dtype)
        assert isinstance(reward, float), f"reward is a {type(reward).__name__}, not a float"
        assert type(terminated) is bool and type(truncated) is bool, (terminated, truncated)
        assert isinstance(info, dict) and isinstance(info.get("success"), float), info
        assert info.get("t") == t, f"info['t'] is {info.get('t')!r} at step {t}"
        if terminated or truncated:
            break
        assert t < env.episode_length, f"no episode end after episode_length={t} steps"
