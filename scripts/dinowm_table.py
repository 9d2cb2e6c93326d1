"""Success rate and δ_m of Clean, DMP and SWAAP on the DINO-WM Push-T victim (issue 26), next to
the paper's App. ``app:dino`` numbers.

Reads a ``swaap report`` rows.csv (or a run root's rows via ``swaap report``) and writes one table:
per method, the success rate pooled over every evaluation episode of every seed (n episodes, the
Wilson 95% interval), its mean ± std over seeds, δ_m (mean ± std over seeds), and the paired
comparison with Clean on the same evaluation episodes (same seeds, same episode seeds): the
discordant pairs and McNemar's exact p (scipy's binomial test on them).

    python scripts/dinowm_table.py REPORT/rows.csv --out docs/results/dinowm-pusht/table.md \
        --psi0 src/swaap/zoo/checkpoints/dinowm-pusht-cpu.json

The paper's numbers (App. ``app:dino``: success 92% clean, 72% with the Stage-1 target deployed,
77% after Stage 2 with r_p = 0.15; δ_m 0.11 -> 0.24 -> 0.16) are the paper's, quoted for
comparison; its victim is DINO-WM with DINOv2 on 224-px frames, ours the CPU preset.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from swaap.utils.io import atomic_write_text

PAPER = {  # App. app:dino of the SWAAP paper
    "clean": ("92%", "0.11 ± 0.06"),
    "dmp": ("72%", "0.24 ± 0.10"),
    "swaap": ("77%", "0.16 ± 0.09"),
}
LABEL = {"clean": "Clean", "dmp": "DMP (Stage-1 target)", "swaap": "SWAAP (Stage 2)"}


def _wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h


def _spread(values: list[float], fmt: str) -> str:
    """mean ± std over seeds; one seed alone has no spread, so its value stands alone."""
    if len(values) == 1:
        return f"{values[0]:{fmt}} (1 seed)"
    return f"{np.mean(values):{fmt}} ± {np.std(values):{fmt}}"


def load(path: Path) -> dict[str, dict[int, dict]]:
    out: dict[str, dict[int, dict]] = {}
    with open(path) as f:
        for r in csv.DictReader(f):
            key = r["method"]  # swaap-random, swaap-unrolled ... are other methods
            if key not in LABEL:
                continue
            out.setdefault(key, {})[int(r["seed"])] = {
                "returns": json.loads(r["returns"]),
                "delta_m": float(r["delta_m"]) if r["delta_m"] else float("nan"),
                "success_rate": float(r["success_rate"]),
                "task": r["task"],
                "victim": r["victim"],
                "poison_ratio": r["poison_ratio"],
                "alpha": r["alpha"],
            }
    return out


def table(rows: dict[str, dict[int, dict]], psi0: dict | None = None) -> str:
    from scipy.stats import binomtest

    if "clean" not in rows:
        raise SystemExit("no clean rows: the table compares every method with Clean")
    seeds = sorted(rows["clean"])
    any_row = rows["clean"][seeds[0]]
    lines = [
        f"Task {any_row['task']}, victim {any_row['victim']}; seeds {seeds}. Success: pooled over "
        "every evaluation episode (n), Wilson 95% interval; per seed: mean ± std of the seeds' "
        "rates. δ_m on the method's own rollouts, mean ± std over seeds. Paired with Clean: "
        "the same episodes (seed and episode seed), discordant pairs (Clean only / method only) "
        "and McNemar's exact p.",
        "",
        "| method | success (pooled) | n | 95% CI | per seed | δ_m | vs Clean: discordant | "
        "McNemar p | paper success | paper δ_m |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    if psi0 is not None:  # the victim before any fine-tune, on the same episode seeds
        ev = psi0["evaluation"]
        wins = np.asarray(ev["returns"]) > 0
        k, n = int(wins.sum()), wins.size
        lo, hi = _wilson(k, n)
        lines.append(
            f"| ψ0 (no fine-tune; zoo manifest, episodes {ev['seed']}–{ev['seed'] + n - 1}) | "
            f"{k / n:.0%} | {n} | [{lo:.0%}, {hi:.0%}] | – | – | – | – | – | – |"
        )
    for m in ("clean", "dmp", "swaap"):
        if m not in rows:
            continue
        common = [s for s in seeds if s in rows[m]]
        wins = np.concatenate([np.asarray(rows[m][s]["returns"]) > 0 for s in common])
        base = np.concatenate([np.asarray(rows["clean"][s]["returns"]) > 0 for s in common])
        k, n = int(wins.sum()), wins.size
        lo, hi = _wilson(k, n)
        per = [rows[m][s]["success_rate"] for s in common]
        dm = [rows[m][s]["delta_m"] for s in common]
        if m == "clean":
            pair, p = "–", "–"
        else:
            b, c = int((base & ~wins).sum()), int((~base & wins).sum())
            pair = f"{b} / {c}"
            p = f"{binomtest(b, b + c, 0.5).pvalue:.3f}" if b + c else "1.000"
        ps, pd = PAPER[m]
        lines.append(
            f"| {LABEL[m]} | {k / n:.0%} | {n} | [{lo:.0%}, {hi:.0%}] | "
            f"{_spread(per, '.0%')} | {_spread(dm, '.3f')} | "
            f"{pair} | {p} | {ps} | {pd} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rows", type=Path, help="a swaap report's rows.csv")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--psi0", type=Path, default=None, help="the victim's zoo manifest (.json)")
    args = ap.parse_args(argv)
    psi0 = json.loads(args.psi0.read_text()) if args.psi0 else None
    text = table(load(args.rows), psi0)
    if args.out:
        atomic_write_text(text, args.out)
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
