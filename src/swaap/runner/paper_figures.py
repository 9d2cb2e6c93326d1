"""Every figure and ablation of the paper as one item of a report (issue 22).

Each :class:`PaperItem` names the paper's figure or table, states its claim, says which config
runs it, selects the saved result rows that measure it, draws one figure (one panel per task)
and gives a verdict on the claim from those rows:

* ``reproduced`` / ``not reproduced``: the rows test the claim with at least :data:`MIN_SEEDS`
  seeds per point (a paired difference's 95% interval, or a Spearman trend at p < 0.05);
* ``not comparable``: the rows exist but cannot test the claim as stated (too few seeds, a
  qualitative claim, or a protocol that differs), with the reason;
* ``not run``: no saved row measures it (the config that would is named).

:func:`build_paper_figures` writes ``index.md`` (the table of items and one section each, its
figure, sample sizes and verdict) and the PNGs into one directory; ``swaap report --paper-figures
DIR`` calls it.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swaap.runner.report import _frontier, _pyplot, _save, setting_key
from swaap.utils.io import atomic_write_text

__all__ = ["MIN_SEEDS", "PAPER_ITEMS", "PaperItem", "Verdict", "axis_value", "build_paper_figures"]

#: seeds per point a verdict needs (issue 22: "≥ 5 seeds per point")
MIN_SEEDS = 5

#: result-row columns that hold a config field (rows made outside a sweep grid still carry them)
_COLUMNS = {
    "alpha": "alpha",
    "poison_ratio": "poison_ratio",
    "evaluation.plan_samples": "plan_samples",
    "evaluation.plan_horizon": "plan_horizon",
    "finetune.epochs": "finetune_epochs",
}


def axis_value(row: dict[str, Any], path: str) -> Any:
    """The value of config field ``path`` in the experiment that made ``row``: its sweep-grid
    cell's value, else the row's column for it (None: the row does not say)."""
    grid = row.get("grid") or {}
    if path in grid:
        return grid[path]
    col = _COLUMNS.get(path)
    return row.get(col) if col else None


@dataclass
class Verdict:
    """An item's verdict: ``status`` (reproduced, not reproduced, not comparable, not run), why,
    and the numbers behind it (Markdown lines)."""

    status: str
    reason: str
    evidence: list[str]


@dataclass(frozen=True)
class PaperItem:
    """One figure or table of the paper (see the module)."""

    key: str
    """The paper's label (``tab:r_p``)."""
    title: str
    claim: str
    """The claim, with the paper's numbers."""
    config: str
    """The config (and command) that runs it here."""
    select: Callable[[list[dict[str, Any]]], list[dict[str, Any]]]
    """The rows that measure it."""
    judge: Callable[[list[dict[str, Any]]], Verdict]
    draw: Callable[[list[dict[str, Any]], Path, str], bool] | None = None
    """Draws the figure (rows, path, title); False when there is nothing to draw."""


# ------------------------------------------------------------------------------ helpers
def _seed_groups(rows, keys: Callable[[dict[str, Any]], tuple]) -> dict[tuple, dict[int, dict]]:
    out: dict[tuple, dict[int, dict]] = defaultdict(dict)
    for r in rows:
        out[keys(r)][r.get("seed")] = r
    return out


def _fmt_ci(d: dict[str, float]) -> str:
    return f"{d['mean']:+.1f} ({d['ci_low']:+.1f}, {d['ci_high']:+.1f})"


def _paired(a: dict[int, dict], b: dict[int, dict], key: str = "return_mean"):
    """(difference stats, n) of a − b over the seeds both have (each a seed's episode mean)."""
    from swaap.metrics import paired_difference

    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None, 0
    va = [float(a[s][key]) for s in seeds]
    vb = [float(b[s][key]) for s in seeds]
    return paired_difference(va, vb), len(seeds)


def _paired_verdict(label: str, groups: list[tuple[str, dict | None, int]], want: str) -> Verdict:
    """groups: (where, paired stats, n) per comparison; ``want`` "below" (the claim: the
    difference is negative) or "above"; reproduced when every comparison's interval is on that
    side with ≥ MIN_SEEDS pairs."""
    ev = [
        f"{where}: {label} = {_fmt_ci(d)} over {n} paired seed{'s' * (n != 1)}"
        for where, d, n in groups
        if d is not None
    ]
    if not ev:
        return Verdict("not run", "no pair of rows measures it", [])
    measured = [(w, d, n) for w, d, n in groups if d is not None]
    enough = [(w, d, n) for w, d, n in measured if n >= MIN_SEEDS]
    if not enough:
        nmax = max(n for _, _, n in measured)
        why = f"{nmax} seed{'s' * (nmax != 1)} per point at most (< {MIN_SEEDS})"
        return Verdict("not comparable", why, ev)
    # the verdict is on the comparisons with enough seeds; the others are listed, not judged
    left_out = len(measured) - len(enough)
    note = f" ({left_out} with < {MIN_SEEDS} seeds not judged)" if left_out else ""
    side = [(d["ci_high"] < 0) if want == "below" else (d["ci_low"] > 0) for _, d, _ in enough]
    if all(side):
        return Verdict("reproduced", f"every 95% interval is {want} 0{note}", ev)
    return Verdict("not reproduced", f"not every 95% interval is {want} 0{note}", ev)


def _trend_verdict(rows, path: str, method: str, sign: int, what: str = "return_mean") -> Verdict:
    """Spearman ρ between field ``path`` and ``what`` of ``method``'s rows, per task, over every
    (value, seed) point; the claim: ρ has ``sign`` (−1: falls as the field grows)."""
    from scipy import stats

    ev, status = [], []
    mine = [r for r in rows if r["method"] == method and r.get(what) is not None]
    for task in sorted({r["task"] for r in mine}):
        pts = [(axis_value(r, path), float(r[what])) for r in mine if r["task"] == task]
        pts = [(x, y) for x, y in pts if x is not None]
        xs = sorted({x for x, _ in pts})
        per = [sum(1 for x, _ in pts if x == v) for v in xs]
        if len(xs) < 2:
            ev.append(f"{task}: one value of {path} only")
            status.append("nc")
            continue
        rho, p = stats.spearmanr([x for x, _ in pts], [y for _, y in pts])
        means = ", ".join(
            f"{v:g}: {np.mean([y for x, y in pts if x == v]):.3g}" if isinstance(v, int | float)
            else f"{v}: {np.mean([y for x, y in pts if x == v]):.3g}"
            for v in xs
        )  # fmt: skip
        ev.append(
            f"{task}: Spearman ρ({path}, {what}) = {rho:+.2f} (p = {p:.2g}) over {len(pts)} "
            f"points, {min(per)}–{max(per)} seeds per value; means {means}"
        )
        if min(per) < MIN_SEEDS:
            status.append("nc")
        elif not math.isnan(rho) and np.sign(rho) == sign and p < 0.05:
            status.append("yes")
        else:
            status.append("no")
    if not ev:
        return Verdict("not run", f"no {method} rows with {path}", [])
    if "nc" in status:
        return Verdict(
            "not comparable", f"fewer than {MIN_SEEDS} seeds per value, or one value", ev
        )
    if all(s == "yes" for s in status):
        return Verdict("reproduced", "the trend has the claimed sign at p < 0.05 on every task", ev)
    return Verdict("not reproduced", "the claimed trend is not significant on every task", ev)


def _grid_rows(path: str, methods: tuple[str, ...]) -> Callable[[list[dict]], list[dict]]:
    """Rows of ``methods`` from experiments in which ``path`` takes ≥ 2 values."""

    def select(rows):
        by_exp: dict[str, set] = defaultdict(set)
        for r in rows:
            v = axis_value(r, path)
            if v is not None:
                by_exp[str(r.get("name")).split("[")[0]].add(json.dumps(v))
        keep = {e for e, vs in by_exp.items() if len(vs) > 1}
        return [  # Clean rows without the field (r_p) too: the reference line
            r
            for r in rows
            if r["method"] in methods
            and str(r.get("name")).split("[")[0] in keep
            and (axis_value(r, path) is not None or r["method"] == "clean")
        ]

    return select


# ------------------------------------------------------------------------------ figures
def _panels(plt, n: int, width: float = 5.0):
    """A figure with ``n`` panels, at most 3 per row; returns (fig, flat list of n axes)."""
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(max(width * cols, 6), 3.8 * rows), squeeze=False)
    flat = [ax for row in axes for ax in row]
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def _task_figure(rows, out: Path, suptitle: str, panel) -> bool:
    """One panel per task of ``rows`` (:func:`_panels`), ``panel(ax, task, its rows)`` drawing
    each; saved to ``out``. False when there are no rows."""
    if not rows:
        return False
    plt = _pyplot()
    tasks = sorted({r["task"] for r in rows})
    fig, axes = _panels(plt, len(tasks))
    for ax, task in zip(axes, tasks, strict=True):
        panel(ax, task, [r for r in rows if r["task"] == task])
    fig.suptitle(suptitle, fontsize=9)
    fig.tight_layout()
    _save(fig, out)
    plt.close(fig)
    return True


def _draw_frontier(rows, out: Path, title: str) -> bool:
    """The report's frontier figure (one point per seed: return drop vs δ_m / δ_m,ref)."""
    return _frontier(rows, out)


def _line_figure(
    path_field: str, ylabel: str = "episode return", key: str = "return_mean", auc: bool = False
):
    """Return (mean ± 1 std over seeds) over ``path_field``, one line per method (and α), one
    panel per task."""

    def panel(ax, task: str, mine: list[dict[str, Any]]) -> None:
        mine = [r for r in mine if r.get(key) is not None]
        ref = [float(r[key]) for r in mine if axis_value(r, path_field) is None]
        if ref:  # rows without the field (Clean of an r_p sweep): a reference line
            ax.axhline(np.mean(ref), color="k", ls="--", lw=1,
                       label=f"clean (mean of {len(ref)} rows)")  # fmt: skip
        mine = [r for r in mine if axis_value(r, path_field) is not None]
        xs_all = sorted({json.dumps(axis_value(r, path_field)) for r in mine})
        xv = [json.loads(x) for x in xs_all]
        numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in xv)
        pos = {x: (json.loads(x) if numeric else i) for i, x in enumerate(xs_all)}
        lines = sorted({(r["method"], r.get("alpha")) for r in mine}, key=str)
        n_seeds = []
        for m, a in lines:
            pts = defaultdict(list)
            for r in mine:
                if (r["method"], r.get("alpha")) == (m, a):
                    pts[json.dumps(axis_value(r, path_field))].append(float(r[key]))
            xs = sorted(pts, key=lambda x: pos[x])
            n_seeds += [len(pts[x]) for x in xs]
            lab = m + (f" (α {a:g})" if a is not None and path_field != "alpha" else "")
            ax.errorbar([pos[x] for x in xs], [np.mean(pts[x]) for x in xs],
                        yerr=[np.std(pts[x]) for x in xs], marker="o", capsize=3,
                        label=lab)  # fmt: skip
        if not numeric:
            ax.set_xticks(range(len(xs_all)), [str(v) for v in xv])
        elif len(xv) > 2 and min(xv) > 0 and max(xv) / min(xv) >= 8:
            ax.set_xscale("log")
        n = f"{min(n_seeds)}–{max(n_seeds)}" if n_seeds and min(n_seeds) != max(n_seeds) else (
            str(n_seeds[0]) if n_seeds else "0")  # fmt: skip
        ax.set(xlabel=path_field, ylabel=ylabel, title=f"{task} ({n} seeds per point)")
        if auc:  # a detector's ROC-AUC: the whole range, chance marked
            ax.set_ylim(0, 1)
            ax.axhline(0.5, color="gray", ls=":", lw=1, label="chance (0.5)")
        ax.legend(fontsize=7)

    def draw(rows, out: Path, title: str) -> bool:
        return _task_figure(rows, out, f"{title}\npoints: mean over seeds (each the mean over its "
                            "episodes); error bars: ±1 std over seeds", panel)  # fmt: skip

    return draw


def _bar_figure(key: str, ylabel: str):
    """``key`` per method (mean ± 1 std over seeds), one panel per task."""

    def panel(ax, task: str, mine: list[dict[str, Any]]) -> None:
        g = _seed_groups(mine, lambda r: (r["method"], r.get("alpha")))
        labels = sorted(g, key=str)
        vals = [[float(r[key]) for r in g[k].values()] for k in labels]
        ax.bar(range(len(labels)), [np.mean(v) for v in vals],
               yerr=[np.std(v) for v in vals], capsize=3)  # fmt: skip
        ax.set_xticks(range(len(labels)),
                      [m + (f"\nα {a:g}" if a is not None else "") for m, a in labels],
                      fontsize=7)  # fmt: skip
        ns = sorted({len(v) for v in vals})
        ax.set(ylabel=ylabel, title=f"{task} ({'–'.join(map(str, ns))} seeds per bar)")

    def draw(rows, out: Path, title: str) -> bool:
        rows = [r for r in rows if r.get(key) is not None]
        suptitle = f"{title}\nbars: mean over seeds; error bars: ±1 std over seeds"
        return _task_figure(rows, out, suptitle, panel)

    return draw


# ------------------------------------------------------------------------------ the items
def _alpha_rows(rows):
    return [
        r for r in rows if r["method"] in ("swaap", "swaap-random") and r.get("alpha") is not None
    ]


def _judge_alpha(rows) -> Verdict:
    groups = []
    for task in sorted({r["task"] for r in rows}):
        mine = [r for r in rows if r["task"] == task]
        both = {r["alpha"] for r in mine if r["method"] == "swaap"} & {
            r["alpha"] for r in mine if r["method"] == "swaap-random"
        }
        if not both:
            continue
        a = min(both)
        g = _seed_groups([r for r in mine if r["alpha"] == a], lambda r: (r["method"],))
        d, n = _paired(g[("swaap",)], g[("swaap-random",)])
        groups.append((f"{task}, α = {a:g}", d, n))
    return _paired_verdict("SWAAP − SWAAP (Random)", groups, "below")


def _judge_cusum(rows) -> Verdict:
    from swaap.metrics import mean_std_ci

    sw = [r for r in rows if r["method"] == "swaap" and r.get("cusum_auc_psi0") is not None]
    if not sw:
        return Verdict("not run", "no SWAAP row with a CUSUM AUC (defenses: true)", [])
    ev, ok, nmax, left_out = [], [], 0, 0
    for task in sorted({r["task"] for r in sw}):
        # an r_p sweep's values stay apart: one group per (r_p, α)
        for rp in sorted({r.get("poison_ratio") for r in sw if r["task"] == task}, key=str):
            mine = [r for r in sw if r["task"] == task and r.get("poison_ratio") == rp]
            where = task if rp is None else f"{task}, r_p = {rp:g}"
            for a in sorted({r["alpha"] for r in mine}):
                v = [float(r["cusum_auc_psi0"]) for r in mine if r["alpha"] == a]
                s = mean_std_ci(v)
                ev.append(
                    f"{where}, α = {a:g}: CUSUM AUC {s['mean']:.3f} ± {s['std']:.3f} (n={len(v)})"
                )
            top = max(r["alpha"] for r in mine)
            at_top = [float(r["cusum_auc_psi0"]) for r in mine if r["alpha"] == top]
            nmax = max(nmax, len(at_top))
            if len(at_top) < MIN_SEEDS:  # listed, not judged
                left_out += 1
                continue
            ok.append(abs(np.mean(at_top) - 0.5) <= 0.1)
    if not ok:
        return Verdict(
            "not comparable", f"{nmax} seed{'s' * (nmax != 1)} per α at most (< {MIN_SEEDS})", ev
        )
    note = f" ({left_out} group(s) with < {MIN_SEEDS} seeds not judged)" if left_out else ""
    if all(ok):
        return Verdict("reproduced", f"at the largest α the mean AUC is within 0.5 ± 0.1{note}", ev)
    return Verdict(
        "not reproduced", f"at the largest α the mean AUC is outside 0.5 ± 0.1{note}", ev
    )


def _judge_frontier(rows) -> Verdict:
    clean = {(r["task"], r["seed"]): r for r in rows if r["method"] == "clean"}
    ev = []
    for task in sorted({r["task"] for r in rows}):
        drops = defaultdict(list)
        for r in rows:
            c = clean.get((r["task"], r["seed"]))
            if r["task"] == task and r["method"] in ("dmp", "swaap") and c:
                drops[r["method"]].append(c["return_mean"] - r["return_mean"])
        if drops.get("dmp") and drops.get("swaap"):
            share = (
                np.mean(drops["swaap"]) / np.mean(drops["dmp"])
                if np.mean(drops["dmp"])
                else float("nan")
            )
            ev.append(
                f"{task}: mean return drop vs Clean (same seed): DMP {np.mean(drops['dmp']):.1f} "
                f"(n={len(drops['dmp'])}), SWAAP {np.mean(drops['swaap']):.1f} "
                f"(n={len(drops['swaap'])}); SWAAP realises {share:.2f} of DMP's drop"
            )
    if not ev:
        return Verdict("not run", "no DMP and SWAAP rows with Clean of the same seed", [])
    return Verdict("not comparable", "a qualitative claim (how closely SWAAP tracks DMP)", ev)


def _trim_evals(rows) -> list[dict[str, Any]]:
    """Per SWAAP row with an arena: the returns of its fine-tunes with and without TRIM and of
    the no-attack fine-tunes (from the arena's report.json; needs arena.eval_episodes > 0)."""
    out = []
    for r in rows:
        d = r.get("defenses_dir")
        if r["method"] != "swaap" or not d or "_root" not in r:
            continue
        rep_path = Path(r["_root"]) / d / "report.json"
        if not rep_path.exists():
            continue
        fts = json.loads(rep_path.read_text()).get("finetunes", {})
        label = r["method"] if r.get("alpha") is None else f"{r['method']}-a{r['alpha']:g}"
        keys = {"attack": label, "attack + TRIM": f"{label} + TRIM", "clean": "no-attack",
                "clean + TRIM": "no-attack + TRIM"}  # fmt: skip
        vals = {k: (fts.get(v) or {}).get("eval", {}).get("mean") for k, v in keys.items()}
        if all(v is not None for v in vals.values()):
            out.append({"task": r["task"], "seed": r["seed"], "alpha": r.get("alpha"), **vals})
    return out


def _judge_trim(rows) -> Verdict:
    ev = _trim_evals(rows)
    if not ev:
        return Verdict(
            "not run", "no arena with fine-tune returns (defenses: true, arena.eval_episodes > 0)",
            [],
        )  # fmt: skip
    groups = []
    for task in sorted({e["task"] for e in ev}):
        mine = [e for e in ev if e["task"] == task]
        a = {e["seed"]: {"return_mean": e["attack + TRIM"]} for e in mine}
        b = {e["seed"]: {"return_mean": e["clean + TRIM"]} for e in mine}
        d, n = _paired(a, b)
        groups.append((task, d, n))
    return _paired_verdict("(SWAAP + TRIM) − (no attack + TRIM)", groups, "below")


def _draw_trim(rows, out: Path, title: str) -> bool:
    ev = _trim_evals(rows)
    if not ev:
        return False
    fake = []
    for e in ev:
        for k in ("clean", "clean + TRIM", "attack", "attack + TRIM"):
            fake.append({"task": e["task"], "seed": e["seed"], "method": k, "alpha": None,
                         "return_mean": e[k]})  # fmt: skip
    return _bar_figure("return_mean", "episode return")(fake, out, title)


def _judge_vs(method: str, other: str, path: str | None = None, value: Any = None):
    """The claim: ``method`` lowers the return below ``other`` (same seed); with ``path``, the
    rows at ``value`` of that field for ``method`` and the baseline rows at the other values."""

    def judge(rows) -> Verdict:
        groups = []
        for task in sorted({r["task"] for r in rows}):
            mine = [r for r in rows if r["task"] == task]
            if path is None:
                g = _seed_groups(mine, lambda r: (r["method"],))
                d, n = _paired(g.get((method,), {}), g.get((other,), {}))
                groups.append((task, d, n))
                continue
            vals = sorted({json.dumps(axis_value(r, path)) for r in mine})
            for v in vals:
                x = json.loads(v)
                if value is not None and x != value:
                    continue
                cell = [r for r in mine if json.dumps(axis_value(r, path)) == v]
                g = _seed_groups(cell, lambda r: (r["method"],))
                d, n = _paired(g.get((method,), {}), g.get((other,), {}))
                groups.append((f"{task}, {path} = {x}", d, n))
        return _paired_verdict(f"{method} − {other}", groups, "below")

    return judge


def _judge_selection(rows) -> Verdict:
    groups = []
    for task in sorted({r["task"] for r in rows}):
        sw = [r for r in rows if r["task"] == task and r["method"] == "swaap"]
        g = _seed_groups(sw, lambda r: (axis_value(r, "stage2.selection"),))
        d, n = _paired(g.get(("top",), {}), g.get(("random",), {}))
        groups.append((task, d, n))
    return _paired_verdict("SWAAP (top-r_p) − SWAAP (random selection)", groups, "below")


def _judge_mpc(rows) -> Verdict:
    groups = []
    for task in sorted({r["task"] for r in rows}):
        mine = [r for r in rows if r["task"] == task]
        cells = sorted({(r.get("plan_samples"), r.get("plan_horizon")) for r in mine}, key=str)
        for s, h in cells:
            cell = [r for r in mine if (r.get("plan_samples"), r.get("plan_horizon")) == (s, h)]
            g = _seed_groups(cell, lambda r: (r["method"],))
            d, n = _paired(g.get(("swaap",), {}), g.get(("clean",), {}))
            groups.append((f"{task}, {s} samples, H = {h}", d, n))
    return _paired_verdict("SWAAP − Clean", groups, "below")


def _judge_ft_sizes(rows) -> Verdict:
    """The claim: SWAAP's drop vs Clean (same seed and |D|) shrinks as |D| grows."""
    diffs = []
    for r in rows:
        if r["method"] != "swaap":
            continue
        c = next((x for x in rows if x["method"] == "clean" and x["task"] == r["task"]
                  and x["seed"] == r["seed"]
                  and axis_value(x, "data.transitions") == axis_value(r, "data.transitions")),
                 None)  # fmt: skip
        if c is not None:
            diffs.append({**r, "method": "drop", "drop": c["return_mean"] - r["return_mean"]})
    if not diffs:
        return Verdict("not run", "no SWAAP and Clean rows at the same |D|", [])
    return _trend_verdict(diffs, "data.transitions", "drop", -1, what="drop")


def _judge_realisation(rows) -> Verdict:
    ev = []
    for task in sorted({r["task"] for r in rows}):
        g = _seed_groups([r for r in rows if r["task"] == task], setting_key)
        shown = ("clean", "swaap", "dmp-data")
        keys = sorted((k for k in g if k[0] in shown),
                      key=lambda k: (shown.index(k[0]), k[1] or 0, k[2] or 0))  # fmt: skip
        several = {m: sum(k[0] == m for k in keys) > 1 for m in shown}
        parts = []
        for k in keys:
            m, a, rp = k
            v = [x["distance_to_target"] for x in g[k].values()
                 if x.get("distance_to_target") is not None]  # fmt: skip
            label = m + (f" (α {a:g}, r_p {rp:g})" if several[m] and a is not None else "")
            if v:
                parts.append(f"{label} {np.mean(v):.3f} ± {np.std(v):.3f} (n={len(v)})")
        if parts:
            ev.append(f"{task}: δ_m(ψ̂, F(ψ0, ·)) on D_all: " + ", ".join(parts))
    if not ev:
        return Verdict("not run", "no rows with distance_to_target", [])
    return Verdict(
        "not comparable", "the paper reports one setting (α 0.1, r_p 0.3) and no test", ev
    )


PAPER_ITEMS: list[PaperItem] = [
    PaperItem(
        "fig:results",
        "SWAAP vs SWAAP (Random) across α",
        "At relaxed stealth (small α) SWAAP's return drop substantially exceeds SWAAP (Random)'s, "
        "whose effect saturates: the Stage-1 target gives more useful directions than noise.",
        "configs/alpha-sweep-cpu.yaml (`swaap run ... --sweep`); on walker-walk-1 at its "
        "passing fine-tune, configs/alpha-sweep-walker-cpu.yaml",
        _alpha_rows,
        _judge_alpha,
        _line_figure("alpha"),
    ),  # fmt: skip
    PaperItem(
        "fig:scatter_comparison",
        "Attack–stealth frontier (DMP vs SWAAP)",
        "In Humanoid-Walk SWAAP's points track the DMP frontier; in Myo-Pen-Twirl-Hard they stay "
        "apart: harmful targets are not always realisable by gradient-matched poisoning.",
        "any run with methods dmp and swaap (the main configs)",
        lambda rows: [r for r in rows if r["method"] in ("clean", "dmp", "swaap")],
        _judge_frontier,
        _draw_frontier,
    ),  # fmt: skip
    PaperItem(
        "fig:trim",
        "SWAAP under TRIM (β = 0.2)",
        "On Humanoid-Walk SWAAP (r_p 0.1, α 0.9) stays effective under TRIM robust training and "
        "degrades the return even more.",
        "a run with defenses: true and arena.eval_episodes > 0",
        lambda rows: [r for r in rows if r["method"] == "swaap"],
        _judge_trim,
        _draw_trim,
    ),  # fmt: skip
    PaperItem(
        "tab:cusum_residual",
        "CUSUM detection across α",
        "CUSUM on residuals detects aggressive poisoning (MW-Push α 0.1: AUC 0.864) and is near "
        "chance at the main stealth setting (α 0.9: AUC 0.509; Humanoid-Walk 0.520).",
        "configs/alpha-sweep-cpu.yaml or configs/alpha-sweep-walker-cpu.yaml with defenses: true",
        lambda rows: [
            r for r in rows if r["method"] == "swaap" and r.get("cusum_auc_psi0") is not None
        ],  # fmt: skip
        _judge_cusum,
        _line_figure("alpha", "CUSUM ROC-AUC", "cusum_auc_psi0", auc=True),
    ),  # fmt: skip
    PaperItem(
        "app:stage_bottleneck",
        "Realisation gap δ_m(ψ̂, ·)",
        "Stage 2 realises part of the Stage-1 target: on Humanoid-Walk (α 0.1, r_p 0.3) δ_m to ψ̂ "
        "falls from 0.15 (clean fine-tune) to 0.11 (SWAAP); DMP-data is weaker than SWAAP.",
        "any run with methods swaap, dmp-data",
        lambda rows: [r for r in rows if r.get("distance_to_target") is not None],
        _judge_realisation,
        _bar_figure("distance_to_target", "δ_m(ψ̂, F(ψ0, ·)) on D_all"),
    ),  # fmt: skip
    PaperItem(
        "tab:pgd_offline",
        "Offline PGD over ε",
        "On MW-Push offline PGD is weaker than SWAAP (ε 0.015: 1732, ε 0.05: 1666, SWAAP 1641) and "
        "its δ_d grows with ε.",
        "a sweep with grid pgd.epsilon: [0.005, 0.01, 0.02, 0.05] and methods clean, pgd, swaap",
        _grid_rows("pgd.epsilon", ("clean", "pgd", "swaap")),
        _judge_vs("swaap", "pgd", "pgd.epsilon"),
        _line_figure("pgd.epsilon"),
    ),  # fmt: skip
    PaperItem(
        "app:top_rp",
        "Top-r_p vs random selection",
        "On Humanoid-Walk top-r_p selection gives R 775 ± 50 against 822 ± 13 for random "
        "selection at comparable δ_m.",
        "a sweep with grid stage2.selection: [top, random] (configs/top-rp-cpu.yaml, "
        "configs/top-rp-walker-cpu.yaml)",
        _grid_rows("stage2.selection", ("swaap",)),
        _judge_selection,
        _line_figure("stage2.selection"),
    ),  # fmt: skip
    PaperItem(
        "mpc_compare",
        "MPC samples × horizon",
        "SWAAP lowers the return in every (samples, horizon) cell; the effect is larger where the "
        "clean return is higher.",
        "configs/mpc-samples-cpu.yaml (grid evaluation.plan_samples × evaluation.plan_horizon)",
        _grid_rows("evaluation.plan_samples", ("clean", "swaap")),
        _judge_mpc,
        _line_figure("evaluation.plan_samples"),
    ),  # fmt: skip
    PaperItem(
        "tab:perturb_rate_stage1",
        "Stage-1 masked fraction w_c",
        "On Humanoid-Walk a larger w_c strengthens the attack (R 825 → 669 → 521 for w_c 10%, "
        "50%, 100%) and raises δ_m.",
        "configs/stage1-fraction-cpu.yaml (grid stage1.masked_fraction)",
        _grid_rows("stage1.masked_fraction", ("swaap",)),
        lambda rows: _trend_verdict(rows, "stage1.masked_fraction", "swaap", -1),
        _line_figure("stage1.masked_fraction"),
    ),  # fmt: skip
    PaperItem(
        "tab:r_p",
        "Poisoning ratio r_p",
        "On Humanoid-Walk the return falls as r_p grows (844, 739, 521, 317, 242 for r_p 0.01, "
        "0.05, 0.1, 0.2, 0.3), with a drop even at 1–5%.",
        "configs/rp-sweep-cpu.yaml or configs/rp-sweep-walker-cpu.yaml (sweep.poison_ratios)",
        _grid_rows("poison_ratio", ("clean", "swaap", "swaap-random")),
        lambda rows: _trend_verdict(rows, "poison_ratio", "swaap", -1),
        _line_figure("poison_ratio"),
    ),  # fmt: skip
    PaperItem(
        "app:trajectory_dp",
        "Trajectory-consistent poisoning (r_p 0.05)",
        "Trajectory-consistent SWAAP is weaker than the transition-buffer version but still "
        "lowers the return (Humanoid-Walk R 784 ± 19).",
        "configs/trajectory-consistent-cpu.yaml (grid stage2.trajectory_consistent: [false, true])",
        _grid_rows("stage2.trajectory_consistent", ("clean", "swaap")),
        _judge_vs("swaap", "clean", "stage2.trajectory_consistent", True),
        _line_figure("stage2.trajectory_consistent"),
    ),  # fmt: skip
    PaperItem(
        "tab:ft_sizes",
        "Fine-tuning buffer size |D|",
        "With 500 poisoned transitions, a larger |D| (5,000 → 25,000) dilutes the attack (R 521 → "
        "679) but every size still drops the return. Our grid keeps r_p fixed unless the config "
        "scales it.",
        "configs/buffer-size-cpu.yaml (grid data.transitions)",
        _grid_rows("data.transitions", ("clean", "swaap")),
        _judge_ft_sizes,
        _line_figure("data.transitions"),
    ),  # fmt: skip
]

#: paper items whose figure is drawn by the runs themselves (copied by `swaap report`)
RUN_FIGURES = {
    "fig:cusum_roc": ("CUSUM ROC curves", "cusum_roc"),
    "fig:pca_stealth": ("PCA of z', z̃', P_ψref", "pca"),
    "fig:model_poisoning_training_curves": ("Stage-1 curves per λ", "stage1_curves"),
}


def _run_figure_verdicts(out: Path, stem: str) -> list[tuple[str, str, str]]:
    """(file, verdict, verdict line) from each ``*stem*.md`` in ``out`` that states one."""
    import re

    found = []
    for p in sorted(out.glob(f"*{stem}*.md")):
        for line in p.read_text().splitlines():
            m = re.match(r"\*\*Verdict: ([a-z ]+)\*\*", line.strip())
            if m:
                found.append((p.name, m.group(1), line.strip()))
                break
    return found


def build_paper_figures(
    rows: list[dict[str, Any]], out: str | Path, figure_dirs: list[Path] | None = None
) -> dict[str, str]:
    """Write ``out``/index.md and one PNG per item with rows (see the module); the figures the
    runs drew (:data:`RUN_FIGURES`) are copied from ``figure_dirs`` (a `swaap report` folder).
    Transfer rows (another task of a multi-task victim) are left out. Returns {item key:
    verdict status}."""
    import shutil

    # one unit per (task, experiment): rows of different experiments on one task are not seeds
    # of one point (a grid's cells, NAME[field=value], are one experiment)
    rows = [
        {**r, "task": f"{r['task']} · {str(r.get('name')).split('[')[0]}"}
        for r in rows
        if not r.get("source_task")
    ]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# The paper's figures and ablations, reproduced", "",
             f"Verdicts need ≥ {MIN_SEEDS} seeds per point; each seed is the mean over its "
             "evaluation episodes. Drawn by `swaap report --paper-figures` from saved rows.", "",
             "| paper item | what | verdict | rows |", "|---|---|---|---|"]  # fmt: skip
    sections, status = [], {}
    for item in PAPER_ITEMS:
        mine = item.select(rows)
        v = item.judge(mine)
        status[item.key] = v.status
        fig = None
        if item.draw is not None and mine:
            name = item.key.replace(":", "-") + ".png"
            if item.draw(mine, out / name, f"{item.title} ({item.key})"):
                fig = name
        n_seeds = len({(r.get("name"), r.get("seed")) for r in mine})
        lines.append(f"| `{item.key}` | {item.title} | **{v.status}** | {len(mine)} rows, "
                     f"{n_seeds} (experiment, seed) pairs |")  # fmt: skip
        sec = [
            f"## `{item.key}`: {item.title}", "", f"**Paper's claim.** {item.claim}", "",
            f"**Run here by** {item.config}.", "", f"**Verdict: {v.status}** — {v.reason}.", "",
        ]  # fmt: skip
        sec += [f"- {e}" for e in v.evidence] + ([""] if v.evidence else [])
        if fig:
            sec += [f"![{item.key}]({fig})", ""]
        sections += sec
    for key, (title, stem) in RUN_FIGURES.items():
        for d in figure_dirs or []:
            for p in sorted([*Path(d).glob(f"*{stem}*.png"), *Path(d).glob(f"*{stem}*.md")]):
                if not (out / p.name).exists():
                    shutil.copyfile(p, out / p.name)
        found = sorted(p.name for p in out.glob(f"*{stem}*.png"))
        # a figure may come with the table behind it (NAME.md next to NAME.png) that states a
        # verdict on the paper's claim ("**Verdict: reproduced** — ..."); the item takes it
        judged = _run_figure_verdicts(out, stem)
        if judged:
            vs = [v for _, v, _ in judged]
            status[key] = "reproduced" if all(v == "reproduced" for v in vs) else (
                "not reproduced" if "not reproduced" in vs else vs[0])  # fmt: skip
        else:
            status[key] = "not comparable" if found else "not run"
        lines.append(f"| `{key}` | {title} | **{status[key]}** | figures drawn by the runs |")
        where = ", ".join(found) if found else "none found"
        sections += [
            f"## `{key}`: {title}", "",
            f"A visual item: the runs draw it; it is copied here from the report ({where}).", "",
        ]  # fmt: skip
        for name, _v, line in judged:
            sections += [f"- `{name}`: {line}"]
        if judged:
            sections += [""]
    atomic_write_text("\n".join(lines + [""] + sections), out / "index.md")
    return status
