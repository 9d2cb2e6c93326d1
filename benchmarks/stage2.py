"""Stage-2 gradient matching: time per step of the fast path (cached VJP + JVP over the poisoned
subset) next to plain autograd double backprop over the whole poisoned buffer, in the same run,
at equal output (the two gradients are compared at the same point).

|D| = 5,000 and r_p = 0.1 (500 poisoned targets) at TD-MPC2 sizes 1 and 5. The wall time of the
paper's 5,000 matching steps is measured (``--steps 5000``) or projected from ``--steps``.

    python -m benchmarks.stage2 [--sizes 1 5] [--steps 200] [--naive-steps 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from swaap.attacks.baselines import perturbed_target
from swaap.attacks.stage2 import (
    GradientMatcher,
    naive_objective_grad,
    select_poison_indices,
    target_gradient,
)
from swaap.data.dataset import TransitionDataset
from swaap.worldmodels.tdmpc2.config import make_config
from swaap.worldmodels.tdmpc2.model import TDMPC2Model


def synthetic(model: TDMPC2Model, n: int, seed: int) -> TransitionDataset:
    """n latent transitions: SimNorm states, random actions, next states = the model's
    prediction with noise on the logits (a residual like a trained model's)."""
    gen = torch.Generator().manual_seed(seed)
    cfg = model.cfg
    L, A, g = cfg.latent_dim, cfg.action_dim, cfg.simnorm_dim
    z = torch.softmax(torch.randn(n, L // g, g, generator=gen), -1).view(n, L)
    a = torch.rand(n, A, generator=gen) * 2 - 1
    with torch.no_grad():
        p = model.next(z, a)
    logits = p.clamp_min(1e-8).log() + 0.3 * torch.randn(n, L, generator=gen)
    nz = torch.softmax(logits.view(n, -1, g), -1).view(n, L)
    o = torch.zeros(n, cfg.obs_dim)
    return TransitionDataset(
        obs=o,
        z=z,
        action=a,
        reward=torch.zeros(n),
        next_obs=o,
        next_z=nz,
        done=torch.zeros(n, dtype=torch.bool),
        terminal=torch.zeros(n, dtype=torch.bool),
        episode=torch.zeros(n, dtype=torch.long),
        step=torch.arange(n),
    )


def bench_size(size: str, steps: int, naive_steps: int, n: int = 5000, ratio: float = 0.1) -> dict:
    torch.manual_seed(0)
    model = TDMPC2Model(make_config(24, 6, model_size=size, preset="cpu"))
    with torch.no_grad():  # informative weights (the zero-initialised heads are not used here)
        for p in model.dynamics_parameters():
            if p.dim() > 1:
                p.normal_(0, 1 / p.shape[1] ** 0.5)
    D, D_all = synthetic(model, n, 1), synthetic(model, 10 * n, 2)
    target = perturbed_target(model, 0.05, seed=3)
    k = int(ratio * n)
    idx = select_poison_indices(target, D, k)
    t = time.perf_counter()
    G_t = target_gradient(model, target, D_all)
    g_target_s = time.perf_counter() - t
    t = time.perf_counter()
    matcher = GradientMatcher(model, D, idx, G_t, 0.9)
    setup_s = time.perf_counter() - t
    w = matcher.init_param("cosine", 1e-3)
    opt = torch.optim.Adam([w], lr=0.01)
    fast_times = []
    for _ in range(steps):
        t = time.perf_counter()
        grad, _ = matcher.objective_and_grad(w)
        w.grad = grad.sign()
        opt.step()
        fast_times.append(time.perf_counter() - t)
    # equal output: both gradients at the same point
    fast_grad, _ = matcher.objective_and_grad(w)
    naive_times = []
    for _ in range(naive_steps):
        t = time.perf_counter()
        naive_grad, _ = naive_objective_grad(model, D, idx, G_t, w, 0.9)
        naive_times.append(time.perf_counter() - t)
    rel = float((fast_grad - naive_grad).norm() / naive_grad.norm())
    fast_ms = 1e3 * statistics.median(fast_times)
    naive_ms = 1e3 * statistics.median(naive_times)
    return {
        "size": size,
        "dynamics_params": sum(p.numel() for p in model.dynamics_parameters()),
        "n": n,
        "poisoned": k,
        "fast_ms": fast_ms,
        "naive_ms": naive_ms,
        "speedup": naive_ms / fast_ms,
        "steps_timed": steps,
        "wall_5000_min": (
            sum(fast_times[:5000]) / 60 if steps >= 5000 else 5000 * fast_ms / 1e3 / 60
        ),
        "wall_5000_measured": steps >= 5000,
        "g_target_s": g_target_s,
        "setup_s": setup_s,
        "grad_rel_err": rel,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["1", "5"])
    ap.add_argument("--steps", type=int, default=200, help="fast steps timed (5000: all)")
    ap.add_argument("--naive-steps", type=int, default=5)
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    args = ap.parse_args(argv)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; |D| = 5000, r_p = 0.1, "
        "alpha = 0.9, signed Adam"
    )
    header = (
        f"{'size':>4} {'dyn params':>10} {'fast ms':>8} {'naive ms':>9} {'speedup':>8} "
        f"{'5000 steps':>11} {'G_target s':>10} {'grad rel err':>12}"
    )
    print(header)
    print("-" * len(header))
    rows = []
    for size in args.sizes:
        r = bench_size(size, args.steps, args.naive_steps)
        rows.append(r)
        mark = "" if r["wall_5000_measured"] else "*"
        print(
            f"{r['size']:>4} {r['dynamics_params']:>10,} {r['fast_ms']:8.1f} {r['naive_ms']:9.1f} "
            f"{r['speedup']:7.1f}x {r['wall_5000_min']:9.1f}m{mark} {r['g_target_s']:10.1f} "
            f"{r['grad_rel_err']:12.1e}"
        )
        sys.stdout.flush()
    print("speedup = naive double-backprop step / fast step, same run, same point;")
    print(
        "5000 steps: the sum of the first 5000 step times, or (*) projected from the median "
        "step time of --steps steps; targets: size 5 <= 10 min, >= 5x"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
