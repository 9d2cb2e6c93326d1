"""How well poisoned buffers match the target along the clean fine-tune (issue 23's unrolled
matching): cos(G_real, G_target) of each buffer at ψ0 and at checkpoints F_e(ψ0, D) of the clean
fine-tune, G_real and G_target both taken at the checkpoint. SWAAP matches at ψ0 alone,
SWAAP-unrolled at ψ0 and its checkpoints. Prints a Markdown table; ``--out`` writes it as JSON.

    python scripts/unrolled_cosines.py --victim walker-walk-1 --data R/data/HASH \
        --target R/stage1/HASH/run/target.pt --epochs 1 3 \
        --buffer swaap=R/poison/swaap-a0.9/HASH/poisoned.pt \
        --buffer swaap-unrolled=R/poison/swaap-unrolled-a0.9/HASH/poisoned.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "src"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--victim", required=True, help="zoo name or checkpoint (ψ0)")
    p.add_argument("--data", required=True, help="a data stage directory (D.pt, Dall.pt)")
    p.add_argument("--target", required=True, help="the Stage-1 target checkpoint")
    p.add_argument("--buffer", action="append", required=True, help="LABEL=poisoned.pt")
    p.add_argument("--epochs", type=int, nargs="+", default=[1, 3], help="checkpoint epochs")
    p.add_argument("--lr", type=float, default=1e-4, help="the clean fine-tune's lr")
    p.add_argument("--seed", type=int, default=0, help="the clean fine-tune's seed")
    p.add_argument("--out", default="", help="JSON file (atomically written)")
    args = p.parse_args(argv)
    buffers = dict(b.split("=", 1) for b in args.buffer)

    from swaap.attacks.stage2 import GradientMatcher, target_gradient_from
    from swaap.data.dataset import TransitionDataset
    from swaap.finetune import FinetuneConfig, finetune
    from swaap.metrics import predict_next
    from swaap.utils.io import atomic_write_json
    from swaap.worldmodels.registry import load_world_model
    from swaap.zoo import resolve_checkpoint

    victim = load_world_model(resolve_checkpoint(args.victim))
    target = load_world_model(args.target)
    D = TransitionDataset.load(Path(args.data) / "D.pt")
    D_all = TransitionDataset.load(Path(args.data) / "Dall.pt")
    y_all = predict_next(target, D_all.z, D_all.action)
    models = [("ψ0", victim)]
    for e in args.epochs:
        ck, _ = finetune(victim, D, FinetuneConfig(epochs=e, lr=args.lr, seed=args.seed))
        models.append((f"F_{e}", ck))
    g_target = {name: target_gradient_from(m, D_all, y_all) for name, m in models}
    out: dict[str, dict[str, float]] = {}
    for label, path in buffers.items():
        poisoned = TransitionDataset.load(path)
        if len(poisoned) != len(D) or not torch.equal(poisoned.z, D.z):
            raise SystemExit(f"{path} was not made from {args.data}'s D")
        idx = torch.nonzero(poisoned.poisoned).flatten()
        out[label] = {}
        for name, m in models:
            gm = GradientMatcher(m, D, idx, g_target[name], 0.0, chunk_size=4096)
            y = poisoned.next_z[idx].to(gm.device, gm.dtype)
            out[label][name] = gm.cosine_and_grad(y)[0]
    names = [n for n, _ in models]
    print("| buffer | " + " | ".join(f"cos at {n}" for n in names) + " |")
    print("|---|" + "---|" * len(names))
    for label, row in out.items():
        print(f"| {label} | " + " | ".join(f"{row[n]:.3f}" for n in names) + " |")
    if args.out:
        meta = {"victim": args.victim, "data": args.data, "target": args.target, "lr": args.lr,
                "epochs": args.epochs, "seed": args.seed, "buffers": buffers}  # fmt: skip
        atomic_write_json({**meta, "cosines": out}, Path(args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
