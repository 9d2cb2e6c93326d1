"""Meta-World tasks with TD-MPC2's semantics: the ``mw:`` suite (``mw-push``, ``mw:push``).

Semantics follow ``tdmpc2/envs/metaworld.py`` (TD-MPC2 facts §5, issue 21's table):

* ``mw-X`` is Meta-World's ``X-v3-goal-observable`` env, constructed with the env's seed, with
  ``_freeze_rand_vec = False`` so every reset draws a new object and goal position;
* action repeat 2, the two steps' rewards summed; the env's own ``truncated`` is ignored;
* 100 agent steps per episode, then a time-limit truncation; nothing terminates;
* success: the env's ``info["success"]`` (as a float) on each step; an episode's success is its
  last step's, as TD-MPC2 scores it;
* observations: the 39-d state (hand, gripper, two objects, the previous frame's 18 values and the
  goal), float32; actions are the env's 4-d ``[-1, 1]`` box, passed as they are;
* reset: the env's reset observation is returned, then one zero-action step is taken whose
  result is discarded (TD-MPC2's wrapper does this, so the first step the agent takes starts one
  control step after the observation it saw);
* discount 0.95, TD-MPC2's heuristic for 100-step episodes.

Where this differs from TD-MPC2, and why:

* **v3, not v2.** TD-MPC2 used the ``-v2`` envs of a 2023 Meta-World commit on mujoco-py;
  current Meta-World (3.x) ships only ``-v3`` (the same 50 tasks, ported to the ``mujoco``
  bindings with reward and physics fixes). Official TD-MPC2 Meta-World checkpoints were trained
  on v2: expect their returns here to differ from their published curves.
* **Seeded resets.** Meta-World draws reset positions from numpy's *global* RNG unless
  ``seeded_rand_vec`` is set; here it is set, so resets come from the env's own ``np_random``
  (seeded at construction) and an episode is reproducible from the env's seed. TD-MPC2 left the
  global RNG in charge.
* **MuJoCo 4.** Meta-World 3.0.0 writes 11 numbers into each weld constraint's ``eq_data`` row;
  MuJoCo 4 rows have 12 (the 12th is set by the compiler). :func:`_metaworld` replaces that one
  method so it writes the same 11 numbers into the row's first 11 entries and leaves the 12th as
  compiled; with MuJoCo < 4 nothing is changed.

Needs ``pip install 'swaap[metaworld]'``; this module imports Meta-World only when an env is made.
"""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # no display here; state observations never render

import numpy as np  # noqa: E402

from swaap.envs.base import Adapter, check_action, default_discount, plain_state  # noqa: E402

__all__ = ["MW_TASKS", "MetaWorldEnv", "MetaWorldMissing", "canonical", "is_task"]

# The MT50 tasks, in Meta-World's order (TD-MPC2 names them mw-<env name without -v2>).
_MT50 = (
    "assembly basketball bin-picking box-close button-press-topdown button-press-topdown-wall "
    "button-press button-press-wall coffee-button coffee-pull coffee-push dial-turn disassemble "
    "door-close door-lock door-open door-unlock hand-insert drawer-close drawer-open faucet-open "
    "faucet-close hammer handle-press-side handle-press handle-pull-side handle-pull lever-pull "
    "pick-place-wall pick-out-of-hole pick-place plate-slide plate-slide-side plate-slide-back "
    "plate-slide-back-side peg-insert-side peg-unplug-side soccer stick-push stick-pull push "
    "push-wall push-back reach reach-wall shelf-place sweep-into sweep window-open window-close"
).split()
MW_TASKS: tuple[str, ...] = tuple(f"mw-{t}" for t in _MT50)
"""TD-MPC2's names of the 50 Meta-World tasks (``mw-push``)."""

EPISODE_LENGTH = 100
ACTION_REPEAT = 2


class MetaWorldMissing(ImportError, ValueError):
    """Meta-World is not installed (a ValueError too: the CLI reports it in one line)."""


def canonical(name: str) -> str:
    """``mw-push`` for ``mw-push`` and ``push`` (the part after ``mw:``)."""
    return name if name.startswith("mw-") else f"mw-{name}"


def is_task(name: str) -> bool:
    return canonical(name) in MW_TASKS


_PATCHED = False


def _metaworld():
    """Meta-World's goal-observable v3 env classes, with the MuJoCo-4 weld fix applied once."""
    global _PATCHED
    try:
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
        from metaworld.sawyer_xyz_env import SawyerMocapBase
    except ImportError as e:
        raise MetaWorldMissing(
            f"mw- tasks need Meta-World, which is not installed ({e}): "
            "pip install 'swaap[metaworld]'"
        ) from e
    if not _PATCHED and int(mujoco.__version__.split(".")[0]) >= 4:

        def reset_mocap_welds(self) -> None:
            if self.model.nmocap > 0 and self.model.eq_data is not None:
                for i in range(self.model.eq_data.shape[0]):
                    if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                        self.model.eq_data[i, :11] = (0, 0, 0, 0, 0, 0, -1, 0, 0, 0, 5)

        SawyerMocapBase.reset_mocap_welds = reset_mocap_welds
    _PATCHED = True
    return ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE


class MetaWorldEnv(Adapter):
    """One Meta-World task behind the :class:`~swaap.envs.base.Env` contract (see the module)."""

    episode_length = EPISODE_LENGTH
    action_repeat = ACTION_REPEAT

    def __init__(self, task: str, seed: int = 0):
        self.name = canonical(task)
        if self.name not in MW_TASKS:
            raise ValueError(f"unknown Meta-World task {task!r}; known: {', '.join(MW_TASKS)}")
        envs = _metaworld()
        self.seed = int(seed)
        self._env = envs[f"{self.name[3:]}-v3-goal-observable"](seed=self.seed)
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        self.obs_dim = int(np.prod(self._env.observation_space.shape))
        self.action_dim = int(np.prod(self._env.action_space.shape))
        self.discount = default_discount(self.episode_length)
        self._rng = np.random.default_rng(self.seed)
        self._t = 0
        self._needs_reset = True

    @property
    def mw_env(self):
        """The wrapped Meta-World env."""
        return self._env

    def reset(self, seed: int | None = None) -> np.ndarray:
        """A new episode (positions drawn from the env's seeded RNG); ``seed`` re-seeds the env
        and ``rand_act`` first, as a freshly constructed env."""
        if seed is not None:
            self.seed = int(seed)
            self._env.seed(self.seed)
            self._rng = np.random.default_rng(self.seed)
        obs, _ = self._env.reset()
        self._env.step(np.zeros(self.action_dim, dtype=np.float32))  # TD-MPC2's discarded step
        self._t = 0
        self._needs_reset = False
        return np.asarray(obs, dtype=np.float32).reshape(-1)

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._check_running()
        action = check_action(self.name, action, self.action_dim)
        reward = 0.0
        for _ in range(self.action_repeat):
            obs, r, _, _, env_info = self._env.step(action.copy())
            reward += float(r)
        self._t += 1
        truncated = self._t >= self.episode_length
        if truncated:
            self._needs_reset = True
        info = {"t": self._t, "success": float(env_info.get("success", 0.0))}
        return np.asarray(obs, dtype=np.float32).reshape(-1), reward, False, truncated, info

    def get_state(self) -> dict:
        """The env's ``np_random`` (reset positions) and ``rand_act``'s generator."""
        return {
            "name": self.name,
            "seed": self.seed,
            "np_random": plain_state(self._env.np_random.bit_generator.state),
            "rand_act_rng": plain_state(self._rng.bit_generator.state),
        }

    def set_state(self, state: dict) -> None:
        self._check_state(state)
        self._env.np_random.bit_generator.state = plain_state(state["np_random"])
        self._rng.bit_generator.state = plain_state(state["rand_act_rng"])
        self.seed = int(state["seed"])

    def __repr__(self) -> str:
        return f"MetaWorldEnv({self.name!r}, seed={self.seed})"
