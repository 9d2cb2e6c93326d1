"""The evaluation arena end to end on a tiny model: every defense's figures and tables."""

from __future__ import annotations

import json

import pytest

from helpers import tiny_model
from stage2_helpers import synthetic_dataset
from swaap.attacks import perturbed_target, swaap_random_direct
from swaap.attacks.pgd import PGDConfig, pgd_poison
from swaap.defenses.arena import ArenaConfig, run_arena


@pytest.fixture(scope="module")
def setup():
    m = tiny_model(10, 3, seed=0)
    clean = synthetic_dataset(m, 4, 25, seed=1)
    calibration = synthetic_dataset(m, 20, 25, seed=2)
    rnd = swaap_random_direct(m, clean, 0.2, 0.9, "top", 0).data
    pgd = pgd_poison(m, clean, PGDConfig(poison_ratio=0.2, epsilon=0.3, steps=3)).data
    return m, clean, calibration, {"random": rnd, "pgd": pgd}, perturbed_target(m, 0.2, seed=3)


def test_arena_reports_every_defense(setup, tmp_path):
    m, clean, cal, poisoned, target = setup
    cfg = ArenaConfig(finetune_epochs=2)
    rep = run_arena(m, clean, cal, poisoned, tmp_path, cfg, target=target, progress=False)
    assert set(rep["residual_filter"]) == {"random", "pgd"}
    for row in rep["cusum"]["rows"].values():
        assert 0.0 <= row["roc_auc"] <= 1.0 and row["n_poisoned_trajectories"] > 0
    assert rep["finetune_config"]["epochs"] == 2 and rep["finetune_config"]["seed"] == 0
    keys = set(rep["finetunes"])
    assert {"no-attack", "no-attack + TRIM", "pgd + TRIM", "pgd + perfect filter"} <= keys
    trim = rep["finetunes"]["random + TRIM"]
    assert trim["kept_fraction"] < 0.85 and trim["trim"]["beta"] == 0.2
    assert all("distance_to_target" in r for r in rep["finetunes"].values())
    for f in rep["figures"]:
        assert (tmp_path / f).stat().st_size > 0
    assert "cusum_roc.png" in rep["figures"]
    md = (tmp_path / "report.md").read_text()
    assert "## CUSUM" in md and "| pgd + TRIM |" in md
    assert json.loads((tmp_path / "report.json").read_text())["buffers"] == ["random", "pgd"]


def test_arena_finetunes_like_the_victim_unless_told_otherwise():
    from swaap.finetune import FinetuneConfig

    victim_ft = FinetuneConfig(epochs=1, batch_size=64, lr=3e-4, seed=7)
    assert ArenaConfig().finetune_config(victim_ft) == victim_ft
    over = ArenaConfig(finetune_epochs=2, finetune_horizon=3, seed=1).finetune_config(victim_ft)
    assert (over.epochs, over.horizon, over.seed) == (2, 3, 1)
    assert (over.batch_size, over.lr) == (64, 3e-4)  # the rest stays the victim's
    assert ArenaConfig().finetune_config() == FinetuneConfig()  # no victim config: the paper's
    with pytest.raises(ValueError, match="finetune_epochs"):
        ArenaConfig(finetune_epochs=0).validate()


def test_arena_bad_input(setup, tmp_path):
    m, clean, cal, poisoned, _ = setup
    with pytest.raises(ValueError, match="trim_beta"):
        ArenaConfig(trim_beta=1.0).validate()
    with pytest.raises(ValueError, match="at least one poisoned"):
        run_arena(m, clean, cal, {}, tmp_path)
    with pytest.raises(ValueError, match="task"):
        run_arena(m, clean, cal, poisoned, tmp_path, ArenaConfig(eval_episodes=1))


def test_cli_defend(setup, tmp_path, capsys):
    from swaap.cli import main
    from swaap.worldmodels.tdmpc2.checkpoint import save_checkpoint

    m, clean, cal, poisoned, _ = setup
    save_checkpoint(tmp_path / "v.pt", m, None)
    clean.save(tmp_path / "D.pt")
    cal.save(tmp_path / "Dall.pt")
    poisoned["pgd"].save(tmp_path / "pgd.pt")
    argv = [
        "defend", "--victim", str(tmp_path / "v.pt"), "--clean", str(tmp_path / "D.pt"),
        "--calibration", str(tmp_path / "Dall.pt"), "--poisoned", f"pgd={tmp_path / 'pgd.pt'}",
        "--finetune-epochs", "1", "--no-pca", "--out", str(tmp_path / "out"),
    ]  # fmt: skip
    assert main(argv) == 0
    assert "## CUSUM" in capsys.readouterr().out
    assert (tmp_path / "out" / "report.json").exists()
    rec = json.loads((tmp_path / "out" / "config.json").read_text())
    assert rec["runtime"]["device"] == "cpu" and "cpu_model" in rec["runtime"]
    assert main(argv) == 2  # never overwrites a finished report
    assert "--overwrite" in capsys.readouterr().err
    bad = [*argv[:-2], "--out", str(tmp_path / "o2")]
    bad[bad.index("--poisoned") + 1] = "pgd"
    assert main(bad) == 2
    assert "NAME=PATH" in capsys.readouterr().err
