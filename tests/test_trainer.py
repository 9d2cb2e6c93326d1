"""Online training: a short tiny pretrain learns, writes its logs, and resumes bit-exactly."""

from __future__ import annotations

import csv

import pytest
import torch

from swaap.worldmodels.tdmpc2.checkpoint import load_world_model
from swaap.worldmodels.tdmpc2.trainer import PretrainConfig, pretrain


def _cfg(run_dir, steps):
    return PretrainConfig(
        task="dmc:walker-walk",
        model_size="tiny",
        preset="tiny",
        steps=steps,
        seed=3,
        mpc=False,
        seed_steps=500,
        eval_every=0,
        eval_episodes=1,
        checkpoint_every=500,
        run_dir=str(run_dir),
    )


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("full")
    summary = pretrain(_cfg(run_dir, 2500), progress=False)
    return run_dir, summary


@torch.no_grad()
def _losses_on_buffer(run_dir, model):
    from swaap.worldmodels.tdmpc2.buffer import EpisodeBuffer
    from swaap.worldmodels.tdmpc2.config import TDMPC2Config
    from swaap.worldmodels.tdmpc2.model import TDMPC2Model

    state = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    cfg = TDMPC2Config.from_dict(state["agent_config"])
    buf = state["buffer"]
    buffer = EpisodeBuffer(
        10**6, cfg.obs_dim, cfg.action_dim, episode_length=buf["obs"].shape[1] - 1
    )
    buffer.load_state_dict(buf)
    obs, action, reward, _ = buffer.sample(512, cfg.horizon, torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    out = []
    for m in (model, TDMPC2Model(cfg)):
        m.eval()
        zs = m.encode(obs)
        z, cons, rew = zs[0], 0.0, 0.0
        for t in range(cfg.horizon):
            rew += float(m.two_hot.soft_ce(m.reward_logits(z, action[t]), reward[t]).mean())
            z = m.next(z, action[t])
            cons += float(torch.nn.functional.mse_loss(z, zs[t + 1]))
        out.append({"consistency": cons, "reward": rew})
    return out


def test_pretrain_lowers_consistency_loss_and_logs(full_run):
    run_dir, summary = full_run
    rows = _rows(run_dir / "train.csv")
    assert [int(r["step"]) for r in rows] == list(range(500, 2501, 500))
    assert rows[0]["consistency_loss"] == ""  # seed episode: no updates yet
    for key in ("consistency_loss", "reward_loss"):
        assert float(rows[-1][key]) > 0
    # it learned: on the run's own replay data the trained model's consistency and reward losses
    # are far below those of the same architecture freshly initialised (the logged per-episode
    # means follow a moving buffer, so their trend differs from CPU to CPU)
    trained, fresh = _losses_on_buffer(run_dir, load_world_model(summary["model"]))
    for key in ("consistency", "reward"):
        assert trained[key] < 0.5 * fresh[key], (key, trained, fresh)
    for key in ("value_loss", "pi_loss", "episode_return", "grad_norm"):
        assert rows[-1][key] != ""
    assert (run_dir / "config.json").exists()
    assert (run_dir / "eval.csv").exists()
    assert list((run_dir / "tb").iterdir())
    assert summary["steps"] == 2500
    model = load_world_model(summary["model"])
    assert model.cfg.model_size == "tiny"
    assert model.checkpoint_info["task"] == "walker-walk"


def test_resume_matches_uninterrupted_run(tmp_path):
    whole, stopped = tmp_path / "whole", tmp_path / "stopped"
    pretrain(_cfg(whole, 1000), progress=False)
    pretrain(_cfg(stopped, 750), progress=False)  # "stops" at step 750, inside an episode
    pretrain(_cfg(stopped, 1000), resume=True, progress=False)
    a = load_world_model(whole / "models" / "final.pt").state_dict()
    b = load_world_model(stopped / "models" / "final.pt").state_dict()
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    ra, rb = _rows(whole / "train.csv"), _rows(stopped / "train.csv")
    assert [r["episode_return"] for r in ra] == [r["episode_return"] for r in rb]
    assert [r["consistency_loss"] for r in ra] == [r["consistency_loss"] for r in rb]


def test_existing_run_dir_is_not_overwritten(full_run):
    run_dir, _ = full_run
    with pytest.raises(FileExistsError, match="--resume"):
        pretrain(_cfg(run_dir, 2500), progress=False)


def test_resume_without_checkpoint_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        pretrain(_cfg(tmp_path / "nothing", 1000), resume=True, progress=False)


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("task", "dmc:walker-wlak", "walker-walk"),
        ("steps", 0, "steps"),
        ("seed_steps", 100, "shorter than one episode"),
    ],
)
def test_bad_pretrain_config(tmp_path, field, value, match):
    cfg = _cfg(tmp_path / "bad", 1000)
    setattr(cfg, field, value)
    with pytest.raises(ValueError, match=match):
        pretrain(cfg, progress=False)


def test_export_model_from_last_checkpoint(full_run, tmp_path):
    from swaap.worldmodels.tdmpc2.trainer import export_model

    run_dir, summary = full_run
    out = export_model(run_dir, tmp_path / "m.pt")
    exported = load_world_model(out)
    final = load_world_model(summary["model"])  # the last checkpoint is at the final step
    for (k, a), b in zip(exported.state_dict().items(), final.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    with pytest.raises(FileExistsError):
        export_model(run_dir, out)
