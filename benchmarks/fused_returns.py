"""Do the fast paths keep the returns? Paired evaluation of a zoo victim, eager next to a fast
path, on the same episode seeds.

    python -m benchmarks.fused_returns --work-dir W [--victim walker-walk-1] [--episodes 20]
        [--fast fused] [--num-envs 10] [--threads 2]

Episode i is seeded i under both kernels, so the pairs share the initial state and the
environment's noise. The fast path's float rounding sends MPC along another trajectory after a
few steps, so only the statistics can agree, and the test is paired. Each batch of
``--num-envs`` episodes is one cell, saved atomically under ``W/``. A stopped run resumes with
the same command. The summary has the mean ± std of each path, the paired difference with its
95% t interval, the paired t-test's p, Wilcoxon's p and Welch's p. It goes to ``W/summary.json``,
and is printed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work-dir", type=Path, required=True)
    p.add_argument("--victim", default="walker-walk-1")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--fast", default="fused", choices=["fused", "compiled"])
    p.add_argument("--num-envs", type=int, default=10)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    if args.episodes < 2 or args.episodes % args.num_envs:
        p.error("--episodes must be >= 2 and a multiple of --num-envs")

    from scipy import stats

    from benchmarks.machine import machine_info, machine_line
    from swaap.evaluate import evaluate
    from swaap.metrics import paired_difference
    from swaap.utils.io import atomic_write_json, runtime_info
    from swaap.worldmodels.tdmpc2 import fused
    from swaap.worldmodels.tdmpc2.checkpoint import load_checkpoint
    from swaap.worldmodels.tdmpc2.planner import set_compile
    from swaap.zoo import manifest, resolve_checkpoint

    torch.set_num_threads(args.threads)
    model, _ = load_checkpoint(resolve_checkpoint(args.victim))
    task = manifest(args.victim)["task"]
    print(machine_line())
    args.work_dir.mkdir(parents=True, exist_ok=True)
    returns: dict[str, list[float]] = {}
    walls: dict[str, float] = {}
    for path in ("eager", args.fast):
        fused.set_fused(path == "fused")
        set_compile(path == "compiled")
        returns[path], walls[path] = [], 0.0
        starts = list(range(0, args.episodes, args.num_envs))
        for i0 in starts:
            cell_path = args.work_dir / f"{path}-{i0}.json"
            if not cell_path.exists():
                res = evaluate(model, task, episodes=args.num_envs, seed=i0, progress=True)
                cell = {
                    "returns": res["returns"],
                    "wall_time_s": res["wall_time_s"],
                    "runtime": runtime_info(),
                }
                atomic_write_json(cell, cell_path)
                print(f"{path} episodes {i0}-{i0 + args.num_envs - 1}: {res['mean']:.1f}")
            cell = json.loads(cell_path.read_text())
            returns[path] += cell["returns"]
            walls[path] += cell["wall_time_s"]
    fused.set_fused(False)
    set_compile(False)

    a, b = np.asarray(returns[args.fast]), np.asarray(returns["eager"])
    diff = paired_difference(a, b)
    summary = {
        "victim": args.victim,
        "task": task,
        "episodes": args.episodes,
        "num_envs": args.num_envs,
        "planner": {"num_samples": model.cfg.num_samples, "iterations": model.cfg.iterations},
        "machine": machine_info(),
        "fast": args.fast,
        "returns": returns,
        "wall_time_s": walls,
        "mean": {k: float(np.mean(v)) for k, v in returns.items()},
        "std": {k: float(np.std(v)) for k, v in returns.items()},
        "paired": diff,
        "wilcoxon_p": float(stats.wilcoxon(a, b).pvalue) if np.any(a != b) else 1.0,
        "welch_p": float(stats.ttest_ind(a, b, equal_var=False).pvalue),
    }
    atomic_write_json(summary, args.work_dir / "summary.json")
    print(
        f"{args.victim}, {args.episodes} paired episodes at {model.cfg.num_samples} samples: "
        f"eager {summary['mean']['eager']:.1f} ± {summary['std']['eager']:.1f}, "
        f"{args.fast} {summary['mean'][args.fast]:.1f} ± {summary['std'][args.fast]:.1f}"
    )
    print(
        f"paired difference {diff['mean']:+.1f} [{diff['mean'] - diff['ci_halfwidth']:+.1f}, "
        f"{diff['mean'] + diff['ci_halfwidth']:+.1f}] (95% t), paired t p = {diff['p_value']:.3f}, "
        f"Wilcoxon p = {summary['wilcoxon_p']:.3f}, Welch p = {summary['welch_p']:.3f}; "
        f"wall time eager {walls['eager']:.0f} s, {args.fast} {walls[args.fast]:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
