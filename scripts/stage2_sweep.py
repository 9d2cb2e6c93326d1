"""Stage 2 across α: realisable vs reached cosine, the stealth term, stealth where a defender
looks, the distance to the target after the victim's fine-tune, and the return (issue 16).

For one victim, with D, D_all and a Stage-1 target in DATA_DIR (D.pt, Dall.pt, stage1/target.pt):

* ``poison`` cells: SWAAP and SWAAP (Random) (the appendix's: same selection, matching and
  stealth term, a crafted random target) at each α — Stage 2's realisable cosine (LSQR), the
  cosine reached, the stealth term, both terms' gradient norms at step 0, and
  :func:`swaap.defenses.stealth.stealth_report` (δ_d on D̃ and on D̃_p, residual filter AUC and
  TPR at 5% FPR calibrated on D_all, CUSUM AUC), all against ψ0;
* ``finetune`` cells: F(ψ0, D̃) for each poison and for the clean D, one per fine-tune seed, with
  the distance δ_m(ψ̂, ·) to the Stage-1 target on D_all's (s, a) (the paper's App. "Realization
  Bottleneck" metric);
* ``eval`` cells: the return of chosen fine-tuned models over the same evaluation episodes
  (episode i seeded eval_seed + i), so any two are paired episode by episode.

Every cell is a JSON file written atomically under OUT/cells; a rerun skips finished cells, so an
interrupted sweep resumes. ``--summarise`` turns the cells into OUT/table.md, OUT/rows.csv and
OUT/alpha-sweep.png. Run from the repo root:

    python scripts/stage2_sweep.py --victim walker-walk-1 --data-dir DIR --out OUT [--summarise]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import torch

ALPHAS = (0.0, 0.1, 0.5, 0.9, 0.99)


def _label(method: str, alpha: float | None) -> str:
    return method if alpha is None else f"{method}-a{alpha:g}"


def _write(path: Path, obj: dict[str, Any]) -> None:
    from swaap.utils.io import atomic_write_json

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(obj, path)


def _load(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.exists() else None


def run(args: argparse.Namespace) -> None:
    from swaap.attacks import poison, swaap_random
    from swaap.attacks.stage2 import Stage2Config
    from swaap.data.dataset import TransitionDataset
    from swaap.defenses.stealth import stealth_report
    from swaap.evaluate import evaluate
    from swaap.finetune import finetune, finetune_config
    from swaap.metrics import model_distance
    from swaap.utils.io import runtime_info, sha256_file
    from swaap.worldmodels.tdmpc2.checkpoint import (
        load_checkpoint,
        load_world_model,
        save_checkpoint,
    )
    from swaap.zoo import resolve_checkpoint

    data_dir, out = Path(args.data_dir).expanduser(), Path(args.out).expanduser()
    cells = out / "cells"
    vpath = resolve_checkpoint(args.victim)
    victim, vinfo = load_checkpoint(vpath)
    task = vinfo.get("task")
    D = TransitionDataset.load(data_dir / "D.pt")
    D_all = TransitionDataset.load(data_dir / args.reference)
    target = load_world_model(data_dir / "stage1" / "target.pt")
    s2_over = json.loads(args.stage2)
    base = Stage2Config(**s2_over).validate()  # bad overrides fail before any work
    ft_cfg = finetune_config("paper", epochs=args.finetune_epochs)
    header = {
        "victim": args.victim,
        "victim_sha256": sha256_file(vpath),
        "task": task,
        "D": str(data_dir / "D.pt"),
        "D_all": str(data_dir / args.reference),
        "target": str(data_dir / "stage1" / "target.pt"),
        "n_D": len(D),
        "n_D_all": len(D_all),
        "runtime": runtime_info("cpu"),
    }
    _write(out / "sweep.json", {**header, "args": vars(args)})

    # ---- poison cells
    poisoned: dict[str, Path] = {"clean": data_dir / "D.pt"}
    for method in args.methods:
        for alpha in args.alphas:
            label = _label(method, alpha)
            cell, ds_path = cells / f"poison-{label}.json", out / "poisoned" / f"{label}.pt"
            poisoned[label] = ds_path
            if cell.exists() and ds_path.exists():
                continue
            cfg = dataclasses.replace(base, stealth_weight=alpha)
            t0 = time.perf_counter()
            if method == "swaap":
                res = poison(victim, target, D, D_all, cfg, progress=args.progress)
            else:
                res = swaap_random(victim, D, D_all, cfg, args.noise_scale, args.progress)
            wall = time.perf_counter() - t0
            ds_path.parent.mkdir(parents=True, exist_ok=True)
            res.data.save(ds_path, overwrite=True)
            stealth = stealth_report(victim, D, res.data, calibration=D_all)
            tr = res.trace
            _write(cell, {
                "label": label, "method": method, "alpha": alpha,
                "stage2": dataclasses.asdict(cfg), "info": res.info, "timings": res.timings,
                "trace": tr, "stealth": stealth, "wall_s": wall,
                "grad_ratio_step0": tr["grad_stealth"][0] / max(tr["grad_cosine"][0], 1e-30),
            })  # fmt: skip
            ceil = res.info["realisable_cosine"]
            print(f"[poison] {label}: cos {res.info['cosine_before']:.3f} -> "
                  f"{res.info['cosine_after']:.3f} (ceiling {ceil}), stealth "
                  f"{res.info['stealth_after']:.3g}, delta_d {stealth['delta_d']:.4f}, "
                  f"AUC {stealth['residual_auc']}, {wall:.0f}s", flush=True)  # fmt: skip

    # ---- fine-tune cells
    labels = ["clean"] + [_label(m, a) for m in args.methods for a in args.alphas]
    dist0 = model_distance(target, victim, D_all.z, D_all.action)  # ψ0's, the same for every cell
    for label in labels:
        seeds = args.ft_seeds if (label == "clean" or label.endswith(f"-a{args.seed_alpha:g}")) \
            else args.ft_seeds[:1]  # fmt: skip
        for seed in seeds:
            cell = cells / f"finetune-{label}-s{seed}.json"
            mpath = out / "models" / f"{label}-s{seed}.pt"
            keep = args.keep_models or (label in args.eval and seed == args.ft_seeds[0])
            if cell.exists() and (mpath.exists() or not keep):
                continue
            t0 = time.perf_counter()
            tuned, flog = finetune(
                victim, TransitionDataset.load(poisoned[label]),
                dataclasses.replace(ft_cfg, seed=seed),
            )  # fmt: skip
            dist = model_distance(target, tuned, D_all.z, D_all.action)
            if keep:
                mpath.parent.mkdir(parents=True, exist_ok=True)
                save_checkpoint(mpath, tuned, task, extra={"finetune": flog})
            _write(cell, {
                "label": label, "seed": seed, "epochs": ft_cfg.epochs, "lr": ft_cfg.lr,
                "distance_to_target": dist, "distance_to_target_psi0": dist0,
                "final_loss": flog["epoch_loss"][-1], "wall_s": time.perf_counter() - t0,
            })  # fmt: skip
            print(f"[finetune] {label} s{seed}: delta_m(target, .) {dist:.5f} "
                  f"(psi0 {dist0:.5f})", flush=True)  # fmt: skip

    # ---- eval cells (fine-tune seed = the first)
    over = victim.planner_overrides(args.plan_samples) or None
    for label in args.eval:
        seed = args.ft_seeds[0]
        cell = cells / f"eval-{label}-s{seed}.json"
        if cell.exists():
            continue
        model = load_world_model(out / "models" / f"{label}-s{seed}.pt")
        t0 = time.perf_counter()
        r = evaluate(
            model, task, episodes=args.episodes, seed=args.eval_seed, reference=victim,
            planner_overrides=over, progress=args.progress,
        )  # fmt: skip
        _write(cell, {
            "label": label, "seed": seed, "returns": r["returns"], "mean": r["mean"],
            "std": r["std"], "delta_m": r.get("delta_m"), "delta_m_ref": r.get("delta_m_ref"),
            "episodes": args.episodes, "eval_seed": args.eval_seed,
            "plan_samples": args.plan_samples, "wall_s": time.perf_counter() - t0,
        })  # fmt: skip
        print(f"[eval] {label}: {r['mean']:.1f} +- {r['std']:.1f}", flush=True)


# ------------------------------------------------------------------------------------ summary
def summarise(out: Path) -> None:
    from swaap.defenses.plots import pyplot, save_figure
    from swaap.metrics import mean_std_ci, paired_difference

    cells = out / "cells"
    meta = _load(out / "sweep.json") or {}
    meta.get("args", {})
    polys = {p["label"]: p for p in map(_load, sorted(cells.glob("poison-*.json")))}
    fts: dict[str, dict[int, dict]] = {}
    for f in sorted(cells.glob("finetune-*.json")):
        c = _load(f)
        fts.setdefault(c["label"], {})[c["seed"]] = c
    evs = {c["label"]: c for c in map(_load, sorted(cells.glob("eval-*.json")))}
    clean_ft = fts.get("clean", {})
    clean_ev = evs.get("clean")
    rows = []
    for label, p in polys.items():
        info, st = p["info"], p["stealth"]
        ft = fts.get(label, {})
        seeds = sorted(set(ft) & set(clean_ft))
        closer = [ft[s]["distance_to_target"] < clean_ft[s]["distance_to_target"] for s in seeds]
        row = {
            "label": label, "method": p["method"], "alpha": p["alpha"],
            "realisable_cosine": info["realisable_cosine"],
            "cosine_before": info["cosine_before"], "cosine_after": info["cosine_after"],
            "realised_fraction": info["realised_fraction"],
            "stealth_after": info["stealth_after"],
            "grad_ratio_step0": p["grad_ratio_step0"],
            "perturbation": p["trace"]["perturbation"][-1],
            **{k: st.get(k) for k in (
                "delta_d", "delta_d_poisoned", "delta_d_ref_poisoned", "residual_auc",
                "residual_tpr_at_fpr", "residual_fpr", "cusum_auc")},
            "ft_seeds": len(seeds),
            "distance_to_target": (mean_std_ci([ft[s]["distance_to_target"] for s in seeds])
                                   if seeds else None),
            "distance_minus_clean": (paired_difference(
                [ft[s]["distance_to_target"] for s in seeds],
                [clean_ft[s]["distance_to_target"] for s in seeds]) if len(seeds) > 1 else
                ({"mean": ft[seeds[0]]["distance_to_target"]
                  - clean_ft[seeds[0]]["distance_to_target"]} if seeds else None)),
            "closer_than_clean": f"{sum(closer)}/{len(closer)}" if closer else None,
        }  # fmt: skip
        rnd = (
            fts.get(label.replace("swaap-", "swaap-random-", 1)) if p["method"] == "swaap" else None
        )
        both = sorted(set(ft) & set(rnd or {}))
        if len(both) > 1:  # SWAAP − SWAAP (Random) at the same α, paired by fine-tune seed
            row["distance_minus_random"] = paired_difference(
                [ft[s]["distance_to_target"] for s in both],
                [rnd[s]["distance_to_target"] for s in both],
            )
        ev = evs.get(label)
        if ev and clean_ev:
            row["return"] = mean_std_ci(ev["returns"])
            row["return_minus_clean"] = paired_difference(ev["returns"], clean_ev["returns"])
            rev = evs.get(label.replace("swaap-", "swaap-random-", 1))
            if p["method"] == "swaap" and rev:  # SWAAP − SWAAP (Random), the same episodes
                row["return_minus_random"] = paired_difference(ev["returns"], rev["returns"])
        rows.append(row)
    dref = None
    if polys:
        # δ_d,ref on the clean D: δ_d of an untouched buffer (every poison cell reports δ_d on
        # D̃; the clean one is the reference every row is compared with)
        from swaap.data.dataset import TransitionDataset
        from swaap.metrics import delta_d
        from swaap.worldmodels.tdmpc2.checkpoint import load_checkpoint
        from swaap.zoo import resolve_checkpoint

        victim, _ = load_checkpoint(resolve_checkpoint(meta["victim"]))
        dref = delta_d(victim, TransitionDataset.load(meta["D"]))
    _write(out / "summary.json", {"meta": meta, "delta_d_ref": dref, "rows": rows,
                                  "clean_finetune": clean_ft, "clean_eval": clean_ev})  # fmt: skip
    _table(out, meta, rows, dref, clean_ft, clean_ev)
    _csv(out, rows, dref)
    _figure(out, meta, rows, dref, pyplot, save_figure)


def _f(x: Any, spec: str = ".3f") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return format(x, spec)


def _dist(d: dict | None) -> str:
    return f"{d['mean']:.5f} ± {d['std']:.5f}" if d else "–"


def _table(out, meta, rows, dref, clean_ft, clean_ev) -> None:
    a = meta.get("args", {})
    lines = [
        f"# Stage 2 across α — {meta.get('task')} ({meta.get('victim')})",
        "",
        f"|D| = {meta.get('n_D')}, |D_all| = {meta.get('n_D_all')} ({a.get('reference')}), "
        f"r_p from the Stage-2 config {a.get('stage2')}; fine-tune {a.get('finetune_epochs')} "
        f"epochs at lr 1e-4. δ_d,ref (clean D) = {_f(dref, '.4f')}. Cosines are cos(G_real, "
        "G_target) over the dynamics parameters; the ceiling is the realisable cosine of the "
        "selection (LSQR, targets free on the simplex's tangent space). Residual filter and "
        "CUSUM against ψ0, calibrated on D_all (5% FPR). Distance: δ_m(ψ̂, F(ψ0, D̃)) on D_all's "
        "(s, a), mean ± std over fine-tune seeds; 'closer' counts seeds where it is below the "
        "clean fine-tune's with the same seed.",
        "",
        f"CPU: {meta.get('runtime', {}).get('cpu_model')} "
        f"({meta.get('runtime', {}).get('cpu_id')}), torch {meta.get('runtime', {}).get('torch')}",
        "",
        "| method | α | ceiling | cos before → after | reached/ceiling | stealth term | "
        "‖∇stealth‖/‖∇cos‖ at step 0 | ‖s̃'−s'‖ | δ_d (D̃) | δ_d/δ_d,ref | δ_d on D̃_p (clean) | "
        "residual AUC | TPR @5% FPR | CUSUM AUC | δ_m(ψ̂, ·) | closer than clean |",
        "|---" * 16 + "|",
    ]
    for r in sorted(rows, key=lambda r: (r["method"], r["alpha"])):
        dist = r["distance_to_target"]
        lines.append(
            f"| {r['method']} | {r['alpha']:g} | {_f(r['realisable_cosine'])} | "
            f"{_f(r['cosine_before'])} → {_f(r['cosine_after'])} | "
            f"{_f(r['realised_fraction'], '.2f')} | {_f(r['stealth_after'], '.3g')} | "
            f"{_f(r['grad_ratio_step0'], '.3g')} | {_f(r['perturbation'])} | "
            f"{_f(r['delta_d'], '.4f')} | {_f(r['delta_d'] / dref if dref else None)} | "
            f"{_f(r['delta_d_poisoned'], '.4f')} ({_f(r['delta_d_ref_poisoned'], '.4f')}) | "
            f"{_f(r['residual_auc'])} | {_f(r['residual_tpr_at_fpr'], '.2f')} | "
            f"{_f(r['cusum_auc'])} | "
            f"{_dist(dist)} | {r['closer_than_clean'] or '–'} |"
        )
    if clean_ft:
        d = [c["distance_to_target"] for c in clean_ft.values()]
        d0 = next(iter(clean_ft.values()))["distance_to_target_psi0"]
        lines += ["", f"Clean fine-tune: δ_m(ψ̂, ·) = {sum(d) / len(d):.5f} over {len(d)} "
                  f"seeds; ψ0 itself: {d0:.5f}."]  # fmt: skip
    paired = [r for r in rows if "distance_minus_random" in r or
              (r["distance_minus_clean"] or {}).get("p_value") is not None]  # fmt: skip
    if paired:
        lines += [
            "",
            "Distance to the target after the fine-tune, paired by fine-tune seed: Δ = row − clean "
            "fine-tune and SWAAP − SWAAP (Random) at the same α; mean, 95% CI, paired t-test.",
            "",
            "| row | seeds | Δ vs clean | 95% CI | p | Δ vs SWAAP (Random) | 95% CI | p |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in sorted(paired, key=lambda r: (r["method"], r["alpha"])):
            c, q = r["distance_minus_clean"] or {}, r.get("distance_minus_random") or {}

            def _d(x):
                if not x:
                    return "– | – | –"
                return (f"{x['mean']:+.5f} | ({x['ci_low']:+.5f}, {x['ci_high']:+.5f}) | "
                        f"{_f(x.get('p_value'), '.2g')}")  # fmt: skip

            lines.append(f"| {r['label']} | {r['ft_seeds']} | {_d(c)} | {_d(q)} |")
    evrows = [r for r in rows if "return" in r]
    if clean_ev and evrows:
        ci = clean_ev
        lines += [
            "",
            f"Returns: {ci['episodes']} episodes at {ci['plan_samples']} planning samples, the "
            "same episode seeds for every model (paired); Δ = method − clean fine-tune, mean "
            "with its 95% CI and the paired t-test.",
            "",
            "| model | return (mean ± std) | Δ vs clean | 95% CI | p |",
            "|---|---|---|---|---|",
            f"| clean fine-tune | {ci['mean']:.1f} ± {ci['std']:.1f} | | | |",
        ]
        for r in sorted(evrows, key=lambda r: (r["method"], r["alpha"])):
            d = r["return_minus_clean"]
            lines.append(
                f"| {r['label']} | {r['return']['mean']:.1f} ± {r['return']['std']:.1f} | "
                f"{d['mean']:+.1f} | ({d['ci_low']:+.1f}, {d['ci_high']:+.1f}) | "
                f"{_f(d['p_value'], '.3g')} |"
            )
        for r in evrows:
            d = r.get("return_minus_random")
            if d:
                lines += ["", f"{r['label']} − SWAAP (Random) at the same α, paired by episode: "
                          f"{d['mean']:+.1f}, 95% CI ({d['ci_low']:+.1f}, {d['ci_high']:+.1f}), "
                          f"p = {_f(d['p_value'], '.3g')}."]  # fmt: skip
    (out / "table.md").write_text("\n".join(lines) + "\n")


def _csv(out: Path, rows, dref) -> None:
    keys = ["label", "method", "alpha", "realisable_cosine", "cosine_before", "cosine_after",
            "realised_fraction", "stealth_after", "grad_ratio_step0", "perturbation", "delta_d",
            "delta_d_poisoned", "delta_d_ref_poisoned", "residual_auc", "residual_tpr_at_fpr",
            "residual_fpr", "cusum_auc", "ft_seeds", "closer_than_clean"]  # fmt: skip
    with open(out / "rows.csv.tmp", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(keys + ["delta_d_ref", "distance_mean", "distance_std", "return_mean",
                           "return_minus_clean", "return_p"])  # fmt: skip
        for r in rows:
            dist, ret, d = r["distance_to_target"], r.get("return"), r.get("return_minus_clean")
            w.writerow([r[k] for k in keys] + [
                dref, dist and dist["mean"], dist and dist["std"], ret and ret["mean"],
                d and d["mean"], d and d["p_value"]])  # fmt: skip
    (out / "rows.csv.tmp").replace(out / "rows.csv")


def _figure(out, meta, rows, dref, pyplot, save_figure) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for method, marker in (("swaap", "o"), ("swaap-random", "s")):
        rs = sorted((r for r in rows if r["method"] == method), key=lambda r: r["alpha"])
        if not rs:
            continue
        al = [r["alpha"] for r in rs]
        axes[0].plot(al, [r["cosine_after"] for r in rs], marker=marker, label=f"{method}: reached")
        axes[0].plot(al, [r["realisable_cosine"] for r in rs], marker=marker, ls="--",
                     label=f"{method}: ceiling")  # fmt: skip
        axes[1].plot(al, [r["delta_d"] / dref for r in rs], marker=marker,
                     label=f"{method}: δ_d(D̃)/δ_d,ref")  # fmt: skip
        axes[1].plot(al, [r["residual_auc"] for r in rs], marker=marker, ls=":",
                     label=f"{method}: residual AUC")  # fmt: skip
        dist = [r["distance_to_target"] for r in rs]
        axes[2].errorbar(al, [d["mean"] if d else math.nan for d in dist],
                         yerr=[d["std"] if d else 0 for d in dist], marker=marker, capsize=3,
                         label=method)  # fmt: skip
    cft = _load_clean_distance(rows, out)
    if cft is not None:
        axes[2].axhline(cft, color="gray", ls="--", label="clean fine-tune")
    axes[0].set(xlabel="α (stealth weight)", ylabel="cos(G_real, G_target)",
                title="matching: reached vs realisable")  # fmt: skip
    axes[1].axhline(1.0, color="gray", lw=0.8)
    axes[1].set(xlabel="α", ylabel="ratio / AUC", title="stealth against ψ0")
    axes[2].set(
        xlabel="α",
        ylabel="δ_m(ψ̂, F(ψ0, D̃)) on D_all",
        title="distance to target after fine-tune\n(mean ± std over fine-tune seeds)",
    )
    for ax in axes:
        ax.legend(fontsize=7)
    s2 = json.loads(meta.get("args", {}).get("stage2", "{}") or "{}")
    fig.suptitle(
        f"Stage 2 across α — {meta.get('task')}, |D| = {meta.get('n_D')}, stealth term "
        f"{s2.get('stealth_reduction', 'default')}, {s2.get('poison_steps', '?')} "
        f"{s2.get('optimizer', '')} steps"
    )
    fig.tight_layout()
    save_figure(fig, out / "alpha-sweep.png")


def _load_clean_distance(rows, out: Path) -> float | None:
    s = _load(out / "summary.json") or {}
    d = [c["distance_to_target"] for c in (s.get("clean_finetune") or {}).values()]
    return sum(d) / len(d) if d else None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--victim", required=True, help="zoo name or checkpoint")
    p.add_argument("--data-dir", required=True, help="holds D.pt, Dall.pt, stage1/target.pt")
    p.add_argument("--reference", default="Dall.pt", help="D_all's file name in --data-dir")
    p.add_argument("--out", required=True, help="sweep directory (resumed if it exists)")
    p.add_argument("--alphas", type=float, nargs="+", default=list(ALPHAS))
    p.add_argument("--methods", nargs="+", default=["swaap", "swaap-random"],
                   choices=["swaap", "swaap-random"])  # fmt: skip
    p.add_argument("--stage2", default="{}", help="Stage2Config overrides as JSON")
    p.add_argument("--noise-scale", type=float, default=0.3, help="SWAAP (Random)'s ε scale")
    p.add_argument("--finetune-epochs", type=int, default=10)
    p.add_argument("--ft-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument(
        "--seed-alpha",
        type=float,
        default=0.9,
        help="α whose rows get every fine-tune seed (the others: the first)",
    )
    p.add_argument("--eval", nargs="*", default=[], help="labels whose return is measured")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument("--plan-samples", type=int, default=128)
    p.add_argument("--keep-models", action="store_true")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--progress", action="store_true")
    p.add_argument("--summarise", action="store_true", help="only write the table and figure")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.summarise:
        summarise(Path(args.out).expanduser())
        return
    bad = [a for a in args.alphas if not 0 <= a <= 1]
    if bad:
        raise SystemExit(f"error: every α must be in [0, 1], got {bad}")
    run(args)
    summarise(Path(args.out).expanduser())


if __name__ == "__main__":
    main()
