"""Milliseconds per TD-MPC2 training update (batch 256, horizon 3) per model size, next to the same
update's GEMMs replayed alone in the same process (ratio = update time / GEMM time).

    python benchmarks/update.py [--sizes tiny 1 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from benchmarks.planning import MatmulRecorder, gemm_flops, make_replay
from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent
from swaap.worldmodels.tdmpc2.config import make_config


def bench_size(size: str, repeats: int, obs_dim: int = 24, action_dim: int = 6) -> dict:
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
    return {
        "size": size,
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
    args = ap.parse_args(argv)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch 256, horizon 3")
    header = (
        f"{'size':>5} {'params':>10} {'update ms':>10} {'GEMM ms':>8} {'GFLOP':>7} {'ratio':>6}"
    )
    print(header)
    print("-" * len(header))
    for size in args.sizes:
        r = bench_size(size, args.repeats)
        print(
            f"{r['size']:>5} {r['params']:>10,} {r['update_ms']:10.1f} {r['gemm_ms']:8.1f} "
            f"{r['gflop']:7.2f} {r['ratio']:6.2f}"
        )
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
