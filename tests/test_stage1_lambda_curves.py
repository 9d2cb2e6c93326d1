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
