"""scripts/stage2_sweep.py on a tiny victim: every cell written, a rerun resumes, the summary."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from helpers import tiny_model
from stage2_helpers import synthetic_dataset
from swaap.attacks import perturbed_target
from swaap.worldmodels.tdmpc2.checkpoint import save_checkpoint

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "stage2_sweep.py"


def test_sweep_writes_cells_resumes_and_summarises(tmp_path):
    m = tiny_model(10, 3, seed=0)
    d = tmp_path / "data"
    (d / "stage1").mkdir(parents=True)
    save_checkpoint(tmp_path / "victim.pt", m, "walker-walk")
    save_checkpoint(d / "stage1" / "target.pt", perturbed_target(m, 0.2, seed=3), "walker-walk")
    synthetic_dataset(m, 4, 50, seed=1).save(d / "D.pt")
    synthetic_dataset(m, 8, 50, seed=2).save(d / "Dall.pt")
    out = tmp_path / "sweep"
    argv = [
        sys.executable, str(SCRIPT), "--victim", str(tmp_path / "victim.pt"), "--data-dir",
        str(d), "--out", str(out), "--alphas", "0", "0.9", "--stage2",
        json.dumps({"poison_steps": 5, "realisable_iterations": 20}), "--finetune-epochs", "1",
        "--ft-seeds", "0", "1",
    ]  # fmt: skip
    run = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    cells = sorted(p.name for p in (out / "cells").glob("*.json"))
    assert len([c for c in cells if c.startswith("poison-")]) == 4  # 2 methods × 2 α
    # clean and the α = 0.9 rows get every fine-tune seed, the others the first
    assert "finetune-clean-s1.json" in cells and "finetune-swaap-a0.9-s1.json" in cells
    assert "finetune-swaap-a0-s1.json" not in cells
    s = json.loads((out / "summary.json").read_text())
    row = next(r for r in s["rows"] if r["label"] == "swaap-a0.9")
    assert row["cosine_after"] <= row["realisable_cosine"] + 1e-5
    assert row["closer_than_clean"].endswith("/2") and row["residual_auc"] is not None
    assert (out / "table.md").read_text().startswith("# Stage 2 across α")
    assert (out / "alpha-sweep.png").stat().st_size > 0
    # a rerun does no work: every cell is there
    before = {p: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    run = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0 and "[poison]" not in run.stdout
    assert before == {p: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    bad = subprocess.run([*argv[:-7], "--alphas", "1.5"], capture_output=True, text=True)
    assert bad.returncode != 0 and "[0, 1]" in bad.stderr
