"""`swaap collect | poison | finetune | export` end to end on a tiny victim in the real env."""

from __future__ import annotations

import json

import pytest
import torch

from helpers import tiny_model
from swaap.attacks import perturbed_target
from swaap.cli import main
from swaap.data import TransitionDataset
from swaap.worldmodels.tdmpc2.checkpoint import load_world_model, save_checkpoint


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("stage2")
    model = tiny_model(24, 6, seed=0)
    save_checkpoint(d / "victim.pt", model, "walker-walk")
    save_checkpoint(d / "target.pt", perturbed_target(model, 0.2, seed=1), "walker-walk")
    for name, seed in (("D", 0), ("D_all", 100)):
        argv = ["collect", "--victim", str(d / "victim.pt"), "--transitions", "500", "--policy"]
        argv += ["prior", "--out", str(d / f"{name}.pt"), "--seed", str(seed)]
        assert main(argv) == 0
    return d


def test_collect_writes_dataset_with_manifest(files):
    data = TransitionDataset.load(files / "D.pt")
    assert len(data) == 500 and data.meta["policy"] == "prior"
    assert data.meta["random_action_prob"] == 0.03
    manifest = json.loads((files / "D.pt.json").read_text())
    assert len(manifest["sha256"]) == 64 and manifest["transitions"] == 500


def _poison_argv(files, out, *extra):
    return [
        "poison", "--victim", str(files / "victim.pt"), "--target", str(files / "target.pt"),
        "--data", str(files / "D.pt"), "--data-all", str(files / "D_all.pt"), "--out", str(out),
        *extra,
    ]  # fmt: skip


def test_poison_end_to_end_and_no_silent_overwrite(files, tmp_path, capsys):
    out = tmp_path / "run"
    argv = _poison_argv(files, out, "--steps", "5", "--finetune", "--epochs", "1")
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["budget_used"] == summary["budget"] == 50
    assert set(summary["target_distance"]) >= {"psi0", "finetuned_clean", "finetuned_poisoned"}
    pois = TransitionDataset.load(out / "poisoned.pt")
    assert int(pois.poisoned.sum()) == 50
    res = json.loads((out / "result.json").read_text())
    assert res["trace"]["step"][-1] == 5 and len(res["indices"]) == 50
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["stage2_config"]["stealth_weight"] == 0.9 and "git_revision" in cfg
    assert cfg["runtime"]["device"] == "cpu" and "cpu_model" in cfg["runtime"]
    load_world_model(out / "finetuned_poisoned.pt")
    # a second run into the same directory is refused
    assert main(argv) == 2
    assert "exists" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "msg"),
    [
        (["--poison-ratio", "0"], "poison_ratio"),
        (["--poison-ratio", "1.5"], "poison_ratio"),
        (["--stealth-weight", "2"], "stealth_weight"),
        (["--stealth-weight", "-0.1"], "stealth_weight"),
        (["--restarts", "0"], "restarts"),
        (["--method", "dmp-data", "--selection", "alignment"], "--selection alignment"),
        (["--stealth-reduction", "max"], "--stealth-reduction"),
        (["--selection", "worst"], "--selection"),
    ],
)
def test_poison_bad_input_fails_before_work(files, tmp_path, capsys, extra, msg):
    out = tmp_path / "bad"
    try:
        rc = main(_poison_argv(files, out, *extra))
    except SystemExit as e:  # argparse's own refusal of an unknown choice
        rc = e.code
    assert rc == 2
    assert msg in capsys.readouterr().err
    assert not out.exists()


def test_poison_rejects_data_of_another_task(files, tmp_path, capsys):
    other = tiny_model(5, 1, seed=0)  # e.g. a cartpole model
    save_checkpoint(tmp_path / "other.pt", other, "cartpole-swingup")
    argv = _poison_argv(files, tmp_path / "x")
    argv[argv.index("--victim") + 1] = str(tmp_path / "other.pt")
    assert main(argv) == 2
    assert "obs_dim" in capsys.readouterr().err


def test_baselines_and_finetune_cli(files, tmp_path, capsys):
    for method in ("swaap-random", "swaap-random-direct", "dmp-data"):
        steps = ["--steps", "3"] if method == "swaap-random" else []  # Stage 2: a few steps
        assert main(_poison_argv(files, tmp_path / method, "--method", method, *steps)) == 0
        s = json.loads(capsys.readouterr().out)
        assert s["method"] == method and s["budget_used"] == 50
    # SWAAP (Random) goes through Stage 2: it needs D_all, and says so before any work
    argv = _poison_argv(files, tmp_path / "no-dall", "--method", "swaap-random")
    i = argv.index("--data-all")
    assert main(argv[:i] + argv[i + 2 :]) == 2
    assert "--method swaap-random needs --data-all" in capsys.readouterr().err
    assert not (tmp_path / "no-dall").exists()
    argv = ["finetune", "--victim", str(files / "victim.pt"), "--data", str(files / "D.pt")]
    argv += ["--out", str(tmp_path / "ft.pt"), "--epochs", "2"]
    assert main(argv) == 0
    tuned = load_world_model(tmp_path / "ft.pt")
    victim = load_world_model(files / "victim.pt")
    assert not torch.equal(tuned._dynamics[0].weight, victim._dynamics[0].weight)
    assert torch.equal(tuned._pi[0].weight, victim._pi[0].weight)


def test_poison_refuses_a_target_of_another_task(files, tmp_path, capsys):
    model = load_world_model(files / "victim.pt")
    save_checkpoint(tmp_path / "t.pt", perturbed_target(model, 0.2, seed=1), "walker-run")
    argv = _poison_argv(files, tmp_path / "x")
    argv[argv.index("--target") + 1] = str(tmp_path / "t.pt")
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "task 'walker-run'" in err[0] and "walker-walk" in err[0]
    assert not (tmp_path / "x").exists()


def test_collect_with_fewer_samples_than_the_victims_elites(files, tmp_path):
    """--num-samples below the victim's num_elites (64 in TD-MPC2's configs) caps the elites
    instead of failing the planner's config check."""
    victim = load_world_model(files / "victim.pt")
    n = max(2, victim.cfg.num_elites // 2)
    argv = ["collect", "--victim", str(files / "victim.pt"), "--transitions", "20"]
    argv += ["--num-samples", str(n), "--num-envs", "2", "--out", str(tmp_path / "d.pt")]
    assert main(argv) == 0
    over = TransitionDataset.load(tmp_path / "d.pt").meta["planner_overrides"]
    assert over["num_samples"] == n and over["num_elites"] <= n
    assert main([*argv[:-1], str(tmp_path / "e.pt"), "--num-samples", "1"]) == 2
