"""Two tables from a defense-arena report (``report.json`` of ``swaap defend`` or of ``swaap
run``'s defenses stage): each registered data filter against each poisoned buffer (ROC-AUC, TPR,
FPR at the calibrated threshold), and each fine-tune's distance to the Stage-1 target ψ̂ next
to ψ0's, with what its robust trainer reported.

    python scripts/arena_table.py REPORT.json [--out TABLE.md]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _f(x, fmt: str = ".3f") -> str:
    return "–" if x is None else f"{x:{fmt}}"


def tables(rep: dict) -> str:
    lines = ["| filter | buffer | ROC-AUC | TPR | FPR |", "|---|---|---|---|---|"]
    for det in rep.get("detectors", {}).values():
        for buf, m in sorted(det["buffers"].items()):
            lines.append(
                f"| {det['title']} | {buf} | {_f(m.get('roc_auc'))} | {_f(m.get('tpr'))} | "
                f"{_f(m.get('fpr'))} |"
            )
    d0 = rep.get("distance_to_target_psi0")
    lines += [
        "",
        f"ψ0's distance to the target ψ̂ on the calibration data: {_f(d0, '.4f')}.",
        "",
        "| fine-tune | distance to ψ̂ | kept | final loss | wall s |",
        "|---|---|---|---|---|",
    ]
    for key, r in rep.get("finetunes", {}).items():
        lines.append(
            f"| {key} | {_f(r.get('distance_to_target'), '.4f')} | {_f(r.get('kept_fraction'))} "
            f"| {_f(r.get('final_loss'), '.2e')} | {_f(r.get('wall_time_s'), '.0f')} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    text = tables(json.loads(args.report.read_text()))
    if args.out:
        args.out.write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
