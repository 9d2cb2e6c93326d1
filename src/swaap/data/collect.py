"""Rolling out a world-model agent in the real environment, and collecting datasets from it.

:func:`rollout` is the one loop behind evaluation, δ_m and dataset collection: episodes run in
batches of ``num_envs`` parallel environments; episode i is seeded ``seed + i``; torch's RNG is
forked and re-seeded ``seed + i0`` at the start of the batch whose first episode is i0, so a
batch is reproducible on its own. Random-action replacement (the paper's 3% for data
collection) draws from its own numpy generator, so it does not disturb the planner's stream.

Episodes may end early (a termination) and have any length up to the task's episode length: an
ended episode records nothing more while the rest of its batch runs on, and each episode's
return, length and success (``info["success"]`` at its last step, as TD-MPC2 scores it) are
returned.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from swaap.data.dataset import TransitionDataset
from swaap.envs import BatchedEnv, episode_length, parse_task_name


def _check_dims(model, env: BatchedEnv, task: str) -> None:
    spec = model.spec
    if spec.multitask:  # TD-MPC2's multi-task wrapper: obs zero-padded, actions sliced
        if env.action_dim > spec.action_dim or env.obs_dim > spec.obs_dim:
            raise ValueError(
                f"multi-task model takes obs_dim <= {spec.obs_dim}, action_dim <= "
                f"{spec.action_dim} but {task} has obs_dim={env.obs_dim}, "
                f"action_dim={env.action_dim}"
            )
        return
    if env.action_dim != spec.action_dim or env.obs_dim != spec.obs_dim:
        raise ValueError(
            f"model expects obs_dim={spec.obs_dim}, action_dim={spec.action_dim} but "
            f"{task} has obs_dim={env.obs_dim}, action_dim={env.action_dim}"
        )


def task_id(model, task: str) -> int | None:
    """The task id of ``task`` in a multi-task model (None for a single-task one): its index in
    the model's task list (``model.task_names``: TD-MPC2's mt30 / mt80 for official files)."""
    if not model.spec.multitask:
        return None
    names = getattr(model, "task_names", None)
    if not names:
        raise ValueError(
            "this multi-task model has no task names, so no task id for "
            f"{task!r}: load it with task_names=[...] in task-id order"
        )
    canon = parse_task_name(task)
    for i, n in enumerate(names):
        try:
            if parse_task_name(n) == canon:
                return i
        except ValueError:  # a task of its set that no suite here runs (TD-MPC2's custom DMC)
            continue
    raise ValueError(
        f"{task!r} is not one of this multi-task model's {len(names)} tasks ({', '.join(names)})"
    )


@torch.no_grad()
def rollout(
    model,
    task: str,
    episodes: int,
    seed: int = 0,
    num_envs: int | None = None,
    mpc: bool = True,
    eval_mode: bool = True,
    random_action_prob: float = 0.0,
    record: bool = False,
    planner_overrides: dict | None = None,
    progress: bool = False,
    desc: str | None = None,
    workers: int = 1,
    max_steps: int | None = None,
    resume_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` episodes of ``model`` acting in ``task``.

    ``mpc`` plans with MPPI (``planner_overrides`` changes its samples, iterations ...), else
    the policy prior acts (its mean in eval mode). With probability ``random_action_prob`` an
    action is replaced by a uniform random one. Returns ``returns``, ``lengths`` and
    ``successes`` (per episode), and with ``record`` the transitions as numpy arrays (obs,
    action, reward, next_obs, done, terminal, episode, step; ``done`` marks an episode's last
    transition, ``terminal`` a termination).

    ``workers`` > 1 runs the batches of ``num_envs`` episodes in that many processes, which
    share this process's torch threads (at least one each). Each batch is seeded as above, so
    the returns are the serial run's with the same ``num_envs``. They can differ bitwise when a
    worker runs fewer threads than the serial run did. ``max_steps`` ends every episode after
    that many agent steps; benchmarks use it, and its returns are partial.

    ``resume_dir`` saves each finished batch there (atomically, with the model's sha256 and
    the call's settings) and, on a later call with the same arguments, loads the batches found
    instead of running them again: an interrupted evaluation resumes at its first unfinished
    batch with the returns of an uninterrupted one (each batch is seeded on its own). A saved
    batch of another model or other settings is refused."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not 0 <= random_action_prob <= 1:
        raise ValueError(f"random_action_prob must be in [0, 1], got {random_action_prob}")
    num_envs = min(episodes, 10) if num_envs is None else num_envs
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    tid = task_id(model, task)
    if tid is not None and record:
        raise ValueError(
            "a multi-task model is evaluated for its returns only: recorded transitions "
            "(δ_m, datasets) need a single-task model"
        )
    if workers > 1 and model.device.type != "cpu":
        raise ValueError(f"workers > 1 runs CPU processes; the model is on {model.device}")
    if workers > 1 and episodes > num_envs:
        return _rollout_workers(
            model, task, episodes, seed, num_envs, workers,
            dict(mpc=mpc, eval_mode=eval_mode, random_action_prob=random_action_prob,
                 record=record, planner_overrides=planner_overrides, max_steps=max_steps,
                 resume_dir=resume_dir),
        )  # fmt: skip
    device = model.device
    was_training = model.training
    model.eval()
    parts: list[dict[str, Any]] = []
    start = time.perf_counter()
    fork_devices = []
    if device.type == "cuda":
        fork_devices = [torch.cuda.current_device() if device.index is None else device.index]
    ident = None
    if resume_dir is not None:
        ident = _batch_identity(model, task, mpc, eval_mode, random_action_prob, record,
                                planner_overrides, max_steps)  # fmt: skip
    with torch.random.fork_rng(devices=fork_devices):
        planner = model.make_planner(planner_overrides) if mpc else None
        done_eps = 0
        bar = tqdm(
            total=episodes * episode_length(task),
            desc=desc or f"rollout {task}",
            disable=not progress,
            leave=False,
            unit="step",
            mininterval=2.0,
        )
        while done_eps < episodes:
            n = min(num_envs, episodes - done_eps)
            part = None
            if resume_dir is not None:
                path = Path(resume_dir) / f"batch-seed{seed + done_eps}-n{n}.pt"
                part = _load_batch(path, ident)
            if part is None:
                t_batch = time.perf_counter()
                part = _run_batch(
                    model, planner, task, tid, n, seed + done_eps, eval_mode,
                    random_action_prob, record, max_steps, bar,
                )  # fmt: skip
                part["wall_time_s"] = time.perf_counter() - t_batch
                if resume_dir is not None:
                    _save_batch(path, ident, part)
            else:
                bar.update(n * episode_length(task))
            parts.append({**part, "first_episode": done_eps})
            done_eps += n
        bar.close()
    model.train(was_training)
    out: dict[str, Any] = {
        "returns": [r for p in parts for r in p["returns"]],
        "lengths": [n for p in parts for n in p["lengths"]],
        "successes": [x for p in parts for x in p["successes"]],
        "random_actions": sum(p["random_actions"] for p in parts),
        "wall_time_s": time.perf_counter() - start,
    }
    if resume_dir is not None:  # the batches' own times, resumed ones included
        out["batch_wall_time_s"] = float(sum(p["wall_time_s"] for p in parts))
        out["resumed_batches"] = sum(bool(p.get("resumed")) for p in parts)
    if record:
        for p in parts:  # a batch numbers its episodes from 0
            p["rec"] = {**p["rec"], "episode": p["rec"]["episode"] + p["first_episode"]}
        arrays = {k: np.concatenate([p["rec"][k] for p in parts]) for k in REC_KEYS}
        order = np.lexsort((arrays["step"], arrays["episode"]))  # episode-major order
        out["transitions"] = {k: v[order] for k, v in arrays.items()}
    return out


REC_KEYS = ("obs", "action", "reward", "next_obs", "done", "terminal", "episode", "step")
BATCH_FIELDS = ("returns", "lengths", "successes", "random_actions", "wall_time_s")
"""What a saved batch holds besides its identity and its recorded transitions."""


def _run_batch(
    model, planner, task, tid, n, seed, eval_mode, random_action_prob, record, max_steps, bar,
) -> dict[str, Any]:  # fmt: skip
    """One batch of :func:`rollout`: ``n`` episodes side by side, seeded ``seed`` (torch,
    numpy) and ``seed + j`` (episode j's env), its episodes numbered 0 .. n - 1. It depends
    on nothing else, so a saved batch stands in for any call that reaches the same seed."""
    device = model.device
    rec: dict[str, list[np.ndarray]] = {k: [] for k in REC_KEYS}
    random_actions = 0
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = BatchedEnv(task, n, seed=seed)
    _check_dims(model, env, task)
    obs = env.reset()
    ep_return = np.zeros(n)
    ep_length = np.zeros(n, dtype=np.int64)
    ep_success = np.zeros(n)
    alive = np.ones(n, dtype=bool)
    if planner is not None:
        planner.reset()
    for t in range(env.episode_length if max_steps is None else max_steps):
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device)
        if tid is not None and obs_t.shape[-1] < model.spec.obs_dim:  # zero-padded
            obs_t = torch.nn.functional.pad(obs_t, (0, model.spec.obs_dim - obs.shape[-1]))
        if planner is not None:
            if tid is None:
                action = planner.plan(obs_t, t0=t == 0, eval_mode=eval_mode)
            else:
                action = planner.plan(obs_t, t0=t == 0, eval_mode=eval_mode, task=tid)
        else:
            a, info = model.pi(model.encode(obs_t, tid), tid)
            action = info["mean"] if eval_mode else a
        action = action.float().cpu().numpy()[:, : env.action_dim]
        if random_action_prob > 0:
            swap = rng.random(n) < random_action_prob
            if swap.any():
                action[swap] = rng.uniform(-1, 1, size=(int(swap.sum()), action.shape[1]))
                random_actions += int(swap.sum())
        next_obs, reward, terminated, truncated, infos = env.step(action)
        done = terminated | truncated
        ep_return += reward * alive
        ep_length += alive
        idx = np.flatnonzero(alive)
        ep_success[idx] = [float(infos[i].get("success", 0.0)) for i in idx]
        if record:
            rec["obs"].append(obs[idx])
            rec["action"].append(action[idx])
            rec["reward"].append(reward[idx])
            rec["next_obs"].append(next_obs[idx])
            last = t == env.episode_length - 1 or t + 1 == max_steps
            rec["done"].append(done[idx] | last)
            rec["terminal"].append(terminated[idx])
            rec["episode"].append(idx)
            rec["step"].append(np.full(idx.size, t))
        alive &= ~done
        obs = next_obs
        bar.update(n)
        if not alive.any():
            break
    env.close()
    part: dict[str, Any] = {
        "returns": [float(r) for r in ep_return],
        "lengths": [int(x) for x in ep_length],
        "successes": [float(x) for x in ep_success],
        "random_actions": random_actions,
    }
    if record:
        part["rec"] = {k: np.concatenate(v) for k, v in rec.items()}
    return part


def _batch_identity(model, task, mpc, eval_mode, random_action_prob, record, overrides,
                    max_steps) -> dict[str, Any]:  # fmt: skip
    """What a saved batch must have been run with to stand in for a fresh one: the call's
    settings and the sha256 of the model's parameters and buffers."""
    h = hashlib.sha256()
    for name, v in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(v.detach().float().cpu().contiguous().numpy().tobytes())
    return {
        "task": task, "mpc": bool(mpc), "eval_mode": bool(eval_mode),
        "random_action_prob": float(random_action_prob), "record": bool(record),
        "planner_overrides": json.dumps(overrides or {}, sort_keys=True, default=str),
        "max_steps": max_steps, "model_sha256": h.hexdigest(),
    }  # fmt: skip


def _save_batch(path: Path, ident: dict[str, Any], part: dict[str, Any]) -> None:
    from swaap.utils.io import atomic_torch_save

    blob = {"identity": json.dumps(ident, sort_keys=True), **{k: part[k] for k in BATCH_FIELDS}}
    if "rec" in part:
        blob["rec"] = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in part["rec"].items()}
    atomic_torch_save(blob, path)


def _load_batch(path: Path, ident: dict[str, Any]) -> dict[str, Any] | None:
    """A batch saved by an earlier, interrupted call with the same settings, else None (a file
    from other settings is refused: it would silently mix two evaluations)."""
    if not path.exists():
        return None
    blob = torch.load(path, weights_only=True)
    if blob.get("identity") != json.dumps(ident, sort_keys=True):
        raise ValueError(
            f"{path} holds a batch of another rollout (other model or settings); delete "
            f"{path.parent} to start this one afresh"
        )
    part = {k: blob[k] for k in BATCH_FIELDS}
    if "rec" in blob:
        part["rec"] = {k: v.numpy() for k, v in blob["rec"].items()}
        if "first_episode" in blob:  # the first files numbered episodes within the whole call
            part["rec"]["episode"] = part["rec"]["episode"] - int(blob["first_episode"])
    part["resumed"] = True
    return part


def _worker_batch(model, task: str, n: int, seed: int, threads: int, flags: dict, kw: dict):
    """One batch of :func:`rollout` in a worker process (spawned: nothing inherited)."""
    from swaap.worldmodels.registry import set_acceleration

    torch.set_num_threads(threads)
    set_acceleration(**flags)
    return rollout(model, task, n, seed=seed, num_envs=n, **kw)


def _rollout_workers(model, task, episodes, seed, num_envs, workers, kw) -> dict[str, Any]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from swaap.worldmodels.registry import acceleration

    starts = list(range(0, episodes, num_envs))
    workers = min(workers, len(starts))
    threads = max(1, torch.get_num_threads() // workers)
    flags = acceleration()
    start = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [
            pool.submit(
                _worker_batch,
                model,
                task,
                min(num_envs, episodes - i0),
                seed + i0,
                threads,
                flags,
                kw,
            )  # fmt: skip
            for i0 in starts
        ]
        parts = [f.result() for f in futures]
    out: dict[str, Any] = {
        "returns": [r for p in parts for r in p["returns"]],
        "lengths": [n for p in parts for n in p["lengths"]],
        "successes": [x for p in parts for x in p["successes"]],
        "random_actions": sum(p["random_actions"] for p in parts),
        "wall_time_s": time.perf_counter() - start,
        "workers": workers,
    }
    if kw["record"]:
        for i0, p in zip(starts, parts, strict=True):
            p["transitions"]["episode"] = p["transitions"]["episode"] + i0
        out["transitions"] = {
            k: np.concatenate([p["transitions"][k] for p in parts]) for k in parts[0]["transitions"]
        }
    return out


@torch.no_grad()
def encode_all(model, obs: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """z = enc(obs) in chunks, on the model's device, returned on the CPU."""
    out = []
    for i in range(0, obs.shape[0], chunk):
        out.append(model.encode(obs[i : i + chunk].to(model.device)).float().cpu())
    return torch.cat(out)


def to_dataset(
    model, transitions: dict[str, np.ndarray], meta: dict[str, Any]
) -> TransitionDataset:
    """Recorded numpy transitions -> a :class:`TransitionDataset` with latents from ``model``."""
    obs = torch.as_tensor(transitions["obs"], dtype=torch.float32)
    next_obs = torch.as_tensor(transitions["next_obs"], dtype=torch.float32)
    done = torch.as_tensor(transitions["done"], dtype=torch.bool)
    terminal = transitions.get("terminal")  # recordings without it: DMC, which never terminates
    return TransitionDataset(
        obs=obs,
        z=encode_all(model, obs),
        action=torch.as_tensor(transitions["action"], dtype=torch.float32),
        reward=torch.as_tensor(transitions["reward"], dtype=torch.float32),
        next_obs=next_obs,
        next_z=encode_all(model, next_obs),
        done=done,
        terminal=(
            torch.zeros_like(done)
            if terminal is None
            else torch.as_tensor(terminal, dtype=torch.bool)
        ),
        episode=torch.as_tensor(transitions["episode"], dtype=torch.long),
        step=torch.as_tensor(transitions["step"], dtype=torch.long),
        meta=meta,
    ).validate()


def collect_dataset(
    model,
    task: str,
    transitions: int,
    seed: int = 0,
    random_action_prob: float = 0.03,
    mpc: bool = True,
    num_envs: int = 10,
    planner_overrides: dict | None = None,
    progress: bool = True,
    victim: str | None = None,
) -> TransitionDataset:
    """Roll out the clean agent (eval-mode MPC, or the prior's mean with ``mpc=False``) with a
    ``random_action_prob`` chance per step of a uniform random action, and keep the first
    ``transitions`` transitions (whole episodes are collected: ceil(transitions / 500) of them
    for DMControl; where episodes end early, more episodes follow, episode i still seeded
    ``seed + i``, until there are enough). ``victim`` (e.g. the checkpoint's sha256) goes into
    the metadata."""
    if transitions < 1:
        raise ValueError(f"transitions must be >= 1, got {transitions}")
    ell = episode_length(task)
    episodes, parts, have = 0, [], 0
    res: dict[str, Any] = {"returns": [], "lengths": [], "random_actions": 0, "wall_time_s": 0.0}
    while have < transitions:
        more = -(-(transitions - have) // ell)
        part = rollout(
            model,
            task,
            more,
            seed=seed + episodes,
            num_envs=min(num_envs, more),
            mpc=mpc,
            eval_mode=True,
            random_action_prob=random_action_prob,
            record=True,
            planner_overrides=planner_overrides,
            progress=progress,
            desc=f"collect {transitions} transitions",
        )
        part["transitions"]["episode"] = part["transitions"]["episode"] + episodes
        parts.append(part["transitions"])
        for k in ("returns", "lengths", "random_actions", "wall_time_s"):
            res[k] += part[k]
        episodes += more
        have += len(part["transitions"]["obs"])
    tr = {k: np.concatenate([p[k] for p in parts])[:transitions] for k in parts[0]}
    meta = {
        "task": parse_task_name(task),
        "seed": seed,
        "random_action_prob": random_action_prob,
        "policy": "mpc" if mpc else "prior",
        "planner_overrides": planner_overrides or {},
        "episodes": episodes,
        "episode_returns": res["returns"],
        **({"episode_lengths": res["lengths"]} if min(res["lengths"]) < ell else {}),
        "random_actions": res["random_actions"],
        "wall_time_s": res["wall_time_s"],
        "victim": victim,
    }
    return to_dataset(model, tr, meta)
