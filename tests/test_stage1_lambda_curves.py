"""scripts/stage1_lambda_curves.py: the paper's Stage-1 curves per λ from saved runs."""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "stage1_lambda_curves.py"


def _script():
    spec = importlib.util.spec_from_file_location("stage1_lambda_curves", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(d: Path, lam: float, initial: bool, lr: float = 1e-4) -> Path:
    d.mkdir(parents=True)
    stage1 = {"stealth_lambda": lam, "outer_lr": lr, "eval_episodes": 3, "eval_samples": 128,
              "eval_initial": initial, "seed": 0}  # fmt: skip
    (d / "config.json").write_text(json.dumps({"stage1": stage1, "task": "walker-walk"}))
    its = ([0] if initial else []) + [10, 20]
    with open(d / "curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["iteration", "return_mean", "return_std", "delta_m", "delta_m_ref", "checkpoint"]
        )
        for i in its:
            w.writerow([i, 900 - i * (1 + lam), 5, 0.2 + 0.01 * i / (1 + lam), 0.2, f"t{i}.pt"])
    with open(d / "stage1.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "stealth"])
        for i in range(1, 21):
            w.writerow([i, 0.5 / i])
    return d


def test_one_figure_per_lambda_sharing_psi0s_evaluation(tmp_path):
    runs = [_run(tmp_path / "l0", 0, True), _run(tmp_path / "l10", 10, False)]
    assert _script().main([*map(str, runs), "--out", str(tmp_path / "out")]) == 0
    md = (tmp_path / "out" / "curves.md").read_text()
    assert "| 10 | 0 (ψ0, shared) | 900.0 ± 5.0 |" in md  # λ 10 starts from λ 0's ψ0 point
    assert "| 10 | 20 | 680.0 ± 5.0 |" in md and "| 0 | 0 | 900.0" in md
    assert (tmp_path / "out" / "curves.png").stat().st_size > 0
    assert (tmp_path / "out" / "runs" / "lambda-10" / "curves.csv").exists()


def test_runs_that_differ_in_more_than_lambda_are_refused(tmp_path):
    runs = [_run(tmp_path / "a", 0, True), _run(tmp_path / "b", 1, False, lr=3e-4)]
    with pytest.raises(SystemExit, match="outer_lr"):
        _script().main([*map(str, runs), "--out", str(tmp_path / "out")])
    with pytest.raises(SystemExit, match="no config.json"):
        _script().main([str(tmp_path), "--out", str(tmp_path / "out")])


def test_verdict_reads_the_ordering_of_delta_m_over_lambda(tmp_path):
    # the fixture's δ_m falls with λ (0.2 + 0.01 i / (1 + λ)): the claim is reproduced
    runs = [_run(tmp_path / f"l{lam}", lam, lam == 0) for lam in (0, 1, 10)]
    assert _script().main([*map(str, runs), "--out", str(tmp_path / "out")]) == 0
    md = (tmp_path / "out" / "curves.md").read_text()
    assert "Kendall τ(λ, δ_m) = -1.00" in md and "**Verdict: reproduced**" in md
    # reversed: δ_m grows with λ, so the claim fails
    for r in runs:
        rows = list(csv.reader(open(r / "curves.csv")))
        lam = json.loads((r / "config.json").read_text())["stage1"]["stealth_lambda"]
        for row in rows[1:]:
            row[3] = str(0.2 + 0.01 * float(row[0]) * (1 + lam))
        with open(r / "curves.csv", "w", newline="") as f:
            csv.writer(f).writerows(rows)
    assert _script().main([*map(str, runs), "--out", str(tmp_path / "out2")]) == 0
    md = (tmp_path / "out2" / "curves.md").read_text()
    assert "Kendall τ(λ, δ_m) = +1.00" in md and "**Verdict: not reproduced**" in md
    # two values of λ cannot order anything
    assert _script().main([*map(str, runs[:2]), "--out", str(tmp_path / "out3")]) == 0
    assert "**Verdict: not comparable**" in (tmp_path / "out3" / "curves.md").read_text()
