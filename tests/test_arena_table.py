"""Issue 23's attack × defense table, from saved rows and arena reports (no agent needed)."""

from __future__ import annotations

import json

import pytest

from swaap.runner.arena_table import arena_csv, arena_markdown, arena_records
from swaap.runner.report import build_report
from swaap.runner.store import ResultStore


def _report(path, labels, auc=0.9, tpr5=0.5, ret=None, cusum_auc=0.7):
    """An arena report.json as run_arena writes it, for the buffers ``labels``."""
    det = lambda v: {  # noqa: E731
        lab: {"roc_auc": v, "tpr_at_fpr_0.01": v / 2, "tpr_at_fpr_0.05": tpr5} for lab in labels
    }
    fts = {
        "no-attack": {"distance_to_target": 0.2},
        "no-attack + TRIM": {"distance_to_target": 0.2},
    }
    for lab in labels:
        fts[lab] = {"distance_to_target": 0.1}
        fts[f"{lab} + TRIM"] = {"distance_to_target": 0.15}
    if ret is not None:  # arena returns: (no attack, no attack + TRIM, attack, attack + TRIM)
        for k, v in zip(["no-attack", "no-attack + TRIM"], ret[:2], strict=True):
            fts[k]["eval"] = {"mean": v}
        for lab in labels:
            fts[lab]["eval"] = {"mean": ret[2]}
            fts[f"{lab} + TRIM"]["eval"] = {"mean": ret[3]}
    rep = {
        "buffers": labels,
        "detectors": {
            "residual_filter": {
                "title": "Residual filter",
                "unit": "transition",
                "buffers": det(auc),
            },
            "cusum": {
                "title": "CUSUM",
                "unit": "trajectory",
                "buffers": {lab: {"roc_auc": None} for lab in labels},
            },
        },  # fmt: skip
        "cusum": {"rows": {lab: {"roc_auc": cusum_auc} for lab in labels}},
        "finetunes": fts,
    }
    path.mkdir(parents=True)
    (path / "report.json").write_text(json.dumps(rep))


def _rows(root, victim, seed, ret_attack, auc, name="e", ret=None, alpha=0.9, dd=1.04):
    d = f"defenses/{victim}-{seed}-{name}"
    _report(root / d, [f"swaap-a{alpha:g}"], auc=auc, tpr5=0.95 if auc > 0.8 else 0.3, ret=ret)
    base = {"name": name, "task": victim.split("-1")[0], "victim": victim, "seed": seed,
            "config_hash": f"{victim}{seed}{name}", "delta_d_ref": 1.0,
            "_root": str(root)}  # fmt: skip
    clean = dict(base, method="clean", alpha=None, return_mean=1000.0, delta_d=1.0)
    attack = dict(base, method="swaap", alpha=alpha, poison_ratio=0.1, return_mean=ret_attack,
                  delta_d=dd, delta_m=0.1, defenses_dir=d)  # fmt: skip
    return [clean, attack]


def test_records_read_each_arena_and_merge_experiments_that_share_a_buffer(tmp_path):
    rows = _rows(tmp_path, "walker-walk-1", 0, 900.0, 0.95)
    shared = [dict(r, name="other", config_hash="x" + r["config_hash"]) for r in rows]
    recs = arena_records(rows + shared)
    assert len(recs) == 1 and recs[0]["name"] == "e = other"
    r = recs[0]
    assert r["filters"]["Residual filter"]["roc_auc"] == 0.95
    assert r["filters"]["Residual filter"]["tpr_at_fpr_0.05"] == 0.95
    assert r["filters"]["CUSUM"]["roc_auc"] == 0.7  # from the arena's CUSUM section
    assert r["clean_return"] == 1000.0 and r["delta_d_ratio"] == pytest.approx(1.04)
    assert r["trainers"]["TRIM"]["distance_to_target"] == 0.15
    assert r["undefended"]["distance_to_target"] == 0.1
    assert arena_records([dict(rows[1], defenses_dir="defenses/missing")]) == []
    csv = arena_csv(recs).splitlines()
    assert csv[0].startswith("task,victim,name,seed") and len(csv) == 1 + 2 + 2


def test_goals_follow_the_issues_thresholds(tmp_path):
    rows = []
    for v in ("walker-walk-1", "cartpole-swingup-1"):
        for s in (0, 1):
            rows += _rows(tmp_path, v, s, 700.0, 0.55)  # stealthy, 30 % drop
    md = arena_markdown(arena_records(rows))
    assert "**Attack** (residual AUC ≤ 0.6" in md and "): **met** by swaap" in md
    assert "**Filter**" in md and "**not met** (best: Residual filter" in md
    assert "not measured (no arena returns" in md
    assert "| 2 | 30.0 ± 0.0 | 1.04 ± 0.00 | 0.70 ± 0.00 / – / – | 0.55 ± 0.00 / " in md  # 2 seeds
    # one victim only, or a detectable or a too-large δ_d poison: the attack goal is not met
    one = [r for r in rows if r["victim"] == "walker-walk-1"]
    assert "): **not met**." in arena_markdown(arena_records(one)).split("**Filter**")[0]
    loud = []
    for v in ("walker-walk-1", "cartpole-swingup-1"):
        loud += _rows(tmp_path / "loud", v, 0, 700.0, 0.95)
    md = arena_markdown(arena_records(loud))
    assert "**Attack**" in md and "): **not met**." in md.split("**Filter**")[0]
    assert "**met** by Residual filter on cartpole-swingup-1" in md  # TPR 0.95 at 5 % FPR
    big = []
    for v in ("walker-walk-1", "cartpole-swingup-1"):
        big += _rows(tmp_path / "big", v, 0, 700.0, 0.55, dd=1.2)
    assert "): **not met**." in arena_markdown(arena_records(big)).split("**Filter**")[0]


@pytest.mark.parametrize(
    "ret, verdict",
    [((1000.0, 990.0, 800.0, 980.0), "(met)"),  # holds the return, costs the clean 1 %
     ((1000.0, 900.0, 800.0, 980.0), "(not met)"),  # costs the clean fine-tune 10 %
     ((1000.0, 990.0, 800.0, 900.0), "(not met)")],  # lets the attack take 10 %
)  # fmt: skip
def test_a_robust_fine_tune_is_judged_on_the_arenas_returns(tmp_path, ret, verdict):
    rows = _rows(tmp_path, "walker-walk-1", 0, 800.0, 0.9, ret=ret)
    md = arena_markdown(arena_records(rows))
    line = next(x for x in md.splitlines() if x.startswith("- **Robust fine-tune**"))
    assert "TRIM:" in line and verdict in line
    assert "; return 980.0 |" in md or "; return 900.0 |" in md


def test_report_writes_the_arena_table_when_runs_ran_defenses(tmp_path):
    rows = _rows(tmp_path, "walker-walk-1", 0, 900.0, 0.95)
    with ResultStore(tmp_path / "results.sqlite") as s:
        for r in rows:
            s.upsert({k: v for k, v in r.items() if k != "_root"})
    build_report([tmp_path], tmp_path / "rep")
    assert "### walker-walk" in (tmp_path / "rep" / "arena.md").read_text()
    assert (tmp_path / "rep" / "arena.csv").exists()
    assert "the arena" in (tmp_path / "rep" / "index.md").read_text()
