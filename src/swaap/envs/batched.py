"""``num_envs`` copies of one task, of any registered suite, stepped together in-process."""

from __future__ import annotations

import numpy as np

__all__ = ["BatchedEnv"]


class BatchedEnv:
    """``num_envs`` copies of a task seeded ``seed, seed+1, ...``, stepped together.

    ``step`` returns ``(obs (n, O), reward (n,), terminated (n,), truncated (n,), infos)``.
    Copies whose episodes end early (a termination) stop there: until the next ``reset`` they
    are not stepped again, and their rows repeat the last observation with reward 0,
    ``terminated`` and ``truncated`` False and ``info {"finished": True}``; ``finished`` is
    the mask of such copies. DMC copies all end together at the time limit.
    """

    def __init__(self, name: str, num_envs: int, seed: int = 0):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.seed = int(seed)
        from swaap.envs.registry import make_env

        self.envs = [make_env(name, seed=self.seed + i) for i in range(self.num_envs)]
        first = self.envs[0]
        self.name = first.name
        self.episode_length = int(first.episode_length)
        self.discount = float(first.discount)
        self.obs_dim = first.obs_dim
        self.action_dim = first.action_dim
        if hasattr(first, "action_repeat"):
            self.action_repeat = first.action_repeat
        self.finished = np.zeros(self.num_envs, dtype=bool)
        self._last_obs: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        self._last_obs = np.stack([env.reset() for env in self.envs])
        self.finished[:] = False
        return self._last_obs

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, self.action_dim):
            raise ValueError(
                f"{self.name}: expected actions of shape ({self.num_envs}, {self.action_dim}), "
                f"got {actions.shape}"
            )
        if self._last_obs is None:
            raise RuntimeError(f"{self.name}: step() called before reset()")
        obs = self._last_obs.copy()
        reward = np.zeros(self.num_envs, dtype=np.float64)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict] = [{"finished": True} for _ in range(self.num_envs)]
        for i, (env, a) in enumerate(zip(self.envs, actions, strict=True)):
            if self.finished[i]:
                continue
            obs[i], reward[i], terminated[i], truncated[i], infos[i] = env.step(a)
        self.finished |= terminated | truncated
        self._last_obs = obs
        return obs, reward, terminated, truncated, infos

    def rand_act(self) -> np.ndarray:
        return np.stack([env.rand_act() for env in self.envs])

    def get_state(self) -> dict:
        return {"name": self.name, "envs": [env.get_state() for env in self.envs]}

    def set_state(self, state: dict) -> None:
        if len(state["envs"]) != self.num_envs:
            raise ValueError(f"state has {len(state['envs'])} envs, expected {self.num_envs}")
        for env, s in zip(self.envs, state["envs"], strict=True):
            env.set_state(s)

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def __len__(self) -> int:
        return self.num_envs

    def __repr__(self) -> str:
        return f"BatchedEnv({self.name!r}, num_envs={self.num_envs}, seed={self.seed})"
