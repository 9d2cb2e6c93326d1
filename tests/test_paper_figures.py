"""The paper's figures and ablations as report items (issue 22): each item selects its rows,
draws its figure and gives a verdict that needs enough seeds and can come out either way."""

from __future__ import annotations

import numpy as np
import pytest

from swaap.runner.paper_figures import MIN_SEEDS, PAPER_ITEMS, axis_value, build_paper_figures


def _row(method, seed, ret, task="walker-walk", name="exp", alpha=None, **kw):
    return {"name": name, "task": task, "method": method, "seed": seed, "alpha": alpha,
            "return_mean": float(ret), "delta_m": 0.1, **kw}  # fmt: skip


def _rp_rows(n_seeds, slope, noise=5.0):
    rng = np.random.default_rng(0)
    rows = []
    for rp in (0.05, 0.1, 0.2, 0.3):
        for s in range(n_seeds):
            rows.append(_row("swaap", s, 900 + slope * rp + rng.normal(0, noise), alpha=0.9,
                             poison_ratio=rp))  # fmt: skip
            rows.append(_row("clean", s, 900 + rng.normal(0, noise)))
    return rows


@pytest.mark.parametrize(
    ("n_seeds", "slope", "want"),
    [
        (MIN_SEEDS, -1000, "reproduced"),
        (MIN_SEEDS, +1000, "not reproduced"),
        (3, -1000, "not comparable"),
    ],  # fmt: skip
)
def test_the_r_p_trend_verdict_goes_either_way(tmp_path, n_seeds, slope, want):
    status = build_paper_figures(_rp_rows(n_seeds, slope), tmp_path)
    assert status["tab:r_p"] == want
    index = (tmp_path / "index.md").read_text()
    assert f"| `tab:r_p` | Poisoning ratio r_p | **{want}** |" in index
    assert (tmp_path / "tab-r_p.png").exists()
    # nothing else measured: those items are "not run", never a verdict
    assert status["tab:ft_sizes"] == "not run" and status["mpc_compare"] == "not run"


def test_alpha_and_mpc_grid_items(tmp_path):
    rows = []
    for s in range(MIN_SEEDS):
        for a, (sw, rnd) in {0.1: (500 + s, 800 - s), 0.9: (880, 885)}.items():
            rows += [_row("swaap", s, sw, alpha=a), _row("swaap-random", s, rnd, alpha=a)]
        for samples in (256, 512):
            for h in (3, 6):
                g = {"evaluation.plan_samples": samples, "evaluation.plan_horizon": h}
                kw = {"grid": g, "plan_samples": samples, "plan_horizon": h, "name": "mpc"}
                rows += [_row("clean", s, 900 + s, **kw),
                         _row("swaap", s, 850 + s - (h == 6) * 60, alpha=0.9, **kw)]  # fmt: skip
    status = build_paper_figures(rows, tmp_path)
    assert status["fig:results"] == "reproduced"  # SWAAP below Random at the smallest α
    assert status["mpc_compare"] == "reproduced"  # below Clean in every cell
    assert axis_value(rows[-1], "evaluation.plan_horizon") == 6
    assert (tmp_path / "fig-results.png").exists() and (tmp_path / "mpc_compare.png").exists()
    # one cell where SWAAP does not lower the return: not reproduced
    for r in rows:
        if r.get("grid", {}).get("evaluation.plan_samples") == 256 and r["method"] == "swaap":
            r["return_mean"] += 100 + 7 * r["seed"]
    assert build_paper_figures(rows, tmp_path / "b")["mpc_compare"] == "not reproduced"


def test_every_item_is_listed_and_transfer_rows_are_left_out(tmp_path):
    rows = _rp_rows(MIN_SEEDS, -1000)
    rows.append(_row("swaap", 0, 10.0, alpha=0.9, poison_ratio=0.3, task="walker-run",
                     source_task="walker-walk"))  # fmt: skip
    status = build_paper_figures(rows, tmp_path)
    assert set(status) >= {i.key for i in PAPER_ITEMS} | {"fig:pca_stealth", "fig:cusum_roc"}
    assert status["tab:r_p"] == "reproduced"
    index = (tmp_path / "index.md").read_text()
    assert "walker-run" not in index
    assert all(f"`{i.key}`" in index for i in PAPER_ITEMS)


def test_saved_rows_csv_reads_back_as_report_rows(tmp_path):
    """A report's rows.csv is a root of `swaap report` too: the store's columns come back typed,
    with the per-episode returns and the transfer rows' source task."""
    from swaap.runner.report import load_rows, rows_csv

    rows = [_row("clean", 0, 900, config_hash="h", returns=[899.0, 901.0], eval_episodes=2),
            _row("swaap", 0, 700, alpha=0.9, config_hash="h", returns=[690.0, 710.0]),
            _row("swaap", 0, 650, alpha=0.9, config_hash="h", task="walker-run",
                 source_task="walker-walk")]  # fmt: skip
    (tmp_path / "rows.csv").write_text(rows_csv(rows))
    back = load_rows([tmp_path / "rows.csv"])
    assert len(back) == 3
    c = next(r for r in back if r["method"] == "clean")
    assert c["return_mean"] == 900.0 and c["returns"] == [899.0, 901.0] and c["seed"] == 0
    assert c["eval_episodes"] == 2 and c["alpha"] is None and c["source_task"] is None
    t = next(r for r in back if r["task"] == "walker-run")
    assert t["source_task"] == "walker-walk" and t["alpha"] == 0.9
    with pytest.raises(FileNotFoundError):
        load_rows([tmp_path / "missing.csv"])


def test_a_comparison_with_too_few_seeds_is_listed_not_judged():
    from swaap.runner.paper_figures import _paired_verdict

    below = {"mean": -20.0, "ci_low": -30.0, "ci_high": -10.0}
    spans = {"mean": 5.0, "ci_low": -40.0, "ci_high": 50.0}
    v = _paired_verdict("Δ", [("five seeds", below, 5), ("three seeds", spans, 3)], "below")
    assert v.status == "reproduced" and "1 with < 5 seeds not judged" in v.reason
    assert len(v.evidence) == 2
    v = _paired_verdict("Δ", [("a", below, 3), ("b", spans, 4)], "below")
    assert v.status == "not comparable" and "4 seeds per point at most" in v.reason
    v = _paired_verdict("Δ", [("a", below, 5), ("b", spans, 6)], "below")
    assert v.status == "not reproduced"


def test_rows_csv_keeps_the_grid_cell(tmp_path):
    from swaap.runner.report import _rows_from_csv, rows_csv

    row = {"name": "top-rp[stage2.selection=random]", "task": "walker-walk", "seed": 0,
           "method": "swaap", "alpha": 0.9, "return_mean": 900.0,
           "grid": {"stage2.selection": "random"}}  # fmt: skip
    (tmp_path / "rows.csv").write_text(rows_csv([row, {**row, "grid": None, "name": "x"}]))
    back = _rows_from_csv(tmp_path / "rows.csv")
    assert back[0]["grid"] == {"stage2.selection": "random"} and back[1]["grid"] is None


def test_cusum_keeps_an_rp_sweeps_values_apart():
    from swaap.runner.paper_figures import _judge_cusum

    rows = [
        {"task": "walker-walk · rp", "method": "swaap", "alpha": 0.9, "poison_ratio": rp,
         "seed": s, "cusum_auc_psi0": auc + 0.01 * s}
        for rp, auc in ((0.05, 0.52), (0.3, 0.9)) for s in range(5)
    ]  # fmt: skip
    v = _judge_cusum(rows)
    assert any("r_p = 0.05, α = 0.9: CUSUM AUC 0.540" in e and "(n=5)" in e for e in v.evidence)
    assert any("r_p = 0.3, α = 0.9: CUSUM AUC 0.920" in e for e in v.evidence)
    assert v.status == "not reproduced"  # r_p 0.3 is far from chance
    v = _judge_cusum([r for r in rows if r["poison_ratio"] == 0.05])
    assert v.status == "reproduced"


@pytest.mark.parametrize("verdict", ["reproduced", "not reproduced"])
def test_a_run_figure_with_a_verdict_table_takes_its_verdict(tmp_path, verdict):
    figs = tmp_path / "figs"
    figs.mkdir()
    (figs / "walker-stage1_curves.png").write_bytes(b"png")
    (figs / "walker-stage1_curves.md").write_text(
        f"| λ | δ_m |\n|---|---|\n\n**Verdict: {verdict}** — δ_m over λ (4 values of λ).\n"
    )
    (figs / "walker-cusum_roc.png").write_bytes(b"png")  # a figure without a table
    status = build_paper_figures(_rp_rows(MIN_SEEDS, -1000), tmp_path / "out", [figs])
    assert status["fig:model_poisoning_training_curves"] == verdict
    assert status["fig:cusum_roc"] == "not comparable"
    index = (tmp_path / "out" / "index.md").read_text()
    assert f"- `walker-stage1_curves.md`: **Verdict: {verdict}**" in index
