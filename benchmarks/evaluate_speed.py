"""Agent steps per second of ``swaap evaluate`` on a zoo victim: today's eager path next to the
fast paths, measured in the same run on the same machine.

    python -m benchmarks.evaluate_speed [--victim walker-walk-1] [--steps 40] [--threads 2]
        [--modes eager fused eager-w2 fused-w2 compiled]

Every mode runs the real evaluation loop (:func:`swaap.data.collect.rollout`): MPPI with the
victim's own planner (512 samples, 6 iterations, horizon 3), the real MuJoCo environments, and
10 episodes side by side, each cut after ``--steps`` agent steps. The modes are:

- ``eager``: one process, 10 envs, ``--threads`` torch threads. This is today's path and the
  reference.
- ``fused``: the same, with the fused LayerNorm + Mish / SimNorm kernels (``swaap --fused``).
- ``*-w2``: 2 worker processes, each running 5 envs on ``--threads`` / 2 threads.
- ``compiled``: ``swaap --compile`` (torch.compile of the value estimate). Its compile time is
  not counted.
- ``MODE@N`` (``eager@2``, ``fused@5``): a single-process mode with the episodes run N side by
  side, in batches one after another, as ``evaluation.num_envs: N`` runs them; a batch that
  finished is saved and survives an interruption, so smaller batches lose less.

The ratio is each mode's steps per second over eager's. Returns are partial (``--steps``), so
only throughput is compared; ``benchmarks/fused_returns.py`` compares returns.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

MODES = ("eager", "fused", "eager-w2", "fused-w2", "compiled")


def parse_mode(mode: str) -> tuple[str, int | None]:
    """``fused@2`` -> ("fused", 2); a plain mode has no batch size."""
    base, _, n = mode.partition("@")
    if base not in MODES or (n and (not n.isdigit() or int(n) < 1 or base.endswith("-w2"))):
        raise ValueError(
            f"mode {mode!r}: expected one of {', '.join(MODES)}, or a single-process one "
            "with @N (episodes side by side), e.g. fused@2"
        )
    return base, int(n) if n else None


def run_mode(model, task: str, mode: str, steps: int, episodes: int) -> dict:
    from swaap.data.collect import rollout
    from swaap.worldmodels.tdmpc2 import fused
    from swaap.worldmodels.tdmpc2.planner import set_compile

    base, batch = parse_mode(mode)
    fused.set_fused(base.startswith("fused"))
    set_compile(base == "compiled")
    workers = 2 if base.endswith("-w2") else 1
    num_envs = batch or episodes // workers
    if base == "compiled":  # compile outside the timed run: one short rollout of the same shape
        rollout(model, task, num_envs, num_envs=num_envs, max_steps=2)
    t = time.perf_counter()
    res = rollout(model, task, episodes, num_envs=num_envs, workers=workers, max_steps=steps)
    wall = time.perf_counter() - t
    fused.set_fused(False)
    set_compile(False)
    return {
        "mode": mode,
        "workers": workers,
        "envs_per_process": num_envs,
        "agent_steps": episodes * steps,
        "wall_s": wall,
        "steps_per_s": episodes * steps / wall,
        "partial_return_mean": sum(res["returns"]) / len(res["returns"]),
    }


def _mode(mode: str) -> str:
    try:
        parse_mode(mode)
    except ValueError as e:  # argparse prints this one's message
        raise argparse.ArgumentTypeError(str(e)) from None
    return mode


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--victim", default="walker-walk-1")
    p.add_argument("--steps", type=int, default=40, help="agent steps per episode")
    p.add_argument("--episodes", type=int, default=10, help="episodes side by side")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--modes", nargs="+", default=list(MODES[:4]), type=_mode, metavar="MODE")
    p.add_argument(
        "--ratio-to-first", action="store_true", help="ratios over the first mode, whatever it is"
    )
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = p.parse_args(argv)
    if args.episodes % 2:
        p.error("--episodes must be even (the -w2 modes split them over 2 processes)")

    from benchmarks.machine import machine_line, save_rows
    from swaap.worldmodels.tdmpc2.checkpoint import load_checkpoint
    from swaap.zoo import manifest, resolve_checkpoint

    torch.set_num_threads(args.threads)
    model, _ = load_checkpoint(resolve_checkpoint(args.victim))
    task = manifest(args.victim)["task"]
    print(machine_line())
    print(
        f"{args.victim} ({task}), MPPI {model.cfg.num_samples} samples x {model.cfg.iterations} "
        f"iterations, horizon {model.cfg.horizon}; {args.episodes} episodes (side by side "
        f"unless the mode says @N), {args.steps} agent steps each, {args.threads} threads in all"
    )
    header = f"{'mode':>9} {'procs':>5} {'envs':>4} {'wall s':>8} {'steps/s':>8} {'ratio':>6}"
    print(header)
    print("-" * len(header))
    rows = []
    for mode in args.modes:
        r = run_mode(model, task, mode, args.steps, args.episodes)
        rows.append(r)
        base = rows[0]["steps_per_s"] if rows[0]["mode"] == "eager" else float("nan")
        if args.ratio_to_first:
            base = rows[0]["steps_per_s"]
        r["ratio_vs_eager"] = r["steps_per_s"] / base
        print(
            f"{mode:>9} {r['workers']:>5} {r['envs_per_process']:>4} {r['wall_s']:8.1f} "
            f"{r['steps_per_s']:8.2f} {r['ratio_vs_eager']:6.2f}"
        )
        sys.stdout.flush()
    if args.ratio_to_first:
        print(f"ratio = steps/s over the first mode's ({args.modes[0]}) in this run")
    else:
        print("ratio = steps/s over the eager mode's in this run; target >= 3")
    save_rows(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
