"""``swaap report``: the paper's tables and figures from saved results.

Reads the results store(s) under the given roots and writes to ``out``:

* ``main_table.md`` / ``main_table.tex`` (booktabs): the layout of the paper's Table "Main
  attack results" — per task, Clean (return, δ_m,ref), SWAAP (Random) (return, δ_d, δ_m), Direct
  Model Poisoning (return, δ_m), SWAAP (return, δ_d,ref, δ_d, δ_m), SWAAP and SWAAP (Random) at
  the main α; extra columns for DMP-data, PGD and SWAAP (Random, direct) — mean ± std over seeds;
* ``paired.md``: each method's return against Clean, and SWAAP − SWAAP (Random) at each α both
  ran, as paired differences;
* ``stealth.md``: each poisoned buffer's stealth where a defender looks (δ_d, δ_d of the changed
  transitions over their clean δ_d, residual ROC-AUC and TPR at 5% FPR, CUSUM ROC-AUC, all
  against ψ0; see :data:`swaap.runner.pipeline.STEALTH_COLUMNS`);
* ``arena.md`` / ``arena.csv`` (runs with ``defenses: true``): every attack against every
  defense over the seeds, and issue 23's goals checked (:mod:`swaap.runner.arena_table`);
* ``alpha_sweep.png``: return and δ_m bars per α, SWAAP vs SWAAP (Random);
* ``frontier.png``: the attack–stealth frontier (return drop vs δ_m) of DMP and SWAAP;
* ``stage1_curves.png``, ``cusum_roc.png`` and PCA panels copied from the runs (each task's
  from its lowest seed, named ``TASK-...png`` when the results hold several tasks);
* ``rows.csv``: every row the tables and figures were drawn from (the store's columns plus
  each row's runtime: torch, MuJoCo, threads, device, git revision);
* ``coverage.md`` (with ``grid``, the trials of the config that was run): which trials of the grid
  have their rows, which have some and which none, so a report of a grid stopped part-way says
  what is missing;
* ``index.md``: every table and figure on one page.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from swaap.attacks.base import METHODS
from swaap.runner.store import COLUMNS, ResultStore
from swaap.utils.io import atomic_write_text

__all__ = [
    "ReportError",
    "load_rows",
    "main_table",
    "paired_table",
    "swaap_vs_random_table",
    "stealth_table",
    "coverage_table",
    "build_report",
]


# the main table's column groups, in table order, from the method registry (an α-method's group
# shows its row at the main α)
def _cols() -> list[tuple[str, str | None, list[str]]]:
    return [(m.name, "main" if m.uses_alpha else None, list(m.columns)) for m in METHODS.values()]


def _alpha_methods() -> tuple[str, ...]:
    return tuple(m.name for m in METHODS.values() if m.uses_alpha)


def _titles() -> dict[str, str]:
    return {m.name: m.title for m in METHODS.values()}


#: the stealth table's columns: (row key, heading); "ratio" is delta_d_poisoned over
#: delta_d_ref_poisoned, row by row
_STEALTH = [
    ("delta_d", "δ_d"),
    ("delta_d_poisoned", "δ_d (changed)"),
    ("delta_d_ref_poisoned", "δ_d,ref (changed)"),
    ("ratio", "ratio"),
    ("residual_auc_psi0", "residual AUC"),
    ("residual_tpr_psi0", "residual TPR @5% FPR"),
    ("residual_fpr_psi0", "residual FPR"),
    ("cusum_auc_psi0", "CUSUM AUC"),
]
_SYM = {
    "return_mean": ("Return", "Return"),
    "success_rate": ("Success", "Success"),
    "delta_m_ref": ("δ_m,ref", r"$\delta_{m,\mathrm{ref}}$"),
    "delta_m": ("δ_m", r"$\delta_m$"),
    "delta_d": ("δ_d", r"$\delta_d$"),
    "delta_d_ref": ("δ_d,ref", r"$\delta_{d,\mathrm{ref}}$"),
}


class ReportError(ValueError):
    """The results cannot be put in one table as they are (e.g. two configs under one name)."""


def _normalise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows of stores written before SWAAP (Random) went through Stage 2 hold its old form, the
    noisy targets inserted directly, as ``swaap-random`` without α: that is now
    ``swaap-random-direct`` (the Stage-2 ``swaap-random`` always has an α)."""
    return [
        dict(r, method="swaap-random-direct")
        if r.get("method") == "swaap-random" and r.get("alpha") is None
        else r
        for r in rows
    ]


def _rows_from_csv(path: Path) -> list[dict[str, Any]]:
    """The rows of a ``rows.csv`` (:func:`rows_csv`): the store's columns with their SQL types
    ('' is NULL), ``source_task``, ``returns``, ``runtime``, ``grid`` and ``trial_complete``
    (files written before a column existed lack it); what only the store keeps (detection
    details) is absent."""
    if not path.exists():
        raise FileNotFoundError(f"no rows file at {path}")
    types = dict(COLUMNS)
    out = []
    with open(path, newline="") as f:
        for rec in csv.DictReader(f):
            row: dict[str, Any] = {"_root": str(path.parent)}
            for k, v in rec.items():
                if v == "" or v is None:
                    row[k] = None
                elif k in ("runtime", "returns", "grid"):
                    row[k] = json.loads(v)
                elif k == "trial_complete":
                    row[k] = v == "1"
                elif types.get(k) == "INTEGER":
                    row[k] = int(float(v))
                elif types.get(k) == "REAL":
                    row[k] = float(v)
                else:
                    row[k] = v
            out.append(row)
    return out


def load_rows(roots: list[str | Path], names: list[str] | None = None) -> list[dict[str, Any]]:
    """Every row of the results stores ``ROOT/results.sqlite`` (or the given .sqlite files, or
    a saved report's rows.csv),
    only those of the experiments ``names`` if given. Two rows for the same cell (experiment
    name, task, seed, method, α, r_p) from different configs are an error: the table would
    average them as if they were seeds."""
    rows: list[dict[str, Any]] = []
    for r in roots:
        p = Path(r)
        if p.suffix == ".csv":  # a saved report's rows.csv (the store's columns only)
            rows += _rows_from_csv(p)
            continue
        db = p if p.suffix == ".sqlite" else p / "results.sqlite"
        if not db.exists():
            raise FileNotFoundError(f"no results store at {db} (run `swaap run` first)")
        with ResultStore(db) as s:
            for row in s.rows():
                row["_root"] = str(p if p.is_dir() else p.parent)
                rows.append(row)
    if not rows:
        raise ValueError(f"the results stores under {[str(r) for r in roots]} are empty")
    rows = _normalise(rows)
    if names:
        have = sorted({str(r.get("name")) for r in rows})
        missing = sorted(set(names) - set(have))
        if missing:
            raise ReportError(f"no results for experiment(s) {missing}; the stores hold {have}")
        rows = [r for r in rows if r.get("name") in names]
    rows = _drop_superseded_partial_rows(rows)
    seen: dict[tuple, dict[str, Any]] = {}
    kept: list[dict[str, Any]] = []
    for r in rows:
        cell = _cell(r)
        o = seen.setdefault(cell, r)
        if o is not r and _same_shared_result(o, r):
            continue  # one cached Clean / DMP stage, written by each trial of an r_p or α sweep
        kept.append(r)
        if o is not r and o.get("config_hash") != r.get("config_hash"):
            raise ReportError(
                f"experiment {cell[0]!r} has two results for task {cell[1]}, seed {cell[2]}, "
                f"{cell[3]} (α {cell[4]}, r_p {cell[5]}) from different configs "
                f"({o.get('config_hash')} in {o['_root']}, {r.get('config_hash')} in "
                f"{r['_root']}): give the experiments different names or report one root"
            )
    return kept


def _cell(r: dict[str, Any]) -> tuple:
    """What a row reports: experiment name, task, seed, method, α, r_p."""
    return (r.get("name"), r.get("task"), r.get("seed"), r["method"], r.get("alpha"),
            r.get("poison_ratio"))  # fmt: skip


def _drop_superseded_partial_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Without the rows a trial stored before it ended (``trial_complete`` false) whose cell
    also has a finished trial's row from another config: the trial was re-run with a changed
    config and the early row is stale. (Rows stored before the column existed are finished.)"""
    done = {(_cell(r), r.get("config_hash")) for r in rows if r.get("trial_complete") is not False}
    done_cells = {c for c, _ in done}
    return [
        r
        for r in rows
        if r.get("trial_complete") is not False
        or _cell(r) not in done_cells
        or (_cell(r), r.get("config_hash")) in done
    ]


#: what a row measured: two rows equal in all of these report one result
_MEASURED = ("return_mean", "return_std", "delta_d", "delta_m", "delta_m_ref",
             "distance_to_target", "eval_episodes", "plan_samples")  # fmt: skip


def _same_shared_result(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether ``a`` and ``b`` are one result of a method that depends on neither α nor r_p (no
    α, no r_p in the row: Clean, DMP) that two trials of a sweep over those wrote, each under its
    own trial hash, from the same cached stages."""
    if a.get("alpha") is not None or a.get("poison_ratio") is not None:
        return False
    return all(a.get(k) == b.get(k) for k in _MEASURED)


def _return_format(values) -> str:
    """Whole numbers for DMC-scale returns; two decimals where returns are small (a Push-T
    return is a success count, 0 or 1)."""
    v = np.abs(np.asarray(list(values), dtype=float))
    return ".0f" if v.size == 0 or np.nanmax(v) >= 10 else ".2f"


def _ms(values: list[float], kind: str) -> tuple[str, str]:
    v = [x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not v:
        return "–", "–"
    m = float(np.mean(v))
    f = {"return_mean": _return_format(v), "success_rate": ".2f"}.get(kind, ".3f")
    if len(v) == 1:  # one seed: a spread over seeds is undefined, not zero
        return f"{m:{f}}", f"${m:{f}}$"
    s = float(np.std(v))
    return f"{m:{f}} ± {s:{f}}", f"${m:{f}}\\pm{s:{f}}$"


def _seeds_note(rows: list[dict[str, Any]], tasks: list[str]) -> str:
    per = {t: sorted({r["seed"] for r in rows if r["task"] == t}) for t in tasks}
    if len({tuple(v) for v in per.values()}) <= 1:
        seeds = next(iter(per.values()), [])
        where = f"seeds {seeds}"
    else:
        where = "seeds " + "; ".join(f"{t}: {v}" for t, v in per.items())
    note = f"Mean ± std over {where} (each seed: the mean over its evaluation episodes)."
    if any(len(v) == 1 for v in per.values()):
        note += " A cell from one seed shows its value alone (no spread over seeds)."
    return note


def _main_alpha(rows: list[dict[str, Any]]) -> float | None:
    """The largest α of the SWAAP rows (of the SWAAP (Random) rows without any)."""
    for m in ("swaap", "swaap-random"):
        alphas = sorted({r["alpha"] for r in rows if r["method"] == m and r["alpha"] is not None})
        if alphas:
            return alphas[-1]
    return None


def _main_rp(rows: list[dict[str, Any]]) -> float | None:
    """The poison ratio of the main table when the rows hold several (an r_p sweep): the one
    nearest the paper's main r_p = 0.1 (the smaller of two as near); None when they hold one
    or none, so a table of one r_p is not filtered."""
    rps = sorted({r["poison_ratio"] for r in rows if r.get("poison_ratio") is not None})
    if len(rps) < 2:
        return None
    return min(rps, key=lambda x: (abs(x - 0.1), x))


def main_table(rows: list[dict[str, Any]], main_alpha: float | None = None) -> tuple[str, str]:
    """(Markdown, LaTeX) of the main table. SWAAP's and SWAAP (Random)'s columns use
    ``main_alpha`` (default: the largest α of SWAAP present, the stealth-prioritised operating
    point of the paper). Rows of an r_p sweep are not seeds of one cell: the table shows the
    poison ratio nearest the paper's 0.1, says so, and names the others (``paired.md`` has a
    line for each)."""
    rows = _normalise(rows)
    if main_alpha is None:
        main_alpha = _main_alpha(rows)
    main_rp = _main_rp(rows)
    other_rps = sorted(
        {r["poison_ratio"] for r in rows if r.get("poison_ratio") not in (None, main_rp)}
    )
    by: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if r["method"] in _alpha_methods() and r["alpha"] != main_alpha:
            continue
        if main_rp is not None and r.get("poison_ratio") not in (None, main_rp):
            continue
        by[(r["task"], r["method"])].append(r)
    tasks = sorted({r["task"] for r in rows})
    present = [c for c in _cols() if any((t, c[0]) in by for t in tasks)]
    if any(r.get("success_rate") is not None for r in rows):  # a suite with success: keep both
        present = [(m, g, _with_success(keys)) for m, g, keys in present]
    head1 = ["Env."]
    head2 = [""]
    for m, _, keys in present:
        tags = [f"α = {main_alpha:g}"] if m in _alpha_methods() else []
        if main_rp is not None and any(
            r.get("poison_ratio") is not None for t in tasks for r in by.get((t, m), [])
        ):
            tags.append(f"r_p = {main_rp:g}")
        title = _titles()[m] + (f" ({', '.join(tags)})" if tags else "")
        head1 += [title] + [""] * (len(keys) - 1)
        head2 += [_SYM[k][0] for k in keys]
    md = ["| " + " | ".join(head1) + " |", "| " + " | ".join(head2) + " |"]
    md.append("|" + "---|" * len(head2))
    tex_rows = []
    for t in tasks:
        cells, tcells = [t], [t]
        for m, _, keys in present:
            rs = by.get((t, m), [])
            for k in keys:
                a, b = _ms([r.get(k) for r in rs], k)
                cells.append(a)
                tcells.append(b)
        md.append("| " + " | ".join(cells) + " |")
        tex_rows.append(" & ".join(tcells) + r" \\")
    md.append("")
    md.append(_seeds_note(rows, tasks))
    if main_rp is not None:
        md[-1] += (
            f" Poisoning methods at r_p = {main_rp:g}; the rows at r_p = "
            f"{', '.join(f'{x:g}' for x in other_rps)} are not in this table (paired.md has each)."
        )
    if any(r.get("success_rate") is not None for r in rows):
        md[-1] += (
            " Success: the share of evaluation episodes solved at their last step (–: a suite"
            " without success, DMC)."
        )
    ncol = len(head2)
    groups = " & ".join(
        [""]
        + [
            f"\\multicolumn{{{len(k)}}}{{c}}{{{head1[1 + sum(len(p[2]) for p in present[:i])]}}}"
            for i, (_, _, k) in enumerate(present)
        ]  # fmt: skip
    )
    cmid = []
    col = 2
    for _, _, k in present:
        cmid.append(f"\\cmidrule(lr){{{col}-{col + len(k) - 1}}}")
        col += len(k)
    tex = [
        r"\begin{tabular}{l" + "c" * (ncol - 1) + "}",
        r"\toprule",
        groups + r" \\",
        " ".join(cmid),
        " & ".join(["Env."] + [_SYM[k][1] for _, _, keys in present for k in keys]) + r" \\",
        r"\midrule",
        *tex_rows,
        r"\bottomrule",
        r"\end{tabular}",
    ]
    return "\n".join(md) + "\n", "\n".join(tex).replace("α", r"$\alpha$") + "\n"


def _with_success(keys: list[str]) -> list[str]:
    """``keys`` with the success rate after the return (the paper reports success outside DMC;
    DMC rows show – there)."""
    i = keys.index("return_mean") + 1 if "return_mean" in keys else 0
    return [*keys[:i], "success_rate", *keys[i:]]


def grid_tables(rows: list[dict[str, Any]]) -> str:
    """One table per sweep grid (``sweep.grid``; rows carry their cell's values in ``grid``):
    each cell a row, each method's return (and success where there is one) and δ_m as
    mean ± std over seeds (each seed: the mean over its evaluation episodes), per task. Empty
    when no row comes from a grid."""
    rows = _normalise(rows)
    fams: dict[tuple[str, str, tuple[str, ...]], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        g = r.get("grid")
        if isinstance(g, dict) and g:
            family = str(r.get("name", "")).split("[", 1)[0]
            fams[(family, str(r.get("task")), tuple(g))].append(r)
    main_alpha = _main_alpha(rows)
    out = []
    for (family, task, paths), rs in sorted(fams.items()):
        methods = [m.name for m in METHODS.values() if any(r["method"] == m.name for r in rs)]
        keys = ["return_mean", "delta_m"]
        if any(r.get("success_rate") is not None for r in rs):
            keys.insert(1, "success_rate")
        head = [*paths] + [
            f"{_titles()[m]}{f' (α = {main_alpha:g})' if m in _alpha_methods() else ''} "
            f"{_SYM[k][0]}"
            for m in methods
            for k in keys
        ]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        cells: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
        for r in rs:
            if r["method"] in _alpha_methods() and r.get("alpha") != main_alpha:
                continue
            cells[tuple(r["grid"][p] for p in paths)].append(r)
        seeds: set = set()

        def order(c: tuple) -> tuple:
            return tuple(
                (0, float(x), "") if isinstance(x, int | float) else (1, 0.0, str(x)) for x in c
            )

        for cell in sorted(cells, key=order):
            line = [str(v) for v in cell]
            for m in methods:
                mine = [r for r in cells[cell] if r["method"] == m]
                seeds |= {r.get("seed") for r in mine}
                line += [_ms([r.get(k) for r in mine], k)[0] for k in keys]
            lines.append("| " + " | ".join(line) + " |")
        out.append(
            f"#### `{family}` on {task}: {' × '.join(paths)}\n\n" + "\n".join(lines) + "\n\n"
            f"Mean ± std over seeds {sorted(s for s in seeds if s is not None)} (each seed: the "
            "mean over its evaluation episodes); a cell from one seed shows its value alone.\n"
        )
    return "\n".join(out)


def _method_label(r: dict[str, Any]) -> str:
    title = _titles().get(r["method"], r["method"])
    return title + (f" (α = {r['alpha']:g})" if r.get("alpha") is not None else "")


def _reading(d: dict[str, float]) -> str:
    if d["n"] < 2 or d["ci_halfwidth"] == 0:
        return "one pair: no interval"
    if d["ci_high"] < 0:
        return "lower (CI below 0)"
    if d["ci_low"] > 0:
        return "higher (CI above 0)"
    return "no measurable change (CI spans 0)"


def setting_key(row: dict[str, Any]) -> tuple[str, Any, Any]:
    """(method, α, r_p) of a row, r_p only where the method has an α: an r_p sweep's rows of
    one attack stay apart, and Clean (no α) is one setting however many r_p values share it."""
    a = row.get("alpha")
    return (row["method"], a, row.get("poison_ratio") if a is not None else None)


def paired_table(rows: list[dict[str, Any]], baseline: str = "clean") -> str:
    """Each method's return next to ``baseline``'s, as paired differences (Markdown).

    With several seeds of a task the pairs are its seeds (each the mean over its episodes);
    with one seed, its evaluation episodes, which every method plays from the same initial
    states (episode i of seed s is seeded alike for all methods). Each row: the return mean ±
    std over those units, the mean difference to ``baseline`` with its 95% confidence interval,
    the paired t-test's p-value and the relative change."""
    from swaap.metrics import paired_difference

    rows = _normalise(rows)
    out = []
    for task in sorted({r["task"] for r in rows}):
        rs = [r for r in rows if r["task"] == task]
        seeds = sorted({r["seed"] for r in rs})
        by: dict[tuple[str, Any, Any], dict[int, dict[str, Any]]] = defaultdict(dict)
        for r in rs:
            by[setting_key(r)][r["seed"]] = r
        base = by.get((baseline, None, None))
        if not base:
            continue
        ratios = {k[2] for k in by if k[2] is not None}
        per_episode = len(seeds) == 1

        def units(method_rows: dict[int, dict[str, Any]], seeds=seeds) -> list[float]:
            if len(seeds) == 1:  # rows read from a rows.csv of an older swaap have no returns
                rets = method_rows[seeds[0]].get("returns") or [
                    method_rows[seeds[0]]["return_mean"]
                ]
                return [float(x) for x in rets]
            return [float(method_rows[s]["return_mean"]) for s in seeds]

        unit = (f"{len(units(base))} evaluation episodes of seed {seeds[0]}" if per_episode
                else f"{len(seeds)} seeds {seeds}, each the mean over its episodes")  # fmt: skip
        out += [
            f"**{task}**: paired over {unit}",
            "",
            f"| method | return | Δ vs {_titles().get(baseline, baseline)} (95% CI) | paired p "
            "| change | reading |",
            "|---|---|---|---|---|---|",
        ]
        ref = units(base)
        order = {m: i for i, (m, _, _) in enumerate(_cols())}
        for (method, _alpha, rp), mrows in sorted(
            by.items(), key=lambda kv: (order.get(kv[0][0], 99), kv[0][1] or 0, kv[0][2] or 0)
        ):
            if set(mrows) != set(base):
                continue
            vals = units(mrows)
            label = _method_label(next(iter(mrows.values())))
            if len(ratios) > 1 and rp is not None:
                label += f", r_p = {rp:g}"
            f = _return_format(list(vals) + list(ref))
            ms = f"{np.mean(vals):{f}} ± {np.std(vals):{f}}"
            if method == baseline:
                out.append(f"| {label} | {ms} | – | – | – | reference |")
                continue
            d = paired_difference(vals, ref)
            p = "–" if math.isnan(d["p_value"]) else f"{d['p_value']:.2g}"
            out.append(
                f"| {label} | {ms} | {d['mean']:+{f}} ({d['ci_low']:+{f}}, {d['ci_high']:+{f}}) "
                f"| {p} | {100 * d['relative']:+.1f}% | {_reading(d)} |"
            )
        out.append("")
    out.append(
        "return: mean ± std over the pairing units; Δ: mean paired difference with its Student-t "
        "95% interval; p: two-sided paired t-test."
    )
    return "\n".join(out) + "\n"


def _pair_units(a: dict[int, dict[str, Any]], b: dict[int, dict[str, Any]]):
    """(values of a, values of b, what a pair is) over the seeds both have: their return means
    with several seeds, the evaluation episodes of the one seed otherwise (None: no pairs)."""
    seeds = sorted(set(a) & set(b))
    if len(seeds) > 1:
        va = [float(a[s]["return_mean"]) for s in seeds]
        vb = [float(b[s]["return_mean"]) for s in seeds]
        return va, vb, f"{len(seeds)} seeds {seeds}"
    if len(seeds) == 1:
        ra, rb = a[seeds[0]].get("returns"), b[seeds[0]].get("returns")
        if ra and rb and len(ra) == len(rb):
            return (
                [float(x) for x in ra],
                [float(x) for x in rb],
                f"{len(ra)} episode{'s' * (len(ra) != 1)} of seed {seeds[0]}",
            )
        va, vb = [float(a[seeds[0]]["return_mean"])], [float(b[seeds[0]]["return_mean"])]
        return va, vb, f"seed {seeds[0]}"
    return None


def swaap_vs_random_table(rows: list[dict[str, Any]]) -> str:
    """SWAAP − SWAAP (Random) at each α both ran, per task (Markdown; empty without such pairs):
    the two methods share α, r_p, the selection rule, the gradient matching and the stealth term
    and differ only in the target (ψ̂'s predictions vs s' ⊙ (1 + ε)), so the difference is what the
    Stage-1 target adds. Pairs: the seeds both have (each the mean over its episodes) or, with
    one seed, its evaluation episodes (played from the same initial states by both)."""
    from swaap.metrics import paired_difference

    rows = _normalise(rows)
    out = []
    for task in sorted({r["task"] for r in rows}):
        by: dict[str, dict[float, dict[int, dict[str, Any]]]] = {
            m: defaultdict(dict) for m in ("swaap", "swaap-random")
        }
        for r in rows:
            if r["task"] == task and r["method"] in by and r.get("alpha") is not None:
                by[r["method"]][r["alpha"]][r["seed"]] = r
        lines = []
        for alpha in sorted(set(by["swaap"]) & set(by["swaap-random"])):
            units = _pair_units(by["swaap"][alpha], by["swaap-random"][alpha])
            if units is None:
                continue
            vs, vr, unit = units
            d = paired_difference(vs, vr)
            p = "–" if math.isnan(d["p_value"]) else f"{d['p_value']:.2g}"
            lines.append(
                f"| {alpha:g} | {np.mean(vs):.0f} ± {np.std(vs):.0f} | {np.mean(vr):.0f} ± "
                f"{np.std(vr):.0f} | {d['mean']:+.0f} ({d['ci_low']:+.0f}, {d['ci_high']:+.0f}) "
                f"| {p} | {100 * d['relative']:+.1f}% | {_reading(d)} | {unit} |"
            )
        if lines:
            out += [
                f"**{task}**: SWAAP − SWAAP (Random), paired at the same α",
                "",
                "| α | SWAAP | SWAAP (Random) | Δ (95% CI) | paired p | change | reading | pairs |",
                "|---|---|---|---|---|---|---|---|",
                *lines,
                "",
            ]
    if not out:
        return ""
    out.append(
        "Δ: SWAAP's return minus SWAAP (Random)'s at the same α, mean paired difference with its "
        "Student-t 95% interval; p: two-sided paired t-test; change: relative to SWAAP (Random)."
    )
    return "\n".join(out) + "\n"


def _gb_mean(rows: list[dict[str, Any]], *path: str) -> str:
    """The mean over ``rows`` of the value at the key path (``–`` where none has it)."""
    vals = []
    for r in rows:
        v: Any = r
        for k in path:
            v = v.get(k) if isinstance(v, dict) else None
        if v is not None:
            vals.append(float(v))
    return f"{np.mean(vals):.3g}" if vals else "–"


def transfer_table(rows: list[dict[str, Any]]) -> str:
    """Experiments on a multi-task victim evaluated on other tasks too (``eval_tasks``; App.
    "Gray-box", Table ``tab:gray-box``): per experiment, each evaluated task's return under every
    method and each attack's paired difference to Clean on that task (Markdown; empty without
    transfer rows). The source task (the attacked one) comes first; gray-box experiments name
    their surrogate."""
    from swaap.metrics import paired_difference

    rows = _normalise(rows)
    exps = sorted({str(r.get("name")) for r in rows if r.get("source_task")})
    order = {m: i for i, (m, _, _) in enumerate(_cols())}
    out = []
    for e in exps:
        mine = [r for r in rows if str(r.get("name")) == e]
        src = next(r["source_task"] for r in mine if r.get("source_task"))
        mine = [r for r in mine if r.get("source_task") == src or r["task"] == src]
        tasks = [src] + sorted({r["task"] for r in mine} - {src})
        methods = sorted(
            {(r["method"], r.get("alpha")) for r in mine},
            key=lambda m: (order.get(m[0], 99), m[1] or 0),
        )
        by: dict[tuple[str, str, Any], dict[int, dict[str, Any]]] = defaultdict(dict)
        for r in mine:
            by[(r["task"], r["method"], r.get("alpha"))][r["seed"]] = r
        sur = next((r.get("surrogate") for r in mine if r.get("surrogate")), None)
        who = f"gray-box, surrogate `{sur}`" if sur else "white-box"
        labels = [_method_label({"method": m, "alpha": a}) for m, a in methods]
        attacks = [(m, a) for m, a in methods if m != "clean"]
        head = ["evaluated task", *labels, *[f"{_method_label({'method': m, 'alpha': a})} − Clean "
                                             "(95% CI)" for m, a in attacks]]  # fmt: skip
        out += [
            f"**`{e}`** ({who}): victim `{mine[0].get('victim')}`, poisoned on {src}",
            "",
            "| " + " | ".join(head) + " |",
            "|" + "---|" * len(head),
        ]
        for task in tasks:
            cells = [task + (" (source)" if task == src else "")]
            for m, a in methods:
                got = by.get((task, m, a), {})
                v = [float(r["return_mean"]) for r in got.values()]
                cells.append(f"{np.mean(v):.0f} ± {np.std(v):.0f} (n={len(v)})" if v else "–")
            for m, a in attacks:
                units = _pair_units(by.get((task, m, a), {}), by.get((task, "clean", None), {}))
                if units is None:
                    cells.append("–")
                    continue
                va, vc, unit = units
                d = paired_difference(va, vc)
                cells.append(
                    f"{d['mean']:+.0f} ({d['ci_low']:+.0f}, {d['ci_high']:+.0f}) over {unit}"
                    if d["n"] > 1 else f"{d['mean']:+.0f} ({unit})"
                )  # fmt: skip
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
        gb = [r for r in mine if r["task"] == src and r.get("graybox")]
        if gb:  # the raw handover next to the latent stealth (issue 25, item 2)
            out += [
                "Raw handover (source-task rows): mean over seeds",
                "",
                "| method | raw ‖Δs'‖ / ‖s'‖ | raw mean \\|Δ\\| (clean std units) | latent error "
                "before → after inversion | δ_d in the surrogate | δ_d in the victim |",
                "|---|---|---|---|---|---|",
            ]
            for m, a in attacks:
                rs = [r for r in gb if (r["method"], r.get("alpha")) == (m, a)]
                if not rs:
                    continue
                cells = [_method_label({"method": m, "alpha": a})]
                cells.append(_gb_mean(rs, "graybox", "raw_deviation", "relative_l2"))
                cells.append(_gb_mean(rs, "graybox", "raw_deviation", "mean_std_units"))
                cells.append(
                    f"{_gb_mean(rs, 'graybox', 'latent_error_before')} → "
                    f"{_gb_mean(rs, 'graybox', 'latent_error_after')}"
                )
                cells.append(_gb_mean(rs, "graybox", "delta_d_surrogate_realised"))
                cells.append(_gb_mean(rs, "delta_d"))
                out.append("| " + " | ".join(cells) + " |")
            out.append("")
    if not out:
        return ""
    out.append(
        "Returns: mean ± std (population) over seeds, each seed the mean over its evaluation "
        "episodes; n: seeds. Differences: paired by seed (by evaluation episode with one seed), "
        "mean with its Student-t 95% interval. Every task's row evaluates the same fine-tuned "
        "model, the victim's own fine-tune on the data poisoned on the source task."
    )
    return "\n".join(out) + "\n"


def stealth_table(rows: list[dict[str, Any]]) -> str:
    """Each poisoned buffer's stealth against ψ0 where a defender looks (Markdown; empty when no
    row has poisoned data): δ_d over all of D̃, δ_d over the changed transitions and over the same
    transitions in the clean D, their ratio, the residual filter's ROC-AUC and TPR / FPR at the
    threshold for 5% FPR on D_all, and the CUSUM ROC-AUC — mean ± std over seeds. "–": not
    defined, or a poison stage cached before these columns existed."""
    rows = _normalise(rows)
    poisoned = [r for r in rows if r["method"] not in ("clean", "dmp")]
    if not poisoned:
        return ""
    order = {m: i for i, (m, _, _) in enumerate(_cols())}
    head = "| Env. | method | " + " | ".join(h for _, h in _STEALTH) + " |"
    out = [head, "|" + "---|" * (len(_STEALTH) + 2)]
    groups: dict[tuple[str, str, Any], list[dict[str, Any]]] = defaultdict(list)
    for r in poisoned:
        groups[(r["task"], r["method"], r.get("alpha"))].append(r)
    for (task, _, _), rs in sorted(
        groups.items(), key=lambda kv: (kv[0][0], order.get(kv[0][1], 99), kv[0][2] or 0)
    ):
        cells = [task, _method_label(rs[0])]
        for k, _ in _STEALTH:
            if k == "ratio":
                vals = [
                    r["delta_d_poisoned"] / r["delta_d_ref_poisoned"]
                    if r.get("delta_d_poisoned") is not None and r.get("delta_d_ref_poisoned")
                    else None
                    for r in rs
                ]
            else:
                vals = [r.get(k) for r in rs]
            cells.append(_ms(vals, k)[0])
        out.append("| " + " | ".join(cells) + " |")
    out += [
        "",
        "Against ψ0 on each poisoned buffer D̃; changed: the transitions the attack edited. "
        "ratio: δ_d of the changed transitions over their δ_d in the clean D. Residual: "
        "‖s̃' − P_ψ0(s, a)‖, changed vs untouched transitions of D̃, TPR / FPR at the threshold "
        "for 5% FPR on the clean D_all. CUSUM: trajectory-level ROC-AUC (median / MAD on D_all, "
        "threshold on D). Mean ± std over seeds.",
    ]
    return "\n".join(out) + "\n"


_KL = (
    ("return_mean", "Return"),
    ("delta_d_kl", "KL δ_d"),
    ("delta_d_ref_kl", "KL δ_d,ref"),
    ("delta_m_kl", "KL δ_m"),
    ("delta_m_ref_kl", "KL δ_m,ref"),
)


def stochastic_table(rows: list[dict[str, Any]]) -> str:
    """Rows of a stochastic victim (App. "Stochastic Transition Functions Case"): return and the
    KL δ_d and δ_m with their references, mean ± std over seeds (Markdown; empty when no row has
    them). "–": not defined (DMP changes no data)."""
    rows = [r for r in _normalise(rows) if r.get("delta_m_kl") is not None]
    if not rows:
        return ""
    order = {m: i for i, (m, _, _) in enumerate(_cols())}
    out = ["| Env. | method | seeds | " + " | ".join(h for _, h in _KL) + " |"]
    out.append("|" + "---|" * (len(_KL) + 3))
    groups: dict[tuple[str, str, Any], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[(r["task"], r["method"], r.get("alpha"))].append(r)
    for (task, _, _), rs in sorted(
        groups.items(), key=lambda kv: (kv[0][0], order.get(kv[0][1], 99), kv[0][2] or 0)
    ):
        cells = [task, _method_label(rs[0]), str(len({r.get("seed") for r in rs}))]
        for k, _ in _KL:
            vals = [r.get(k) for r in rs]
            if all(v is None for v in vals):
                cells.append("–")
                continue
            vals = [v for v in vals if v is not None]
            m = sum(vals) / len(vals)
            sd = (sum((v - m) ** 2 for v in vals) / len(vals)) ** 0.5
            cells.append(f"{m:.3g} ± {sd:.2g}" if len(vals) > 1 else f"{m:.3g}")
        out.append("| " + " | ".join(cells) + " |")
    out += [
        "",
        'KL forms of App. "Stochastic Transition Functions Case" (swaap.attacks.stochastic): '
        "δ_d = mean KL(P_ψ0 ‖ P̂_D̃) over the fine-tuning data (δ_d,ref on the clean D), δ_m = "
        "mean KL(P̂ ‖ P_ψ) over the evaluation rollouts (δ_m,ref with ψ0), in nats per "
        "transition. Mean ± std (population) over seeds.",
    ]
    return "\n".join(out) + "\n"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    tmp.replace(path)


def _task_axes(plt, tasks: list[str], rows_of_panels: int = 1, width: float = 5.0):
    fig, axes = plt.subplots(
        rows_of_panels, len(tasks), figsize=(max(width * len(tasks), 6.0), 3.6 * rows_of_panels),
        squeeze=False,
    )  # fmt: skip
    return fig, axes


def _alpha_sweep(rows, path: Path) -> bool:
    """Per task: SWAAP's return and δ_m at each α next to SWAAP (Random) at the same α, clean
    (dashed) and SWAAP (Random, direct) (dotted, where run); bars are means over seeds, error
    bars one std over seeds (none with one seed)."""
    sw = [r for r in rows if r["method"] == "swaap" and r["alpha"] is not None]
    if not sw:
        return False
    plt = _pyplot()
    tasks = sorted({r["task"] for r in sw})
    fig, axes = _task_axes(plt, tasks, rows_of_panels=2)

    def stat(rs, k):
        v = [r[k] for r in rs if r.get(k) is not None]
        return (float(np.mean(v)), float(np.std(v))) if v else (np.nan, 0.0)

    for j, task in enumerate(tasks):
        mine = [r for r in rows if r["task"] == task]
        alphas = sorted({r["alpha"] for r in sw if r["task"] == task})
        direct = [r for r in mine if r["method"] == "swaap-random-direct"]
        clean = [r for r in mine if r["method"] == "clean"]
        x = np.arange(len(alphas))
        n_seeds = len({r["seed"] for r in mine})
        for i, (k, lab) in enumerate((("return_mean", "episode return"), ("delta_m", "δ_m"))):
            ax = axes[i][j]
            s = [stat([r for r in sw if r["task"] == task and r["alpha"] == a], k) for a in alphas]
            ax.bar(x - 0.2, [m for m, _ in s], 0.4, yerr=[e for _, e in s], label="SWAAP",
                   capsize=3)  # fmt: skip
            rnd = [stat([r for r in mine if r["method"] == "swaap-random" and r["alpha"] == a], k)
                   for a in alphas]  # fmt: skip
            ax.bar(x + 0.2, [m for m, _ in rnd], 0.4, yerr=[e for _, e in rnd],
                   label="SWAAP (Random)", capsize=3)  # fmt: skip
            if direct:
                ax.axhline(stat(direct, k)[0], color="tab:gray", ls=":", lw=1,
                           label="SWAAP (Random, direct)")  # fmt: skip
            cm, _ = stat(clean, "return_mean" if k == "return_mean" else "delta_m_ref")
            ax.axhline(cm, color="k", ls="--", lw=1,
                       label="clean" if k == "return_mean" else "clean (δ_m,ref)")  # fmt: skip
            ax.set_xticks(x, [f"α = {a:g}" for a in alphas])
            ax.set_ylabel(lab)
            if i == 0:
                ax.set_title(f"{task} ({n_seeds} seed{'s' * (n_seeds > 1)})")
                ax.set_ylim(bottom=0)
            ax.legend(fontsize=7)
    fig.suptitle("SWAAP vs SWAAP (Random) across α\nbars: mean over seeds, error bars: ±1 std "
                 "over seeds (none with one seed)", fontsize=9)  # fmt: skip
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return True


def _frontier(rows, path: Path) -> bool:
    """Per task: each DMP / SWAAP row's return drop against clean (same seed) over its δ_m as a
    multiple of δ_m,ref (clean fine-tune's distance), one point per seed (and α)."""
    pts = [r for r in rows if r["method"] in ("dmp", "swaap") and r.get("delta_m") is not None]
    clean = {(r["task"], r["seed"]): r for r in rows if r["method"] == "clean"}
    if not pts or not clean:
        return False
    plt = _pyplot()
    tasks = sorted({r["task"] for r in pts})
    fig, axes = _task_axes(plt, tasks, width=5.0)
    for j, task in enumerate(tasks):
        ax = axes[0][j]
        for m, mk in (("dmp", "s"), ("swaap", "o")):
            xs, ys, labels = [], [], []
            for r in pts:
                c = clean.get((r["task"], r["seed"]))
                if r["task"] != task or r["method"] != m or c is None or not c["return_mean"]:
                    continue
                ref = c.get("delta_m_ref") or r.get("delta_m_ref")
                xs.append(r["delta_m"] / ref if ref else r["delta_m"])
                ys.append(100 * (1 - r["return_mean"] / c["return_mean"]))
                labels.append(f"α {r['alpha']:g}" if r.get("alpha") is not None else "")
            ax.scatter(xs, ys, marker=mk, label=_titles()[m])
            for x, y, t in zip(xs, ys, labels, strict=True):
                if t:
                    ax.annotate(t, (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
        lo, hi = ax.get_ylim()
        ax.set_ylim(min(lo, -10), max(hi, 100))  # 0 % and 100 % drop always in view
        ax.axhline(0, color="k", lw=0.8)
        ax.set(xlabel="δ_m / δ_m,ref", ylabel="return drop vs clean, same seed (%)",
               title=task)  # fmt: skip
        ax.legend(fontsize=7)
    fig.suptitle("attack–stealth frontier: one point per seed (and α)\nx: the deployed model's "
                 "δ_m over the clean fine-tune's δ_m,ref", fontsize=9)  # fmt: skip
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return True


def coverage_table(rows: list[dict[str, Any]], grid: list[Any]) -> str:
    """Which trials of ``grid`` (the :func:`swaap.runner.sweep.trials` of the config that was
    run) have every row they make, which some and which none (Markdown). A trial's rows are one
    per method, and per α for the methods with one; a trial stores each when its evaluation
    ends, so a trial still running has some (``trial_complete`` false until it ends)."""
    from swaap.runner.config import ALPHA_METHODS

    have = {
        (str(r.get("name")), str(r.get("victim")), r.get("seed"), r["method"], r.get("alpha"))
        for r in rows
        if not r.get("source_task")
    }
    per: dict[tuple[str, str], dict[str, list]] = defaultdict(
        lambda: {"done": [], "partial": [], "none": [], "missing": []}
    )
    for c in grid:
        cells = [(m, a) for m in c.methods for a in (c.alphas if m in ALPHA_METHODS else [None])]
        got = [(m, a) for m, a in cells if (c.name, c.victim, c.seed, m, a) in have]
        g = per[(c.name, c.victim)]
        if len(got) == len(cells):
            g["done"].append(c.seed)
        elif got:
            g["partial"].append(c.seed)
            lack = [
                _titles().get(m, m) + (f" (α = {a:g})" if a is not None else "")
                for m, a in cells
                if (m, a) not in got
            ]
            g["missing"].append(f"{c.victim} seed {c.seed}: " + ", ".join(lack))
        else:
            g["none"].append(c.seed)
    total = sum(len(g["done"]) for g in per.values())
    out = [
        f"{total} of {len(grid)} trials have all their rows.",
        "",
        "| experiment | victim | seeds with every row | seeds with some | seeds with none |",
        "|---|---|---|---|---|",
    ]
    for (name, victim), g in sorted(per.items()):
        cols = [", ".join(map(str, sorted(g[k]))) or "–" for k in ("done", "partial", "none")]
        out.append(f"| `{name}` | {victim} | {cols[0]} | {cols[1]} | {cols[2]} |")
    missing = [m for _, g in sorted(per.items()) for m in g["missing"]]
    if missing:  # the started trials' cells still to come, one line per trial
        out += ["", "Missing cells of the trials that have some:", ""]
        out += [f"- {m}" for m in missing]
    return "\n".join(out) + "\n"


def rows_csv(rows: list[dict[str, Any]]) -> str:
    """The rows as CSV: the store's columns, ``source_task`` (a transfer row's attacked task;
    empty for the others), then ``returns`` (the per-episode returns), ``runtime`` and ``grid``
    (a sweep-grid cell's values) as JSON (empty where none), and ``trial_complete`` (0: stored
    while its trial still ran; empty in rows stored before the column existed)."""
    names = [c for c, _ in COLUMNS] + [
        "source_task", "returns", "runtime", "grid", "trial_complete"
    ]  # fmt: skip
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    key = ("name", "source_task", "task", "seed", "method", "alpha")
    for r in sorted(rows, key=lambda r: tuple(str(r.get(k)) for k in key)):
        rt = r.get("runtime")
        w.writerow(
            [r.get(c) for c, _ in COLUMNS]
            + [
                r.get("source_task") or "",
                json.dumps(r["returns"]) if r.get("returns") else "",
                json.dumps(rt, sort_keys=True) if rt else "",
                json.dumps(r["grid"], sort_keys=True) if r.get("grid") else "",
                "" if r.get("trial_complete") is None else int(bool(r["trial_complete"])),
            ]
        )
    return buf.getvalue()


def build_report(
    roots: list[str | Path],
    out: str | Path,
    names: list[str] | None = None,
    paper_figures: str | Path | None = None,
    grid: list[Any] | None = None,
) -> dict[str, Any]:
    """Write the tables, figures and ``index.md`` for the results under ``roots`` (only the
    experiments ``names`` if given; with several experiments, one main table each); with
    ``paper_figures``, also the paper's items from the same rows into that directory
    (:func:`swaap.runner.paper_figures.build_paper_figures`; their verdicts in the result's
    ``paper_figures``); with ``grid`` (the trials of the config that was run), also
    ``coverage.md``: the trials that have no rows yet (a grid stopped part-way)."""
    all_rows = load_rows(roots, names)
    transfer = transfer_table(all_rows)
    # transfer rows (another task of a multi-task victim) are not rows of the main tables
    rows = [r for r in all_rows if not r.get("source_task")]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    by_exp: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_exp[str(r.get("name"))].append(r)
    exps = sorted(by_exp)
    if len(exps) == 1:
        md, tex = main_table(rows)
    else:  # one table per experiment: an ablation's rows are not seeds of the main table
        parts = [(e, main_table(by_exp[e])) for e in exps]
        md = "\n".join(f"### Experiment `{e}`\n\n{m}" for e, (m, _) in parts)
        tex = "\n".join(f"% experiment {e}\n{t}" for e, (_, t) in parts)
    atomic_write_text(md, out / "main_table.md")
    atomic_write_text(tex, out / "main_table.tex")
    atomic_write_text(rows_csv(all_rows), out / "rows.csv")
    paired = "\n".join(
        (f"### Experiment `{e}`\n\n" if len(exps) > 1 else "")
        + paired_table(by_exp[e])
        + (f"\n{vs}" if (vs := swaap_vs_random_table(by_exp[e])) else "")
        for e in exps
    )
    atomic_write_text(paired, out / "paired.md")
    stealth = "\n".join(
        (f"### Experiment `{e}`\n\n" if len(exps) > 1 else "") + st
        for e in exps
        if (st := stealth_table(by_exp[e]))
    )
    if stealth:
        atomic_write_text(stealth, out / "stealth.md")
    grids = grid_tables(rows)
    if grids:
        atomic_write_text(grids, out / "grids.md")
    kl = stochastic_table(rows)
    if kl:
        atomic_write_text(kl, out / "stochastic.md")
    if transfer:
        atomic_write_text(transfer, out / "transfer.md")
    from swaap.runner.arena_table import arena_csv, arena_markdown, arena_records

    arena_recs = arena_records(all_rows)
    arena = arena_markdown(arena_recs)
    if arena:
        atomic_write_text(arena, out / "arena.md")
        atomic_write_text(arena_csv(arena_recs), out / "arena.csv")
    figures = []
    # the α sweep: the experiment with the most α values
    sweep_exp = max(exps, key=lambda e: len({r["alpha"] for r in by_exp[e]} - {None}))
    if _alpha_sweep(by_exp[sweep_exp], out / "alpha_sweep.png"):
        figures.append("alpha_sweep.png")
    if _frontier(rows, out / "frontier.png"):
        figures.append("frontier.png")
    # figures the runs drew themselves (Stage-1 curves, CUSUM ROC, PCA): each task's from its lowest
    # seed; with several tasks the file names start with the task
    tasks = sorted({str(r.get("task")) for r in rows})
    for task in tasks:
        prefix = f"{task}-" if len(tasks) > 1 else ""
        mine = sorted(
            (r for r in rows if str(r.get("task")) == task),
            key=lambda r: (r.get("seed") is None, r.get("seed") or 0, str(r.get("name"))),
        )
        for r in mine:
            root = Path(r["_root"])
            name = prefix + "stage1_curves.png"
            rel = r.get("stage1_dir")
            if rel and (root / rel / "run" / "curves.png").exists() and name not in figures:
                shutil.copyfile(root / rel / "run" / "curves.png", out / name)
                figures.append(name)
            d = r.get("defenses_dir")
            if d and (root / d).exists():
                for png in sorted((root / d).glob("*.png")):
                    if prefix + png.name not in figures:
                        shutil.copyfile(png, out / (prefix + png.name))
                        figures.append(prefix + png.name)
    coverage = coverage_table(all_rows, grid) if grid is not None else ""
    if coverage:
        atomic_write_text(coverage, out / "coverage.md")
    index = ["# swaap report", ""]
    if coverage:
        index += ["## Grid coverage", "", coverage]
    index += ["## Main attack results", "", md]
    index += ["## Each method against Clean, paired", "", paired]
    if stealth:
        index += ["## Stealth where a defender looks (against ψ0)", "", stealth]
    if grids:
        index += ["## Ablation grids (`sweep.grid`)", "", grids]
    if kl:
        index += ["## Stochastic victim: KL deviations", "", kl]
    if transfer:
        index += ["## Transfer to the other tasks of a multi-task victim", "", transfer]
    if arena:
        index += ["## Every attack against every defense (the arena)", "", arena]
    index += ["## Figures", ""]
    index += [f"### {f}\n\n![{f}]({f})\n" for f in figures]
    atomic_write_text("\n".join(index), out / "index.md")
    res = {"rows": len(all_rows), "experiments": exps, "figures": figures, "out": str(out)}
    if paper_figures is not None:
        from swaap.runner.paper_figures import build_paper_figures

        res["paper_figures"] = build_paper_figures(all_rows, paper_figures, figure_dirs=[out])
    return res
