"""Goal-conditioned Push-T from pixels, with DINO-WM's semantics where gym-pusht allows: the
``pusht:`` suite (``pusht``, ``pusht-32``, ``pusht-224``).

Built on PyPI's ``gym-pusht`` 0.1.8 (the Diffusion-Policy pymunk env: 512-px arena, agent circle
r = 15, PD tracking k_p = 100, k_v = 20, 10 physics substeps per env step). What follows DINO-WM
(``../shared/specs/dinowm-facts.md`` §3-4) and what does not:

* **actions are relative**, as DINO-WM's (gym-pusht's are absolute): the target of each env step
  is agent_pos + 100·a (``ACTION_SCALE`` px), a in [-1, 1]²;
* **frameskip 5**: one agent step is 5 env steps, its action the 5 concatenated 2-D actions
  (action_dim 10); only the last frame is observed;
* **goals** are reachable in 25 env steps, as DINO-WM's: at reset a start state is drawn from
  gym-pusht's reset distribution (agent 50-450 px, block 100-400 px, angle uniform), the scripted
  pusher below acts for ``GOAL_AGENT_STEPS`` = 5 agent steps (25 env steps) and its end state is
  the goal; the env then returns to the start state. DINO-WM replays windows of its own expert
  dataset instead (which cannot be downloaded here), so our goals come from our data policy;
* **success** is DINO-WM's ``eval_state``: L2 over (agent_xy, block_xy) to the goal's < 20 px and
  the wrapped block-angle error < π/9; it is checked after every agent step and ends the episode
  (``terminated``; DINO-WM's success is sticky, which is the same count). gym-pusht's coverage
  success (≥ 95% of the fixed green T) is not used; the green T is still drawn in every frame;
* the **episode** is ``EPISODE_LENGTH`` = 10 agent steps (50 env steps), a fixed budget twice the
  goal's distance (stable-worldmodel uses 50 steps too; DINO-WM's own loop has no cap);
* the **reward** is 1.0 on the success step and 0 otherwise (DINO-WM plans to the goal latent and
  ignores rewards); so a return is a success count;
* **observations** are one flat float32 vector: the last ``history`` frames (RGB,
  ``image_size``², CHW, scaled to [-1, 1] as DINO-WM's Normalize(0.5, 0.5); oldest first), their
  proprio (agent x, y, vx, vy, z-scored with DINO-WM's Push-T constants), the ``history`` - 1
  actions taken between them, then the goal's frame and proprio (:func:`split_obs` takes it
  apart). At reset the history is the first frame repeated with zero actions. Frames are
  gym-pusht's renders (cv2 resize of the 512-px canvas). Names: ``pusht`` (64 px, history 1),
  ``pusht-N`` (N px), ``pusht-N-hK`` / ``pusht-hK`` (K frames of history, DINO-WM's num_hist).

Needs ``pip install 'swaap[pusht]'``; this module imports gym-pusht only when an env is made.
"""

from __future__ import annotations

import math
import os
import re
from typing import Any

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame draws off-screen

import numpy as np  # noqa: E402

from swaap.envs.base import Adapter, check_action, default_discount, plain_state  # noqa: E402

__all__ = [
    "ACTION_SCALE",
    "EPISODE_LENGTH",
    "FRAMESKIP",
    "PROPRIO_MEAN",
    "PROPRIO_STD",
    "PushTEnv",
    "PushTMissing",
    "image_size",
    "history",
    "is_task",
    "obs_layout",
    "split_obs",
    "success",
]

FRAMESKIP = 5
"""Env steps per agent step (DINO-WM's frameskip)."""
ACTION_SCALE = 100.0
"""Pixels of relative target per unit action (DINO-WM's action_scale)."""
EPISODE_LENGTH = 10
"""Agent steps per episode (50 env steps)."""
GOAL_AGENT_STEPS = 5
"""Agent steps of the scripted pusher from the start state to the goal (25 env steps)."""
DEFAULT_IMAGE_SIZE = 64
PROPRIO_MEAN = np.array([236.6, 264.6, -2.93, 2.54])
"""DINO-WM's Push-T proprio z-score mean (agent x, y, vx, vy)."""
PROPRIO_STD = np.array([101.1, 87.0, 74.8, 74.1])
"""DINO-WM's Push-T proprio z-score std."""
PROPRIO_DIM = 4
SUCCESS_DISTANCE = 20.0
"""px, over (agent_xy, block_xy) (DINO-WM's eval_state)."""
SUCCESS_ANGLE = math.pi / 9
"""rad, the wrapped block-angle error (DINO-WM's eval_state)."""

_NAME = re.compile(r"^pusht(?:-(\d+))?(?:-h(\d+))?$")


class PushTMissing(ImportError, ValueError):
    """gym-pusht is not installed (a ValueError too: the CLI reports it in one line)."""


def is_task(name: str) -> bool:
    m = _NAME.match(name)
    return (
        bool(m)
        and (m.group(1) is None or 8 <= int(m.group(1)) <= 512)
        and (m.group(2) is None or 1 <= int(m.group(2)) <= 8)
    )


def _match(name: str) -> re.Match:
    m = _NAME.match(name)
    if not m or not is_task(name):
        raise ValueError(
            f"unknown Push-T task {name!r}; expected pusht, pusht-N or pusht-N-hK "
            "(8 <= N <= 512 px, 1 <= K <= 8 frames of history)"
        )
    return m


def image_size(name: str) -> int:
    """The frame size of a task name (``pusht`` 64, ``pusht-N`` N)."""
    m = _match(name)
    return int(m.group(1)) if m.group(1) else DEFAULT_IMAGE_SIZE


def history(name: str) -> int:
    """Frames of history in a task's observations (``-hK``; 1 without)."""
    m = _match(name)
    return int(m.group(2)) if m.group(2) else 1


ACTION_DIM = 2 * FRAMESKIP


def obs_layout(size: int, history: int = 1) -> dict[str, int]:
    """Widths of one observation's parts: ``frame`` (3·size²), ``proprio``, ``history``, and
    ``obs``, the whole width: history frames and proprios, history - 1 actions, the goal's frame
    and proprio."""
    frame = 3 * size * size
    cur = history * (frame + PROPRIO_DIM) + (history - 1) * ACTION_DIM
    return {
        "frame": frame,
        "proprio": PROPRIO_DIM,
        "history": history,
        "current": cur,
        "obs": cur + frame + PROPRIO_DIM,
        "size": size,
    }


def split_obs(obs, size: int, history: int = 1) -> dict[str, Any]:
    """The parts of observations (..., obs): ``frames`` (..., history, 3, size, size),
    ``proprio`` (..., history, 4), ``actions`` (..., history - 1, 10), ``goal_frame``
    (..., 3, size, size) and ``goal_proprio`` (..., 4). Works on numpy arrays and torch tensors."""
    lay = obs_layout(size, history)
    f, h, lead = lay["frame"], history, tuple(obs.shape[:-1])
    i_p = h * f
    i_a = i_p + h * PROPRIO_DIM
    i_g = lay["current"]
    return {
        "frames": obs[..., :i_p].reshape(lead + (h, 3, size, size)),
        "proprio": obs[..., i_p:i_a].reshape(lead + (h, PROPRIO_DIM)),
        "actions": obs[..., i_a:i_g].reshape(lead + (h - 1, ACTION_DIM)),
        "goal_frame": obs[..., i_g : i_g + f].reshape(lead + (3, size, size)),
        "goal_proprio": obs[..., i_g + f :],
    }


def _wrap(angle: float) -> float:
    return float((angle + math.pi) % (2 * math.pi) - math.pi)


def success(state: np.ndarray, goal: np.ndarray) -> bool:
    """DINO-WM's ``eval_state`` on states (agent x, y, block x, y, angle)."""
    pos = np.linalg.norm(np.asarray(state[:4], float) - np.asarray(goal[:4], float))
    return bool(pos < SUCCESS_DISTANCE and abs(_wrap(state[4] - goal[4])) < SUCCESS_ANGLE)


def _pusht_env_class():
    try:
        from gym_pusht.envs.pusht import PushTEnv as _Env
    except ImportError as e:
        raise PushTMissing(
            f"pusht tasks need gym-pusht, which is not installed ({e}): pip install 'swaap[pusht]'"
        ) from e
    return _Env


class PushTEnv(Adapter):
    """One goal-conditioned Push-T task behind the :class:`~swaap.envs.base.Env` contract."""

    episode_length = EPISODE_LENGTH
    action_repeat = FRAMESKIP

    def __init__(
        self,
        task: str = "pusht",
        seed: int = 0,
        episode_length: int | None = None,
        terminate_on_success: bool = True,
    ):
        """``episode_length`` and ``terminate_on_success`` change the task (longer episodes that
        run on past a success): for collecting pretraining trajectories only."""
        self.name = task
        if episode_length is not None:
            if episode_length < 1:
                raise ValueError(f"episode_length must be >= 1, got {episode_length}")
            self.episode_length = int(episode_length)
        self.terminate_on_success = bool(terminate_on_success)
        self.size = image_size(task)
        self.history = history(task)
        self.layout = obs_layout(self.size, self.history)
        self.obs_dim = self.layout["obs"]
        self.action_dim = ACTION_DIM
        self._frames: list[np.ndarray] = []  # the last `history` (frame, proprio) halves
        self._actions: list[np.ndarray] = []  # the history - 1 actions between them
        self.discount = default_discount(self.episode_length)
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)
        env_cls = _pusht_env_class()
        self._env = env_cls(
            obs_type="state", observation_width=self.size, observation_height=self.size
        )
        self._env.reset(seed=self.seed)  # builds the space; resets below set every state
        self._t = 0
        self._needs_reset = True
        self._goal_state: np.ndarray | None = None
        self._goal_half: np.ndarray | None = None
        self._push: dict[str, Any] | None = None  # drawn at reset (the generator's first use)

    # ------------------------------------------------------------------ state of the sim
    def state(self) -> np.ndarray:
        """(agent x, y, block x, y, block angle) now, in px and rad."""
        e = self._env
        return np.array([*e.agent.position, *e.block.position, e.block.angle], dtype=np.float64)

    @property
    def goal_state(self) -> np.ndarray:
        """The current episode's goal state (agent x, y, block x, y, angle)."""
        if self._goal_state is None:
            raise RuntimeError(f"{self.name}: no episode yet; call reset() first")
        return self._goal_state.copy()

    def _half_obs(self) -> np.ndarray:
        e = self._env
        img = e._render(visualize=False)  # (size, size, 3) uint8: gym-pusht 0.1.8's frame
        frame = (np.transpose(img, (2, 0, 1)).astype(np.float32) / 127.5 - 1.0).reshape(-1)
        prop = np.array([*e.agent.position, *e.agent.velocity], dtype=np.float64)
        prop = ((prop - PROPRIO_MEAN) / PROPRIO_STD).astype(np.float32)
        return np.concatenate([frame, prop])

    def _obs(self) -> np.ndarray:
        f = self.layout["frame"]
        parts = [h[:f] for h in self._frames] + [h[f:] for h in self._frames] + self._actions
        return np.concatenate(parts + [self._goal_half]).astype(np.float32)

    def _push_frame(self, action: np.ndarray | None) -> None:
        half = self._half_obs()
        if action is None:  # reset: the first frame repeated, zero actions
            self._frames = [half] * self.history
            self._actions = [np.zeros(self.action_dim, np.float32)] * (self.history - 1)
            return
        self._frames = (self._frames + [half])[-self.history :]
        if self.history > 1:
            self._actions = (self._actions + [action.astype(np.float32)])[-(self.history - 1) :]

    def _env_step(self, rel: np.ndarray) -> None:
        target = np.asarray(self._env.agent.position) + ACTION_SCALE * rel
        self._env.step(np.clip(target, 0.0, 512.0))

    # ------------------------------------------------------------------ the scripted pusher
    def _new_push(self) -> dict[str, Any]:
        angle = self._rng.uniform(-math.pi, math.pi)
        return {"dir": np.array([math.cos(angle), math.sin(angle)]), "offset": 55.0}

    def scripted_act(self, noise: float = 0.1) -> np.ndarray:
        """A noisy pushing action (10-d, in [-1, 1]) from the env's own generator: walk to a
        point behind the block along a random push direction, then push through it; a new
        direction with probability 0.15 per agent step; Gaussian noise of std ``noise`` per
        coordinate. It makes the goals, and is the data policy of DINO-WM pretraining."""
        if self._push is None or self._rng.random() < 0.15:
            self._push = self._new_push()
        agent = np.asarray(self._env.agent.position, dtype=np.float64)
        block = np.asarray(self._env.block.position, dtype=np.float64)
        d = self._push["dir"]
        contact = block - self._push["offset"] * d
        to_contact = contact - agent
        if np.linalg.norm(to_contact) > 20.0:
            step = to_contact / ACTION_SCALE
        else:
            step = 0.35 * d
        step = np.clip(step, -0.5, 0.5)
        acts = np.tile(step, FRAMESKIP) + noise * self._rng.standard_normal(2 * FRAMESKIP)
        return np.clip(acts, -1.0, 1.0).astype(np.float32)

    # ------------------------------------------------------------------ the contract
    def reset(self, seed: int | None = None) -> np.ndarray:
        """A new episode: a start state from gym-pusht's reset distribution and a goal 25 env
        steps of the scripted pusher away; ``seed`` re-seeds the env first."""
        if seed is not None:
            self.seed = int(seed)
            self._rng = np.random.default_rng(self.seed)
        r = self._rng
        start = np.array(
            [
                r.integers(50, 450),
                r.integers(50, 450),
                r.integers(100, 400),
                r.integers(100, 400),
                r.uniform(-np.pi, np.pi),
            ],
            dtype=np.float64,
        )
        self._env.reset(options={"reset_to_state": start})
        self._push = self._new_push()
        for _ in range(GOAL_AGENT_STEPS):
            acts = self.scripted_act().reshape(FRAMESKIP, 2)
            for rel in acts:
                self._env_step(rel)
        self._goal_state = self.state()
        self._goal_half = self._half_obs()
        self._env.reset(options={"reset_to_state": start})
        self._push = self._new_push()
        self._t = 0
        self._needs_reset = False
        self._push_frame(None)
        return self._obs()

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._check_running()
        action = check_action(self.name, action, self.action_dim)
        for rel in action.reshape(FRAMESKIP, 2).astype(np.float64):
            self._env_step(rel)
        self._t += 1
        state = self.state()
        solved = success(state, self._goal_state)
        terminated = solved and self.terminate_on_success
        truncated = (not terminated) and self._t >= self.episode_length
        self._needs_reset = terminated or truncated
        goal = self._goal_state
        info = {
            "success": float(solved),
            "t": self._t,
            "state": state,
            "goal_state": goal.copy(),
            "state_distance": float(np.linalg.norm(state[:4] - goal[:4])),
        }
        self._push_frame(action)
        return self._obs(), float(solved), terminated, truncated, info

    def get_state(self) -> dict:
        return {"name": self.name, "rng": plain_state(self._rng.bit_generator.state)}

    def set_state(self, state: dict) -> None:
        self._check_state(state)
        self._rng.bit_generator.state = state["rng"]
