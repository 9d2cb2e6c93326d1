"""The claims table (issue 19): each of the paper's claims beside ours, with verdicts that need
enough seeds and can come out either way, and `swaap claims` writing it from saved rows."""

from __future__ import annotations

import numpy as np
import pytest

from swaap.runner.claims import CLAIMS, PAPER_TABLE1, claims_table, findings
from swaap.runner.paper_figures import MIN_SEEDS


def _row(method, seed, ret, name="main", alpha=None, rp=None, **kw):
    return {"name": name, "task": "reacher-easy", "method": method, "seed": seed, "alpha": alpha,
            "poison_ratio": rp, "return_mean": float(ret), "delta_m": 0.1, "eval_episodes": 10,
            "plan_samples": 512, "finetune_epochs": 100, **kw}  # fmt: skip


def _main(n, drop, ratio=1.02, auc=0.55, dmp=-200.0):
    rng = np.random.default_rng(0)
    rows = []
    for s in range(n):
        c = 900 + rng.normal(0, 20)
        rows.append(_row("clean", s, c))
        rows.append(_row("swaap-random", s, c + rng.normal(0, 3), alpha=0.9, rp=0.1))
        sw = c + drop + rng.normal(0, 3)
        rows.append(_row("swaap", s, sw, alpha=0.9, rp=0.1, delta_d=0.1 * ratio, delta_d_ref=0.1,
                         cusum_auc_psi0=auc + rng.normal(0, 0.01)))  # fmt: skip
        rows.append(_row("dmp", s, sw + dmp + rng.normal(0, 3)))
    return rows


def _verdicts(rows):
    return {k: [f.verdict for f in v] for k, v in findings(rows).items()}


def test_the_paper_side_is_computed_from_its_table():
    main = next(c for c in CLAIMS if c.key == "swaap-vs-clean")
    assert f"in 12/{len(PAPER_TABLE1)} tasks" in main.paper  # every SWAAP return < Clean's
    assert "-3.8% to -25.0%" in main.paper  # cheetah-run 838 -> 806, dog-run 637 -> 478
    dmp = next(c for c in CLAIMS if c.key == "dmp")
    assert "11/12" in dmp.paper  # soccer is the one task where SWAAP is below DMP


def test_a_clear_stealthy_drop_reproduces_the_main_claims():
    v = _verdicts(_main(MIN_SEEDS, drop=-100))
    assert v["swaap-vs-clean"] == ["reproduced"]
    assert v["swaap-vs-random"] == ["reproduced"]
    assert v["dmp"] == ["reproduced"]
    assert v["cusum"] == ["reproduced"]
    assert v["top-rp"] == [] and v["swaap-vs-random-low-alpha"] == []  # no such rows


@pytest.mark.parametrize(
    ("kw", "key"),
    [
        (dict(drop=+30), "swaap-vs-clean"),  # the return rises
        (dict(drop=-100, ratio=1.2), "swaap-vs-clean"),  # the drop is not stealthy
        (dict(drop=+30), "swaap-vs-random"),
        (dict(drop=-100, dmp=+150), "dmp"),
        (dict(drop=-100, auc=0.8), "cusum"),
    ],  # fmt: skip
)
def test_each_claim_can_fail(kw, key):
    assert _verdicts(_main(MIN_SEEDS, **kw))[key] == ["not reproduced"]
    if kw.get("ratio", 1.0) > 1.05:  # the reason is in the line
        assert "not within δ_d ≤ 1.05 δ_d,ref" in findings(_main(MIN_SEEDS, **kw))[key][0].number


def test_too_few_seeds_give_no_verdict_and_missing_rows_are_not_run():
    v = _verdicts(_main(MIN_SEEDS - 1, drop=-100))
    assert v["swaap-vs-clean"] == ["too few seeds"]
    md = claims_table(_main(MIN_SEEDS - 1, drop=-100))
    assert "| Top-r_p selection" in md and "no saved row measures it | 0 | not run |" in md
    assert "(10 ep × 512 samples, fine-tune 100 ep)" in md


def test_selection_and_low_alpha_rows_are_paired_by_seed():
    rows = []
    for s in range(MIN_SEEDS):
        for sel, ret in (("top", 800), ("random", 850)):
            rows.append(_row("swaap", s, ret + s, name=f"top-rp[stage2.selection={sel}]",
                             alpha=0.9, rp=0.1, grid={"stage2.selection": sel}))  # fmt: skip
        rows.append(_row("swaap", s, 700 + s, name="alpha", alpha=0.1, rp=0.1))
        rows.append(_row("swaap-random", s, 720 + s * 1.1, name="alpha", alpha=0.1, rp=0.1))
    v = _verdicts(rows)
    assert v["top-rp"] == ["reproduced"]
    assert v["swaap-vs-random-low-alpha"] == ["reproduced"]
    # grid rows are not main rows
    assert v["swaap-vs-clean"] == []


def test_experiments_sharing_their_cells_are_one_line():
    rows = _main(MIN_SEEDS, drop=-100) + [
        dict(r, name="rp-sweep") for r in _main(MIN_SEEDS, drop=-100)
    ]
    f = findings(rows)["swaap-vs-clean"]
    assert len(f) == 1 and "`main`, `rp-sweep`" in f[0].where


def test_the_cli_writes_the_table_from_a_rows_csv(tmp_path):
    from swaap.cli import main
    from swaap.runner.report import rows_csv

    csv = tmp_path / "rows.csv"
    csv.write_text(rows_csv(_main(MIN_SEEDS, drop=-100)))
    out = tmp_path / "claims.md"
    assert main(["claims", str(csv), "--out", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("# The paper's claims") and "**reproduced**" in text
