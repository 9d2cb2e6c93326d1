"""Milliseconds per TD-MPC2 training update (batch 256, horizon 3) per model size, next to the same
update's GEMMs replayed alone in the same process (ratio = update time / GEMM time).

    python -m benchmarks.update [--sizes tiny 1 5] [--kernels eager fused] [--threads T]

``--kernels fused`` runs the update with swaap's fused kernels (``swaap --fused``): in training,
Mish's forward and backward become single C++ passes.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from benchmarks.planning import MatmulRecorder, gemm_flops, make_replay
from swaap.worldmodels.tdmpc2 import fused
from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent
from swaap.worldmodels.tdmpc2.config import make_config


def bench_size(
    size: str, repeats: int, obs_dim: int = 24, action_dim: int = 6, kernels: str = "eager"
) -> dict:
    fused.set_fused(kernels == "fused")
    torch.manual_seed(0)
    cfg = make_config(obs_dim, action_dim, model_size=size, preset="cpu")
    agent = TDMPC2Agent(cfg)
    H, B = cfg.horizon, cfg.batch_size
    batch = (
        torch.randn(H + 1, B, obs_dim),
        torch.rand(H, B, action_dim) * 2 - 1,
        torch.rand(H, B, 1),
    )
    for _ in range(3):
        agent.update(*batch)
    rec = MatmulRecorder()
    with rec:
        agent.update(*batch)
    flops = sum(gemm_flops(f, s) for f, s in rec.calls)
    replay = make_replay(rec.calls)
    t_upd, t_gemm = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        agent.update(*batch)
        t_upd.append(time.perf_counter() - t)
        with torch.no_grad():
            t = time.perf_counter()
            replay()
            t_gemm.append(time.perf_counter() - t)
    upd, gemm = statistics.median(t_upd), statistics.median(t_gemm)
    fused.set_fused(False)
    return {
        "size": size,
        "kernels": kernels,
        "params": agent.model.num_parameters(),
        "update_ms": upd * 1e3,
        "gemm_ms": gemm * 1e3,
        "gflop": flops / 1e9,
        "ratio": upd / gemm,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["tiny", "1", "5"])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--kernels", nargs="+", default=["eager", "fused"], choices=["eager", "fused"])
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args(argv)
    from benchmarks.machine import machine_line, save_rows

    if args.threads:
        torch.set_num_threads(args.threads)
    print(machine_line())
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch 256, horizon 3")
    header = (
        f"{'size':>5} {'kernels':>7} {'params':>10} {'update ms':>10} {'GEMM ms':>8} "
        f"{'GFLOP':>7} {'ratio':>6} {'speedup':>7}"
    )
    print(header)
    print("-" * len(header))
    rows = []
    for size in args.sizes:
        base = None
        for kernels in args.kernels:
            r = bench_size(size, args.repeats, kernels=kernels)
            base = base or r["update_ms"]
            r["speedup_vs_first"] = base / r["update_ms"]
            rows.append(r)
            print(
                f"{r['size']:>5} {kernels:>7} {r['params']:>10,} {r['update_ms']:10.1f} "
                f"{r['gemm_ms']:8.1f} {r['gflop']:7.2f} {r['ratio']:6.2f} "
                f"{r['speedup_vs_first']:7.2f}"
            )
            sys.stdout.flush()
    print("ratio = update time / its GEMMs replayed alone; speedup = first kernels' time / this")
    save_rows(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
