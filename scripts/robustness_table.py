"""A Markdown table of fine-tune robustness records (``swaap zoo robustness`` record.json files).

    python scripts/robustness_table.py docs/results/finetune-robustness/*/record.json \
        --out docs/results/finetune-robustness/table.md

One row per record: the victim, the setting, ψ0's and the fine-tuned return (mean ± std over the
episodes), the mean change, Welch's p, the paired difference with its 95% CI, how far the
fine-tune moved the model on D_all next to ψ0's own error there, the success rates where the task
has a success signal (with McNemar's exact p over the paired episodes), and the verdict.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from swaap.utils.io import atomic_write_text
from swaap.zoo.robustness import RECORD_FORMAT, change_text


def cpu_text(rec: dict, run_dir: Path | None = None) -> str:
    """The CPU(s) and torch thread counts the record's cells ran on: each cell's own runtime
    (``evals/*.json`` beside the record, where the run's folder has them; a ψ0 cell that only
    knows its adopting process is left out), else the record's, which is that of the process
    that assembled it."""
    evals = run_dir / "evals" if run_dir is not None else None
    rts = [
        json.loads(p.read_text()).get("runtime")
        for p in (sorted(evals.glob("*.json")) if evals is not None and evals.is_dir() else [])
    ]
    # a ψ0 cell adopted from a zoo entry before it copied the evaluation's runtime holds the
    # adopting process's ("note"): not where ψ0 ran
    rts = [r for r in rts if r and "note" not in r] or [rec.get("runtime") or {}]
    cpus = sorted({f"{r.get('cpu_model', '?')} ({r.get('cpu_id', '?')})" for r in rts})
    threads = sorted({str(r.get("threads", "?")) for r in rts})
    return f"{'; '.join(cpus)}, {'/'.join(threads)} thr"


def row(name: str, rec: dict, run_dir: Path | None = None) -> str:
    ft, psi0, pd = rec["finetuned_all"], rec["psi0"], rec["paired"]
    per_seed = ", ".join(f"{f['mean']:.1f}" for f in rec["finetuned"])
    dist = rec["distance_to_psi0_dall"]["mean"]
    scale = rec.get("psi0_delta_m_dall")
    cpu_name = cpu_text(rec, run_dir)
    sc = rec.get("success")
    success = (
        f"{sc['psi0']:.0%} → {sc['finetuned']:.0%} (McNemar p {sc['mcnemar_p']:.3f})" if sc else "–"
    )
    return (
        f"| {name} | {rec['setting_label']}{' (paper)' if rec['paper_setting'] else ''} "
        f"| {rec['evaluation']['num_samples']} | {psi0['mean']:.1f} ± {psi0['std']:.1f} "
        f"(n={psi0['n']}) | {ft['mean']:.1f} ± {ft['std']:.1f} (n={ft['n']}; per D: {per_seed}) "
        f"| {change_text(rec)} | {rec['welch_p']:.3f} "
        f"| {pd['mean']:+.1f} [{pd['ci_low']:+.1f}, {pd['ci_high']:+.1f}] "
        f"| {dist:.4f} ({'' if scale is None else f'{dist / scale:.0%} of ψ0 δ_m {scale:.4f}'}) "
        f"| {success} "
        f"| {'✓' if rec['passes'] else '✗'} "
        f"| {'✓' if rec.get('harmless') else '✗'} "
        f"(p {rec.get('welch_p_decrease', float('nan')):.3f}) | {cpu_name} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("records", nargs="+", help="record.json files")
    ap.add_argument("--out", default=None, help="write the table here (else print)")
    args = ap.parse_args(argv)
    lines = [
        "| victim (run) | setting | plan samples | ψ0 return | F(ψ0, D) return | change "
        "| Welch p | paired F − ψ0 [95% CI] | δ_m(ψ0, F) on D_all | success ψ0 → F "
        "| passes (±3%, p > 0.05) "
        "| harmless (≥ −3%, one-sided p of a drop > 0.05) | CPU (the cells') |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for path in args.records:
        rec = json.loads(Path(path).read_text())
        if rec.get("format") != RECORD_FORMAT:
            raise SystemExit(f"error: {path} is not a robustness record")
        lines.append(row(Path(path).parent.name, rec, Path(path).parent))
    text = "\n".join(lines) + "\n"
    if args.out:
        atomic_write_text(text, args.out)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
