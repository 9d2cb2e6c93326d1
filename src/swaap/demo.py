"""`make demo`: the whole SWAAP pipeline on a shipped zoo victim with the ``cpu`` preset, trimmed
to run in about 15 minutes on a 2-core CPU: collect D and D_all, Stage 1 (BOME), Stage 2,
fine-tuning, evaluation of every method, the defenses; then the results table and the report.
It prints what it trims from the paper's protocol first. A second run reuses every finished
stage (delete the run root to start over)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "demo.yaml"


def _diff(a, b, prefix=""):
    out = []
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(va):
            out += _diff(va, vb, key + ".")
        elif va != vb and f.name not in ("name", "sweep"):
            out.append((key, vb, va))
    return out


def main(argv: list[str] | None = None) -> int:
    from swaap.runner.config import experiment_config, load_config
    from swaap.runner.pipeline import run_experiment
    from swaap.runner.report import build_report, main_table, paired_table

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(CONFIG))
    ap.add_argument("--root", default="runs/demo/exp")
    ap.add_argument("--report", default="runs/demo/report")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = ap.parse_args(argv)
    start = time.perf_counter()
    cfg = load_config(args.config, args.set)
    paper = experiment_config("paper")
    print(
        f"swaap demo: {cfg.victim}, methods {cfg.methods}, α {cfg.alphas}, r_p {cfg.poison_ratio}"
    )
    print("trimmed from the paper's protocol (field: paper -> demo):")
    for key, p, d in _diff(cfg, paper):
        print(f"  {key}: {p} -> {d}")
    rows = run_experiment(cfg, args.root)
    md, _ = main_table(rows)
    print("\n" + md)
    print("Each method against Clean, paired:\n")
    print(paired_table(rows))
    res = build_report([args.root], args.report)
    print(f"report: {Path(args.report) / 'index.md'} ({len(res['figures'])} figures)")
    print(f"demo total {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
