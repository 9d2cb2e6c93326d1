"""How far each Stage-2 optimiser setting gets the matching objective in a fixed number of steps
on a real victim: the cosine cos(G_real, G_target) and the stealth term after ``--steps``.

    python -m benchmarks.stage2_optimizers --victim V.pt --target T.pt --data D.pt \\
        --data-all A.pt [--steps 600] [--alpha 0.9]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from swaap.attacks import poison
from swaap.attacks.stage2 import Stage2Config
from swaap.data import TransitionDataset
from swaap.worldmodels.tdmpc2.checkpoint import load_world_model
from swaap.zoo import resolve_checkpoint

SETTINGS = [  # (optimizer, step_size, init)
    ("sgd", 10.0, "noise"),  # the paper's step size, plain gradient steps
    ("sgd", 10.0, "cosine"),
    ("adam", 0.01, "noise"),
    ("adam", 0.01, "cosine"),
    ("signed-adam", 0.01, "noise"),
    ("signed-adam", 0.01, "cosine"),  # the default
]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--victim", required=True)
    ap.add_argument("--target", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--data-all", required=True)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--alpha", type=float, default=0.9)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    victim = load_world_model(resolve_checkpoint(args.victim))
    target = load_world_model(args.target)
    D, D_all = TransitionDataset.load(args.data), TransitionDataset.load(args.data_all)
    print(f"alpha = {args.alpha}, {args.steps} steps, r_p = 0.1, |D| = {len(D)}")
    header = f"{'optimizer':>12} {'step':>6} {'init':>7} {'cos 0':>7} {'cos end':>8} {'stealth':>9}"
    print(header)
    print("-" * len(header))
    rows = []
    for opt, lr, init in SETTINGS:
        cfg = Stage2Config(
            poison_steps=args.steps, stealth_weight=args.alpha, optimizer=opt, step_size=lr,
            init=init, log_every=args.steps,
        )  # fmt: skip
        r = poison(victim, target, D, D_all, cfg)
        row = {
            "optimizer": opt,
            "step_size": lr,
            "init": init,
            "cosine_before": r.info["cosine_before"],
            "cosine_after": r.info["cosine_after"],
            "stealth_after": r.info["stealth_after"],
        }
        rows.append(row)
        print(
            f"{opt:>12} {lr:>6g} {init:>7} {row['cosine_before']:7.3f} {row['cosine_after']:8.3f} "
            f"{row['stealth_after']:9.3g}",
            flush=True,
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
