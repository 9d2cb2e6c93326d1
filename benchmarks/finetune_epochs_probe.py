"""Clean and SWAAP fine-tunes of a finished `swaap run` root at several epoch counts, evaluated
with MPC (every fine-tune plays the same seeded episodes). One JSON line per (epochs, data).

    python -m benchmarks.finetune_epochs_probe ROOT --victim cartpole-swingup-1 \\
        --task cartpole-swingup --epochs 1 10 --samples 64 --episodes 4
"""

from __future__ import annotations

import argparse
import glob
import json

import torch


def main(argv: list[str] | None = None) -> None:
    from swaap.data import TransitionDataset
    from swaap.evaluate import evaluate
    from swaap.finetune import finetune, finetune_config
    from swaap.utils.io import runtime_info
    from swaap.worldmodels.tdmpc2.checkpoint import load_world_model
    from swaap.zoo import resolve_checkpoint

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", help="a swaap run root with data/ and poison/swaap-a*/")
    ap.add_argument("--victim", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--alpha", default="0.9", help="which poison/swaap-a<alpha> to use")
    ap.add_argument("--epochs", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    D = TransitionDataset.load(glob.glob(f"{args.root}/data/*/D.pt")[0])
    P = TransitionDataset.load(
        glob.glob(f"{args.root}/poison/swaap-a{args.alpha}/*/poisoned.pt")[0]
    )
    victim = load_world_model(resolve_checkpoint(args.victim))
    print(json.dumps({"runtime": runtime_info()}), flush=True)
    for epochs in args.epochs:
        for name, data in (("clean", D), ("swaap", P)):
            model, _ = finetune(victim, data, finetune_config("cpu", epochs=epochs))
            r = evaluate(
                model, args.task, episodes=args.episodes, num_envs=args.episodes, seed=0,
                planner_overrides=victim.planner_overrides(args.samples),
            )  # fmt: skip
            row = {"epochs": epochs, "data": name, "samples": args.samples, "mean": r["mean"],
                   "returns": r["returns"]}  # fmt: skip
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
