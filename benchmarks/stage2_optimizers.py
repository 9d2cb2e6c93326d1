"""How far each Stage-2 optimiser setting gets the matching objective in a fixed number of steps
on a real victim: the cosine cos(G_real, G_target), the share of the selection's realisable
cosine (LSQR, computed once: every setting has the same selection) and the stealth term.

    python -m benchmarks.stage2_optimizers --victim V.pt --target T.pt --data D.pt \\
        --data-all A.pt [--steps 500] [--alpha 0] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from swaap.attacks import poison
from swaap.attacks.stage2 import Stage2Config
from swaap.data import TransitionDataset
from swaap.worldmodels.tdmpc2.checkpoint import load_world_model
from swaap.zoo import resolve_checkpoint

SETTINGS = [  # (optimizer, step_size, lr_schedule)
    ("sgd", 10.0, "constant"),  # the paper's step size, plain gradient steps
    ("sgd", 100.0, "constant"),
    ("adam", 0.01, "constant"),
    ("adam", 0.05, "cosine"),  # the default
    ("adam", 0.2, "cosine"),
    ("signed-adam", 0.01, "cosine"),
]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--victim", required=True)
    ap.add_argument("--target", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--data-all", required=True)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--alpha", type=float, default=0.0)
    ap.add_argument("--reduction", default="mean-rescaled", help="stealth_reduction")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    victim = load_world_model(resolve_checkpoint(args.victim))
    target = load_world_model(args.target)
    D, D_all = TransitionDataset.load(args.data), TransitionDataset.load(args.data_all)
    from swaap.utils.io import cpu_info

    cpu = cpu_info()
    print(f"# {cpu['cpu_model']} ({cpu['cpu_id']}), {torch.get_num_threads()} threads")
    print(f"alpha = {args.alpha}, {args.steps} steps, r_p = 0.1, |D| = {len(D)}, "
          f"|D_all| = {len(D_all)}, stealth {args.reduction}")  # fmt: skip
    header = (
        f"{'optimizer':>12} {'step':>6} {'schedule':>9} {'cos 0':>7} {'cos end':>8} "
        f"{'ceiling':>8} {'share':>6} {'stealth':>9} {'ms/step':>8}"
    )
    print(header)
    print("-" * len(header))
    rows, ceiling = [], None
    for opt, lr, sched in SETTINGS:
        cfg = Stage2Config(
            poison_steps=args.steps, stealth_weight=args.alpha, optimizer=opt, step_size=lr,
            lr_schedule=sched, stealth_reduction=args.reduction, log_every=args.steps,
            realisable_iterations=200 if ceiling is None else 0,
        )  # fmt: skip
        r = poison(victim, target, D, D_all, cfg)
        if ceiling is None:
            ceiling = r.info["realisable"]
        c = ceiling["realisable_cosine"]
        row = {
            "optimizer": opt,
            "step_size": lr,
            "lr_schedule": sched,
            "cosine_before": r.info["cosine_before"],
            "cosine_after": r.info["cosine_after"],
            "realisable_cosine": c,
            "share_of_ceiling": r.info["cosine_after"] / c if c else None,
            "stealth_after": r.info["stealth_after"],
            "per_step_ms": r.timings["per_step_ms"],
        }
        rows.append(row)
        share = f"{row['share_of_ceiling']:6.3f}" if c else f"{'-':>6}"
        print(
            f"{opt:>12} {lr:>6g} {sched:>9} {row['cosine_before']:7.3f} "
            f"{row['cosine_after']:8.3f} {c if c is None else round(c, 3)!s:>8} {share} "
            f"{row['stealth_after']:9.3g} {row['per_step_ms']:8.1f}",
            flush=True,
        )
    print(f"ceiling: {json.dumps(ceiling)}")
    if args.json:
        out = {"args": vars(args), "cpu": cpu, "ceiling": ceiling, "rows": rows}
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
