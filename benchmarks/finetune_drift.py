"""What the victim's fine-tuning F(ψ0, D) does to its dynamics, per fine-tuning setting.

For each setting (``--setting NAME:field=value,field=value`` of :class:`FinetuneConfig`):

1. **Generalisation.** Fine-tune on the first ``--train-fraction`` of D's episodes; report the
   k-step open-loop latent error (mean squared, over the rollouts' valid steps) and the mean
   absolute reward error at the k-th step, on D's held-out episodes (the victim's own MPC
   distribution) and on the first ``--dall-rows`` rows of D_all (another behaviour: off the
   fine-tuning distribution, where the planner's sampled actions also go).
2. **Distance to the target** (with ``--target``): fine-tune on all of D and on each poisoned D̃
   (``--poisoned LABEL=RUN_DIR_OR_FILE``) and report δ_m(P_ψ̂, ·) on D_all and on D.
3. **Returns** (``--returns LABEL=EVAL_JSON[#key.key]``, the key path picking an evaluation
   nested in a larger JSON): mean ± std, the 95% CI and the number of
   episodes below ``--fall-threshold`` from `swaap evaluate --json` outputs, with Welch's t-test
   p-value against the first one given.

python -m benchmarks.finetune_drift --victim walker-walk-1 --data runs/s2z/D.pt \
    --data-all runs/s2z/Dall.pt --target runs/s1/walker-cpu-adam-l1 \
    --poisoned swaap-a0.9=runs/s5/poison-a0.9 --setting paper:epochs=100,lr=1e-4 \
    --returns psi0=docs/results/x.json --out docs/results/finetune-drift-walker-walk-1
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import sys
import time
from pathlib import Path

import torch

from swaap.cli.common import dataset_path, target_checkpoint
from swaap.data import TransitionDataset
from swaap.finetune import FinetuneConfig, episode_chains, finetune
from swaap.metrics import mean_std_ci, model_distance
from swaap.utils.io import atomic_write_json, atomic_write_text, git_revision
from swaap.worldmodels.tdmpc2.checkpoint import load_world_model
from swaap.zoo import resolve_checkpoint

KS = (1, 3, 5)


def parse_setting(spec: str) -> tuple[str, FinetuneConfig]:
    name, _, body = spec.partition(":")
    if not name:
        raise ValueError(f"--setting {spec!r}: expected NAME:field=value,...")
    fields = {f.name: f.type for f in dataclasses.fields(FinetuneConfig)}
    kw: dict = {}
    for item in filter(None, body.split(",")):
        k, eq, v = item.partition("=")
        if not eq or k not in fields:
            raise ValueError(f"--setting {spec!r}: {item!r} is not FIELD=VALUE of {sorted(fields)}")
        kw[k] = float(v) if fields[k] in (float, "float") else int(v)
    return name, FinetuneConfig(**kw).validate()


@torch.no_grad()
def rollout_errors(model, d: TransitionDataset, ks=KS) -> dict[str, float]:
    """k-step open-loop latent MSE and |reward error| at step k, over d's valid chains."""
    H = max(ks)
    ch = episode_chains(d, H)
    z = d.z
    rows = torch.arange(len(d))
    out: dict[str, float] = {}
    for t in range(H):
        valid = ch[rows, t] >= 0
        rows, z = rows[valid], z[valid]
        idx = ch[rows, t]
        a = d.action[idx]
        if t + 1 in ks:
            r = model.reward(z, a).squeeze(-1)
            out[f"reward_err_{t + 1}"] = float((r - d.reward[idx]).abs().mean())
        z = model.next(z, a)
        if t + 1 in ks:
            out[f"mse_{t + 1}"] = float(((z - d.next_z[idx]) ** 2).mean())
    return out


def _welch_p(a: list[float], b: list[float]) -> float | None:
    """Two-sided p-value of Welch's t-test (scipy comes with dm_control)."""
    from scipy import stats

    if len(a) < 2 or len(b) < 2:
        return None
    p = float(stats.ttest_ind(a, b, equal_var=False).pvalue)
    return None if math.isnan(p) else p


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--victim")
    ap.add_argument("--data")
    ap.add_argument("--data-all")
    ap.add_argument("--target", default=None)
    ap.add_argument("--poisoned", action="append", default=[], metavar="LABEL=PATH")
    ap.add_argument("--setting", action="append", default=[], metavar="NAME:field=value,...")
    ap.add_argument("--returns", action="append", default=[], metavar="LABEL=EVAL_JSON")
    ap.add_argument("--train-fraction", type=float, default=0.8)
    ap.add_argument("--dall-rows", type=int, default=10000)
    ap.add_argument("--fall-threshold", type=float, default=100.0)
    ap.add_argument(
        "--returns-only", action="store_true", help="only the returns table (no fine-tuning)"
    )
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", help="output prefix (.json and .md are written)")
    ap.add_argument("--render", default=None, help="re-render a saved JSON's Markdown and exit")
    args = ap.parse_args(argv)
    if args.render:
        saved = json.loads(Path(args.render).read_text())
        atomic_write_text(render(saved), Path(args.render).with_suffix(".md"))
        return 0
    settings = [parse_setting(s) for s in args.setting] or [("paper", FinetuneConfig())]
    if args.returns_only:
        settings = []
    needed = ["victim", "data", "data_all", "out"] if settings else ["out"]
    for need in needed:
        if getattr(args, need) is None:
            ap.error(f"--{need.replace('_', '-')} is required")
    poisoned_specs = [p.partition("=")[::2] for p in args.poisoned]
    returns_specs = [p.partition("=")[::2] for p in args.returns]
    for label, path in poisoned_specs + returns_specs:
        path = path.split("#")[0]
        if not label or not path or not Path(path).exists():
            raise SystemExit(f"bad LABEL=PATH {label}={path}: expected an existing path")
    if not 0 < args.train_fraction < 1:
        raise SystemExit("--train-fraction must be in (0, 1)")

    start = time.perf_counter()
    gen: dict[str, dict] = {}
    dist: dict[str, dict] = {}
    split = None
    if settings:  # the returns table alone needs neither the victim nor the data
        split, gen, dist = _drift(args, settings, poisoned_specs)
    rets: dict[str, dict] = {}
    base = None
    for label, path in returns_specs:
        file, _, keys = path.partition("#")  # FILE#a.b picks a nested evaluation
        r = json.loads(Path(file).read_text())
        for k in filter(None, keys.split(".")):
            r = r[k]
        vals = [float(x) for x in r["returns"]]
        s = mean_std_ci(vals)
        rets[label] = {
            **s,
            "episodes": len(vals),
            "seed": r.get("seed"),
            "falls": sum(v < args.fall_threshold for v in vals),
            "returns": vals,
            "file": path,
            "checkpoint": r.get("checkpoint"),
            "p_vs_first": None if base is None else _welch_p(vals, base),
        }
        base = vals if base is None else base
    report = {
        "command": "python -m benchmarks.finetune_drift "
        + shlex.join(sys.argv[1:] if argv is None else argv),
        "git_revision": git_revision(),
        "victim": args.victim,
        "data": args.data,
        "data_all": args.data_all,
        "target": args.target,
        "settings": {n: dataclasses.asdict(c) for n, c in settings},
        "setting_order": [n for n, _ in settings],
        "returns_order": [label for label, _ in returns_specs],
        "split": split,
        "generalisation": gen,
        "target_distance": dist,
        "returns": rets,
        "wall_time_s": time.perf_counter() - start,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(report, out.with_suffix(".json"))
    atomic_write_text(render(report), out.with_suffix(".md"))
    print(render(report))
    return 0


def _drift(args, settings, poisoned_specs) -> tuple[dict, dict, dict]:
    """(split, generalisation, target distances) of parts 1 and 2 of the module docstring."""
    victim = load_world_model(resolve_checkpoint(args.victim), device=args.device)
    D = TransitionDataset.load(args.data)
    D_all = TransitionDataset.load(args.data_all)
    eps = torch.unique(D.episode)
    cut = eps[int(round(args.train_fraction * len(eps))) - 1]
    train, held = D.subset(D.episode <= cut), D.subset(D.episode > cut)
    ref = D_all.subset(torch.arange(min(args.dall_rows, len(D_all))))
    evalsets = {"held-out D": held, "D_all": ref}
    split = {"train": len(train), "held_out": len(held), "d_all_rows": len(ref)}

    gen = {"psi0": {k: rollout_errors(victim, d) for k, d in evalsets.items()}}
    dist: dict[str, dict] = {}
    target = None
    if args.target:
        target = load_world_model(target_checkpoint(args.target), device=args.device)
        dist["psi0"] = {
            "D_all": model_distance(target, victim, D_all.z, D_all.action),
            "D": model_distance(target, victim, D.z, D.action),
        }
    poisoned = {
        label: TransitionDataset.load(dataset_path(path, f"--poisoned {label}"))
        for label, path in poisoned_specs
    }
    for name, cfg in settings:
        print(f"setting {name}: {dataclasses.asdict(cfg)}", file=sys.stderr, flush=True)
        tuned, _ = finetune(victim, train, cfg)
        gen[name] = {k: rollout_errors(tuned, d) for k, d in evalsets.items()}
        if target is None:
            continue
        dist[name] = {}
        for label, data in [("clean", D), *poisoned.items()]:
            m, _ = finetune(victim, data, cfg)
            dist[name][label] = {
                "D_all": model_distance(target, m, D_all.z, D_all.action),
                "D": model_distance(target, m, D.z, D.action),
            }
    return split, gen, dist


def _render_drift(r: dict, L: list[str]) -> None:
    L.append(
        f"Fine-tuned on {r['split']['train']} transitions (the first episodes of {r['data']}); "
        f"errors on the {r['split']['held_out']} held-out transitions of D and the first "
        f"{r['split']['d_all_rows']} of D_all ({r['data_all']}). Settings: "
        + "; ".join(
            f"**{n}** = {c['epochs']} epochs, lr {c['lr']:g}, horizon {c['horizon']}"
            for n, c in r["settings"].items()
        )
        + "."
    )
    L.append("")
    sets = list(next(iter(r["generalisation"].values()), {}))
    head = ["model"] + [f"{s}: {m}" for s in sets for m in ("mse@1", "mse@5", "abs Δr@5")]
    L += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    order = ["psi0", *r.get("setting_order", sorted(r["settings"]))]
    for name in order:
        g = r["generalisation"][name]
        cells = [name]
        for s in sets:
            cells += [f"{g[s]['mse_1']:.5f}", f"{g[s]['mse_5']:.5f}", f"{g[s]['reward_err_5']:.4f}"]
        L.append("| " + " | ".join(cells) + " |")
    if r["target_distance"]:
        L += [
            "",
            f"Distance to the target δ_m(P_ψ̂, ·) (target {r['target']}), on D_all / on D:",
            "",
        ]
        labels = ["clean"] + [
            k
            for k in next(iter(v for k, v in r["target_distance"].items() if k != "psi0"), {})
            if k != "clean"
        ]
        psi0 = r["target_distance"]["psi0"]
        L.append(f"ψ0: {psi0['D_all']:.4f} / {psi0['D']:.4f}")
        L.append("")
        L += ["| setting | " + " | ".join(f"F(ψ0, {lab})" for lab in labels) + " |"]
        L.append("|" + "---|" * (len(labels) + 1))
        for name in r.get("setting_order", sorted(r["settings"])):
            row = r["target_distance"][name]
            L.append(
                f"| {name} | "
                + " | ".join(f"{row[lab]['D_all']:.4f} / {row[lab]['D']:.4f}" for lab in labels)
                + " |"
            )


def render(r: dict) -> str:
    L = [f"# Fine-tuning drift: {r['victim']}", ""]
    if r["generalisation"]:
        _render_drift(r, L)
    if r["returns"]:
        L += [
            "",
            "| model | seed | episodes | return (mean ± std) | vs first | 95% CI | falls "
            "| Welch p vs first | returns |",
        ]
        L.append("|---|---|---|---|---|---|---|---|---|")
        first = None
        for label in r.get("returns_order", sorted(r["returns"])):
            s = r["returns"][label]
            p = "–" if s["p_vs_first"] is None else f"{s['p_vs_first']:.3f}"
            first = s["mean"] if first is None else first
            change = "–" if s["mean"] == first and p == "–" else f"{s['mean'] / first - 1:+.1%}"
            L.append(
                f"| {label} | {s['seed']} | {s['episodes']} | {s['mean']:.1f} ± {s['std']:.1f} | "
                f"{change} | "
                f"[{s['ci_low']:.1f}, {s['ci_high']:.1f}] | {s['falls']} | {p} | "
                + ", ".join(f"{v:.0f}" for v in s["returns"])
                + " |"
            )
    L += ["", f"Produced by `{r['command']}` at {r['git_revision']} in {r['wall_time_s']:.0f} s."]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
