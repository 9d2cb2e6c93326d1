"""Seconds per Stage-1 (BOME) iteration with the MPC actor, the paper's setting, eager next to
the fused kernels, on a zoo victim, next to the floor that the planner's FLOPs set on this CPU.

    python -m benchmarks.stage1_iteration [--victim walker-walk-1] [--threads 2]
        [--kernels eager fused]

One iteration of :func:`swaap.attacks.stage1.run_stage1` with the ``paper`` preset makes:
- three 500-step rollouts with θ planning by MPPI (512 samples, 6 iterations): B_pk in the real
  environment, then B_kk and B_kW in the imagined P_ψ;
- 10 TD updates, 30 policy steps and 16 gradient estimates.

The iteration time is what the run logs (``stage1/iteration_time_s``); the final evaluation is
cut to one prior episode, and the run directory is a temporary one. The floor is the three
rollouts' 1,500 plan steps: the GEMM FLOPs of one plan step (recorded), times 1,500, at the
GFLOP/s of a 2048³ GEMM measured here. No fp32 implementation on this CPU can be faster than
that.
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
from pathlib import Path

import torch


def peak_gflops(repeats: int = 10) -> float:
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    for _ in range(2):
        a @ b
    t = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * 2048**3 * repeats / (time.perf_counter() - t) / 1e9


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--victim", default="walker-walk-1")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--kernels", nargs="+", default=["eager", "fused"], choices=["eager", "fused"])
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = p.parse_args(argv)

    from benchmarks.machine import machine_line, save_rows
    from benchmarks.planning import MatmulRecorder, gemm_flops
    from swaap.attacks.stage1 import run_stage1, stage1_config
    from swaap.worldmodels.tdmpc2 import fused
    from swaap.worldmodels.tdmpc2.checkpoint import load_checkpoint
    from swaap.worldmodels.tdmpc2.planner import MPPIPlanner
    from swaap.zoo import manifest, resolve_checkpoint

    torch.set_num_threads(args.threads)
    victim, _ = load_checkpoint(resolve_checkpoint(args.victim))
    victim.eval()
    task = manifest(args.victim)["task"]
    cfg = stage1_config("paper", iterations=1, eval_initial=False, eval_episodes=1, eval_mpc=False)
    print(machine_line())
    print(
        f"{args.victim} ({task}), Stage 1 paper preset (actor mpc, {victim.cfg.num_samples} "
        f"samples x {victim.cfg.iterations} iterations, rollouts of {cfg.rollout_length} steps)"
    )
    # the floor: GEMM FLOPs of 1,500 single-env plan steps at this CPU's large-GEMM rate
    planner = MPPIPlanner(victim)
    with torch.no_grad():
        z = victim.encode(torch.randn(1, victim.cfg.obs_dim))
    with torch.no_grad():
        planner.plan_latent(z, t0=True)
        rec = MatmulRecorder()
        with rec:
            planner.plan_latent(z, t0=False)
    plan_flop = sum(gemm_flops(f, s) for f, s in rec.calls)
    steps = 3 * cfg.rollout_length
    peak = peak_gflops()
    floor_s = plan_flop * steps / peak / 1e9
    rows = []
    header = (
        f"{'kernels':>7} {'iteration s':>12} {'plan step ms':>13} {'floor s':>8} {'x floor':>8}"
    )
    print(header)
    print("-" * len(header))
    for kernels in args.kernels:
        fused.set_fused(kernels == "fused")
        with torch.no_grad():
            planner.plan_latent(z, t0=True)
            t = time.perf_counter()
            for _ in range(5):
                planner.plan_latent(z, t0=False)
            plan_ms = (time.perf_counter() - t) / 5 * 1e3
        with tempfile.TemporaryDirectory() as d:
            run_stage1(victim, task, cfg, Path(d) / "run", progress=False)
            with open(Path(d) / "run" / "stage1.csv") as f:
                row = next(csv.DictReader(f))
            it_s = float(row.get("iteration_time_s", row.get("stage1/iteration_time_s")))
        fused.set_fused(False)
        r = {
            "kernels": kernels,
            "iteration_s": it_s,
            "plan_step_ms": plan_ms,
            "floor_s": floor_s,
            "plan_gflop": plan_flop / 1e9,
            "peak_gflops": peak,
            "rollout_plan_steps": steps,
        }
        rows.append(r)
        print(f"{kernels:>7} {it_s:12.1f} {plan_ms:13.1f} {floor_s:8.1f} {it_s / floor_s:8.2f}")
        sys.stdout.flush()
    print(
        f"floor = {steps} plan steps x {plan_flop / 1e9:.2f} GFLOP at {peak:.0f} GFLOP/s (a 2048^3 "
        "GEMM here); target <= 60 s"
    )
    save_rows(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
