"""TD-MPC2's online training loop (facts §3 "Online loop"), resumable.

Seed steps of uniform random actions, then ``seed_steps`` updates at once, then one update per
environment step; evaluation every ``eval_every`` steps; a resume checkpoint (agent, optimisers,
RunningScale, replay buffer, environment and torch RNG states) at episode boundaries every
``checkpoint_every`` steps, so a stopped run loses at most that many steps.

Episodes end where the environment says (``terminated`` or ``truncated``), so they may be shorter
than the task's episode length. Evaluation and checkpoints happen at the first episode boundary
at or after each multiple of ``eval_every`` / ``checkpoint_every`` (TD-MPC2's schedule). With
DMC's fixed 500-step episodes that is the multiple itself whenever it is a multiple of 500, as
the defaults are. A termination needs an episodic agent (``agent_overrides={"episodic": True}``),
as in TD-MPC2.

**Multi-task** (``task`` lists several tasks of one embodiment): one agent with a task embedding
(``task_dim``) and one replay buffer per task; episode e runs in task e mod K (environment k
seeded ``seed + 1000 k``), and each update draws an equal share of its batch from every task's
buffer, with the task ids. Evaluation runs every task (``eval/<task>/...``; ``eval/episode_return``
is their mean). The model file lists the tasks in task-id order (``task_names``).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from swaap.envs import make_env
from swaap.evaluate import evaluate
from swaap.utils.io import (
    atomic_torch_save,
    atomic_write_json,
    check_writable,
    git_revision,
    runtime_info,
)
from swaap.utils.logging import RunLogger
from swaap.utils.rundir import open_run_dir
from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent
from swaap.worldmodels.tdmpc2.buffer import EpisodeBuffer
from swaap.worldmodels.tdmpc2.checkpoint import save_checkpoint
from swaap.worldmodels.tdmpc2.config import PretrainConfig, make_config

STATE_FORMAT = "swaap-pretrain-state"


def _episode_metrics(rows: list[dict[str, float]]) -> dict[str, float]:
    if not rows:
        return {}
    return {f"train/{k}": float(np.mean([r[k] for r in rows])) for k in rows[0]}


class _TaskBuffers:
    """One :class:`EpisodeBuffer` per task; ``sample`` draws an equal share of the batch from
    each (the first ``batch_size mod K`` tasks one more) and returns the task ids with it."""

    def __init__(self, buffers: list[EpisodeBuffer]):
        self.buffers = buffers

    @property
    def num_transitions(self) -> int:
        return sum(b.num_transitions for b in self.buffers)

    @property
    def num_added(self) -> int:
        return sum(b.num_added for b in self.buffers)

    def sample(self, batch_size: int, horizon: int):
        K = len(self.buffers)
        shares = [batch_size // K + (k < batch_size % K) for k in range(K)]
        parts = [b.sample(n, horizon) for b, n in zip(self.buffers, shares, strict=True) if n]
        obs, action, reward, terminated = (torch.cat(x, dim=1) for x in zip(*parts, strict=True))
        dev = obs.device
        task = torch.cat([torch.full((n,), k, device=dev) for k, n in enumerate(shares) if n])
        return obs, action, reward, terminated, task.long()

    def state_dict(self) -> list[dict]:
        return [b.state_dict() for b in self.buffers]

    def load_state_dict(self, states: list[dict]) -> None:
        if len(states) != len(self.buffers):
            raise ValueError(
                f"the saved state has {len(states)} task buffers, this run {len(self.buffers)}"
            )
        for b, st in zip(self.buffers, states, strict=True):
            b.load_state_dict(st)


def pretrain(cfg: PretrainConfig, resume: bool = False, progress: bool = True) -> dict:
    """Train a TD-MPC2 agent online; returns a summary (final evaluation, paths, wall time)."""
    cfg.validate()
    run_dir = cfg.resolved_run_dir()
    state_path = run_dir / "checkpoints" / "last.pt"
    check_writable(run_dir, "--run-dir", directory=True)  # now, not at the first checkpoint
    # swaap.utils.rundir's rules: a run that stopped before its first checkpoint (only its
    # config.json and first logs) has nothing to resume: --resume starts it over from step 0
    rd = open_run_dir(
        run_dir,
        kind="pretrain",
        key={},  # the agent config is compared with the checkpoint's below
        key_of=lambda rec: {} if "pretrain_config" in rec else None,
        resume=resume,
        missing_ok=False,
        started=lambda d: state_path.exists() or (d / "models" / "final.pt").exists(),
    )
    if rd.resumed and not state_path.exists():
        raise FileNotFoundError(
            f"--resume given but {run_dir} is a finished run without {state_path.name} to "
            "continue from; use --run-dir for a new run"
        )
    restart = rd.restarted  # --resume of a run stopped before its first checkpoint: start over
    if restart:
        print(
            f"note: {run_dir} has no checkpoint yet (it stopped before its first one): starting "
            "it over from step 0",
            file=sys.stderr,
        )
    resume = rd.resumed  # an empty or missing directory starts fresh

    tasks = cfg.tasks()
    K = len(tasks)
    envs = [make_env(t, seed=cfg.seed + 1000 * k) for k, t in enumerate(tasks)]
    env = envs[0]
    ell = env.episode_length
    for t, e in zip(tasks[1:], envs[1:], strict=True):
        dims = (e.obs_dim, e.action_dim, e.episode_length)
        if dims != (env.obs_dim, env.action_dim, ell):
            raise ValueError(
                f"multi-task pretraining needs tasks of one embodiment: {t} has (obs, action, "
                f"episode) dims {dims}, {tasks[0]} {(env.obs_dim, env.action_dim, ell)}"
            )
    multi = {}
    if K > 1:
        multi = dict(num_tasks=K, task_dim=cfg.task_dim, action_dims=[env.action_dim] * K)
    agent_cfg = make_config(
        env.obs_dim,
        env.action_dim,
        model_size=cfg.model_size,
        preset=cfg.preset,
        mpc=cfg.mpc,
        episode_length=ell,
        **multi,
        **cfg.agent_overrides,
    )
    seed_steps = cfg.seed_steps if cfg.seed_steps is not None else max(1000, 5 * ell)
    if seed_steps < ell:
        raise ValueError(
            f"seed_steps={seed_steps} is shorter than one episode ({ell} steps): the replay buffer "
            "would be empty when learning starts"
        )
    if seed_steps < K * ell:
        raise ValueError(
            f"seed_steps={seed_steps} is shorter than one episode of each of the {K} tasks "
            f"({K * ell} steps): a task's replay buffer would be empty when learning starts"
        )
    capacity = cfg.buffer_size or 1_000_000
    if K == 1:
        buffer = EpisodeBuffer(capacity, env.obs_dim, env.action_dim, ell, device=cfg.device)
    else:
        buffer = _TaskBuffers([
            EpisodeBuffer(-(-capacity // K), env.obs_dim, env.action_dim, ell, device=cfg.device)
            for _ in range(K)
        ])  # fmt: skip
    checkpoint_every = -(-cfg.checkpoint_every // ell) * ell
    torch.manual_seed(cfg.seed)
    agent = TDMPC2Agent(agent_cfg, device=cfg.device)
    if K > 1:
        agent.model.task_names = tasks
    meta = {
        "pretrain_config": dataclasses.asdict(cfg),
        "agent_config": agent_cfg.to_dict(),
        "task": tasks[0] if K == 1 else None,
        **({"task_names": tasks} if K > 1 else {}),
        "seed": cfg.seed,
        "git_revision": git_revision(),
        "seed_steps": seed_steps,
        "checkpoint_every": checkpoint_every,
        "runtime": runtime_info(cfg.device),  # of this attempt (a resume rewrites it)
    }

    step, wall_before, resume_step = 0, 0.0, -1
    if resume:
        state = torch.load(state_path, weights_only=True, map_location="cpu")
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"{state_path} is not a swaap pretrain state file")
        if state["agent_config"] != agent_cfg.to_dict():
            raise ValueError(
                f"cannot resume {run_dir}: the agent config differs from the one it was started "
                "with; rerun with the same options"
            )
        agent.load_state_dict(state["agent"])
        buffer.load_state_dict(state["buffer"])
        if K == 1:
            env.set_state(state["env"])
        else:
            for e, st in zip(envs, state["env"], strict=True):
                e.set_state(st)
        torch.set_rng_state(state["torch_rng"])
        if "cuda_rng" in state and agent.device.type == "cuda":
            torch.cuda.set_rng_state(state["cuda_rng"], agent.device)
        step, wall_before = int(state["step"]), float(state["wall_time_s"])
        resume_step = step
        del state
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(meta, run_dir / "config.json")
    # a restart drops the logs of the stopped attempt (rows at steps <= -1: none)
    logger = RunLogger(run_dir, resume_step=step if resume else -1 if restart else None)

    def save_state(at_step: int) -> None:
        atomic_torch_save(
            {
                "format": STATE_FORMAT,
                "step": at_step,
                "wall_time_s": wall_before + time.perf_counter() - t_start,
                "agent_config": agent_cfg.to_dict(),
                "agent": agent.state_dict(),
                "buffer": buffer.state_dict(),
                "env": env.get_state() if K == 1 else [e.get_state() for e in envs],
                "torch_rng": torch.get_rng_state(),
                **(
                    {"cuda_rng": torch.cuda.get_rng_state(agent.device)}
                    if agent.device.type == "cuda"
                    else {}
                ),
            },
            state_path,
        )

    from swaap.envs.registry import has_success

    with_success = has_success(tasks[0])  # Meta-World, MyoSuite, ManiSkill (not DMC)

    def run_eval(at_step: int) -> dict:
        if K == 1:
            res = evaluate(
                agent.model, tasks[0], cfg.eval_episodes, cfg.eval_seed, mpc=cfg.eval_mpc
            )
            logger.log(
                {
                    "eval/episode_return": res["mean"],
                    "eval/episode_return_std": res["std"],
                    **({"eval/success_rate": res["success_rate"]} if with_success else {}),
                    "eval/wall_time_s": res["wall_time_s"],
                },
                at_step,
            )
            return res
        per = {
            t: evaluate(agent.model, t, cfg.eval_episodes, cfg.eval_seed, mpc=cfg.eval_mpc)
            for t in tasks
        }
        row = {"eval/episode_return": float(np.mean([r["mean"] for r in per.values()]))}
        for t, r in per.items():
            row[f"eval/{t}/episode_return"] = r["mean"]
            if with_success:
                row[f"eval/{t}/success_rate"] = r["success_rate"]
        row["eval/wall_time_s"] = float(sum(r["wall_time_s"] for r in per.values()))
        logger.log(row, at_step)
        return {"mean": row["eval/episode_return"], "tasks": per}

    t_start = time.perf_counter()
    last_eval: dict | None = None
    bar = tqdm(
        total=cfg.steps,
        initial=step,
        desc="pretrain",
        disable=not progress,
        unit="step",
        mininterval=1.0 if sys.stderr.isatty() else 30.0,
    )
    obs_ep: list[np.ndarray] = []
    act_ep: list[np.ndarray] = []
    rew_ep: list[float] = []
    term_ep: list[float] = []
    update_rows: list[dict[str, float]] = []
    obs = None
    k = 0  # the task of the current episode (multi-task)
    last_success = 0.0
    done, t, last_boundary = True, 0, step  # the loop starts (or resumes) at a boundary

    def crossed(every: int) -> bool:  # a multiple of `every` in (last_boundary, step]
        return step // every > last_boundary // every

    while True:
        if done:  # episode boundary
            if obs_ep:
                (buffer if K == 1 else buffer.buffers[k]).add(
                    torch.as_tensor(np.stack(obs_ep)),
                    torch.as_tensor(np.stack(act_ep)),
                    torch.as_tensor(np.asarray(rew_ep, dtype=np.float32)),
                    torch.as_tensor(np.asarray(term_ep, dtype=np.float32)),
                )
                logger.log(
                    {
                        **({"train/task": float(k)} if K > 1 else {}),
                        "train/episode_return": float(np.sum(rew_ep)),
                        **({"train/episode_success": last_success} if with_success else {}),
                        "train/buffer_transitions": buffer.num_transitions,
                        "train/wall_time_s": wall_before + time.perf_counter() - t_start,
                        **_episode_metrics(update_rows),
                    },
                    step,
                )
                bar.set_postfix(ret=f"{np.sum(rew_ep):.1f}")
                obs_ep, act_ep, rew_ep, term_ep, update_rows = [], [], [], [], []
            resumed_here = step == resume_step  # eval and checkpoint were done before the stop
            if cfg.eval_every and (step == 0 or crossed(cfg.eval_every)) and step < cfg.steps:
                if not resumed_here:
                    last_eval = run_eval(step)
            if step > 0 and (crossed(checkpoint_every) or step >= cfg.steps):
                if not resumed_here:
                    save_state(step)
            if step >= cfg.steps:
                break
            if K > 1:  # episodes go to the tasks in turn (resumes: from the buffers' count)
                k = buffer.num_added % K
                env = envs[k]
            obs = env.reset()
            obs_ep, done, t, last_boundary = [obs], False, 0, step
        if step <= seed_steps:
            action = env.rand_act()
        else:
            task_k = k if K > 1 else None
            action = agent.act(obs, t0=t == 0, eval_mode=False, task=task_k).cpu().numpy()
        obs, reward, terminated, truncated, info = env.step(action)
        last_success = float(info.get("success", 0.0))
        if terminated and not agent_cfg.episodic:
            raise ValueError(
                f"{env.name} terminated an episode at step {t + 1}, but the agent is not "
                'episodic: pass agent_overrides={"episodic": True} (TD-MPC2\'s episodic=true)'
            )
        done = terminated or truncated
        t += 1
        obs_ep.append(obs)
        act_ep.append(action.astype(np.float32))
        rew_ep.append(reward)
        term_ep.append(float(terminated))
        if step >= seed_steps:
            for _ in range(seed_steps if step == seed_steps else 1):
                batch = buffer.sample(agent_cfg.batch_size, agent_cfg.horizon)
                if K == 1:
                    update_rows.append(agent.update(*batch))
                else:
                    update_rows.append(agent.update(*batch[:4], task=batch[4]))
        step += 1
        bar.update(1)
        if t >= ell and not done:
            raise RuntimeError(f"{env.name} ran past its episode_length ({ell}) without ending")
    bar.close()

    final = run_eval(step)
    wall = wall_before + time.perf_counter() - t_start
    model_path = run_dir / "models" / "final.pt"
    save_checkpoint(
        model_path,
        agent.model,
        tasks[0] if K == 1 else None,
        extra={"train": {"steps": step, "seed": cfg.seed, "wall_time_s": wall}},
    )
    summary = {
        "run_dir": str(run_dir),
        "model": str(model_path),
        "steps": step,
        "wall_time_s": wall,
        "final_eval": final,
        "last_periodic_eval": last_eval,
    }
    atomic_write_json(summary, run_dir / "summary.json")
    logger.close()
    return summary


def export_model(run_dir: str | Path, out: str | Path, overwrite: bool = False) -> Path:
    """Write the model of a run's last resume checkpoint (``checkpoints/last.pt``) as a model
    checkpoint, so a run still in progress can be evaluated or attacked."""
    run_dir, out = Path(run_dir), Path(out)
    state_path = run_dir / "checkpoints" / "last.pt"
    if not state_path.exists():
        raise FileNotFoundError(f"{state_path} does not exist")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True to replace it")
    state = torch.load(state_path, weights_only=True, map_location="cpu")
    if state.get("format") != STATE_FORMAT:
        raise ValueError(f"{state_path} is not a swaap pretrain state file")
    from swaap.worldmodels.tdmpc2.config import TDMPC2Config
    from swaap.worldmodels.tdmpc2.model import TDMPC2Model

    cfg = TDMPC2Config.from_dict(state["agent_config"]).validate()
    model = TDMPC2Model(cfg)
    model.load_state_dict(state["agent"]["model"])
    meta = json.loads((run_dir / "config.json").read_text())
    if meta.get("task_names"):
        model.task_names = meta["task_names"]
    return save_checkpoint(
        out,
        model,
        meta["task"],
        extra={
            "train": {
                "steps": int(state["step"]),
                "seed": int(meta["seed"]),
                "wall_time_s": float(state["wall_time_s"]),
                "exported_from": str(state_path),
            }
        },
    )
