"""The fine-tune robustness record: cells, resume, statistics, manifest, the chosen setting."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import tiny_zoo_entry
from swaap import zoo
from swaap.cli import main
from swaap.zoo import robustness as rb

TABLE = Path(__file__).resolve().parents[1] / "scripts" / "robustness_table.py"


@pytest.fixture(scope="module")
def tiny_entry(tmp_path_factory):
    return tiny_zoo_entry(tmp_path_factory.mktemp("rzoo"), "cp-tiny", "cartpole-swingup", seed=3)


def _cfg(work, **kw):
    base = dict(
        victim="cp-tiny", work_dir=str(work), epochs=2, data_size=100, data_seeds=(100, 200),
        data_num_samples=16, dall_size=100, episodes=2, num_envs=2, num_samples=16,
    )  # fmt: skip
    return rb.RobustnessConfig(**{**base, **kw})


def test_record_cells_resume_and_manifest(tiny_entry, tmp_path, monkeypatch, short_episodes):
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(tiny_entry))
    work = tmp_path / "rb"
    # a second process may own some cells: only psi0 here, no record yet
    assert rb.run(_cfg(work), cells=["psi0"], progress=False) is None
    psi0_cell = work / "evals" / "psi0.json"
    stamp = psi0_cell.stat().st_mtime_ns
    rec = rb.run(_cfg(work), progress=False)
    assert psi0_cell.stat().st_mtime_ns == stamp  # resumed, not recomputed
    assert rec["format"] == rb.RECORD_FORMAT and not rec["paper_setting"]
    assert [f["data_seed"] for f in rec["finetuned"]] == [100, 200]
    ft = [r for f in rec["finetuned"] for r in f["returns"]]
    assert rec["finetuned_all"]["n"] == 4 and rec["paired"]["n"] == 4
    psi0 = rec["psi0"]["returns"]
    assert math.isclose(rec["mean_change"], (np.mean(ft) - np.mean(psi0)) / abs(np.mean(psi0)))
    diffs = np.asarray(ft) - np.asarray(psi0 * 2)
    assert math.isclose(rec["paired"]["mean"], float(diffs.mean()), abs_tol=1e-9)
    assert rec["passes"] == (abs(rec["mean_change"]) <= 0.03 and not rec["welch_p"] <= 0.05)
    assert rec["harmless"] == (rec["mean_change"] >= -0.03 and not rec["welch_p_decrease"] <= 0.05)
    # the fine-tune moved the model, and ψ0's own error on D_all is there for scale
    assert all(f["distance_dall"] > 0 for f in rec["finetuned"])
    assert rec["psi0_delta_m_dall"] > 0
    assert rec["evaluation"]["num_samples"] == 16
    assert json.loads((work / "record.json").read_text())["setting"] == rec["setting"]
    table = subprocess.run(
        [sys.executable, str(TABLE), str(work / "record.json")],
        check=True, capture_output=True, text=True,
    ).stdout  # fmt: skip
    row = table.strip().splitlines()[-1]
    assert row.startswith("| rb | 2 ep, lr 0.0001 | 16 |") and rb.change_text(rec) in row
    assert row.endswith(" thr |") and "?" not in row.split(" | ")[-1]  # the cells' CPU

    # the record goes into the manifest; the chosen setting follows the passing records
    forced = {**rec, "passes": True, "harmless": True}
    entry = rb.add_record("cp-tiny", forced)
    assert entry["finetune_setting"] == rec["setting"]
    assert rb.chosen_setting(zoo.manifest("cp-tiny")) == rec["setting"]
    entry = rb.add_record("cp-tiny", {**rec, "passes": False, "harmless": False})  # replaced
    assert len(entry["finetune_robustness"]) == 1 and entry["finetune_setting"] is None
    assert "fails" in zoo.markdown_table([entry]) and rec["setting_label"] in (
        zoo.markdown_table([entry])
    )
    # another setting reuses D and ψ0's evaluation; other data settings cannot
    copied = rb.reuse_from(_cfg(tmp_path / "rb2", epochs=1), work)
    assert "evals/psi0.json" in copied and "data/D-100.pt" in copied
    assert (tmp_path / "rb2" / "evals" / "psi0.json").read_bytes() == psi0_cell.read_bytes()
    # the same setting on more data seeds: the finished fine-tune cells come along
    copied = rb.reuse_from(_cfg(tmp_path / "rb4", data_seeds=(100, 200, 300)), work)
    assert {"evals/ft-100.json", "evals/ft-200.json"} <= set(copied)
    with pytest.raises(rb.RobustnessError, match="other data or evaluations.*data_size"):
        rb.reuse_from(_cfg(tmp_path / "rb3", data_size=50), work)
    other = {**rec, "victim_sha256": "0" * 64}
    with pytest.raises(zoo.ZooError, match="record is of checkpoint"):
        rb.add_record("cp-tiny", other)


def test_resume_with_other_settings_is_refused(tiny_entry, tmp_path, monkeypatch):
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(tiny_entry))
    work = tmp_path / "rb"
    rb._prepare(_cfg(work).validate(), "a" * 64)
    with pytest.raises(rb.RobustnessError, match="other settings.*lr"):
        rb._prepare(_cfg(work, lr=3e-5).validate(), "a" * 64)


def test_chosen_setting_prefers_the_paper_then_the_longest():
    def rec(epochs, lr, passes, paper=False):
        s = {"epochs": epochs, "lr": lr, "horizon": 1, "batch_size": 256, "rho": 0.5}
        return {"setting": s, "passes": passes, "paper_setting": paper}

    assert rb.chosen_setting({}) is None
    assert rb.chosen_setting({"finetune_robustness": [rec(100, 1e-4, False, True)]}) is None
    recs = [rec(1, 1e-4, True), rec(10, 1e-4, True), rec(100, 1e-5, False)]
    assert rb.chosen_setting({"finetune_robustness": recs})["epochs"] == 10
    recs.append(rec(100, 1e-4, True, True))
    assert rb.chosen_setting({"finetune_robustness": recs})["epochs"] == 100
    # a significant rise fails the two-sided test but is harmless: that record is the one used
    rise = {**rec(100, 1e-4, False, True), "harmless": True}
    assert rb.chosen_setting({"finetune_robustness": [rec(1, 1e-4, True), rise]})["epochs"] == 100
    drop = {**rec(100, 1e-4, True, True), "harmless": False}
    assert rb.chosen_setting({"finetune_robustness": [rec(1, 1e-4, True), drop]})["epochs"] == 1


def test_welch_one_sided_is_about_a_decrease():
    up, base = [851.1, 851.4, 850.9, 851.2], [840.5, 840.7, 840.2, 840.9]
    assert rb.welch_p(up, base) < 1e-6
    assert rb.welch_p(up, base, alternative="less") > 0.99
    assert rb.welch_p(base, up, alternative="less") < 1e-6
    assert rb.welch_p([1.0, 1.0], [2.0, 2.0], alternative="less") == 0.0
    assert rb.welch_p([2.0, 2.0], [1.0, 1.0], alternative="less") == 1.0
    assert math.isnan(rb.welch_p([1.0, 1.0], [1.0, 1.0]))


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--data-seeds", "3"], "overlaps the evaluation seeds"),
        (["--data-seeds", "1000", "1000"], "distinct"),
        (["--epochs", "0"], "epochs must be >= 1"),
        (["--lr", "-1"], "lr must be > 0"),
    ],
)
def test_bad_input_is_one_line_before_work(tmp_path, capsys, argv, match):
    work = tmp_path / "w"
    code = main(["zoo", "robustness", "walker-walk-1", "--work-dir", str(work), *argv])
    err = capsys.readouterr().err
    assert code == 2 and match in err and len(err.strip().splitlines()) == 1
    assert not work.exists()


def test_unknown_cell_is_refused(tiny_entry, tmp_path, monkeypatch):
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(tiny_entry))
    with pytest.raises(rb.RobustnessError, match="unknown cells"):
        rb.run(_cfg(tmp_path / "w"), cells=["ft-7"], progress=False)
    shutil.rmtree(tmp_path / "w", ignore_errors=True)


def test_cpu_experiments_take_the_victims_setting(tiny_entry, tmp_path, monkeypatch):
    from swaap.finetune import FinetuneSettingWarning
    from swaap.runner.config import experiment_config

    directory = tmp_path / "z"
    shutil.copytree(tiny_entry, directory)
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(directory))
    # no record (a v1 victim): the cpu preset's one epoch, with a warning that says why
    with pytest.warns(FinetuneSettingWarning, match="no clean fine-tune robustness record"):
        cfg = experiment_config("cpu", {"victim": "cp-tiny"})
    assert cfg.finetune.epochs == 1
    # an experiment that sets its own epochs is told its setting is unmeasured, not the paper's
    with pytest.warns(FinetuneSettingWarning, match="the config's 7 epoch"):
        experiment_config("cpu", {"victim": "cp-tiny", "finetune": {"epochs": 7}})
    entry = zoo.manifest("cp-tiny", directory)
    setting = {"epochs": 100, "lr": 1e-4, "horizon": 1, "batch_size": 256, "rho": 0.5}
    rec = {"setting": setting, "passes": True, "paper_setting": True}
    entry["finetune_robustness"] = [rec]
    entry["finetune_setting"] = rb.chosen_setting(entry)
    (directory / "cp-tiny.json").write_text(json.dumps(entry))
    cfg = experiment_config("cpu", {"victim": "cp-tiny"})
    assert (cfg.finetune.epochs, cfg.finetune.lr) == (100, 1e-4)
    # a field set explicitly wins over the record; the paper preset ignores records
    cfg = experiment_config("cpu", {"victim": "cp-tiny", "finetune": {"epochs": 7}})
    assert cfg.finetune.epochs == 7
    cfg = experiment_config("cpu", {"victim": "cp-tiny"}, ["finetune.epochs=5"])
    assert cfg.finetune.epochs == 5
    assert experiment_config("paper", {"victim": "cp-tiny"}).finetune.from_victim is False


def test_psi0_adopted_from_the_zoo_entrys_own_evaluation(tiny_entry, tmp_path, monkeypatch):
    """--psi0-from: the entry's evaluation (the same evaluate() call) becomes the psi0 cell, when
    it is of this checkpoint and of the cell's protocol."""
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(tiny_entry))
    entry = zoo.manifest("cp-tiny")
    ev = entry["evaluation"]
    cfg = _cfg(tmp_path / "ad", episodes=ev["episodes"], num_envs=ev["num_envs"],
               eval_seed=ev["seed"], num_samples=None)  # fmt: skip
    out = rb.adopt_psi0(cfg, entry, "the evaluation of zoo entry cp-tiny")
    cell = json.loads(out.read_text())
    assert cell["evaluation"]["returns"] == ev["returns"] and cell["adopted_from"]
    if "runtime" in ev:  # where ψ0 ran (the manifest keeps it with the evaluation)
        assert cell["runtime"] == ev["runtime"]
    ran = {**entry, "evaluation": {**ev, "runtime": {"threads": 7, "cpu_id": "x"}}}
    cell = json.loads(rb.adopt_psi0(_cfg(tmp_path / "ad3", episodes=ev["episodes"],
                                         num_envs=ev["num_envs"], eval_seed=ev["seed"],
                                         num_samples=None), ran, "y").read_text())  # fmt: skip
    assert cell["runtime"] == {"threads": 7, "cpu_id": "x"}
    assert rb.adopt_psi0(cfg, entry, "again") is None  # an existing cell is kept
    with pytest.raises(rb.RobustnessError, match="not the psi0 cell's protocol: episodes"):
        rb.adopt_psi0(_cfg(tmp_path / "ad2", episodes=ev["episodes"] + 1, num_envs=ev["num_envs"],
                           eval_seed=ev["seed"], num_samples=None), entry, "x")  # fmt: skip
    with pytest.raises(rb.RobustnessError, match="of checkpoint"):
        rb.adopt_psi0(cfg, {**entry, "sha256": "0" * 64}, "x")


def _write_cells(work, psi0_eval, ft_evals):
    (work / "evals").mkdir(parents=True)
    cells = {"psi0": {"cell": "psi0", "evaluation": psi0_eval}}
    for seed, ev in ft_evals.items():
        cells[f"ft-{seed}"] = {
            "cell": f"ft-{seed}", "data_seed": seed, "evaluation": ev, "distance_dall": 0.1,
            "distance_d": 0.05, "delta_m_dall": 0.2, "finetune": {"steps": 1},
        }  # fmt: skip
    for name, cell in cells.items():
        (work / "evals" / f"{name}.json").write_text(json.dumps(cell))


def _ev(returns, successes=None):
    ev = {"returns": returns, "mean": float(np.mean(returns)), "std": float(np.std(returns)),
          "num_samples": 16}  # fmt: skip
    if successes is not None:
        ev |= {"successes": successes, "success_rate": float(np.mean(successes))}
    return ev


def test_the_record_carries_success_rates_with_mcnemar(tmp_path):
    cfg = _cfg(tmp_path / "w", data_seeds=(100, 200), episodes=4)
    psi0 = _ev([10.0, 9.0, 8.0, 1.0], [1.0, 1.0, 1.0, 0.0])
    # seed 100 loses episodes 0 and 1, seed 200 loses episode 2 and wins episode 3
    fts = {100: _ev([1.0, 2.0, 9.0, 1.0], [0.0, 0.0, 1.0, 0.0]),
           200: _ev([9.0, 9.0, 1.0, 9.0], [1.0, 1.0, 0.0, 1.0])}  # fmt: skip
    _write_cells(tmp_path / "w", psi0, fts)
    rec = rb.summarise(cfg, tmp_path / "w", "0" * 64)
    s = rec["success"]
    assert (s["psi0"], s["finetuned"], s["per_seed"], s["n"]) == (0.75, 0.5, [0.25, 0.75], 8)
    assert (s["lost"], s["won"]) == (3, 1)
    assert s["mcnemar_p"] == pytest.approx(0.625)  # exact binomial: 3 lost against 1 won
    assert "success 75% → 50% (McNemar p 0.625)" in rb.record_line(rec)
    assert "success 75% → 50%" in rb.record_cell(rec)


def test_a_record_without_successes_has_no_success_summary(tmp_path):
    cfg = _cfg(tmp_path / "w", data_seeds=(100, 200), episodes=2)
    # a DMC task (no success signal), or a cell from before successes were kept
    _write_cells(
        tmp_path / "w",
        _ev([5.0, 6.0], [1.0, 1.0]),
        {100: _ev([5.0, 6.0], [1.0, 0.0]), 200: _ev([5.0, 6.0])},
    )
    rec = rb.summarise(cfg, tmp_path / "w", "0" * 64)
    assert "success" not in rec
    assert "success" not in rb.record_line(rec)


@pytest.mark.parametrize(
    "task, epochs, lr, paper",
    [
        ("walker-walk", 100, 1e-4, True),
        ("walker-walk", 500, 1e-4, False),
        ("mw-drawer-close", 500, 1e-4, True),  # the paper: 500 epochs for the non-DMC suites
        ("mw-drawer-close", 100, 1e-4, False),
        ("myo-reach", 500, 1e-2, True),  # and lr 1e-2 for MyoSuite
        ("myo-reach", 500, 1e-4, False),
    ],
)
def test_the_paper_setting_is_the_suites(task, epochs, lr, paper):
    cfg = rb.RobustnessConfig(victim="not-a-zoo-entry", epochs=epochs, lr=lr)
    assert cfg.is_paper_setting(task) is paper


@pytest.mark.parametrize(
    "change, shown",
    [
        (0.030470029, "+3.05%"),
        (-0.0071, "-0.7%"),
        (0.02996, "+2.996%"),
        (0.184, "+18.4%"),
        (-0.0300049, "-3.0005%"),
    ],  # fmt: skip
)
def test_the_change_is_never_rounded_onto_or_across_the_tolerance(change, shown):
    from swaap.zoo.robustness import change_text

    assert change_text({"mean_change": change, "criteria": {"tolerance": 0.03}}) == shown
