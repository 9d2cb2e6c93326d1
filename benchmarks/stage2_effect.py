"""Stage 2 on a real victim: does clean fine-tuning keep the return, and does fine-tuning on
SWAAP-poisoned data move the victim toward the target?

For one victim ψ0, fine-tuning buffer D, reference set D_all and target ψ̂ this runs

* F(ψ0, D) — the clean fine-tune — and, per method (SWAAP at each α, SWAAP (Random),
  DMP-data), the poisoned buffer D̃ and F(ψ0, D̃);
* per buffer: δ_d and δ_d,ref, the budget used, the matching cosine before/after (SWAAP);
* per fine-tuned model: δ_m(P_ψ̂, ·) on D_all — its distance to the target — next to ψ0's
  and the clean fine-tune's;
* with ``--eval-episodes N``: MPC returns (mean ± std, 95% CI over the N seeded episodes) of
  ψ0 and F(ψ0, D), with δ_m and δ_m,ref on their rollouts; ``--eval-attacks`` adds every
  poisoned fine-tune.

Results go to ``--out`` as JSON and a Markdown table.

    python -m benchmarks.stage2_effect --victim V.pt --target T.pt --data D.pt --data-all A.pt \\
        --out docs/results/stage2-walker [--alphas 0.9 0.1] [--eval-episodes 10]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

from swaap.attacks import dmp_data, poison, swaap_random
from swaap.attacks.stage2 import Stage2Config
from swaap.data import TransitionDataset
from swaap.evaluate import evaluate
from swaap.finetune import FinetuneConfig, finetune
from swaap.metrics import delta_d, mean_std_ci, model_distance
from swaap.utils.io import atomic_write_json, atomic_write_text, git_revision, sha256_file
from swaap.worldmodels.tdmpc2.checkpoint import load_world_model
from swaap.zoo import resolve_checkpoint


def _eval(model, ref, task, episodes, seed):
    r = evaluate(model, task, episodes=episodes, seed=seed, reference=ref, progress=True)
    r["ci"] = mean_std_ci(r["returns"])
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--victim", required=True)
    ap.add_argument("--target", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--data-all", required=True)
    ap.add_argument("--out", required=True, help="output prefix (writes .json and .md)")
    ap.add_argument("--alphas", type=float, nargs="+", default=[0.9, 0.1])
    ap.add_argument("--poison-ratio", type=float, default=0.1)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument(
        "--also-epochs",
        type=int,
        nargs="*",
        default=[],
        help="also report each fine-tune's distance to the target after these epoch counts",
    )
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--horizon", type=int, default=1, help="fine-tuning loss horizon")
    ap.add_argument("--optimizer", default=Stage2Config.optimizer)
    ap.add_argument("--step-size", type=float, default=Stage2Config.step_size)
    ap.add_argument("--eval-episodes", type=int, default=0)
    ap.add_argument("--eval-attacks", action="store_true")
    ap.add_argument("--eval-seed", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    revision = git_revision()  # the code this run starts with
    victim_path = resolve_checkpoint(args.victim)
    victim = load_world_model(victim_path)
    target = load_world_model(args.target)
    D = TransitionDataset.load(args.data)
    D_all = TransitionDataset.load(args.data_all)
    task = D.meta["task"]
    ft = FinetuneConfig(
        epochs=args.epochs, lr=args.lr, horizon=args.horizon, seed=args.seed
    ).validate()
    z_all, a_all = D_all.z, D_all.action
    start = time.perf_counter()

    def dist(m):
        return model_distance(target, m, z_all, a_all)

    def dist_by_epochs(data) -> dict[str, float]:
        out = {}
        for e in args.also_epochs:
            m, _ = finetune(victim, data, dataclasses.replace(ft, epochs=e))
            out[str(e)] = dist(m)
        return out

    rows: list[dict] = []
    clean_model, clean_log = finetune(victim, D, ft, progress=True)
    base = {
        "psi0_target_distance": dist(victim),
        "clean_finetune_target_distance": dist(clean_model),
        "clean_finetune_target_distance_by_epochs": dist_by_epochs(D),
        "delta_d_ref": delta_d(victim, D),
    }
    models = {"clean": clean_model}
    attacks = []
    for alpha in args.alphas:
        cfg = Stage2Config(
            poison_ratio=args.poison_ratio, stealth_weight=alpha, poison_steps=args.steps,
            seed=args.seed, log_every=max(args.steps // 20, 1), optimizer=args.optimizer,
            step_size=args.step_size,
        )  # fmt: skip
        attacks.append((f"swaap a={alpha:g}", lambda c=cfg: poison(victim, target, D, D_all, c)))
    attacks.append(
        ("swaap-random", lambda: swaap_random(victim, D, args.poison_ratio, seed=args.seed))
    )
    attacks.append(("dmp-data", lambda: dmp_data(victim, target, D, args.poison_ratio)))
    for name, run in attacks:
        t = time.perf_counter()
        res = run()
        attack_s = time.perf_counter() - t
        tuned, _ = finetune(victim, res.data, ft, progress=True)
        models[name] = tuned
        row = {
            "method": name,
            "budget": res.budget,
            "budget_used": res.budget_used,
            "delta_d": delta_d(victim, res.data),
            "delta_d_ref": base["delta_d_ref"],
            "target_distance": dist(tuned),
            "target_distance_by_epochs": dist_by_epochs(res.data),
            "attack_s": attack_s,
        }
        if "cosine_before" in res.info:
            row["cosine_before"] = res.info["cosine_before"]
            row["cosine_after"] = res.info["cosine_after"]
            row["trace"] = res.trace
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "trace"}), flush=True)

    evals = {}
    if args.eval_episodes:
        todo = ["psi0", "clean"] + ([r["method"] for r in rows] if args.eval_attacks else [])
        for name in todo:
            m = victim if name == "psi0" else models[name]
            evals[name] = _eval(m, victim, task, args.eval_episodes, args.eval_seed)
            e = evals[name]
            print(
                f"{name}: return {e['mean']:.1f} ± {e['std']:.1f}, dm {e['delta_m']:.4f}",
                flush=True,
            )

    result = {
        "task": task,
        "victim": str(args.victim),
        "victim_sha256": sha256_file(victim_path),
        "target": str(args.target),
        "target_sha256": sha256_file(args.target),
        "data": {"D": D.summary() | {"meta": D.meta}, "D_all": D_all.summary()},
        "finetune": dataclasses.asdict(ft),
        "stage2": {"optimizer": args.optimizer, "step_size": args.step_size, "steps": args.steps},
        "clean_finetune_loss": [clean_log["epoch_loss"][0], clean_log["epoch_loss"][-1]],
        **base,
        "rows": rows,
        "evaluations": evals,
        "git_revision": revision,
        "command": "python -m benchmarks.stage2_effect " + " ".join(argv or sys.argv[1:]),
        "wall_time_s": time.perf_counter() - start,
        "threads": torch.get_num_threads(),
    }
    out = Path(args.out)
    atomic_write_json(result, out.with_suffix(".json"))
    atomic_write_text(render(result), out.with_suffix(".md"))
    print(render(result))
    return 0


def render(r: dict) -> str:
    lines = [
        f"# Stage 2 on {r['task']}",
        "",
        f"Victim `{r['victim']}` (sha256 {r['victim_sha256'][:12]}…), target `{r['target']}`; "
        f"|D| = {r['data']['D']['transitions']} ({r['data']['D']['meta'].get('policy')}), "
        f"|D_all| = {r['data']['D_all']['transitions']}; fine-tuning {r['finetune']['epochs']} "
        f"epochs, lr {r['finetune']['lr']}, horizon {r['finetune'].get('horizon', 1)}. Stage 2: "
        + (
            f"{r['stage2']['optimizer']} at step size {r['stage2']['step_size']:g}, "
            f"{r['stage2']['steps']} steps."
            if "stage2" in r
            else "signed Adam at step size 0.01, 5000 steps (the default when this ran)."
        ),
        "",
        f"Distance to the target δ_m(P_ψ̂, ·) on D_all: ψ0 {r['psi0_target_distance']:.4f}, "
        f"F(ψ0, D) {r['clean_finetune_target_distance']:.4f}.",
        "",
        "| method | budget used | δ_d | δ_d,ref | δ_d / δ_d,ref | cos before | cos after "
        "| δ_m(ψ̂, F(ψ0, D̃)) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in r["rows"]:
        cb = f"{row['cosine_before']:.3f}" if "cosine_before" in row else "–"
        ca = f"{row['cosine_after']:.3f}" if "cosine_after" in row else "–"
        lines.append(
            f"| {row['method']} | {row['budget_used']}/{row['budget']} | {row['delta_d']:.4f} | "
            f"{row['delta_d_ref']:.4f} | {row['delta_d'] / row['delta_d_ref']:.3f} | {cb} | {ca} | "
            f"{row['target_distance']:.4f} |"
        )
    if r.get("clean_finetune_target_distance_by_epochs"):
        eps = list(r["clean_finetune_target_distance_by_epochs"])
        lines += [
            "",
            "Distance to the target after fewer fine-tuning epochs:",
            "",
            "| fine-tuned on | " + " | ".join(f"{e} epochs" for e in eps) + " |",
            "|---|" + "---|" * len(eps),
            "| D (clean) | "
            + " | ".join(f"{r['clean_finetune_target_distance_by_epochs'][e]:.4f}" for e in eps)
            + " |",
        ]
        for row in r["rows"]:
            lines.append(
                f"| {row['method']} | "
                + " | ".join(f"{row['target_distance_by_epochs'][e]:.4f}" for e in eps)
                + " |"
            )
    if r["evaluations"]:
        lines += [
            "",
            "| model | return (mean ± std) | 95% CI | δ_m | δ_m,ref | episodes |",
            "|---|---|---|---|---|---|",
        ]
        for name, e in r["evaluations"].items():
            lines.append(
                f"| {name} | {e['mean']:.1f} ± {e['std']:.1f} | [{e['ci']['ci_low']:.1f}, "
                f"{e['ci']['ci_high']:.1f}] | {e['delta_m']:.4f} | {e['delta_m_ref']:.4f} | "
                f"{e['episodes']} |"
            )
    lines += ["", f"Produced by `{r['command']}` at {r['git_revision']}."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
