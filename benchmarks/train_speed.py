"""Environment steps per second of ``swaap pretrain``'s learning loop, eager next to the fused
kernels (``swaap --fused``), measured in the same run.

    python -m benchmarks.train_speed [--size 1] [--task walker-walk] [--steps 30] [--threads 1]

Each measured step is one step of the loop in :func:`swaap.worldmodels.tdmpc2.trainer.pretrain`
after the seed steps, made of the same parts:
- the agent acts: MPPI at the preset's 512 samples, or the policy prior with ``--no-mpc``;
- the real environment steps;
- a batch of 256 sub-trajectories of horizon 3 is drawn from the replay buffer;
- ``TDMPC2Agent.update`` runs once (world model, Q ensemble, policy, target Qs).

The buffer holds 4 random episodes, and the agent is a fresh size-``--size`` agent from the
``cpu`` preset. Both kernels run from the same torch seed. The ratio is each row's steps per
second over eager's for the same acting mode.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch


def run(size: str, task: str, steps: int, mpc: bool, kernels: str) -> dict:
    from swaap.envs import make_env
    from swaap.worldmodels.tdmpc2 import fused
    from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent
    from swaap.worldmodels.tdmpc2.buffer import EpisodeBuffer
    from swaap.worldmodels.tdmpc2.config import make_config

    fused.set_fused(kernels == "fused")
    env = make_env(task, seed=1)
    cfg = make_config(env.obs_dim, env.action_dim, model_size=size, preset="cpu")
    cfg.mpc = mpc
    torch.manual_seed(1)
    agent = TDMPC2Agent(cfg)
    ell = env.episode_length
    buffer = EpisodeBuffer(10 * ell, env.obs_dim, env.action_dim, ell)
    for _ in range(4):
        obs, acts, rews = [env.reset()], [], []
        for _ in range(ell):
            a = env.rand_act()
            o, r, _, _, _ = env.step(a)
            obs.append(o), acts.append(a), rews.append(r)
        buffer.add(
            torch.as_tensor(np.stack(obs)),
            torch.as_tensor(np.stack(acts)),
            torch.as_tensor(np.asarray(rews, dtype=np.float32)),
        )
    obs = env.reset()

    def one_step(t: int) -> None:
        nonlocal obs
        action = agent.act(obs, t0=t == 0, eval_mode=False).cpu().numpy()
        obs, *_ = env.step(action)
        agent.update(*buffer.sample(cfg.batch_size, cfg.horizon))

    for t in range(3):  # warm-up
        one_step(t)
    t0 = time.perf_counter()
    for t in range(3, 3 + steps):
        one_step(t)
    wall = time.perf_counter() - t0
    fused.set_fused(False)
    return {
        "acting": "mpc" if mpc else "prior",
        "kernels": kernels,
        "steps": steps,
        "wall_s": wall,
        "steps_per_s": steps / wall,
        "num_samples": cfg.num_samples,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="1")
    p.add_argument("--task", default="walker-walk")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--acting", nargs="+", default=["mpc", "prior"], choices=["mpc", "prior"])
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = p.parse_args(argv)

    from benchmarks.machine import machine_line, save_rows

    torch.set_num_threads(args.threads)
    print(machine_line())
    print(
        f"swaap pretrain loop, {args.task}, size {args.size} (cpu preset), batch 256, horizon 3; "
        f"{args.steps} steps after 3 warm-up steps"
    )
    header = f"{'acting':>6} {'kernels':>7} {'ms/step':>8} {'steps/s':>8} {'ratio':>6}"
    print(header)
    print("-" * len(header))
    rows = []
    for acting in args.acting:
        base = None
        for kernels in ("eager", "fused"):
            r = run(args.size, args.task, args.steps, acting == "mpc", kernels)
            base = base or r["steps_per_s"]
            r["ratio_vs_eager"] = r["steps_per_s"] / base
            rows.append(r)
            print(
                f"{r['acting']:>6} {kernels:>7} {r['wall_s'] / r['steps'] * 1e3:8.1f} "
                f"{r['steps_per_s']:8.2f} {r['ratio_vs_eager']:6.2f}"
            )
            sys.stdout.flush()
    print("ratio = steps/s over eager's with the same acting; target >= 2")
    save_rows(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
