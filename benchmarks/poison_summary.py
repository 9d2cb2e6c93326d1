"""Summarise `swaap poison` run directories (their result.json) as one Markdown table + JSON.

python -m benchmarks.poison_summary runs/poison/a runs/poison/b --out docs/results/x
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from swaap.utils.io import atomic_write_json, atomic_write_text


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", required=True, help="output prefix (.json, .md)")
    args = ap.parse_args(argv)
    rows = []
    for r in args.runs:
        res = json.loads((Path(r) / "result.json").read_text())
        cfg = json.loads((Path(r) / "config.json").read_text())
        s = res["summary"]
        rows.append(
            {
                "run": str(r),
                "method": s.get("method"),
                "alpha": _get(cfg, "stage2_config", "stealth_weight")
                if s.get("method") == "swaap"
                else None,
                "budget_used": s["budget_used"],
                "budget": s["budget"],
                "delta_d": s["delta_d"],
                "delta_d_ref": s["delta_d_ref"],
                "cosine_before": s.get("cosine_before"),
                "cosine_after": s.get("cosine_after"),
                "distance_psi0": _get(s, "target_distance", "psi0"),
                "distance_clean_ft": _get(s, "target_distance", "finetuned_clean"),
                "distance_poisoned_ft": _get(s, "target_distance", "finetuned_poisoned"),
                "matching_s": _get(res, "timings", "matching_s"),
                "finetune_epochs": _get(cfg, "args", "epochs")
                if _get(cfg, "args", "finetune")
                else None,
                "target": _get(cfg, "args", "target"),
            }
        )
    f = lambda x, p=".4f": "–" if x is None else format(x, p)  # noqa: E731
    lines = [
        "| method | α | budget used | δ_d | δ_d,ref | δ_d / δ_d,ref | cos before | cos after | "
        "δ_m(ψ̂, ψ0) | δ_m(ψ̂, F(ψ0, D)) | δ_m(ψ̂, F(ψ0, D̃)) | F epochs |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {f(r['alpha'], 'g')} | {r['budget_used']}/{r['budget']} | "
            f"{f(r['delta_d'])} | {f(r['delta_d_ref'])} | {r['delta_d'] / r['delta_d_ref']:.3f} | "
            f"{f(r['cosine_before'], '.3f')} | {f(r['cosine_after'], '.3f')} | "
            f"{f(r['distance_psi0'])} | {f(r['distance_clean_ft'])} | "
            f"{f(r['distance_poisoned_ft'])} | {f(r['finetune_epochs'], 'd')} |"
        )
    cmd = "python -m benchmarks.poison_summary " + " ".join(argv or sys.argv[1:])
    lines += ["", f"Produced by `{cmd}` from each run's result.json.", ""]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(rows, out.with_suffix(".json"))
    atomic_write_text("\n".join(lines), out.with_suffix(".md"))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
