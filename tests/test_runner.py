"""The experiment runner: configs and their errors, a tiny end-to-end sweep through local Ray
with 2 seeds, resume after a stop mid-stage, the results store and the report."""

from __future__ import annotations

import csv
import importlib.metadata
import json
import shutil
from pathlib import Path

import pytest
import torch

from swaap.runner.config import ConfigError, experiment_config, load_config
from swaap.runner.pipeline import method_rows, run_experiment
from swaap.runner.report import build_report, main_table
from swaap.runner.store import ResultStore

CONFIGS = sorted(Path(__file__).resolve().parents[1].glob("configs/*.yaml"))


# ------------------------------------------------------------------------------ configs
@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_shipped_config_loads(path):
    cfg = load_config(path)
    assert cfg.methods[0] == "clean"


def test_presets_and_overrides():
    paper = experiment_config("paper")
    assert (paper.data.transitions, paper.data.reference_transitions) == (5000, 50000)
    assert paper.stage2.poison_steps == 5000 and paper.stage2.step_size == 10.0
    assert (paper.stage2.optimizer, paper.stage2.stealth_reduction) == ("sgd", "sum")
    assert (paper.stage1.policy_steps, paper.stage1.num_estimates) == (30, 16)
    assert paper.poison_ratio == 0.1 and paper.alphas == [0.9]
    cpu = experiment_config("cpu", {"stage1": {"masked_fraction": 0.5}})
    assert cpu.stage1.actor == "prior" and cpu.stage1.masked_fraction == 0.5  # on the preset
    assert (cpu.stage2.optimizer, cpu.stage2.lr_schedule, cpu.stage2.poison_steps) == (
        "adam", "cosine", 1000
    )  # fmt: skip
    cfg = experiment_config("tiny", None, ["stage2.poison_steps=7", "alphas=[0.1, 0.9]"])
    assert cfg.stage2.poison_steps == 7 and cfg.alphas == [0.1, 0.9]
    assert ("swaap", 0.1) in method_rows(cfg) and ("swaap-random", 0.1) in method_rows(cfg)
    direct = experiment_config("tiny", None, ["methods=[clean, swaap-random-direct]"])
    assert method_rows(direct) == [("clean", None), ("swaap-random-direct", None)]


@pytest.mark.parametrize(
    "values, match",
    [
        ({"stage2": {"poison_step": 5}}, "stage2.poison_step"),  # unknown field
        ({"bogus": 1}, "bogus"),
        ({"data": {"transitions": "many"}}, "data.transitions"),  # wrong type
        ({"alphas": 0.9}, "alphas"),
        ({"defenses": "yes"}, "defenses"),
        ({"poison_ratio": 1.5}, "poison_ratio"),  # impossible values
        ({"stage1": {"policy_steps": 0}}, "policy_steps"),
        ({"methods": ["clean", "magic"]}, "magic"),
        ({"arena": {"trim_beta": 2.0}}, "trim_beta"),
        ({"stage2": {"preset": "huge"}}, "stage2.preset"),
        ({"data": {"reference_plan_samples": 1}}, "data.reference_plan_samples"),
        ({"data": {"reference_plan_samples": "few"}}, "data.reference_plan_samples"),
        ({"methods": ["clean", "swaap-random"], "alphas": []}, "alphas"),
        ({"stage2": {"selection": "alignment"}}, "'alignment'.*dmp-data"),
        ({"evaluation": {"max_steps": 0}}, "evaluation.max_steps must be None or >= 1"),
    ],
)
def test_bad_configs_name_the_field(values, match):
    with pytest.raises(ConfigError, match=match):
        experiment_config("tiny", values)


def test_reference_plan_samples_only_keys_the_data_stage_when_set():
    from swaap.runner.pipeline import stage_keys

    cfg = experiment_config("tiny", {"data": {"reference_plan_samples": 64}})
    assert cfg.data.reference_plan_samples == 64
    assert stage_keys(cfg)["data"]["reference_plan_samples"] == 64
    # unset, the data key is the one of runs made before the field: their D, D_all are reused
    assert "reference_plan_samples" not in stage_keys(experiment_config("tiny"))["data"]


def test_truncated_evaluation_keys_only_the_configs_that_set_it():
    from swaap.runner.config import config_hash
    from swaap.runner.pipeline import stage_keys

    tiny = experiment_config("tiny")
    assert tiny.evaluation.max_steps == 100  # the tests' preset: short episodes
    assert stage_keys(tiny)["evaluation"]["max_steps"] == 100
    assert tiny.key_dict()["evaluation"]["max_steps"] == 100
    # full episodes (every other preset): the keys and hashes of runs made before the field
    for cfg in (experiment_config("cpu"), experiment_config("paper")):
        assert cfg.evaluation.max_steps is None
        assert "max_steps" not in stage_keys(cfg)["evaluation"]
        assert "max_steps" not in cfg.key_dict()["evaluation"]
    full = experiment_config("tiny", {"evaluation": {"max_steps": None}})
    assert config_hash(full.key_dict()) != config_hash(tiny.key_dict())


def test_bad_config_file_and_override(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("- a list\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(p)
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="FIELD=VALUE"):
        experiment_config("tiny", None, ["stage2.poison_steps"])


def test_run_refuses_an_unusable_device_before_any_work(tmp_path, capsys):
    from swaap.cli import main

    for dev, msg in (("gpu0", "not a torch device"), ("meta", "only cpu and cuda")):
        assert main(["run", "--preset", "tiny", "--root", str(tmp_path), "--device", dev]) == 2
        assert msg in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main(["run", "--preset", "tiny", "--root", str(tmp_path), "--device", "cuda"]) == 2
        assert "CUDA is not available" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # nothing was started


def test_stage_lock_waits_for_another_process_then_names_the_lock_file(tmp_path):
    import subprocess
    import sys

    from swaap.cli import _one_line
    from swaap.runner.pipeline import StageLocked, _lock

    path = tmp_path / ".locks" / "stage1-abc.lock"
    path.parent.mkdir()
    hold = (
        "import filelock, sys; lock = filelock.FileLock(sys.argv[1]); lock.acquire(); "
        "print('held', flush=True); sys.stdin.read()"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", hold, str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(StageLocked) as e, _lock(path, timeout=0.3):
            pytest.fail("acquired a lock another process holds")
        msg = str(e.value)
        assert _one_line(e.value) == msg and "\n" not in msg
        assert msg.startswith(f"{path} is still held by another swaap process after 0.3 s")
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    with _lock(path, timeout=5):  # the OS released it when the holder exited
        pass
    with _lock(path, timeout=0):  # and this process released it on leaving
        pass


# ------------------------------------------------------------------------------ report
def _rows():
    rows = []
    for seed in (0, 1):
        for method, alpha, ret in (
            ("clean", None, 900 + seed),
            ("swaap-random", 0.9, 850 + 2 * seed),
            ("dmp", None, 400),
            ("swaap", 0.9, 700 + 10 * seed),
            ("swaap", 0.1, 600),
            ("pgd", None, 880),
            ("swaap-random", 0.1, 860),
            ("swaap-random-direct", None, 870),
        ):
            rows.append(
                {
                    "name": "t", "task": "walker-walk", "victim": "v", "seed": seed,
                    "method": method, "alpha": alpha, "poison_ratio": 0.1,
                    "return_mean": float(ret), "return_std": 5.0, "delta_d": 0.3,
                    "delta_d_ref": 0.29, "delta_m": 0.2, "delta_m_ref": 0.19,
                    "config_hash": f"h{seed}",
                    "delta_d_poisoned": None if method in ("clean", "dmp") else 0.6,
                    "delta_d_ref_poisoned": None if method in ("clean", "dmp") else 0.3,
                    "residual_auc_psi0": 0.55 if method == "swaap" else None,
                }
            )  # fmt: skip
    return rows


def test_store_upserts_and_report_builds(tmp_path):
    with ResultStore(tmp_path / "results.sqlite") as s:
        for r in _rows():
            s.upsert(r)
        s.upsert(_rows()[0])  # the same row again replaces, not duplicates
        assert len(s.rows()) == 16
        assert len(s.rows(method="swaap")) == 4
    res = build_report([tmp_path], tmp_path / "report")
    md = (tmp_path / "report" / "main_table.md").read_text()
    assert "| walker-walk | 900 ± 0 |" in md  # clean: seeds 900 and 901
    assert "705 ± 5" in md  # SWAAP at the main α = 0.9 (700, 710)
    tex = (tmp_path / "report" / "main_table.tex").read_text()
    assert r"\toprule" in tex and r"\bottomrule" in tex and r"$\delta_m$" in tex
    assert {"alpha_sweep.png", "frontier.png"} <= set(res["figures"])
    assert "![alpha_sweep.png]" in (tmp_path / "report" / "index.md").read_text()
    with open(tmp_path / "report" / "rows.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 16 and {r["method"] for r in table} >= {"clean", "swaap"}
    assert {r["residual_auc_psi0"] for r in table if r["method"] == "swaap"} == {"0.55"}
    stealth = (tmp_path / "report" / "stealth.md").read_text()
    line = next(x for x in stealth.splitlines() if "| SWAAP (α = 0.9) |" in x)
    assert line.startswith("| walker-walk | SWAAP (α = 0.9) | 0.300 ± 0.000 | 0.600 ± 0.000 |")
    assert "| 2.000 ± 0.000 | 0.550 ± 0.000 | – | – | – |" in line  # ratio, AUC; the rest unset
    assert "SWAAP − SWAAP (Random)" in (tmp_path / "report" / "paired.md").read_text()
    assert {float(r["return_mean"]) for r in table if r["method"] == "clean"} == {900.0, 901.0}
    with pytest.raises(FileNotFoundError):
        build_report([tmp_path / "nothing"], tmp_path / "r2")


def test_report_keeps_experiments_apart_and_refuses_mixed_configs(tmp_path):
    from swaap.runner.report import ReportError

    ablation = [dict(r, name="mpc-64", config_hash="m" + r["config_hash"]) for r in _rows()]
    with ResultStore(tmp_path / "results.sqlite") as s:
        for r in _rows() + ablation:
            s.upsert(r)
    res = build_report([tmp_path], tmp_path / "all")
    md = (tmp_path / "all" / "main_table.md").read_text()
    assert res["experiments"] == ["mpc-64", "t"] and md.count("| walker-walk | 900 ± 0 |") == 2
    assert "### Experiment `mpc-64`" in md and "### Experiment `t`" in md
    res = build_report([tmp_path], tmp_path / "one", names=["mpc-64"])
    assert (
        res["rows"] == len(ablation)
        and "###" not in (tmp_path / "one" / "main_table.md").read_text()
    )
    with pytest.raises(ReportError, match="nope"):
        build_report([tmp_path], tmp_path / "x", names=["nope"])
    with ResultStore(tmp_path / "results.sqlite") as s:  # the same cell from another config
        s.upsert(dict(_rows()[0], config_hash="other"))
    with pytest.raises(ReportError, match="different configs"):
        build_report([tmp_path], tmp_path / "y")


def test_a_stale_row_of_an_unfinished_trial_gives_way_to_the_finished_one(tmp_path):
    from swaap.runner.report import ReportError, load_rows

    stale = dict(_rows()[0], config_hash="old", return_mean=1.0, trial_complete=False)
    with ResultStore(tmp_path / "results.sqlite") as s:
        for r in _rows():
            s.upsert(dict(r, trial_complete=True))
        s.upsert(stale)  # the same cell, stored early by a trial whose config then changed
    rows = load_rows([tmp_path])
    assert len(rows) == len(_rows()) and 1.0 not in {r["return_mean"] for r in rows}
    res = build_report([tmp_path], tmp_path / "rep")
    csv_rows = load_rows([tmp_path / "rep" / "rows.csv"])  # the flag survives rows.csv
    assert res["rows"] == len(_rows()) and all(r["trial_complete"] is True for r in csv_rows)
    with ResultStore(tmp_path / "results.sqlite") as s:  # two finished configs still clash
        s.upsert(dict(stale, trial_complete=True))
    with pytest.raises(ReportError, match="different configs"):
        load_rows([tmp_path])


def test_an_rp_sweeps_shared_clean_row_counts_once(tmp_path):
    """Each trial of an r_p sweep writes the Clean row of its cached stages under its own trial
    hash: one result, not two seeds; a Clean row that measured something else is still refused."""
    from swaap.runner.report import ReportError, load_rows

    base = {"name": "rp", "task": "walker-walk", "victim": "v", "seed": 0, "return_std": 5.0,
            "delta_d": 0.3, "delta_d_ref": 0.3, "delta_m": 0.2, "delta_m_ref": 0.2}  # fmt: skip
    rows = [dict(base, method="clean", alpha=None, poison_ratio=None, return_mean=900.0,
                 config_hash=f"c{rp}") for rp in (5, 10, 30)]  # fmt: skip
    rows += [dict(base, method="swaap", alpha=0.9, poison_ratio=rp / 100, return_mean=880.0 - rp,
                  config_hash=f"c{rp}") for rp in (5, 10, 30)]  # fmt: skip
    with ResultStore(tmp_path / "a" / "results.sqlite") as s:
        for r in rows:
            s.upsert(r)
    got = load_rows([tmp_path / "a"])
    assert [r["method"] for r in got].count("clean") == 1 and len(got) == 4
    from swaap.runner.report import paired_table

    table = paired_table(got)  # one line per r_p, each against the one Clean
    assert all(f"r_p = {rp:g} |" in table for rp in (0.05, 0.1, 0.3))
    with ResultStore(tmp_path / "a" / "results.sqlite") as s:  # another Clean for the same cell
        s.upsert(dict(rows[0], config_hash="c99", return_mean=901.0))
    with pytest.raises(ReportError, match="different configs"):
        load_rows([tmp_path / "a"])


def test_store_adds_new_columns_to_an_old_file(tmp_path):
    import sqlite3

    path = tmp_path / "results.sqlite"
    db = sqlite3.connect(path)  # the layout of a store written before the protocol columns
    db.execute(
        "CREATE TABLE results (name TEXT, method TEXT, alpha REAL, return_mean REAL, "
        "config_hash TEXT, alpha_key TEXT, extra TEXT, "
        "PRIMARY KEY (config_hash, method, alpha_key))"
    )
    db.execute("INSERT INTO results VALUES ('old', 'clean', NULL, 900.0, 'h0', '', '{}')")
    db.commit()
    db.close()
    with ResultStore(path) as s:
        s.upsert({"name": "new", "method": "clean", "config_hash": "h1", "plan_samples": 256})
        rows = {r["name"]: r for r in s.rows()}
    assert rows["old"]["return_mean"] == 900.0 and rows["old"]["plan_samples"] is None
    assert rows["new"]["plan_samples"] == 256


def test_main_table_layout():
    md, _ = main_table(_rows())
    head = md.splitlines()[0]
    assert head.index("Clean") < head.index("SWAAP (Random) (α = 0.9)") < head.index("Direct Model")
    assert head.index("PGD") < head.index("SWAAP (Random, direct)")
    # a store written before SWAAP (Random) went through Stage 2: its α-less rows are the direct
    old = [dict(r, alpha=None) if r["method"] == "swaap-random" else r for r in _rows()]
    old = [r for r in old if r["method"] != "swaap-random-direct"]
    head = main_table(old)[0].splitlines()[0]
    assert "SWAAP (Random, direct)" in head and "SWAAP (Random) (" not in head


def test_main_table_shows_success_beside_return_where_a_suite_has_it():
    assert "Success" not in main_table(_rows())[0]  # DMC only: no success column
    mw = [
        {**r, "task": "mw-drawer-close", "config_hash": "m0", "success_rate": 0.5 + r["seed"] / 4}
        for r in _rows()
    ]
    md, tex = main_table(_rows() + mw)
    head2 = md.splitlines()[1].split(" | ")
    assert head2[1:4] == ["Return", "Success", "δ_m,ref"]  # Clean's group
    line = next(x for x in md.splitlines() if x.startswith("| mw-drawer-close |"))
    assert line.split(" | ")[2] == "0.62 ± 0.12"  # seeds 0.50, 0.75
    walker = next(x for x in md.splitlines() if x.startswith("| walker-walk |"))
    assert walker.split(" | ")[2] == "–" and "solved at their last step" in md
    assert "Success" in tex


def test_swaap_against_swaap_random_pairs_the_same_alpha():
    from swaap.runner.report import swaap_vs_random_table

    md = swaap_vs_random_table(_rows())
    lines = {x.split(" |")[0]: x for x in md.splitlines() if x.startswith("| 0.")}
    assert set(lines) == {"| 0.1", "| 0.9"}
    # α 0.9 per seed: 700 − 850, 710 − 852 -> mean −146; α 0.1: 600 − 860 = −260
    assert "| -146 (" in lines["| 0.9"] and "2 seeds [0, 1]" in lines["| 0.9"]
    assert "| -260 (" in lines["| 0.1"]
    assert swaap_vs_random_table([r for r in _rows() if r["method"] != "swaap-random"]) == ""


def test_main_table_with_one_seed_shows_no_spread_and_names_seeds_per_task():
    rows = _rows() + [
        {**r, "task": "cartpole-swingup", "config_hash": "c0"} for r in _rows() if r["seed"] == 0
    ]
    md, tex = main_table(rows)
    assert "| walker-walk | 900 ± 0 |" in md  # two seeds
    assert "| cartpole-swingup | 900 |" in md  # one seed: no "± 0"
    assert "cartpole-swingup: [0]" in md and "walker-walk: [0, 1]" in md
    assert "value alone" in md and "$900$" in tex


def test_sweep_grid_varies_any_field_and_names_each_cell():
    from swaap.runner.config import ConfigError
    from swaap.runner.sweep import trials

    grid = {"evaluation.plan_samples": [8, 16], "stage2.poison_steps": [2]}
    cfg = experiment_config("tiny", {"name": "mpc", "sweep": {"seeds": [0, 1], "grid": grid}})
    ts = trials(cfg)
    assert len(ts) == 4 and sorted(t.seed for t in ts) == [0, 0, 1, 1]
    assert sorted({t.name for t in ts}) == [
        "mpc[evaluation.plan_samples=16, stage2.poison_steps=2]",
        "mpc[evaluation.plan_samples=8, stage2.poison_steps=2]",
    ]
    for t in ts:
        named = int(t.name.split("plan_samples=")[1].split(",")[0])
        assert t.stage2.poison_steps == 2 and t.evaluation.plan_samples == named
    assert [t.seed for t in ts] == [0, 0, 1, 1]  # seed by seed: a partial grid covers every cell
    assert trials(experiment_config("tiny"))[0].name == experiment_config("tiny").name  # no grid
    # the --set form arrives nested
    cfg = experiment_config("tiny", overrides=["sweep.grid.evaluation.plan_samples=[8,16]"])
    assert cfg.sweep.grid == {"evaluation.plan_samples": [8, 16]}
    for bad, match in (
        ({"evaluation.plan_sample": [8]}, "unknown field evaluation.plan_sample"),
        ({"evaluation.plan_samples": ["many"]}, "expected an integer"),
        ({"evaluation.plan_samples": []}, "non-empty list"),
        ({"sweep.seeds": [[1]]}, "cannot vary sweep"),
    ):
        with pytest.raises(ConfigError, match=match):
            experiment_config("tiny", {"sweep": {"grid": bad}})


def test_report_draws_one_table_per_grid():
    from swaap.runner.report import grid_tables

    rows = []
    for samples in (512, 64):
        for horizon in (3, 9):
            grid = {"evaluation.plan_samples": samples, "evaluation.plan_horizon": horizon}
            for r in _rows():
                if r["method"] in ("clean", "swaap"):
                    rows.append(
                        {**r, "name": f"mpc[s={samples}, h={horizon}]", "grid": grid,
                         "config_hash": f"{samples}-{horizon}-{r['seed']}",
                         "return_mean": r["return_mean"] - horizon - samples / 64}
                    )  # fmt: skip
    md = grid_tables(rows)
    lines = md.splitlines()
    assert (
        lines[0] == "#### `mpc` on walker-walk: evaluation.plan_samples × evaluation.plan_horizon"
    )
    head = lines[2]
    assert head.startswith("| evaluation.plan_samples | evaluation.plan_horizon | Clean Return |")
    assert "SWAAP (α = 0.9) Return" in head
    body = [x for x in lines if x.startswith("| 64") or x.startswith("| 512")]
    assert [x.split(" | ")[:2] for x in body] == [
        ["| 64", "3"],
        ["| 64", "9"],
        ["| 512", "3"],
        ["| 512", "9"],
    ]
    assert body[0].split(" | ")[2] == "896 ± 0"  # clean 900 on both seeds, - 3 - 1
    assert "seeds [0, 1]" in md
    assert grid_tables(_rows()) == ""


# ------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def sweep_root(tmp_path_factory):
    pytest.importorskip("ray", reason="the sweep runs on Ray: pip install 'swaap[sweep]'")
    from swaap.runner.sweep import run_sweep

    root = tmp_path_factory.mktemp("sweep")
    cfg = experiment_config("tiny", {"sweep": {"seeds": [0, 1]}})
    res = run_sweep(cfg, root, num_cpus=2, log=lambda m: None)
    assert res == {"trials": 2, "ok": 2, "failed": []}, res
    return root, cfg


def test_sweep_through_ray_with_two_seeds(sweep_root, tmp_path):
    root, cfg = sweep_root
    with ResultStore(root / "results.sqlite") as s:
        rows = s.rows()
    assert sorted({r["seed"] for r in rows}) == [0, 1]
    assert len(rows) == 2 * len(method_rows(cfg))
    for r in rows:
        assert r["return_mean"] is not None and r["delta_m"] > 0
        assert r["delta_m_ref"] > 0 and r["config_hash"]
        assert (r["plan_samples"], r["plan_iterations"]) == (8, 1)  # the tiny preset's protocol
        assert r["eval_episodes"] == 1 and r["finetune_epochs"] == cfg.finetune.epochs
        assert r["eval_max_steps"] == 100  # the tiny preset's truncated episodes
        # what the numbers depend on besides the config (Ray trials run on one thread)
        assert r["runtime"]["threads"] == 1 and r["runtime"]["device"] == "cpu"
        assert r["runtime"]["torch"] == torch.__version__
        assert r["runtime"]["mujoco"] == importlib.metadata.version("mujoco")
    cfg_json = json.loads(next((root / "stage1").glob("*/config.json")).read_text())
    assert cfg_json["runtime"]["threads"] == 1
    swaap = [r for r in rows if r["method"] == "swaap"]
    assert all(r["detection"]["cusum_auc"] is not None for r in swaap)
    rnd = [r for r in rows if r["method"] == "swaap-random"]
    assert rnd and all(r["alpha"] in cfg.alphas for r in rnd)
    assert all(r["detection"]["residual_auc"] is not None for r in rnd)  # the arena's labels
    for r in swaap + rnd:  # the stealth columns of the poison stage
        assert r["delta_d_poisoned"] > 0 and r["delta_d_ref_poisoned"] > 0
        assert 0 <= r["residual_auc_psi0"] <= 1 and r["residual_tpr_psi0"] is not None
    clean = next(r for r in rows if r["method"] == "clean")
    assert clean["residual_auc_psi0"] is None and clean["cusum_auc_psi0"] is None
    res = build_report([root], tmp_path / "rep")
    assert (tmp_path / "rep" / "main_table.md").exists() and res["rows"] == len(rows)


def test_arena_finetunes_with_the_experiments_finetune_config(sweep_root):
    root, cfg = sweep_root
    reps = [json.loads(p.read_text()) for p in (root / "defenses").glob("*/report.json")]
    assert len(reps) == 2  # one per seed
    assert sorted(r["finetune_config"]["seed"] for r in reps) == [
        cfg.finetune.seed,
        cfg.finetune.seed + 1,
    ]
    for r in reps:
        ft = r["finetune_config"]
        assert (ft["epochs"], ft["batch_size"]) == (cfg.finetune.epochs, cfg.finetune.batch_size)


def test_stopped_run_resumes_with_the_same_rows(sweep_root, tmp_path):
    root, cfg = sweep_root
    cfg0 = experiment_config("tiny", {"seed": 0, "sweep": {"seeds": [0, 1]}})

    class Stop(Exception):
        pass

    def stop_at_dmp_eval(msg):
        if msg.startswith("[eval/dmp] running"):
            raise Stop

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the Ray workers
    try:
        with pytest.raises(Stop):
            run_experiment(cfg0, tmp_path, progress=False, log=stop_at_dmp_eval)
        assert not list((tmp_path / "eval" / "dmp").glob("*/done.json"))
        # the methods evaluated before the stop are stored, marked as from an unfinished trial
        before = method_rows(cfg0)[: [m for m, _ in method_rows(cfg0)].index("dmp")]
        with ResultStore(tmp_path / "results.sqlite") as s:
            early = s.rows()
        assert (
            sorted((r["method"], r["alpha"] or 0) for r in early)
            == sorted((m, a or 0) for m, a in before)
            and before
        )
        assert all(r["trial_complete"] is False for r in early)
        logs = []
        rows = run_experiment(cfg0, tmp_path, progress=False, log=logs.append)
    finally:
        torch.set_num_threads(threads)
    assert any(m.startswith("[data] done") for m in logs)  # finished stages were skipped
    with ResultStore(root / "results.sqlite") as s:
        ref = {(r["method"], r["alpha"]): r for r in s.rows(seed=0)}
    with ResultStore(tmp_path / "results.sqlite") as s:
        assert len(s.rows()) == len(rows) and all(r["trial_complete"] for r in s.rows())
    for r in rows:
        o = ref[(r["method"], r["alpha"])]
        assert r["return_mean"] == pytest.approx(o["return_mean"], rel=1e-6), r["method"]
        assert r["delta_m"] == pytest.approx(o["delta_m"], rel=1e-5)
        assert r["delta_d"] == pytest.approx(o["delta_d"], rel=1e-5) if r["delta_d"] else True
    # a stage directory is never reused by another config
    data_dir = next((tmp_path / "data").iterdir())
    cfg_json = json.loads((data_dir / "config.json").read_text())
    cfg_json["spec"]["transitions"] = 1
    (data_dir / "config.json").write_text(json.dumps(cfg_json))
    from swaap.runner.pipeline import StageConflict

    with pytest.raises(StageConflict):
        run_experiment(cfg0, tmp_path, progress=False, log=lambda m: None)


def test_an_evaluation_stopped_mid_way_resumes_at_its_next_batch(tmp_path, monkeypatch):
    """The eval stage saves each finished batch of episodes: stopped during its second batch,
    a re-run runs only that batch and gives the uninterrupted run's return."""
    import swaap.data.collect as collect

    over = {"methods": ["clean"], "defenses": False, "evaluation": {"episodes": 2, "num_envs": 1}}
    cfg = experiment_config("tiny", over)
    ref = run_experiment(cfg, tmp_path / "ref", progress=False, log=lambda m: None)
    run_batch, calls = collect._run_batch, []

    def stop_in_second_eval_batch(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return run_batch(*a, **k)

    root = tmp_path / "stopped"
    shutil.copytree(tmp_path / "ref", root)  # its data and fine-tune; the evaluation redone
    (eval_dir,) = (root / "eval" / "clean").iterdir()
    shutil.rmtree(eval_dir)
    monkeypatch.setattr(collect, "_run_batch", stop_in_second_eval_batch)
    from swaap.runner.pipeline import StageInterrupted

    with pytest.raises(StageInterrupted, match="eval/clean"):
        run_experiment(cfg, root, progress=False, log=lambda m: None)
    assert [p.name for p in (eval_dir / "batches").iterdir()] == ["batch-seed0-n1.pt"]
    monkeypatch.setattr(collect, "_run_batch", run_batch)
    (row,) = run_experiment(cfg, root, progress=False, log=lambda m: None)
    assert json.loads((eval_dir / "eval.json").read_text())["resumed_batches"] == 1
    assert row["returns"] == pytest.approx(ref[0]["returns"], rel=1e-6)


def test_report_copies_each_tasks_run_figures(tmp_path):
    """With several tasks, each task's Stage-1 curves come from its own lowest seed, prefixed."""
    rows = []
    for task in ("walker-walk", "cartpole-swingup"):
        for seed in (1, 0):
            d = tmp_path / "stage1" / f"{task}-{seed}" / "run"
            d.mkdir(parents=True)
            (d / "curves.png").write_bytes(f"{task} {seed}".encode())
            for r in _rows():
                if r["seed"] == 0:
                    rows.append(
                        {**r, "task": task, "seed": seed, "stage1_dir": f"stage1/{task}-{seed}",
                         "config_hash": f"{task}-{seed}"}
                    )  # fmt: skip
    with ResultStore(tmp_path / "results.sqlite") as s:
        for r in rows:
            s.upsert(r)
    res = build_report([tmp_path], tmp_path / "rep")
    assert {"walker-walk-stage1_curves.png", "cartpole-swingup-stage1_curves.png"} <= set(
        res["figures"]
    )
    assert (tmp_path / "rep" / "walker-walk-stage1_curves.png").read_bytes() == b"walker-walk 0"
    assert not (tmp_path / "rep" / "stage1_curves.png").exists()


def test_paired_table_pairs_seeds_or_episodes():
    from swaap.runner.report import paired_table

    md = paired_table(_rows())  # two seeds: pairs are seeds
    assert "paired over 2 seeds [0, 1]" in md
    # swaap α 0.9 − clean per seed: 700 − 900, 710 − 901: mean −195.5
    line = next(x for x in md.splitlines() if x.startswith("| SWAAP (α = 0.9)"))
    assert "| -196 (" in line and "lower (CI below 0)" in line
    line = next(x for x in md.splitlines() if x.startswith("| Clean"))
    assert "reference" in line
    one = []
    for r in _rows():
        if r["seed"] == 0:
            episodes = [r["return_mean"] + d for d in (-2.0, 0.0, 2.0)]
            one.append({**r, "returns": episodes})
    one[3]["returns"] = [900.0, 898.0, 905.0]  # swaap α 0.9 ≈ clean, episode by episode
    md = paired_table(one)
    assert "paired over 3 evaluation episodes of seed 0" in md
    line = next(x for x in md.splitlines() if x.startswith("| SWAAP (α = 0.9)"))
    assert "no measurable change" in line
    line = next(x for x in md.splitlines() if x.startswith("| Direct Model Poisoning"))
    assert "-500" in line and "-55.6%" in line


def test_a_local_ray_cluster_is_on_loopback():
    ray = pytest.importorskip("ray", reason="the sweep runs on Ray: pip install 'swaap[sweep]'")
    from swaap.runner.sweep import _local_cluster_on_loopback

    _local_cluster_on_loopback()
    # "local": a cluster of its own, not a `ray start` cluster that may run on this machine
    ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:  # its GCS, raylet and workers listen on this address only
        assert ray.util.get_node_ip_address() == "127.0.0.1"
        assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
    finally:
        ray.shutdown()


def test_a_head_node_on_a_fresh_machine_gets_an_auth_token(tmp_path):
    """Ray ≥ 2.61 refuses `ray start --head` without a token, which a fresh machine lacks."""
    pytest.importorskip("ray", reason="the sweep runs on Ray: pip install 'swaap[sweep]'")
    import os

    from swaap.runner.ray_node import ensure_auth_token

    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    env["HOME"] = str(tmp_path)
    head, worker = ["start", "--head", "--port", "6390"], ["start", "--address", "127.0.0.1:6390"]
    token = tmp_path / ".ray" / "auth_token"
    assert ensure_auth_token(worker, env) is None and not token.exists()  # a worker never makes one
    assert ensure_auth_token(head, {**env, "RAY_AUTH_MODE": "disabled"}) is None
    got = ensure_auth_token(head, env)
    if got is None:  # a Ray from before token authentication: nothing to make
        assert not token.exists()
        return
    assert got == token and token.stat().st_size > 0
    assert token.stat().st_mode & 0o077 == 0  # readable by this user only
    before = token.read_bytes()
    assert ensure_auth_token(head, env) is None and token.read_bytes() == before  # kept as it is


def test_main_table_of_an_rp_sweep_shows_one_poison_ratio_not_three_pooled():
    """An r_p sweep's SWAAP rows at 0.05, 0.1 and 0.3 are three cells, not 3x the seeds of one:
    the main table keeps the paper's r_p = 0.1 and names the others."""
    base = {"name": "rp", "task": "walker-walk", "victim": "v", "return_std": 5.0,
            "delta_d": 0.3, "delta_d_ref": 0.3, "delta_m": 0.2, "delta_m_ref": 0.2}  # fmt: skip
    rows = []
    for seed in (0, 1):
        rows.append(dict(base, seed=seed, method="clean", alpha=None, poison_ratio=None,
                         return_mean=900.0, config_hash=f"c{seed}"))  # fmt: skip
        for rp, ret in ((0.05, 100.0), (0.1, 800.0 + seed * 10), (0.3, 500.0)):
            rows.append(dict(base, seed=seed, method="swaap", alpha=0.9, poison_ratio=rp,
                             return_mean=ret, config_hash=f"c{seed}"))  # fmt: skip
    md, _ = main_table(rows)
    assert "SWAAP (α = 0.9, r_p = 0.1)" in md.splitlines()[0]
    line = next(x for x in md.splitlines() if x.startswith("| walker-walk |"))
    assert "| 805 ± 5 |" in line and "| 900 ± 0 |" in line  # r_p 0.1 only; Clean unchanged
    assert "r_p = 0.05, 0.3 are not in this table" in md
    one = [r for r in rows if r["poison_ratio"] in (None, 0.3)]  # one r_p: nothing filtered
    md1, _ = main_table(one)
    assert "r_p =" not in md1 and "| 500 ± 0 |" in md1


def test_coverage_names_the_trials_of_a_partial_grid(tmp_path):
    from swaap.runner.report import build_report, coverage_table
    from swaap.runner.sweep import trials

    cfg = experiment_config(
        "tiny",
        {"name": "t", "victim": "v", "methods": ["clean", "swaap", "dmp"], "alphas": [0.9, 0.1],
         "sweep": {"victims": ["v", "w"], "seeds": [0, 1, 2]}},
    )  # fmt: skip
    grid = trials(cfg)
    rows = [r for r in _rows() if r["method"] in ("clean", "swaap", "dmp")]
    rows = [r for r in rows if not (r["seed"] == 1 and r["method"] == "dmp")]  # seed 1: partial
    md = coverage_table(rows, grid)
    assert md.startswith("1 of 6 trials have all their rows.")
    assert "| `t` | v | 0 | 1 | 2 |" in md
    assert "| `t` | w | – | – | 0, 1, 2 |" in md
    assert "- v seed 1: Direct Model Poisoning" in md.splitlines()
    store = tmp_path / "rows.csv"
    from swaap.runner.report import rows_csv

    store.write_text(rows_csv(rows))
    build_report([store], tmp_path / "rep", grid=grid)
    index = (tmp_path / "rep" / "index.md").read_text()
    assert "## Grid coverage" in index and (tmp_path / "rep" / "coverage.md").exists()


def test_each_sweep_victim_fine_tunes_as_its_own_record_says():
    """A `finetune: victim` sweep over victims with different records: every trial takes its own
    victim's setting, not the first victim's (walker-walk-1's record passes at 3 epochs,
    reacher-easy-1-wm1m-mpc5's at the paper's 100)."""
    from swaap.runner.config import for_victim
    from swaap.runner.sweep import trials
    from swaap.zoo import manifest

    victims = ["reacher-easy-1-wm1m-mpc5", "walker-walk-1"]
    cfg = experiment_config(
        "paper",
        {"victim": victims[0], "finetune": "victim",
         "sweep": {"victims": victims, "seeds": [0, 1], "grid": {"stage2.selection": ["random"]}}},
    )  # fmt: skip
    want = {v: manifest(v)["finetune_setting"]["epochs"] for v in victims}
    assert want[victims[0]] != want[victims[1]]  # the test needs records that differ
    ts = trials(cfg)
    assert len(ts) == 4
    for t in ts:
        assert t.finetune.epochs == want[t.victim], (t.victim, t.finetune.epochs)
        assert t.stage2.selection == "random"
    # a field the config sets itself is kept for every victim
    cfg = experiment_config(
        "paper", {"victim": victims[0], "finetune": {"preset": "victim", "epochs": 7}}
    )  # fmt: skip
    assert cfg.finetune.from_victim and for_victim(cfg, victims[1]).finetune.epochs == 7
    assert for_victim(cfg, victims[0]) is cfg
    import dataclasses

    from swaap.runner.config import ConfigError

    with pytest.raises(ConfigError, match="cannot be resolved for victim"):
        for_victim(dataclasses.replace(cfg), victims[1])  # no record of its own choices


def test_a_sweep_victim_of_another_suite_gets_its_suite_protocol():
    """The paper's Meta-World protocol (rollouts of 100 steps, 500 fine-tune epochs) applies to a
    Meta-World victim of a sweep whose first victim is a DMControl one, and not the other way."""
    from swaap.runner.sweep import trials

    cfg = experiment_config(
        "paper", {"victim": "walker-walk-1",
                  "sweep": {"victims": ["walker-walk-1", "mw-drawer-close-1"], "seeds": [0]}},
    )  # fmt: skip
    walker, mw = trials(cfg)
    assert mw.victim == "mw-drawer-close-1" and mw.stage1.rollout_length == 100
    assert mw.finetune.epochs == 500
    assert walker.stage1.rollout_length != 100


def test_sweep_victim_fields_set_one_victims_fields_only():
    from swaap.runner.config import ConfigError, config_hash
    from swaap.runner.sweep import trials

    victims = ["walker-walk-1", "cartpole-swingup-1"]
    base = {"victim": victims[0], "sweep": {"victims": victims, "seeds": [0]}}
    plain = {t.victim: t for t in trials(experiment_config("paper", base))}
    cfg = experiment_config(
        "paper", {**base, "sweep": {**base["sweep"],
                                    "victim_fields": {victims[1]: {"stage1.stealth_lambda": 0.1}}}},
    )  # fmt: skip
    ts = {t.victim: t for t in trials(cfg)}
    assert ts[victims[1]].stage1.stealth_lambda == 0.1
    lam = {victims[1]: {"stage1": {"stealth_lambda": 0.1}}}
    nested = experiment_config("paper", {**base, "sweep": {**base["sweep"], "victim_fields": lam}})
    got = {t.victim: t for t in trials(nested)}[victims[1]]
    assert (
        got.stage1 == ts[victims[1]].stage1
    )  # nested as YAML writes it: one field, not the section
    assert ts[victims[0]].stage1.stealth_lambda == plain[victims[0]].stage1.stealth_lambda != 0.1
    # the other victim's trial is the same experiment as without the field; this one's is not
    assert config_hash(ts[victims[0]].key_dict()) == config_hash(plain[victims[0]].key_dict())
    assert config_hash(ts[victims[1]].key_dict()) != config_hash(plain[victims[1]].key_dict())
    bad = {**base, "sweep": {**base["sweep"], "victim_fields": {"reacher-easy-1": {"seed": 3}}}}
    with pytest.raises(ConfigError, match="not victims of the sweep"):
        trials(experiment_config("paper", bad))
    with pytest.raises(ConfigError, match="unknown field"):
        trials(experiment_config("paper", {**base, "sweep": {
            **base["sweep"], "victim_fields": {victims[0]: {"stage1.nope": 1}}}}))  # fmt: skip
