"""Bad input and interruption (issue 15, item 4): broken YAML, mistyped ``--set`` values, Ctrl-C
in ``swaap run``, newer official checkpoint layouts, files that are no checkpoint, corrupted
finished stages, and resuming after a kill at every stage boundary of a small pipeline.

The pipeline tests run the real stages except the three slow ones, replaced by fakes that write
the same artifacts: Stage 1 (the target is the victim with shifted dynamics), the evaluation (a
deterministic number of the deployed model's weights) and the defense arena (an empty report)."""

from __future__ import annotations

import contextlib
import copy
import io
import json
import os
import re
import shutil
from pathlib import Path

import pytest
import torch

import swaap.attacks
import swaap.attacks.stage1
import swaap.data.collect
import swaap.defenses.arena
import swaap.finetune
import swaap.runner.pipeline
from swaap.cli import main, parse_set
from swaap.runner.config import ConfigError, experiment_config, load_config
from swaap.runner.store import ResultStore
from swaap.worldmodels.tdmpc2.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from swaap.worldmodels.tdmpc2.config import TDMPC2Config, make_config
from swaap.worldmodels.tdmpc2.model import TDMPC2Model
from swaap.worldmodels.tdmpc2.official_layouts import to_official_state_dict


def _swaap(*argv: str) -> tuple[int, str, str]:
    """``swaap ARGV`` in this process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


def _error_line(err: str) -> str:
    """The one ``error:`` line of stderr (and nothing else: no traceback)."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


# ------------------------------------------------------------------------------ 1. broken YAML
def test_invalid_yaml_in_set_names_the_flag(tmp_path):
    with pytest.raises(ConfigError, match=r"^--set alphas=\[0\.1: not valid YAML \("):
        experiment_config("tiny", None, ["alphas=[0.1"])
    root = tmp_path / "root"
    rc, _, err = _swaap("run", "--preset", "tiny", "--set", "alphas=[0.1", "--root", str(root))
    line = _error_line(err)
    assert rc == 2 and line.startswith("error: --set alphas=[0.1: not valid YAML ("), line
    assert "column 5" in line
    assert not root.exists()  # refused before any work


def test_invalid_yaml_config_file_names_the_file_and_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("preset: tiny\nalphas: [0.1\nseed: 1\n")
    with pytest.raises(ConfigError, match=rf"^config file {re.escape(str(bad))}: not valid YAML"):
        load_config(bad)
    rc, _, err = _swaap("run", str(bad), "--root", str(tmp_path / "root"))
    line = _error_line(err)
    assert rc == 2 and f"config file {bad}: not valid YAML" in line and "line 3" in line, line
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00\x01 not text")
    rc, _, err = _swaap("run", str(binary), "--root", str(tmp_path / "root"))
    assert rc == 2 and f"config file {binary}: not a YAML text file" in _error_line(err)
    assert not (tmp_path / "root").exists()


# ------------------------------------------------------------------------------ 2. --set types
def test_set_values_are_type_checked_against_the_dataclass(tmp_path):
    rc, _, err = _swaap("pretrain", "--set", "num_elites=abc", "--run-dir", str(tmp_path / "p"))
    assert rc == 2 and _error_line(err) == "error: --set num_elites: expected an integer, got 'abc'"
    assert not (tmp_path / "p").exists()
    for item, msg in (
        ("lr=fast", "--set lr: expected a number, got 'fast'"),
        ("episodic=yes", "--set episodic: expected true/false, got 'yes'"),
        ("action_dims=3", "--set action_dims: expected a list, got int 3"),
        ("num_samples=1.5", "--set num_samples: expected an integer, got 1.5"),
    ):
        with pytest.raises(ConfigError) as e:
            parse_set([item], TDMPC2Config)
        assert str(e.value) == msg
    # JSON values of the right type pass; a string field keeps text that JSON reads otherwise
    got = parse_set(["model_size=5", "lr=1", "action_dims=[2, 4]", "obs=rgb"], TDMPC2Config)
    assert got == {"model_size": "5", "lr": 1.0, "action_dims": [2, 4], "obs": "rgb"}
    assert isinstance(got["lr"], float)


def test_stage1_set_is_type_checked_before_loading_the_victim(tmp_path):
    rc, _, err = _swaap(
        "stage1", "--victim", str(tmp_path / "missing.pt"), "--run-dir", str(tmp_path / "s1"),
        "--set", "num_estimates=many",
    )  # fmt: skip
    assert rc == 2
    assert _error_line(err) == "error: --set num_estimates: expected an integer, got 'many'"


# ------------------------------------------------------------------------------ 4. checkpoints
def _model(seed: int = 0) -> TDMPC2Model:
    torch.manual_seed(seed)
    model = TDMPC2Model(make_config(16, 6, "tiny"))
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.1)
    return model.eval()


def test_v2_file_of_a_recent_tensordict_with_meta_q_modules_loads(tmp_path):
    model = _model()
    sd = to_official_state_dict(model, "v2", meta_modules=True)
    # the entries a tensordict-0.15 TD-MPC2 file has: meta placeholders, no __batch_size
    num_q, mlp, inp = model.cfg.num_q, model.cfg.mlp_dim, 16 + 6
    assert sd["_Qs.module.0.weight"].is_meta
    assert tuple(sd["_Qs.module.0.weight"].shape) == (mlp, inp)  # one head
    assert tuple(sd["_target_Qs.module.0.weight"].shape) == (num_q, mlp, inp)  # stacked
    assert sd["_detach_Qs.module.2.bias"].is_meta and "_Qs.params.__batch_size" not in sd
    torch.save({"model": sd}, tmp_path / "new.pt")
    loaded, info = load_checkpoint(tmp_path / "new.pt")
    assert info["layout"] == "v2" and info["target_qs"] == "present" and not info["warnings"]
    ref = model.state_dict()
    for k, v in loaded.state_dict().items():
        assert not v.is_meta and torch.equal(v, ref[k]), k
    # the older v2 layout still loads to the same weights
    torch.save({"model": to_official_state_dict(model, "v2")}, tmp_path / "old.pt")
    old, _ = load_checkpoint(tmp_path / "old.pt")
    for k, v in old.state_dict().items():
        assert torch.equal(v, ref[k]), k


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("_Qs.module.0.weight", torch.zeros(32, 22), "not on the meta device"),  # real values
        ("_Qs.module.7.weight", torch.zeros(32, 22, device="meta"), r"'_Qs\.params\.7\.weight'"),
        ("_Qs.module.0.weight", torch.zeros(3, 3, device="meta"), "placeholder shape"),
    ],
)
def test_q_module_entries_that_are_no_placeholders_are_refused(tmp_path, key, value, match):
    sd = to_official_state_dict(_model(), "v2", meta_modules=True)
    sd[key] = value
    torch.save({"model": sd}, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=match) as e:
        load_checkpoint(tmp_path / "bad.pt")
    assert key in str(e.value)


# ------------------------------------------------------------------------------ 5. not a checkpoint
def test_random_bytes_are_not_a_checkpoint_and_weights_only_stays_on(tmp_path, monkeypatch):
    path = tmp_path / "random.pt"
    path.write_bytes(os.urandom(4096))
    calls = []
    real_load = torch.load

    def load(*a, **kw):
        calls.append(kw.get("weights_only"))
        return real_load(*a, **kw)

    monkeypatch.setattr(torch, "load", load)
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path)
    msg = str(e.value)
    assert msg.startswith(f"{path} is not a swaap or TD-MPC2 checkpoint (could not unpickle: "), msg
    assert "weights_only" not in msg and "\n" not in msg
    assert calls == [True]
    rc, _, err = _swaap("inspect", str(path))
    assert rc == 2 and "is not a swaap or TD-MPC2 checkpoint" in _error_line(err)
    assert "weights_only=False" not in err
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"not a swaap or TD-MPC2 checkpoint \(the file is"):
        load_checkpoint(tmp_path / "empty.pt")


# ------------------------------------------------------------------------------ the pipeline
ARGV = ("run", "--preset", "tiny", "--set", "methods=[clean, swaap-random-direct, dmp]")
#: every stage of that config, in the order the pipeline runs them
STAGES = [
    "data", "stage1", "finetune/clean", "eval/clean", "poison/swaap-random-direct",
    "finetune/swaap-random-direct", "eval/swaap-random-direct", "eval/dmp", "defenses",
]  # fmt: skip
#: the function each kind of stage calls (module, attribute): where a Ctrl-C lands
STAGE_FUNCTIONS = {
    "data": (swaap.data.collect, "collect_dataset"),
    "stage1": (swaap.attacks.stage1, "run_stage1"),
    "finetune": (swaap.finetune, "finetune"),
    "eval": (swaap.runner.pipeline, "_evaluate"),
    "poison": (swaap.attacks.baselines, "swaap_random_direct"),
    "defenses": (swaap.defenses.arena, "run_arena"),
}


def _fake_stage1(victim, task, cfg, run_dir, resume=False, progress=True, victim_info=None):
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    target = copy.deepcopy(victim)
    with torch.no_grad():
        for name, p in target.named_parameters():
            if name.startswith("_dynamics."):
                p.add_(0.01)
    save_checkpoint(run_dir / "target.pt", target, task)
    return {"selection": {"iteration": 0}, "wall_time_s": 0.0}


@torch.no_grad()
def _fake_evaluate(model, victim, task, cfg, resume_dir=None):
    s = float(sum(p.double().sum() for n, p in model.named_parameters() if "_dynamics" in n))
    return {"mean": s, "std": 0.0, "returns": [s], "delta_m": 0.1, "delta_m_ref": 0.1, "ci": [s]}


def _fake_arena(victim, clean, calibration, poisoned, out_dir, cfg, **kw):
    rep = {"cusum": {"rows": {}}, "residual_filter": {}, "finetunes": {}, "figures": []}
    (Path(out_dir) / "report.json").write_text(json.dumps(rep))
    return rep


@pytest.fixture(scope="module")
def fast_stages():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(swaap.attacks.stage1, "run_stage1", _fake_stage1)
        mp.setattr(swaap.runner.pipeline, "_evaluate", _fake_evaluate)
        mp.setattr(swaap.defenses.arena, "run_arena", _fake_arena)
        yield


def _log(out: str, what: str) -> dict[str, str]:
    """Stage -> directory of the ``[stage] running in DIR`` / ``[stage] done (DIR)`` lines."""
    pat = r"^\[(\S+)\] running in (\S+)$" if what == "running" else r"^\[(\S+)\] done \((\S+)\)"
    return {m[1]: m[2] for m in re.finditer(pat, out, flags=re.M)}


def _returns(root: Path) -> dict:
    with ResultStore(root / "results.sqlite") as s:
        return {(r["method"], r["alpha"]): (r["return_mean"], r["delta_d"]) for r in s.rows()}


@pytest.fixture(scope="module")
def finished(fast_stages, tmp_path_factory):
    """A finished run of the small pipeline: (root, stage -> directory, rows)."""
    root = tmp_path_factory.mktemp("finished") / "root"
    rc, out, err = _swaap(*ARGV, "--root", str(root))
    assert rc == 0, err
    dirs = _log(out, "running")
    assert list(dirs) == STAGES
    return root, dirs, _returns(root)


@pytest.mark.parametrize("stage", STAGES)
def test_killed_in_a_stage_then_interrupted_again_then_resumed(
    finished, tmp_path, monkeypatch, stage
):
    """What a run killed (SIGKILL) inside ``stage`` leaves: the stages before it finished, this one
    without done.json, none after it, no rows. The next run is stopped by Ctrl-C in that stage
    (rc 130, the stage named); the one after resumes there and skips every finished stage."""
    src, dirs, rows = finished
    root = tmp_path / "root"
    shutil.copytree(src, root)
    i = STAGES.index(stage)
    (root / dirs[stage] / "done.json").unlink()
    for later in STAGES[i + 1 :]:
        shutil.rmtree(root / dirs[later])
    (root / "results.sqlite").unlink()

    module, attr = STAGE_FUNCTIONS[stage.split("/")[0]]

    def ctrl_c(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(module, attr, ctrl_c)
    rc, out, err = _swaap(*ARGV, "--root", str(root))
    assert rc == 130
    assert err.strip().splitlines()[-1] == (
        f"interrupted at stage {stage}; re-run the same command to resume"
    ), err
    assert "Traceback" not in err
    assert list(_log(out, "done")) == STAGES[:i] and list(_log(out, "running")) == [stage]
    assert not (root / dirs[stage] / "done.json").exists()

    monkeypatch.undo()
    rc, out, err = _swaap(*ARGV, "--root", str(root))
    assert rc == 0, err
    assert list(_log(out, "done")) == STAGES[:i]  # finished stages are skipped
    assert _log(out, "running") == {s: dirs[s] for s in STAGES[i:]}  # the same directories
    got = _returns(root)
    assert got.keys() == rows.keys()
    for k, (ret, dd) in rows.items():
        assert got[k][0] == pytest.approx(ret, rel=1e-6) and got[k][1] == pytest.approx(dd), k


def test_interrupt_outside_a_stage_has_the_generic_message(fast_stages, tmp_path, monkeypatch):
    import swaap.zoo

    def ctrl_c(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(swaap.zoo, "resolve_checkpoint", ctrl_c)
    rc, _, err = _swaap(*ARGV, "--root", str(tmp_path / "root"))
    assert rc == 130 and "interrupted: swaap run stopped" in err and "Traceback" not in err


# ------------------------------------------------------------------------------ 6. corrupted stages
@pytest.mark.parametrize(
    "stage, file, damage, match",
    [
        ("finetune/clean", "model.pt", "flip", "changed since the stage wrote it"),
        ("data", "D.pt", "delete", "is missing"),
        ("eval/clean", "done.json", "garbage", "is unreadable"),
    ],
)
def test_corrupted_finished_stage_names_the_file_and_the_fix(
    finished, tmp_path, stage, file, damage, match
):
    src, dirs, rows = finished
    root = tmp_path / "root"
    shutil.copytree(src, root)
    path = root / dirs[stage] / file
    if damage == "flip":
        blob = bytearray(path.read_bytes())
        blob[len(blob) // 2] ^= 0xFF
        path.write_bytes(bytes(blob))
    elif damage == "delete":
        path.unlink()
    else:
        path.write_text("{not json")
    rc, out, err = _swaap(*ARGV, "--root", str(root))
    line = _error_line(err)
    assert rc == 2 and str(path) in line and match in line, line
    assert f"delete {root / dirs[stage]} and re-run the same command to redo that stage" in line
    assert not _log(out, "running")  # nothing was redone or built on it
    if damage == "flip":  # following the advice redoes that stage only
        shutil.rmtree(root / dirs[stage])
        rc, out, err = _swaap(*ARGV, "--root", str(root))
        assert rc == 0, err
        assert list(_log(out, "running")) == [stage]
        assert _returns(root).keys() == rows.keys()


def test_done_json_records_checksums_and_old_records_without_them_still_resume(finished, tmp_path):
    src, dirs, _ = finished
    rec = json.loads((src / dirs["finetune/clean"] / "done.json").read_text())
    assert set(rec["sha256"]) >= {"model.pt"} and len(rec["sha256"]["model.pt"]) == 64
    assert "config.json" not in rec["sha256"]
    root = tmp_path / "root"
    shutil.copytree(src, root)
    for d in dirs.values():  # done.json as written before checksums were recorded
        done = root / d / "done.json"
        rec = json.loads(done.read_text())
        del rec["sha256"]
        done.write_text(json.dumps(rec))
    rc, out, err = _swaap(*ARGV, "--root", str(root))
    assert rc == 0, err
    assert list(_log(out, "done")) == STAGES and not _log(out, "running")
