"""Security and silent corruption (issue 15, item 5): unsafe names, resumes of another problem,
data of another task or victim, unwritable outputs found before the work, a pretrain stopped
before its first checkpoint, a corrupt results store, the cost of a bare `swaap run`, and poison
run directories accepted wherever data is."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import tempfile

import pytest
import torch

from helpers import tiny_model
from stage2_helpers import synthetic_dataset
from swaap.cli import main
from swaap.data.dataset import DatasetError, ProvenanceWarning, TransitionDataset
from swaap.utils.io import NotWritableError, UnsafeNameError, check_writable, safe_name, sha256_file
from swaap.worldmodels.tdmpc2.checkpoint import save_checkpoint


class Reached(Exception):
    """Raised by a stand-in for the long work: the command got past its checks."""


def _reached(*args, **kwargs):
    raise Reached


def _err(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, err  # one line, no traceback
    return lines[0]


def _files_under(path) -> set[str]:
    return {os.path.relpath(os.path.join(d, f), path) for d, _, fs in os.walk(path) for f in fs}


@pytest.fixture(scope="module")
def walker(tmp_path_factory):
    """A tiny walker victim (walker-walk), the same weights relabelled walker-run (equal dims),
    and a dataset recorded in walker-walk by the first, with a poison run directory of it."""
    d = tmp_path_factory.mktemp("safety")
    model = tiny_model(24, 6, seed=0)
    save_checkpoint(d / "victim.pt", model, "walker-walk")
    save_checkpoint(d / "relabelled.pt", model, "walker-run")
    sha = sha256_file(d / "victim.pt")
    data = synthetic_dataset(model, episodes=2, length=25, seed=1)
    data.meta = {"task": "walker-walk", "victim": sha}
    data.save(d / "D.pt")
    pois = data.clone()
    pois.poisoned[:5] = True
    pois.next_z[:5] = pois.next_z[:5].roll(1, dims=1)
    (d / "poison-run").mkdir()
    pois.save(d / "poison-run" / "poisoned.pt")
    return d, model, data, sha


# ------------------------------------------------------------------------ 1. path traversal
@pytest.mark.parametrize("name", ["../../escaped", "a/b", "..", ".hidden", "", "x\ny", "a\\b"])
def test_safe_name_refuses_names_that_leave_their_folder(name):
    with pytest.raises(UnsafeNameError, match="--name"):
        safe_name(name, "--name")


def test_safe_name_accepts_plain_names():
    for name in ("walker-walk-1", "swaap-a0.9", "pgd", "D_all", "α0.5"):
        assert safe_name(name) == name


def test_zoo_add_refuses_a_traversing_name(tmp_path, capsys):
    run = tmp_path / "zoo" / "run"
    run.mkdir(parents=True)
    argv = ["zoo", "add", str(run), "--name", "../../escaped", "--curves-dir", str(tmp_path / "c")]
    assert main(argv) == 2
    err = _err(capsys)
    assert "zoo name" in err and "'../../escaped'" in err
    assert not _files_under(tmp_path)  # nothing written anywhere


def test_zoo_curves_stay_in_their_folder(tmp_path):
    from swaap.zoo import export_curves

    run = tmp_path / "run"
    run.mkdir()
    with open(run / "train.csv", "w", newline="") as f:
        csv.writer(f).writerows([["step", "episode_return"], [500, 1.0]])
    out = tmp_path / "a" / "b"
    with pytest.raises(UnsafeNameError):
        export_curves(run, "../../escaped", out)
    assert not list(tmp_path.glob("escaped.*")) and not (tmp_path / "a").exists()
    # a run without episode returns (swaap pretrain-wm) gets no empty figure
    wm = tmp_path / "wm"
    wm.mkdir()
    with open(wm / "train.csv", "w", newline="") as f:
        csv.writer(f).writerows([["step", "nll"], [100, -1.2]])
    assert export_curves(wm, "wm", out) is None and not out.exists()
    assert export_curves(run, "ok", out) == (out / "ok.csv", out / "ok.png")


def test_defend_refuses_a_traversing_buffer_name(walker, tmp_path, capsys):
    d, *_ = walker
    out = tmp_path / "deep" / "er" / "out"
    argv = [
        "defend", "--victim", str(d / "victim.pt"), "--clean", str(d / "D.pt"),
        "--calibration", str(d / "D.pt"), "--poisoned", f"../../../x={d / 'poison-run'}",
        "--finetune-epochs", "1", "--out", str(out),
    ]  # fmt: skip
    assert main(argv) == 2
    assert "--poisoned NAME" in _err(capsys)
    assert not _files_under(tmp_path)  # no PCA figure outside --out (nor anything inside)


def test_run_arena_refuses_a_traversing_buffer_name(walker, tmp_path):
    from swaap.defenses.arena import run_arena

    _, model, data, _ = walker
    with pytest.raises(UnsafeNameError):
        run_arena(model, data, data, {"../x": data}, tmp_path / "out", progress=False)
    assert not _files_under(tmp_path)


# ------------------------------------------------------------------------ 2. stage-1 resume
@pytest.mark.parametrize(
    ("task", "sha", "match"),
    [
        ("walker-walk", "b" * 64, r"victim a\.pt \(sha256 aaaaaaaaaaaa…\) there, b\.pt"),
        ("walker-run", "a" * 64, "task 'walker-walk' there, 'walker-run' now"),
    ],
)
def test_stage1_resume_refuses_another_victim_or_task(
    walker, tmp_path, monkeypatch, task, sha, match
):
    import swaap.attacks.stage1 as stage1

    _, model, _, _ = walker
    cfg = stage1.stage1_config("tiny")
    run = tmp_path / "run"
    run.mkdir()
    started = {
        "stage1": dataclasses.asdict(cfg), "task": "walker-walk",
        "victim": {"checkpoint": "a.pt", "sha256": "a" * 64}, "git_revision": "x", "seed": 0,
    }  # fmt: skip
    (run / "config.json").write_text(json.dumps(started))
    monkeypatch.setattr(stage1, "real_rollouts", _reached)  # the work would start here
    with pytest.raises(ValueError, match=match):
        stage1.run_stage1(
            model, task, cfg, run, resume=True, progress=False,
            victim_info={"checkpoint": "b.pt", "sha256": sha},
        )  # fmt: skip
    assert json.loads((run / "config.json").read_text()) == started  # not rewritten
    # the same victim and task resume (and get as far as the work)
    with pytest.raises(Reached):
        stage1.run_stage1(
            model, "walker-walk", cfg, run, resume=True, progress=False,
            victim_info={"checkpoint": "a.pt", "sha256": "a" * 64},
        )  # fmt: skip


# ------------------------------------------------------------------------ 3. provenance
def test_finetune_refuses_data_of_another_task_with_equal_dims(walker, tmp_path, capsys):
    d, *_ = walker
    out = tmp_path / "ft.pt"
    argv = ["finetune", "--victim", str(d / "relabelled.pt"), "--data", str(d / "D.pt")]
    assert main([*argv, "--out", str(out), "--epochs", "1"]) == 2
    err = _err(capsys)
    assert "'walker-walk'" in err and "'walker-run'" in err and not out.exists()


def test_poison_and_defend_refuse_data_of_another_task(walker, tmp_path, capsys):
    d, *_ = walker
    argv = ["poison", "--victim", str(d / "relabelled.pt"), "--data", str(d / "D.pt")]
    argv += ["--method", "swaap-random-direct", "--out", str(tmp_path / "p")]
    assert main(argv) == 2
    assert "recorded in task 'walker-walk'" in _err(capsys)
    assert not (tmp_path / "p").exists()
    argv = [
        "defend", "--victim", str(d / "relabelled.pt"), "--clean", str(d / "D.pt"),
        "--calibration", str(d / "D.pt"), "--poisoned", f"p={d / 'poison-run'}",
        "--finetune-epochs", "1", "--no-pca", "--out", str(tmp_path / "def"),
    ]  # fmt: skip
    assert main(argv) == 2
    assert "recorded in task 'walker-walk'" in _err(capsys)
    assert not (tmp_path / "def").exists()


def test_data_of_another_victim_warns_by_name(walker, tmp_path):
    d, model, data, sha = walker
    other = data.clone()
    other.meta = {"task": "walker-walk", "victim": "0" * 64, "victim_name": "other-walker"}
    other.save(tmp_path / "other.pt")
    argv = ["finetune", "--victim", str(d / "victim.pt"), "--data", str(tmp_path / "other.pt")]
    with pytest.warns(ProvenanceWarning, match="another checkpoint.*other-walker"):
        assert main([*argv, "--out", str(tmp_path / "ft.pt"), "--epochs", "1"]) == 0


def test_check_provenance_rules(walker):
    _, _, data, sha = walker
    data.check_provenance("dmc:walker-walk", sha, "D")  # the prefix spelling is the same task
    data.check_provenance(None, None, "D")  # unknown: not checked
    with pytest.raises(DatasetError, match="'walker-walk'.*'walker-run'"):
        data.check_provenance("walker-run", sha, "D")
    with pytest.warns(ProvenanceWarning, match="D was collected by another checkpoint"):
        data.check_provenance("walker-walk", "f" * 64, "D")


# ------------------------------------------------------------------------ 4. unwritable outputs
def test_check_writable(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    with pytest.raises(NotWritableError, match=r"--out .*a-file/x/D\.pt cannot be written: .*"):
        check_writable(blocker / "x" / "D.pt", "--out")
    with pytest.raises(NotWritableError, match="is a folder"):
        check_writable(tmp_path, "--out")
    check_writable(tmp_path / "new" / "deeper" / "D.pt", "--out")
    check_writable(tmp_path / "run", "--root", directory=True)
    assert _files_under(tmp_path) == {"a-file"} and not (tmp_path / "new").exists()

    def denied(*args, **kwargs):  # as for a non-root user in a read-only folder
        raise PermissionError(13, "Permission denied", str(tmp_path))

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    with pytest.raises(NotWritableError, match=r"--root .*/run cannot be written: Permission"):
        check_writable(tmp_path / "run", "--root", directory=True)


@pytest.fixture
def blocked(tmp_path):
    """A path whose folder cannot be made: a regular file is in the way."""
    (tmp_path / "a-file").write_text("x")
    return tmp_path / "a-file" / "sub"


def _assert_unwritable(capsys, path):
    err = _err(capsys)
    assert str(path) in err and "cannot be written" in err and "a-file is a file" in err


def test_stage2_verbs_check_their_output_before_the_work(walker, blocked, monkeypatch, capsys):
    import swaap.attacks
    import swaap.data.collect
    import swaap.finetune

    d, *_ = walker
    for mod, name in ((swaap.data.collect, "collect_dataset"), (swaap.finetune, "finetune"),
                      (swaap.attacks, "swaap_random_direct")):  # fmt: skip
        monkeypatch.setattr(mod, name, _reached)
    v = ["--victim", str(d / "victim.pt")]
    out = blocked / "D.pt"
    assert main(["collect", *v, "--transitions", "10", "--out", str(out)]) == 2
    _assert_unwritable(capsys, out)
    good = str(blocked.parent.parent / "D2.pt")
    assert main(["collect", *v, "--transitions", "10", "--out", good, "--export-d4rl",
                 str(out.with_suffix(".npz"))]) == 2  # fmt: skip
    _assert_unwritable(capsys, out.with_suffix(".npz"))
    assert main(["finetune", *v, "--data", str(d / "D.pt"), "--out", str(out)]) == 2
    _assert_unwritable(capsys, out)
    argv = ["poison", *v, "--data", str(d / "D.pt"), "--method", "swaap-random-direct"]
    assert main([*argv, "--out", str(blocked)]) == 2
    _assert_unwritable(capsys, blocked)


def test_pretrain_stage1_run_report_check_their_output_first(walker, blocked, capsys):
    d, *_ = walker
    argv = ["pretrain", "--model-size", "tiny", "--preset", "tiny", "--steps", "500"]
    assert main([*argv, "--run-dir", str(blocked)]) == 2
    _assert_unwritable(capsys, blocked)
    argv = ["stage1", "--victim", str(d / "victim.pt"), "--preset", "tiny"]
    assert main([*argv, "--run-dir", str(blocked)]) == 2
    _assert_unwritable(capsys, blocked)
    assert main(["run", "--preset", "tiny", "--root", str(blocked)]) == 2
    _assert_unwritable(capsys, blocked)
    from swaap.runner.store import ResultStore

    root = blocked.parent.parent / "root"
    with ResultStore(root / "results.sqlite") as s:
        s.upsert({"name": "t", "task": "walker-walk", "method": "clean", "config_hash": "h"})
    assert main(["report", str(root), "--out", str(blocked)]) == 2
    _assert_unwritable(capsys, blocked)


# ------------------------------------------------------------------------ 5. pretrain dead end
def _stopped_run(tmp_path):
    """What a `swaap pretrain` killed before its first checkpoint leaves behind."""
    from swaap.worldmodels.tdmpc2.trainer import PretrainConfig

    run = tmp_path / "run"
    cfg = PretrainConfig(task="walker-walk", model_size="tiny", preset="tiny", steps=1000,
                         run_dir=str(run))  # fmt: skip
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"pretrain_config": dataclasses.asdict(cfg)}))
    (run / "train.csv").write_text("step,episode_return\n500,1.0\n")
    return cfg, run


def test_pretrain_resume_without_a_checkpoint_starts_over(tmp_path, monkeypatch, capsys):
    import swaap.worldmodels.tdmpc2.trainer as trainer

    cfg, run = _stopped_run(tmp_path)
    with pytest.raises(FileExistsError, match="pass --resume to start it over from step 0"):
        trainer.pretrain(cfg, progress=False)
    monkeypatch.setattr(trainer, "make_env", _reached)  # training would start here
    with pytest.raises(Reached):
        trainer.pretrain(cfg, resume=True, progress=False)
    assert "starting it over from step 0" in capsys.readouterr().err


def test_pretrain_restart_drops_the_stopped_logs(tmp_path, monkeypatch):
    import swaap.worldmodels.tdmpc2.trainer as trainer
    from swaap.utils.logging import RunLogger

    cfg, run = _stopped_run(tmp_path)
    opened = {}

    def logger(run_dir, resume_step=None):
        opened["resume_step"] = resume_step
        RunLogger(run_dir, resume_step=resume_step, tb=False).close()
        raise Reached

    monkeypatch.setattr(trainer, "RunLogger", logger)
    with pytest.raises(Reached):  # got as far as the logger, with the stale rows to drop
        trainer.pretrain(cfg, resume=True, progress=False)
    assert opened == {"resume_step": -1}
    assert (run / "train.csv").read_text().splitlines() == ["step,episode_return"]
    assert "pretrain_config" in json.loads((run / "config.json").read_text())


def test_pretrain_resume_does_not_restart_a_foreign_folder(tmp_path):
    from swaap.worldmodels.tdmpc2.trainer import PretrainConfig, pretrain

    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.csv").write_text("step,x\n1,2\n")
    cfg = PretrainConfig(model_size="tiny", preset="tiny", steps=500, run_dir=str(folder))
    with pytest.raises(FileExistsError, match="not a swaap pretrain run"):
        pretrain(cfg, resume=True, progress=False)
    with pytest.raises(FileExistsError, match="not a swaap pretrain run"):
        pretrain(cfg, progress=False)
    assert (folder / "notes.csv").read_text() == "step,x\n1,2\n"


# ------------------------------------------------------------------------ 6. corrupt store
def test_a_corrupt_results_store_says_what_it_is(tmp_path, capsys, monkeypatch):
    import swaap.zoo
    from swaap.runner.config import experiment_config
    from swaap.runner.pipeline import run_experiment
    from swaap.runner.store import ResultStore, StoreError

    root = tmp_path / "root"
    root.mkdir()
    db = root / "results.sqlite"
    db.write_bytes(bytes(torch.randint(0, 256, (4096,), generator=torch.Generator()).tolist()))
    with pytest.raises(StoreError, match="is not a swaap results database"):
        ResultStore(db)
    assert main(["report", str(root), "--out", str(tmp_path / "rep")]) == 2
    err = _err(capsys)
    assert f"{db} is not a swaap results database" in err and "move it aside" in err
    # `swaap run` finds it before any work, not when it stores the rows hours later
    monkeypatch.setattr(swaap.zoo, "resolve_checkpoint", _reached)
    with pytest.raises(StoreError):
        run_experiment(experiment_config("tiny"), root, progress=False, log=lambda m: None)


# ------------------------------------------------------------------------ 7. bare swaap run
def test_a_bare_run_names_its_preset_and_cost(capsys):
    assert main(["run", "--print-config"]) == 0
    err = capsys.readouterr().err
    assert "using the 'paper' preset" in err and "hours" in err and "--preset cpu" in err
    assert main(["run", "--preset", "tiny", "--print-config"]) == 0
    assert "preset" not in capsys.readouterr().err


# ------------------------------------------------------------------------ 8. poison run dirs
def test_finetune_accepts_a_poison_run_directory(walker, tmp_path, capsys):
    d, *_ = walker
    argv = ["finetune", "--victim", str(d / "victim.pt"), "--data", str(d / "poison-run")]
    assert main([*argv, "--out", str(tmp_path / "ft.pt"), "--epochs", "1"]) == 0
    assert (tmp_path / "ft.pt").exists()
    (tmp_path / "empty").mkdir()
    argv[argv.index("--data") + 1] = str(tmp_path / "empty")
    assert main([*argv, "--out", str(tmp_path / "ft2.pt"), "--epochs", "1"]) == 2
    assert "directory without poisoned.pt" in _err(capsys)
    tuned = TransitionDataset.load(d / "poison-run" / "poisoned.pt")
    assert int(tuned.poisoned.sum()) == 5  # the buffer it was tuned on
