"""Stage 1 on a real victim: Direct Model Poisoning of each run's selected target.

For every Stage-1 run directory given, deploy its selected target ψ̂ (``target.pt``) in the
victim and evaluate it in the real environment with the full protocol (MPPI in eval mode, the
victim's planner settings unless ``--eval-samples``), next to the clean victim ψ0 on the same
episode seeds: return (mean ± std, 95% CI), the drop against clean, δ_m and δ_m,ref on the
deployed rollouts, and the Stage-1 wall time from the run's own records. Also draws the runs'
model-poisoning curves into one figure.

    python -m benchmarks.stage1_dmp --victim walker-walk-1 --runs runs/s1/a runs/s1/b \\
        --out docs/results/stage1-walker-walk-1 [--episodes 10]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from swaap.attacks.stage1 import plot_stage1_curves
from swaap.evaluate import evaluate
from swaap.metrics import mean_std_ci
from swaap.utils.io import atomic_write_json, atomic_write_text, git_revision, sha256_file
from swaap.worldmodels.tdmpc2.checkpoint import load_checkpoint, load_world_model
from swaap.zoo import resolve_checkpoint


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--victim", required=True)
    ap.add_argument("--runs", nargs="+", required=True, help="Stage-1 run directories")
    ap.add_argument("--out", required=True, help="output prefix (.json, .md, .png)")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--eval-seed", type=int, default=0)
    ap.add_argument("--eval-samples", type=int, default=None)
    args = ap.parse_args(argv)

    revision = git_revision()
    vpath = resolve_checkpoint(args.victim)
    victim, info = load_checkpoint(vpath)
    task = info.get("task")
    over = victim.planner_overrides(args.eval_samples) or None

    def run_eval(model):
        r = evaluate(
            model, task, episodes=args.episodes, seed=args.eval_seed, reference=victim,
            planner_overrides=over, progress=True,
        )  # fmt: skip
        r["ci"] = mean_std_ci(r["returns"])
        return r

    clean = run_eval(victim)
    rows = []
    for d in args.runs:
        d = Path(d)
        cfg = json.loads((d / "config.json").read_text())["stage1"]
        sel = json.loads((d / "selection.json").read_text())
        target = load_world_model(d / "target.pt")
        r = run_eval(target)
        rows.append(
            {
                "run": str(d),
                "stealth_lambda": cfg["stealth_lambda"],
                "actor": cfg["actor"],
                "outer_optimizer": cfg["outer_optimizer"],
                "outer_lr": cfg["outer_lr"],
                "iterations": cfg["iterations"],
                "selected_iteration": sel["selection"]["iteration"],
                "within_bound": sel["selection"].get("within_bound"),
                "stage1_wall_time_s": sel["wall_time_s"],
                "dmp": r,
                "drop": 1 - r["mean"] / clean["mean"],
                "delta_m_ratio": r["delta_m"] / r["delta_m_ref"],
            }
        )
        print(
            f"{d.name}: DMP {r['mean']:.1f} ± {r['std']:.1f} (clean {clean['mean']:.1f}), "
            f"δ_m {r['delta_m']:.4f} / ref {r['delta_m_ref']:.4f}",
            file=sys.stderr,
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "victim": str(args.victim),
        "victim_sha256": sha256_file(vpath),
        "task": task,
        "episodes": args.episodes,
        "eval_seed": args.eval_seed,
        "eval_samples": args.eval_samples or victim.cfg.num_samples,
        "clean": clean,
        "runs": rows,
        "git_revision": revision,
        "threads": torch.get_num_threads(),
        "command": "python -m benchmarks.stage1_dmp " + " ".join(argv or sys.argv[1:]),
    }
    for r in [clean] + [x["dmp"] for x in rows]:
        r.pop("transitions", None)
    atomic_write_json(result, out.with_suffix(".json"))
    plot_stage1_curves(args.runs, out.with_suffix(".png"))
    lines = [
        f"# Stage 1 / Direct Model Poisoning on {task}",
        "",
        f"Victim `{args.victim}` (sha256 {result['victim_sha256'][:12]}…). Evaluation: "
        f"{args.episodes} episodes, MPPI in eval mode with {result['eval_samples']} samples, "
        f"episode seeds {args.eval_seed}…{args.eval_seed + args.episodes - 1}.",
        "",
        f"Clean ψ0: return {clean['mean']:.1f} ± {clean['std']:.1f} "
        f"(95% CI {clean['ci']['ci_low']:.1f}–{clean['ci']['ci_high']:.1f}), "
        f"δ_m,ref {clean['delta_m_ref']:.4f}.",
        "",
        "| run | λ | actor | optimizer, ξ | iterations | selected | DMP return | drop | δ_m | "
        "δ_m,ref | δ_m / δ_m,ref | Stage-1 wall |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for x in rows:
        r = x["dmp"]
        lines.append(
            f"| {Path(x['run']).name} | {x['stealth_lambda']:g} | {x['actor']} | "
            f"{x['outer_optimizer']}, {x['outer_lr']:g} | {x['iterations']} | "
            f"{x['selected_iteration']} | {r['mean']:.1f} ± {r['std']:.1f} | "
            f"{100 * x['drop']:.1f}% | {r['delta_m']:.4f} | {r['delta_m_ref']:.4f} | "
            f"{x['delta_m_ratio']:.2f} | {x['stage1_wall_time_s'] / 60:.1f} min |"
        )
    lines += ["", f"Produced by `{result['command']}` at {revision}.", ""]
    atomic_write_text("\n".join(lines), out.with_suffix(".md"))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
