"""Evaluate a TD-MPC2 world model in the real environment, episodes run in parallel batches."""

from __future__ import annotations

import time

import numpy as np
import torch
from tqdm import tqdm

from swaap.envs import BatchedEnv
from swaap.worldmodels.tdmpc2.model import TDMPC2Model
from swaap.worldmodels.tdmpc2.planner import MPPIPlanner


@torch.no_grad()
def evaluate(
    model: TDMPC2Model,
    task: str,
    episodes: int = 10,
    seed: int = 0,
    num_envs: int | None = None,
    mpc: bool = True,
    eval_mode: bool = True,
    progress: bool = False,
) -> dict:
    """Mean, std and per-episode returns of ``model`` acting in ``task``.

    Episode i runs in an environment seeded ``seed + i``. Episodes run in batches of ``num_envs``;
    torch's RNG is forked (the caller's stream is left untouched) and re-seeded with
    ``seed + i0`` at the start of the batch whose first episode is i0, so the same seed and
    ``num_envs`` give identical returns, and any batch can be re-run on its own.
    ``mpc=False`` acts with the policy prior (its mean in eval mode)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    num_envs = min(episodes, 10) if num_envs is None else num_envs
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    device = model.device
    was_training = model.training
    model.eval()
    returns: list[float] = []
    start = time.perf_counter()
    fork_devices = []
    if device.type == "cuda":
        fork_devices = [torch.cuda.current_device() if device.index is None else device.index]
    with torch.random.fork_rng(devices=fork_devices):
        planner = MPPIPlanner(model)
        done_eps = 0
        bar = tqdm(total=episodes, desc=f"eval {task}", disable=not progress, leave=False)
        while done_eps < episodes:
            n = min(num_envs, episodes - done_eps)
            torch.manual_seed(seed + done_eps)
            env = BatchedEnv(task, n, seed=seed + done_eps)
            if env.action_dim != model.cfg.action_dim or env.obs_dim != model.cfg.obs_dim:
                raise ValueError(
                    f"model expects obs_dim={model.cfg.obs_dim}, action_dim="
                    f"{model.cfg.action_dim} but {task} has obs_dim={env.obs_dim}, "
                    f"action_dim={env.action_dim}"
                )
            obs = env.reset()
            ep_return = np.zeros(n)
            planner.reset()
            for t in range(env.episode_length):
                obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device)
                if mpc:
                    action = planner.plan(obs_t, t0=t == 0, eval_mode=eval_mode)
                else:
                    a, info = model.pi(model.encode(obs_t))
                    action = info["mean"] if eval_mode else a
                obs, reward, done, _ = env.step(action.float().cpu().numpy())
                ep_return += reward
                if done.all():
                    break
            env.close()
            returns.extend(float(r) for r in ep_return)
            done_eps += n
            bar.update(n)
        bar.close()
    model.train(was_training)
    arr = np.asarray(returns)
    return {
        "task": task,
        "episodes": episodes,
        "seed": seed,
        "num_envs": num_envs,
        "mpc": mpc,
        "eval_mode": eval_mode,
        "mean": float(arr.mean()),
        "std": float(arr.std()),
        "returns": returns,
        "wall_time_s": time.perf_counter() - start,
    }
