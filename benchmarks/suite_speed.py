"""Agent steps per second of each suite's environments under random actions, next to DMC's,
measured in the same run (issue 21: what a victim in each suite costs to collect and evaluate).

    python -m benchmarks.suite_speed [--steps 300] [--tasks walker-walk mw-drawer-close ...]
        [--json benchmarks/results/suite_speed.json]

Each task steps one environment through whole episodes (``make_env``, the adapter a victim
uses, action repeats included) for ``--steps`` agent steps, with uniform random actions; a
suite whose package (or, for ManiSkill3, Vulkan device) is missing is reported and skipped. The
ratio is each task's steps per second over the first task's.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from benchmarks.machine import machine_line, save_rows

DEFAULT_TASKS = [
    "walker-walk",
    "mw-drawer-close",
    "mw-push",
    "myo-reach",
    "myo-key-turn",
    "push-cube",
]


def measure(task: str, steps: int, seed: int = 0) -> dict:
    from swaap.envs import make_env

    env = make_env(task, seed=seed)
    try:
        env.reset()
        episodes, t0 = 1, time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.rand_act())
            if terminated or truncated:
                env.reset()
                episodes += 1
        dt = time.perf_counter() - t0
    finally:
        env.close()
    return {
        "task": task,
        "steps": steps,
        "episodes": episodes,
        "seconds": dt,
        "steps_per_s": steps / dt,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--tasks", nargs="+", default=DEFAULT_TASKS)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    print(machine_line())
    rows, ref = [], None
    print(f"| task | agent steps/s | ratio to {args.tasks[0]} | episodes |")
    print("|---|---|---|---|")
    for task in args.tasks:
        try:
            r = measure(task, args.steps)
        except (ImportError, ValueError) as e:  # a missing suite package is a one-line error
            print(f"| {task} | skipped: {str(e).splitlines()[0][:90]} | | |")
            continue
        ref = ref or r["steps_per_s"]
        r["ratio"] = r["steps_per_s"] / ref
        rows.append(r)
        print(f"| {task} | {r['steps_per_s']:.0f} | {r['ratio']:.2f} | {r['episodes']} |")
    save_rows(args.json, rows)


if __name__ == "__main__":
    main()
