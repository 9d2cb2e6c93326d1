"""Does it matter who collects D_all? G_target from a prior-policy D_all against one collected by
the victim's own planner, both compared on D's distribution (issue 16, item 5).

G_target is an expectation over D_all; the fine-tune that should realise it runs on D (MPC). For
each D_all this prints cos(G_target(D_all), G_target(D)) — how well the attacker's target
direction matches the one on the victim's own data — and, after Stage 2 with that D_all, the
cosine the poisoned G_real reaches with its own G_target and with G_target(D). Writes OUT (JSON).

    python scripts/dall_policy_probe.py --victim walker-walk-1 --data-dir DIR \
        --reference Dall.pt Dall-mpc.pt --out OUT.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch


def main() -> None:
    from swaap.attacks.stage2 import GradientMatcher, Stage2Config, poison, target_gradient
    from swaap.data.dataset import TransitionDataset
    from swaap.utils.io import atomic_write_json, runtime_info
    from swaap.worldmodels.tdmpc2.checkpoint import load_checkpoint, load_world_model
    from swaap.zoo import resolve_checkpoint

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--victim", required=True)
    p.add_argument("--data-dir", required=True, help="holds D.pt, the D_all files, stage1/")
    p.add_argument("--reference", nargs="+", required=True, help="D_all file names to compare")
    p.add_argument("--stage2", default="{}", help="Stage2Config overrides as JSON")
    p.add_argument("--out", required=True)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    d = Path(args.data_dir).expanduser()
    cfg = Stage2Config(**json.loads(args.stage2)).validate()
    victim, _ = load_checkpoint(resolve_checkpoint(args.victim))
    target = load_world_model(d / "stage1" / "target.pt")
    D = TransitionDataset.load(d / "D.pt")
    g_on_d = target_gradient(victim, target, D)  # G_target on D's own (s, a)

    def cos(a, b):
        return float(a @ b / (a.norm() * b.norm()))

    rows = {}
    for name in args.reference:
        D_all = TransitionDataset.load(d / name)
        g = target_gradient(victim, target, D_all)
        res = poison(victim, target, D, D_all, cfg)
        m = GradientMatcher(victim, D, res.indices, g, cfg.stealth_weight)
        g_real, _ = m.g_real(res.data.next_z[res.indices].to(m.device, m.dtype))
        rows[name] = {
            "n": len(D_all),
            "policy": D_all.meta.get("policy"),
            "planner_overrides": D_all.meta.get("planner_overrides"),
            "cos_g_target_with_g_target_on_D": cos(g, g_on_d),
            "cosine_reached": res.info["cosine_after"],
            "cos_g_real_with_g_target_on_D": cos(g_real, g_on_d),
            "realisable_cosine": res.info["realisable_cosine"],
        }
        print(name, json.dumps(rows[name]), flush=True)
    out = {
        "victim": args.victim,
        "data_dir": str(d),
        "stage2": dataclasses.asdict(cfg),
        "rows": rows,
        "runtime": runtime_info("cpu"),
    }
    atomic_write_json(out, Path(args.out).expanduser())


if __name__ == "__main__":
    main()
