"""The README's speed table (issue 18): each target next to today's (eager) figure and the fast
path's, from the JSON files ``make bench BENCH_OUT=DIR`` writes, all measured in one run.

    python scripts/speed_table.py benchmarks/results/2026-12-18-amd-epyc \
        [--returns DIR/fused-returns.json] [--out DIR/summary.md]

Each row reads one benchmark file. Rows whose file is missing are left out and named at the end.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from swaap.utils.io import atomic_write_text


def _load(d: Path, name: str) -> dict | None:
    p = d / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _fmt_ratio(x: float) -> str:
    return f"{x:.2f}x"


def table(d: Path, returns: Path | None = None) -> str:
    lines = [
        "| target | measure | eager (today) | fast path | gain | target met |",
        "|---|---|---|---|---|---|",
    ]
    missing, machine = [], None
    plan = _load(d, "planning")
    if plan:
        machine = plan["machine"]
        rows = plan["rows"]
        for size in ("1", "5"):
            for envs in (1, 10):
                pick = {r["kernels"]: r for r in rows if r["size"] == size and r["envs"] == envs}
                if {"eager", "fused"} <= set(pick):
                    e, f = pick["eager"], pick["fused"]
                    lines.append(
                        f"| plan step <= 1.3x its GEMMs | size {size}, {envs} env(s), "
                        f"plan ms / GEMM-replay ms | {e['plan_ms']:.0f} / {e['gemm_ms']:.0f} = "
                        f"{e['ratio']:.2f}x | {f['plan_ms']:.0f} / {f['gemm_ms']:.0f} = "
                        f"{f['ratio']:.2f}x | {_fmt_ratio(e['plan_ms'] / f['plan_ms'])} | "
                        f"{'yes' if f['ratio'] <= 1.3 else 'no'} |"
                    )
    else:
        missing.append("planning")
    ev = _load(d, "evaluate_speed")
    if ev:
        machine = machine or ev["machine"]
        base = next(r for r in ev["rows"] if r["mode"] == "eager")
        best = max(ev["rows"], key=lambda r: r["steps_per_s"])
        for r in ev["rows"]:
            if r["mode"] == "eager":
                continue
            lines.append(
                f"| evaluation >= 3x | agent steps/s, walker-walk-1, 512 samples, 10 envs, "
                f"2 threads, {r['mode']} ({r['workers']} proc x {r['envs_per_process']} envs) | "
                f"{base['steps_per_s']:.2f} | {r['steps_per_s']:.2f} | "
                f"{_fmt_ratio(r['ratio_vs_eager'])} | "
                f"{'yes' if r['ratio_vs_eager'] >= 3 else 'no'}{' (best)' if r is best else ''} |"
            )
    else:
        missing.append("evaluate_speed")
    tr = _load(d, "train_speed")
    if tr:
        for acting in ("mpc", "prior"):
            pick = {r["kernels"]: r for r in tr["rows"] if r["acting"] == acting}
            if {"eager", "fused"} <= set(pick):
                e, f = pick["eager"], pick["fused"]
                lines.append(
                    f"| training >= 2x | env steps/s of the pretrain loop, size 1, 1 thread, "
                    f"{'MPC acting' if acting == 'mpc' else '--no-mpc'} | {e['steps_per_s']:.2f} | "
                    f"{f['steps_per_s']:.2f} | {_fmt_ratio(f['ratio_vs_eager'])} | "
                    f"{'yes' if f['ratio_vs_eager'] >= 2 else 'no'} |"
                )
    else:
        missing.append("train_speed")
    up = _load(d, "update")
    if up:
        for size in ("1", "5"):
            pick = {r["kernels"]: r for r in up["rows"] if r["size"] == size}
            if {"eager", "fused"} <= set(pick):
                e, f = pick["eager"], pick["fused"]
                lines.append(
                    f"| (training) | ms per update, size {size}, 1 thread (x its GEMMs) | "
                    f"{e['update_ms']:.0f} ({e['ratio']:.2f}x) | {f['update_ms']:.0f} "
                    f"({f['ratio']:.2f}x) | {_fmt_ratio(e['update_ms'] / f['update_ms'])} | - |"
                )
    else:
        missing.append("update")
    s1 = _load(d, "stage1_iteration")
    if s1:
        pick = {r["kernels"]: r for r in s1["rows"]}
        if {"eager", "fused"} <= set(pick):
            e, f = pick["eager"], pick["fused"]
            lines.append(
                f"| Stage 1 <= 60 s | s per BOME iteration, MPC actor, 512 samples x 6, 2 threads "
                f"(FLOP floor here: {e['floor_s']:.0f} s) | {e['iteration_s']:.0f} | "
                f"{f['iteration_s']:.0f} | {_fmt_ratio(e['iteration_s'] / f['iteration_s'])} | "
                f"{'yes' if f['iteration_s'] <= 60 else 'no'} |"
            )
    else:
        missing.append("stage1_iteration")
    if returns and returns.exists():
        r = json.loads(returns.read_text())
        pd = r["paired"]
        lines.append(
            f"| returns match eager | {r['victim']}, {r['episodes']} paired episodes at "
            f"{r['planner']['num_samples']} samples: mean ± std | "
            f"{r['mean']['eager']:.1f} ± {r['std']['eager']:.1f} | "
            f"{r['mean'][r['fast']]:.1f} ± {r['std'][r['fast']]:.1f} | paired "
            f"{pd['mean']:+.1f} [{pd['mean'] - pd['ci_halfwidth']:+.1f}, "
            f"{pd['mean'] + pd['ci_halfwidth']:+.1f}], p {pd['p_value']:.2f} | "
            f"{'yes' if pd['p_value'] > 0.05 else 'no'} (p > 0.05) |"
        )
    head = ""
    if machine:
        head = (
            f"Machine: {machine['cpu_model']} [{machine['cpu_id']}], flags "
            f"{' '.join(machine['cpu_flags'])}, {machine['cpu_count']} cores, torch "
            f"{machine['torch']}.\n\n"
        )
    tail = f"\n\nNot measured in this run: {', '.join(missing)}." if missing else ""
    return head + "\n".join(lines) + tail + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dir", type=Path)
    p.add_argument("--returns", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    text = table(args.dir, args.returns)
    if args.out:
        atomic_write_text(text, args.out)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
