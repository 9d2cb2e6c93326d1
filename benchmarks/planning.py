"""Time one MPPI plan step against plain GEMMs of the same FLOPs, measured in the same process.

For each model size x number of environments x dtype: record every matrix multiply that one plan
step issues (shape, strides, dtype), count its FLOPs, then replay exactly those GEMMs on random
tensors. ratio = plan-step time / GEMM-replay time (1.0 would mean the planner is pure GEMM).

    python -m benchmarks.planning [--sizes tiny 1 5] [--envs 1 10] [--dtypes fp32 bf16]
        [--kernels eager fused]

``--kernels fused`` runs the plan step with swaap's fused LayerNorm + Mish / SimNorm kernels
(``swaap --fused``); the GEMM replay is the same GEMMs either way.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from swaap.worldmodels.tdmpc2 import fused
from swaap.worldmodels.tdmpc2.config import make_config
from swaap.worldmodels.tdmpc2.model import TDMPC2Model
from swaap.worldmodels.tdmpc2.planner import MPPIPlanner

aten = torch.ops.aten
MATMULS = {aten.mm.default, aten.addmm.default, aten.bmm.default, aten.baddbmm.default}
#: GEMMs that write into a given output (the fused Q heads); replayed as their plain form
OUT_FORMS = {aten.mm.out: aten.mm.default, aten.addmm.out: aten.addmm.default}


class MatmulRecorder(TorchDispatchMode):
    """Records (op, [(shape, stride, dtype) of tensor args]) for every GEMM op."""

    def __init__(self):
        super().__init__()
        self.calls: list[tuple] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in MATMULS or func in OUT_FORMS:
            specs = [
                (tuple(a.shape), tuple(a.stride()), a.dtype)
                for a in args
                if isinstance(a, torch.Tensor)
            ]
            self.calls.append((OUT_FORMS.get(func, func), specs))
        return func(*args, **(kwargs or {}))


def gemm_flops(func, specs) -> int:
    if func in (aten.mm.default, aten.addmm.default):
        (m, k), (_, n) = specs[-2][0], specs[-1][0]
        return 2 * m * k * n
    (b, m, k), (_, _, n) = specs[-2][0], specs[-1][0]
    return 2 * b * m * k * n


def make_replay(calls, device: str = "cpu"):
    tensors = []
    for func, specs in calls:
        args = []
        for shape, stride, dt in specs:  # same strides (transposed weights, broadcast biases)
            numel = 1 + sum((n - 1) * st for n, st in zip(shape, stride, strict=True))
            args.append(torch.randn(numel, device=device).to(dt).as_strided(shape, stride))
        tensors.append((func, args))

    def run():
        for func, args in tensors:
            func(*args)

    return run


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def timeit(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        _sync()
        t = time.perf_counter()
        fn()
        _sync()
        times.append(time.perf_counter() - t)
    return min(times)


def bench_one(
    size: str,
    num_envs: int,
    dtype: str,
    repeats: int,
    obs_dim=24,
    action_dim=6,
    device="cpu",
    kernels: str = "eager",
):
    fused.set_fused(kernels == "fused")
    torch.manual_seed(0)
    cfg = make_config(obs_dim, action_dim, model_size=size, preset="cpu")
    cfg.plan_bf16 = dtype == "bf16"
    model = TDMPC2Model(cfg).eval().to(device)
    with torch.no_grad():  # give the untrained nets non-trivial weights
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    planner = MPPIPlanner(model)
    obs = torch.randn(num_envs, obs_dim, device=device)
    planner.plan(obs, t0=True, eval_mode=True)

    def step():
        planner.plan(obs, t0=False, eval_mode=True)

    with torch.no_grad():
        rec = MatmulRecorder()
        with rec:
            step()
        flops = sum(gemm_flops(f, s) for f, s in rec.calls)
        replay = make_replay(rec.calls, device)
        # interleave the two measurements so machine noise hits both alike
        t_plan, t_gemm = [], []
        for _ in range(3):
            t_plan.append(timeit(step, repeats))
            t_gemm.append(timeit(replay, repeats))
    plan_s, gemm_s = min(t_plan), min(t_gemm)
    return {
        "size": size,
        "envs": num_envs,
        "dtype": dtype,
        "kernels": kernels,
        "plan_ms": plan_s * 1e3,
        "gemm_ms": gemm_s * 1e3,
        "gflop": flops / 1e9,
        "gemm_calls": len(rec.calls),
        "gflops_per_s": flops / plan_s / 1e9,
        "ratio": plan_s / gemm_s,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["tiny", "1", "5"])
    ap.add_argument("--envs", nargs="+", type=int, default=[1, 10])
    ap.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    ap.add_argument("--kernels", nargs="+", default=["eager", "fused"], choices=["eager", "fused"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args(argv)
    from benchmarks.machine import machine_line, save_rows

    print(machine_line())
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"MPPI: 512 samples, 24 policy trajectories, 64 elites, horizon 3, 6 iterations"
    )
    header = (
        f"{'size':>5} {'envs':>4} {'dtype':>5} {'kernels':>7} {'plan ms':>9} {'GEMM ms':>9} "
        f"{'GFLOP':>7} {'GFLOP/s':>8} {'ratio':>6}"
    )
    print(header)
    print("-" * len(header))
    rows = []
    for size in args.sizes:
        for envs in args.envs:
            for dtype in args.dtypes:
                for kernels in args.kernels:
                    if kernels == "fused" and (dtype != "fp32" or args.device != "cpu"):
                        continue  # the fused kernels are float32 CPU kernels
                    r = bench_one(
                        size, envs, dtype, args.repeats, device=args.device, kernels=kernels
                    )
                    rows.append(r)
                    print(
                        f"{r['size']:>5} {r['envs']:>4} {r['dtype']:>5} {r['kernels']:>7} "
                        f"{r['plan_ms']:9.1f} "
                        f"{r['gemm_ms']:9.1f} {r['gflop']:7.2f} {r['gflops_per_s']:8.1f} "
                        f"{r['ratio']:6.2f}"
                    )
                    sys.stdout.flush()
    print(
        "ratio = plan-step time / time of the same GEMMs replayed alone; target <= 1.3 at "
        "sizes 1 and 5"
    )
    save_rows(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
