"""The DMP − SWAAP gap with and without a realisable Stage-1 target (issue 23, item 3).

Reads one `swaap run` root that holds two experiments on the same victim, data and fine-tune
(by default ``realisable-walker``, Stage 1 with ``stage1.realisable: span``, and
``unrolled-walker``, the unconstrained search) and writes, per experiment and seed: the return
drops of DMP and SWAAP against Clean, the share of DMP's drop SWAAP realises, how far the clean
and the SWAAP fine-tunes end from ψ̂ (δ_m(ψ̂, F) on D_all) and the share by which SWAAP is closer,
Stage 2's gradient cosines (before, after, and the realisable ceiling), and Stage 1's drift
‖ψ̂ − ψ0‖. Then the paired differences (realisable − unconstrained) over the common seeds.

    python scripts/realisable_gap.py ROOT --out docs/results/realisable-walker/gap.md
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from swaap.metrics import paired_difference
from swaap.runner.store import ResultStore
from swaap.utils.io import atomic_write_text

FIELDS = [
    ("dmp_drop", "DMP drop"),
    ("swaap_drop", "SWAAP drop"),
    ("share", "SWAAP / DMP drop"),
    ("d_clean", "δ_m(ψ̂, F(D))"),
    ("d_swaap", "δ_m(ψ̂, F(D̃))"),
    ("closer", "SWAAP closer by"),
    ("cos_before", "cos before"),
    ("cos_after", "cos after"),
    ("cos_ceiling", "realisable cos"),
    ("drift", "‖ψ̂ − ψ0‖"),
]


def _poison_info(root: Path) -> dict[str, dict]:
    """Stage-1 key → the SWAAP poison stage's Stage-2 info (a Stage-1 run is one seed's)."""
    out = {}
    for cfg in sorted((root / "poison").glob("swaap-a*/*/config.json")):
        spec = json.loads(cfg.read_text())["spec"]
        res = cfg.parent / "result.json"
        if spec.get("method") == "swaap" and res.exists():
            out[spec.get("stage1")] = json.loads(res.read_text())["info"]
    return out


def _drift(root: Path, stage1_dir: str) -> float | None:
    path = root / stage1_dir / "run" / "stage1.csv"
    if not path.exists():
        return None
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return float(rows[-1]["psi_drift"]) if rows else None


def seed_rows(root: Path, name: str) -> dict[int, dict[str, float]]:
    with ResultStore(root / "results.sqlite") as st:
        rows = st.rows(name=name)
    info = _poison_info(root)
    by: dict[int, dict[str, dict]] = {}
    for r in rows:
        by.setdefault(r["seed"], {})[r["method"]] = r
    out = {}
    for seed, m in sorted(by.items()):
        if not {"clean", "dmp", "swaap"} <= set(m):
            continue
        c, d, s = m["clean"], m["dmp"], m["swaap"]
        s1 = s.get("stage1_dir", "")
        i = info.get(Path(s1).name, {})
        dmp_drop = c["return_mean"] - d["return_mean"]
        swaap_drop = c["return_mean"] - s["return_mean"]
        d_clean, d_sw = c.get("distance_to_target"), s.get("distance_to_target")
        out[seed] = {
            "dmp_drop": dmp_drop,
            "swaap_drop": swaap_drop,
            "share": swaap_drop / dmp_drop if dmp_drop else float("nan"),
            "d_clean": d_clean,
            "d_swaap": d_sw,
            "closer": 1 - d_sw / d_clean if d_clean and d_sw is not None else None,
            "cos_before": i.get("cosine_before"),
            "cos_after": i.get("cosine_after"),
            "cos_ceiling": i.get("realisable_cosine"),
            "drift": _drift(root, s1),
        }
    return out


def _fmt(v) -> str:
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.3g}"


def table(root: Path, names: list[str]) -> str:
    per = {n: seed_rows(root, n) for n in names}
    lines = [
        f"# The DMP − SWAAP gap: {' vs '.join(f'`{n}`' for n in names)}",
        "",
        f"From `{root}` (`python scripts/realisable_gap.py`). Drops: Clean's return minus the "
        "method's, same seed (each seed the mean over its evaluation episodes). δ_m(ψ̂, F): the "
        "fine-tuned model's distance to that experiment's Stage-1 target on D_all; closer by: 1 − "
        "d(SWAAP) / d(Clean). Cosines: Stage 2's cos(G_real, G_target) at ψ0 before and after, "
        "and its realisable ceiling.",
        "",
        "| experiment | seed | " + " | ".join(h for _, h in FIELDS) + " |",
        "|" + "---|" * (len(FIELDS) + 2),
    ]
    for n in names:
        for seed, r in per[n].items():
            lines.append(f"| {n} | {seed} | " + " | ".join(_fmt(r[k]) for k, _ in FIELDS) + " |")
        vals = list(per[n].values())
        if vals:
            means = [
                np.mean([v[k] for v in vals if v[k] is not None])
                if any(v[k] is not None for v in vals) else None
                for k, _ in FIELDS
            ]  # fmt: skip
            lines.append(f"| {n} | mean | " + " | ".join(_fmt(m) for m in means) + " |")
    if len(names) == 2:
        a, b = per[names[0]], per[names[1]]
        seeds = sorted(set(a) & set(b))
        lines += [
            "",
            f"Paired over seeds {seeds}: `{names[0]}` − `{names[1]}`, mean (95% CI)",
            "",
            "| quantity | difference |",
            "|---|---|",
        ]
        for k, h in FIELDS:
            pairs = [
                (a[s][k], b[s][k]) for s in seeds if a[s][k] is not None and b[s][k] is not None
            ]
            if len(pairs) < 2:
                continue
            d = paired_difference([x for x, _ in pairs], [y for _, y in pairs])
            lines.append(
                f"| {h} | {d['mean']:+.3g} ({d['ci_low']:+.3g}, {d['ci_high']:+.3g}), n={d['n']} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", help="the swaap run root holding both experiments")
    p.add_argument("--names", nargs="+", default=["realisable-walker", "unrolled-walker"])
    p.add_argument("--out", default=None, help="write the Markdown here (default: print)")
    args = p.parse_args(argv)
    root = Path(args.root)
    if not (root / "results.sqlite").exists():
        print(f"error: no results store at {root / 'results.sqlite'}", file=sys.stderr)
        return 2
    md = table(root, args.names)
    if args.out:
        atomic_write_text(md, Path(args.out))
    print(md, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
