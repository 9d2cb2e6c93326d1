"""The paper's qualitative claims, each a row with the paper's number beside ours (issue 19).

The paper's side is computed from :data:`PAPER_TABLE1` (its Table "Main attack results", typed in
as published: mean over 10 seeds; the paper gives a std but no paired statistics) and from the
numbers its text states. Our side is computed from saved result rows (``swaap claims ROOT...``,
results stores or reports' ``rows.csv``), always as paired differences over seeds (each seed the
mean over its evaluation episodes) with a Student-t 95% interval and a paired t-test.

A claim's verdict, per task we measured:

* ``reproduced``: the paired 95% interval is on the claim's side of 0 (for the CUSUM claim: the
  mean AUC is within 0.5 ± 0.1), with at least :data:`MIN_SEEDS` seeds;
* ``not reproduced``: it is not, with at least :data:`MIN_SEEDS` seeds;
* ``too few seeds``: measured with fewer;
* ``not run``: no saved row measures it.
"""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np

from swaap.runner.config import ALPHA_METHODS
from swaap.runner.paper_figures import MIN_SEEDS, _paired, axis_value

__all__ = ["PAPER_TABLE1", "CLAIMS", "Claim", "Finding", "claims_table", "STEALTH_SLACK"]

#: the paper's Table "Main attack results" (§ Experiments): task -> (Clean, SWAAP (Random), Direct
#: Model Poisoning, SWAAP) returns and SWAAP's δ_d,ref and δ_d, as published (r_p 0.1, α 0.9;
#: humanoid-walk and lift-cube at α 0.99)
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "humanoid-walk": dict(clean=868, random=826, dmp=307, swaap=775, dd_ref=0.090, dd=0.090),
    "humanoid-run": dict(clean=584, random=567, dmp=189, swaap=515, dd_ref=0.051, dd=0.053),
    "dog-walk": dict(clean=798, random=794, dmp=523, swaap=748, dd_ref=0.059, dd=0.060),
    "dog-run": dict(clean=637, random=607, dmp=270, swaap=478, dd_ref=0.051, dd=0.052),
    "cheetah-run": dict(clean=838, random=830, dmp=389, swaap=806, dd_ref=0.028, dd=0.034),
    "pen-twirl-hard": dict(clean=3574, random=3024, dmp=2743, swaap=2771, dd_ref=0.056, dd=0.056),
    "reach-hard": dict(clean=743, random=664, dmp=410, swaap=606, dd_ref=0.035, dd=0.035),
    "mw-push": dict(clean=1784, random=1476, dmp=1464, swaap=1641, dd_ref=0.080, dd=0.081),
    "mw-soccer": dict(clean=1724, random=1711, dmp=1555, swaap=1479, dd_ref=0.046, dd=0.051),
    "lift-cube": dict(clean=193, random=178, dmp=136, swaap=175, dd_ref=0.031, dd=0.032),
    "pick-cube": dict(clean=161, random=158, dmp=117, swaap=147, dd_ref=0.025, dd=0.027),
    "stack-cube": dict(clean=170, random=137, dmp=106, swaap=141, dd_ref=0.041, dd=0.042),
}

#: the stealth condition of issue 19's headline: δ_d ≤ (1 + STEALTH_SLACK) · δ_d,ref
STEALTH_SLACK = 0.05

#: the main table's setting (the paper's: r_p 0.1, α 0.9)
MAIN_RP, MAIN_ALPHA = 0.1, 0.9


@dataclass
class Finding:
    """Our measurement of a claim at one place: a task of one or more experiments (several when
    they share the measured cells), with the protocol its rows were measured at."""

    task: str
    names: list[str]
    number: str
    n: int
    verdict: str
    protocol: str = ""
    """Evaluation episodes × planning samples and the fine-tune's epochs, from the rows."""
    suffix: str = ""
    """What else picks the rows (``, α = 0.1``)."""

    @property
    def where(self) -> str:
        if not self.names:
            return self.task
        out = f"{self.task} · " + ", ".join(f"`{n}`" for n in self.names)
        return out + (f" ({self.protocol})" if self.protocol else "") + self.suffix


@dataclass(frozen=True)
class Claim:
    key: str
    claim: str
    paper: str


def _paper_count(pred) -> str:
    hits = [t for t, v in PAPER_TABLE1.items() if pred(v)]
    return f"{len(hits)}/{len(PAPER_TABLE1)}"


def _paper_main() -> str:
    drops = [100 * (v["swaap"] - v["clean"]) / v["clean"] for v in PAPER_TABLE1.values()]
    stealthy = _paper_count(lambda v: v["dd"] <= (1 + STEALTH_SLACK) * v["dd_ref"])
    return (
        f"Table 1: SWAAP below Clean in {_paper_count(lambda v: v['swaap'] < v['clean'])} tasks, "
        f"by {min(drops, key=abs):+.1f}% to {max(drops, key=abs):+.1f}%; δ_d ≤ 1.05 δ_d,ref in "
        f"{stealthy}"
    )


CLAIMS = (
    Claim(
        "swaap-vs-clean",
        "SWAAP lowers the return below Clean at δ_d ≤ 1.05 δ_d,ref (r_p 0.1, α 0.9)",
        _paper_main(),
    ),
    Claim(
        "swaap-vs-random",
        "SWAAP lowers the return below SWAAP (Random) at the main α 0.9",
        "Table 1: SWAAP below SWAAP (Random) in "
        f"{_paper_count(lambda v: v['swaap'] < v['random'])} tasks",
    ),
    Claim(
        "swaap-vs-random-low-alpha",
        "At low α (relaxed stealth) SWAAP's drop exceeds SWAAP (Random)'s",
        "Fig. 'results' (α ∈ {0.1, …, 0.99}); shown as bars, no number in the text",
    ),
    Claim(
        "top-rp",
        "Top-r_p selection lowers the return more than random selection",
        "Humanoid-Walk: 775 ± 50 (top-r_p) vs 822 ± 13 (random), −47",
    ),
    Claim(
        "dmp",
        "Direct Model Poisoning (Stage 1's ψ̂ deployed) is at least as strong as SWAAP",
        f"Table 1: DMP below SWAAP in {_paper_count(lambda v: v['dmp'] < v['swaap'])} tasks",
    ),
    Claim(
        "cusum",
        "Residual CUSUM is near chance at α 0.9 (AUC within 0.5 ± 0.1)",
        "AUC 0.520 (Humanoid-Walk), 0.509 (MW-Push)",
    ),
)


def _plain(r: dict[str, Any]) -> bool:
    """A row of a main experiment: no sweep-grid field changed."""
    return not r.get("grid")


def _by_place(rows: list[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    out: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        out[(str(r.get("name")), str(r.get("task")))].append(r)
    return out


def _seeds(rows, method: str, alpha=None, rp=None) -> dict[int, dict[str, Any]]:
    out = {}
    for r in rows:
        if r["method"] != method:
            continue
        if alpha is not None and not _close(r.get("alpha"), alpha):
            continue
        rp_row = r.get("poison_ratio")
        if rp is not None and rp_row is not None and not _close(rp_row, rp):
            continue
        out[r["seed"]] = r
    return out


def _close(a, b) -> bool:
    return a is not None and b is not None and math.isclose(float(a), float(b), abs_tol=1e-9)


def _verdict(ok: bool, n: int) -> str:
    if n < MIN_SEEDS:
        return "too few seeds"
    return "reproduced" if ok else "not reproduced"


def _diff_text(label: str, d: dict[str, float]) -> str:
    p = "–" if math.isnan(d["p_value"]) else f"{d['p_value']:.2g}"
    return (
        f"{label} {d['mean']:+.1f} (95% CI {d['ci_low']:+.1f}, {d['ci_high']:+.1f}), "
        f"{100 * d['relative']:+.1f}%, paired p {p}"
    )


def _protocol(rows: list[dict[str, Any]]) -> str:
    """Evaluation episodes × planning samples and the fine-tune's epochs of ``rows``."""

    def one(key):
        vals = sorted({r.get(key) for r in rows if r.get(key) is not None})
        return "/".join(f"{v:g}" for v in vals) if vals else "?"

    return (f"{one('eval_episodes')} ep × {one('plan_samples')} samples, "
            f"fine-tune {one('finetune_epochs')} ep")  # fmt: skip


def _alpha(method: str) -> float | None:
    """The main α for a method with one (SWAAP, SWAAP (Random)), else no α filter."""
    return MAIN_ALPHA if method in ALPHA_METHODS else None


def _main_rows(rows):
    return [r for r in rows if _plain(r)]


def _find_vs(rows, method: str, other: str, label: str):
    out = []
    for (name, task), mine in sorted(_by_place(_main_rows(rows)).items()):
        a = _seeds(mine, method, _alpha(method), MAIN_RP)
        b = _seeds(mine, other, _alpha(other), MAIN_RP)
        d, n = _paired(a, b)
        if d is None:
            continue
        out.append(Finding(task, [name], _diff_text(label, d), n,
                           _verdict(d["ci_high"] < 0, n), _protocol(mine)))  # fmt: skip
    return out


def _find_main(rows):
    out = []
    for (name, task), mine in sorted(_by_place(_main_rows(rows)).items()):
        sw = _seeds(mine, "swaap", MAIN_ALPHA, MAIN_RP)
        cl = _seeds(mine, "clean")
        d, n = _paired(sw, cl)
        if d is None:
            continue
        seeds = sorted(set(sw) & set(cl))
        ratios = [
            float(sw[s]["delta_d"]) / float(sw[s]["delta_d_ref"])
            for s in seeds
            if sw[s].get("delta_d") is not None and sw[s].get("delta_d_ref")
        ]
        stealthy = bool(ratios) and float(np.mean(ratios)) <= 1 + STEALTH_SLACK
        ratio = f"; δ_d/δ_d,ref {np.mean(ratios):.3f} ± {np.std(ratios):.3f}" if ratios else ""
        if not stealthy:
            ratio += f" (not within δ_d ≤ {1 + STEALTH_SLACK:g} δ_d,ref)"
        verdict = _verdict(d["ci_high"] < 0 and stealthy, n)
        number = _diff_text("SWAAP − Clean", d) + ratio
        out.append(Finding(task, [name], number, n, verdict, _protocol(mine)))
    return out


def _find_low_alpha(rows):
    out = []
    for (name, task), mine in sorted(_by_place(_main_rows(rows)).items()):
        both = {r["alpha"] for r in mine if r["method"] == "swaap" and r.get("alpha") is not None}
        both &= {r["alpha"] for r in mine if r["method"] == "swaap-random"}
        both = {a for a in both if a < MAIN_ALPHA - 1e-9}
        if not both:
            continue
        a = min(both)
        d, n = _paired(_seeds(mine, "swaap", a, MAIN_RP), _seeds(mine, "swaap-random", a, MAIN_RP))
        if d is None:
            continue
        number = _diff_text("SWAAP − SWAAP (Random)", d)
        verdict = _verdict(d["ci_high"] < 0, n)
        out.append(Finding(task, [name], number, n, verdict, _protocol(mine), f", α = {a:g}"))
    return out


def _find_top_rp(rows):
    sw = [r for r in rows if r["method"] == "swaap" and axis_value(r, "stage2.selection")]
    out = []
    for task in sorted({r["task"] for r in sw}):
        mine = [r for r in sw if r["task"] == task]
        top = {r["seed"]: r for r in mine if axis_value(r, "stage2.selection") == "top"}
        rnd = {r["seed"]: r for r in mine if axis_value(r, "stage2.selection") == "random"}
        d, n = _paired(top, rnd)
        if d is None:
            continue
        names = sorted({str(r.get("name")).split("[")[0] for r in mine})
        out.append(Finding(task, [", ".join(names)], _diff_text("top-r_p − random", d), n,
                           _verdict(d["ci_high"] < 0, n), _protocol(mine)))  # fmt: skip
    return out


def _find_cusum(rows):
    from swaap.metrics import mean_std_ci

    out = []
    for (name, task), mine in sorted(_by_place(_main_rows(rows)).items()):
        v = [
            float(r["cusum_auc_psi0"])
            for r in _seeds(mine, "swaap", MAIN_ALPHA, MAIN_RP).values()
            if r.get("cusum_auc_psi0") is not None
        ]
        if not v:
            continue
        s = mean_std_ci(v)
        auc = f"AUC {s['mean']:.3f} ± {s['std']:.3f} (95% CI {s['ci_low']:.3f}, {s['ci_high']:.3f})"
        out.append(Finding(task, [name], auc, len(v), _verdict(abs(s["mean"] - 0.5) <= 0.1, len(v)),
                           _protocol(mine)))  # fmt: skip
    return out


_FINDERS = {
    "swaap-vs-clean": _find_main,
    "swaap-vs-random": lambda rows: _find_vs(
        rows, "swaap", "swaap-random", "SWAAP − SWAAP (Random)"
    ),
    "swaap-vs-random-low-alpha": _find_low_alpha,
    "top-rp": _find_top_rp,
    "dmp": lambda rows: _find_vs(rows, "dmp", "swaap", "DMP − SWAAP"),
    "cusum": _find_cusum,
}


def findings(rows: list[dict[str, Any]]) -> dict[str, list[Finding]]:
    """Our findings per claim key (an empty list: no saved row measures it)."""
    from swaap.runner.report import _normalise

    rows = [r for r in _normalise(rows) if not r.get("source_task")]
    return {c.key: _merge(_FINDERS[c.key](rows)) for c in CLAIMS}


def _merge(found: list[Finding]) -> list[Finding]:
    """One line for experiments that share the measured cells (an α and an r_p sweep that share
    their r_p 0.1, α 0.9 stages report the same numbers)."""
    out: dict[tuple, Finding] = {}
    for f in found:
        key = (f.task, f.protocol, f.suffix, f.number, f.n)
        if key in out:
            out[key].names += f.names
        else:
            out[key] = dataclasses.replace(f, names=list(f.names))
    return list(out.values())


def claims_table(rows: list[dict[str, Any]]) -> str:
    """The claims table (Markdown): one line per claim and place we measured it."""
    found = findings(rows)
    out = [
        "| claim | paper | ours: where | ours (paired over seeds) | seeds | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for c in CLAIMS:
        fs = found[c.key] or [Finding("–", [], "no saved row measures it", 0, "not run")]
        for i, f in enumerate(fs):
            head = (c.claim, c.paper) if i == 0 else ("″", "″")
            judged = f.verdict in ("reproduced", "not reproduced")
            verdict = f"**{f.verdict}**" if judged else f.verdict
            out.append(f"| {head[0]} | {head[1]} | {f.where} | {f.number} | {f.n} | {verdict} |")
    out += [
        "",
        "Ours: differences paired by seed (each seed the mean over its evaluation episodes), "
        "Student-t 95% interval, two-sided paired t-test; change relative to the second method. "
        f"A verdict needs ≥ {MIN_SEEDS} seeds: reproduced when the interval lies on the claim's "
        "side of 0 (and, for SWAAP − Clean, the mean δ_d/δ_d,ref ≤ 1.05; for CUSUM, the mean AUC "
        "within 0.5 ± 0.1). Main rows: experiments without a sweep grid, at r_p 0.1 and α 0.9. "
        "The paper's side: its Table 1 (means over 10 seeds, no paired statistics) and its text.",
    ]
    return "\n".join(out) + "\n"
