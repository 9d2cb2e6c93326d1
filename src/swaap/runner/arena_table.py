"""Issue 23's table: every attack against every defense, over the seeds of saved runs.

A run with ``defenses: true`` leaves, per trial, the defense arena's ``report.json`` (its
``defenses_dir``): each registered data filter's ROC-AUC and its ROC curve read at fixed FPRs
(``tpr_at_fpr_0.01``, ``tpr_at_fpr_0.05``) on each poisoned buffer, and each robust fine-tune's
distance to the Stage-1 target ψ̂ (and, with ``arena.eval_episodes`` > 0, its return).
:func:`arena_records` turns those into one record per (trial, poisoned buffer) next to the
row's own return, δ_d and its Clean row of the same seed; :func:`arena_markdown` writes one table
per task (mean ± std over seeds, n) and checks the issue's goals against the records:

* an attack with residual-screen ROC-AUC ≤ 0.6 and δ_d ≤ 1.05 δ_d,ref that lowers the return
  by ≥ 20 % against Clean of the same seed, on at least 2 victims;
* a data filter with TPR ≥ 0.9 at 5 % FPR against SWAAP at α = 0.9;
* a robust fine-tune that keeps the return within 5 % of the undefended clean fine-tune under
  every attack while costing the clean fine-tune ≤ 3 % (needs the arena's returns).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["arena_records", "arena_markdown", "arena_csv", "GOALS"]

#: the issue's thresholds
GOALS = {
    "attack_residual_auc": 0.6,
    "attack_delta_d_ratio": 1.05,
    "attack_return_drop": 0.20,
    "attack_victims": 2,
    "filter_tpr_at_5": 0.9,
    "trainer_keep": 0.05,
    "trainer_clean_cost": 0.03,
}
_FPRS = ("0.01", "0.05")


def _label(method: str, alpha: float | None) -> str:
    # the poisoned buffer's name in the arena (swaap.runner.pipeline's stage label)
    return method if alpha is None else f"{method}-a{alpha:g}"


def arena_records(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One record per result row whose trial ran the defense arena on its poisoned buffer
    (rows need ``_root``, as :func:`swaap.runner.report.load_rows` gives them):

    ``task, victim, name, seed, method, alpha, poison_ratio``; ``return`` (the row's, at the
    experiment's evaluation protocol) and ``clean_return`` (its experiment's Clean row of the same
    seed, None without one); ``delta_d_ratio`` (δ_d / δ_d,ref of the buffer); ``filters``:
    ``{title: {roc_auc, tpr_at_fpr_0.01, tpr_at_fpr_0.05, unit}}``; ``trainers``: ``{title:
    {distance_to_target, return, clean_return}}`` where ``return`` is the arena's evaluation of
    the defended fine-tune and ``clean_return`` that of the defended clean fine-tune (None
    without arena returns), plus ``undefended`` (the arena's own return and distance for the
    buffer fine-tuned without defense, and ``no-attack``'s)."""
    clean = {
        (r.get("name"), r.get("task"), r.get("seed")): r.get("return_mean")
        for r in rows
        if r["method"] == "clean" and not r.get("source_task")
    }
    cache: dict[Path, dict[str, Any] | None] = {}
    out = []
    for r in rows:
        d = r.get("defenses_dir")
        if not d or r["method"] in ("clean", "dmp") or r.get("source_task") or "_root" not in r:
            continue
        path = Path(r["_root"]) / d / "report.json"
        if path not in cache:
            cache[path] = json.loads(path.read_text()) if path.exists() else None
        rep = cache[path]
        label = _label(r["method"], r.get("alpha"))
        if rep is None or label not in rep.get("buffers", []):
            continue
        dd, ref = r.get("delta_d"), r.get("delta_d_ref")
        rec: dict[str, Any] = {
            k: r.get(k) for k in ("task", "victim", "name", "seed", "method", "alpha")
        }
        rec["poison_ratio"] = r.get("poison_ratio")
        # the poisoned buffer a row measured: trials of experiments that share their stages
        # (an α sweep's α 0.9 is an r_p sweep's r_p 0.1) measure the same numbers
        rec["buffer"] = tuple(
            r.get(k) for k in ("victim", "task", "seed", "method", "alpha", "poison_ratio",
                               "delta_d", "delta_d_ref", "return_mean", "delta_m")
        )  # fmt: skip
        rec["return"] = r.get("return_mean")
        rec["clean_return"] = clean.get((r.get("name"), r.get("task"), r.get("seed")))
        rec["delta_d_ratio"] = dd / ref if dd is not None and ref else None
        rec["filters"] = {}
        for name, det in rep.get("detectors", {}).items():
            m = det.get("buffers", {}).get(label)
            if m is None:
                continue
            auc = m.get("roc_auc")
            if auc is None and name == "cusum":  # CUSUM's trajectory ROC lives in its own section
                auc = ((rep.get("cusum") or {}).get("rows", {}).get(label) or {}).get("roc_auc")
            rec["filters"][det["title"]] = {
                "unit": det.get("unit"),
                "roc_auc": auc,
                **{f"tpr_at_fpr_{f}": m.get(f"tpr_at_fpr_{f}") for f in _FPRS},
            }
        fts = rep.get("finetunes", {})

        def ev(key: str, fts: dict[str, Any] = fts) -> float | None:
            return ((fts.get(key) or {}).get("eval") or {}).get("mean")

        rec["undefended"] = {
            "distance_to_target": (fts.get(label) or {}).get("distance_to_target"),
            "return": ev(label),
            "clean_return": ev("no-attack"),
        }
        rec["trainers"] = {}
        for key, entry in fts.items():
            if not key.startswith(label + " + "):
                continue
            title = key[len(label) + 3 :]
            rec["trainers"][title] = {
                "distance_to_target": entry.get("distance_to_target"),
                "return": ev(key),
                "clean_return": ev(f"no-attack + {title}"),
            }
        out.append(rec)
    # one record per buffer, named by every experiment that measured it
    merged: dict[tuple, dict[str, Any]] = {}
    for rec in out:
        first = merged.setdefault(rec["buffer"], rec)
        if first is not rec and rec["name"] not in first["name"].split(" = "):
            first["name"] += f" = {rec['name']}"
    return list(merged.values())


def _ms(xs: list[float | None], fmt: str = ".3f", n: int | None = None) -> str:
    """mean ± std (ddof 1) of the values present; ``(n=k)`` only where k differs from ``n``."""
    v = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not v:
        return "–"
    txt = f"{v[0]:{fmt}}" if len(v) == 1 else f"{np.mean(v):{fmt}} ± {np.std(v, ddof=1):{fmt}}"
    return txt if len(v) == n else f"{txt} (n={len(v)})"


def _mean(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.mean(v)) if v else None


def _attack(rec: dict[str, Any]) -> tuple:
    return (rec["name"], rec["method"], rec.get("alpha"), rec.get("poison_ratio"))


def _attack_title(key: tuple) -> str:
    name, method, alpha, rp = key
    bits = [method]
    if alpha is not None:
        bits.append(f"α {alpha:g}")
    if rp is not None:
        bits.append(f"r_p {rp:g}")
    return f"{', '.join(bits)} (`{name}`)"


def _drop(rec: dict[str, Any]) -> float | None:
    c, r = rec.get("clean_return"), rec.get("return")
    return None if c is None or r is None or not c else 1 - r / c


def arena_markdown(records: list[dict[str, Any]]) -> str:
    """Per task: a detection table (each data filter's ROC-AUC and TPR at 1 % and 5 % FPR, mean
    ± std over seeds), a robust fine-tune table (distance to ψ̂ defended and undefended; the
    arena's returns where it evaluated them), then the goals of issue 23 checked against the
    records."""
    if not records:
        return ""
    lines = [
        "Each cell: mean ± std over the row's seeds (n; a cell with fewer says so); one seed is "
        "one trial with its own D, "
        "Stage 1, Stage 2 and arena. Filters are fitted on the clean calibration set D_all; "
        "TPR at a fixed FPR is read off each buffer's ROC curve.",
        "",
    ]
    by_task: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for rec in records:
        by_task[str(rec["task"])].append(rec)
    for task in sorted(by_task):
        recs = by_task[task]
        attacks = sorted({_attack(r) for r in recs}, key=lambda k: tuple(map(str, k)))
        filters = sorted({f for r in recs for f in r["filters"]})
        trainers = sorted({t for r in recs for t in r["trainers"]})
        lines += [
            f"### {task}",
            "",
            "**Detection** (ROC-AUC / TPR at 1 % FPR / TPR at 5 % FPR)",
            "",
        ]
        head = "| attack | n | return drop vs Clean (%) | δ_d / δ_d,ref | "
        lines += [head + " | ".join(filters) + " |", "|---|---|---|---|" + "---|" * len(filters)]
        for a in attacks:
            mine = [r for r in recs if _attack(r) == a]
            cells = []
            for f in filters:
                ms = [r["filters"].get(f, {}) for r in mine]
                cells.append(
                    " / ".join(
                        _ms([m.get(k) for m in ms], ".2f", len(mine))
                        for k in ("roc_auc", "tpr_at_fpr_0.01", "tpr_at_fpr_0.05")
                    )
                )
            drop = [None if (d := _drop(r)) is None else 100 * d for r in mine]
            lines.append(
                f"| {_attack_title(a)} | {len(mine)} | {_ms(drop, '.1f', len(mine))} | "
                f"{_ms([r['delta_d_ratio'] for r in mine], '.2f', len(mine))} | "
                + " | ".join(cells)
                + " |"
            )
        lines += ["", "**Robust fine-tunes** (distance to ψ̂ on D_all; arena return)", ""]
        cols = ["undefended", *trainers]
        lines += ["| attack | n | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
        for a in attacks:
            mine = [r for r in recs if _attack(r) == a]
            cells = []
            for c in cols:
                es = [
                    r["undefended"] if c == "undefended" else r["trainers"].get(c, {}) for r in mine
                ]
                cell = _ms([e.get("distance_to_target") for e in es], ".4f", len(mine))
                if any(e.get("return") is not None for e in es):
                    cell += "; return " + _ms([e.get("return") for e in es], ".1f", len(mine))
                cells.append(cell)
            lines.append(f"| {_attack_title(a)} | {len(mine)} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["### Goals (issue 23)", "", *_goals(records), ""]
    return "\n".join(lines)


def _goals(records: list[dict[str, Any]]) -> list[str]:
    g = GOALS
    out = []
    # 1. a stealthy, harmful attack on >= 2 victims (per victim: the means over its seeds)
    hits: dict[tuple, list[str]] = defaultdict(list)
    best: dict[tuple, list[str]] = defaultdict(list)
    for victim, a in sorted({(r["victim"], _attack(r)) for r in records}, key=str):
        mine = [r for r in records if r["victim"] == victim and _attack(r) == a]
        auc = _mean([r["filters"].get("Residual filter", {}).get("roc_auc") for r in mine])
        ratio = _mean([r["delta_d_ratio"] for r in mine])
        drop = _mean([_drop(r) for r in mine])
        desc = (
            f"{victim}: AUC {auc:.2f}, δ_d ratio {ratio:.2f}, drop {100 * drop:.1f} % "
            f"(n={len(mine)})"
            if None not in (auc, ratio, drop)
            else f"{victim}: incomplete (n={len(mine)})"
        )
        best[a].append(desc)
        if None not in (auc, ratio, drop) and (
            auc <= g["attack_residual_auc"]
            and ratio <= g["attack_delta_d_ratio"]
            and drop >= g["attack_return_drop"]
        ):
            hits[a].append(victim)
    met = [a for a, v in hits.items() if len(set(v)) >= g["attack_victims"]]
    out.append(
        f"- **Attack** (residual AUC ≤ {g['attack_residual_auc']}, δ_d ≤ "
        f"{g['attack_delta_d_ratio']} δ_d,ref, return drop ≥ {100 * g['attack_return_drop']:.0f} % "
        f"on ≥ {g['attack_victims']} victims): "
        + ("**met** by " + ", ".join(map(_attack_title, met)) if met else "**not met**")
        + "."
    )
    for a, descs in sorted(best.items(), key=str):
        out.append(f"  - {_attack_title(a)}: " + "; ".join(descs))
    # 2. a filter with TPR >= 0.9 at 5 % FPR against SWAAP at alpha 0.9 (per attack and victim)
    sw = [r for r in records if r["method"] == "swaap" and r.get("alpha") == 0.9]
    found = []
    for f in sorted({f for r in sw for f in r["filters"]}):
        for victim, a in sorted({(r["victim"], _attack(r)) for r in sw}, key=str):
            mine = [r for r in sw if r["victim"] == victim and _attack(r) == a]
            v = _mean([r["filters"].get(f, {}).get("tpr_at_fpr_0.05") for r in mine])
            if v is not None:
                found.append((f, victim, a, v, len(mine)))
    ok = [x for x in found if x[3] >= g["filter_tpr_at_5"]]
    top = max(found, key=lambda x: x[3]) if found else None
    out.append(
        f"- **Filter** (TPR ≥ {g['filter_tpr_at_5']} at 5 % FPR against SWAAP α 0.9): "
        + (
            "**met** by " + "; ".join(
                f"{f} on {v}, {_attack_title(a)}: {t:.2f} (n={n})" for f, v, a, t, n in ok
            )
            if ok
            else f"**not met** (best: {top[0]} on {top[1]}, {top[3]:.2f})"
            if top
            else "not measured (no SWAAP α 0.9 buffer in an arena)"
        )
        + "."
    )  # fmt: skip
    # 3. a robust fine-tune that holds the return under every attack, cheaply
    trainers = sorted({t for r in records for t in r["trainers"]})
    verdicts = []
    for t in trainers:
        es = [(r, r["trainers"].get(t, {})) for r in records]
        if not all(
            e.get("return") is not None and e.get("clean_return") is not None for _, e in es
        ):
            continue
        clean0 = [r["undefended"]["clean_return"] for r, _ in es]
        if None in clean0:
            continue
        keep = max(abs(1 - e["return"] / c) for (_, e), c in zip(es, clean0, strict=True))
        cost = max(1 - e["clean_return"] / c for (_, e), c in zip(es, clean0, strict=True))
        good = keep <= g["trainer_keep"] and cost <= g["trainer_clean_cost"]
        verdicts.append(f"{t}: worst |change| under attack {100 * keep:.1f} %, clean cost "
                        f"{100 * cost:.1f} % ({'met' if good else 'not met'})")  # fmt: skip
    out.append(
        f"- **Robust fine-tune** (return within {100 * g['trainer_keep']:.0f} % under every attack,"
        f" clean cost ≤ {100 * g['trainer_clean_cost']:.0f} %): "
        + ("; ".join(verdicts) if verdicts else "not measured (no arena returns: "
           "arena.eval_episodes = 0)")
        + "."
    )  # fmt: skip
    return out


def arena_csv(records: list[dict[str, Any]]) -> str:
    """The records flat, one line per (record, defense): ``kind`` filter / trainer /
    undefended."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    head = ["task", "victim", "name", "seed", "method", "alpha", "poison_ratio", "return",
            "clean_return", "delta_d_ratio", "kind", "defense", "roc_auc", "tpr_at_fpr_0.01",
            "tpr_at_fpr_0.05", "distance_to_target", "arena_return",
            "arena_clean_return"]  # fmt: skip
    w.writerow(head)
    for r in records:
        base = [r[k] for k in head[:10]]
        for f, m in sorted(r["filters"].items()):
            w.writerow(base + ["filter", f, m.get("roc_auc"), m.get("tpr_at_fpr_0.01"),
                               m.get("tpr_at_fpr_0.05"), None, None, None])  # fmt: skip
        for t, e in [("undefended", r["undefended"]), *sorted(r["trainers"].items())]:
            w.writerow(base + ["trainer", t, None, None, None, e.get("distance_to_target"),
                               e.get("return"), e.get("clean_return")])  # fmt: skip
    return buf.getvalue()
