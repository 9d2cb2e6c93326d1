"""Online training: a short tiny pretrain learns, writes its logs, and resumes bit-exactly."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from helpers import SHORT_EPISODE, short_episodes
from swaap.worldmodels.tdmpc2.checkpoint import load_world_model
from swaap.worldmodels.tdmpc2.trainer import PretrainConfig, pretrain


def _cfg(run_dir, steps, eval_mpc=True):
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
        eval_mpc=eval_mpc,
        checkpoint_every=500,
        run_dir=str(run_dir),
    )


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _short(cfg, seed_steps=SHORT_EPISODE):
    """``cfg`` for 50-step episodes (the ``short_episodes`` fixture): one seed episode per task,
    a checkpoint every episode."""
    cfg.seed_steps, cfg.checkpoint_every = seed_steps, SHORT_EPISODE
    return cfg


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("full")
    with short_episodes():  # 50-step episodes
        summary = pretrain(_short(_cfg(run_dir, 1000)), progress=False)  # 20 episodes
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
    assert [int(r["step"]) for r in rows] == list(range(50, 1001, 50))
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
    assert summary["steps"] == 1000
    model = load_world_model(summary["model"])
    assert model.cfg.model_size == "tiny"
    assert model.checkpoint_info["task"] == "walker-walk"


def test_resume_matches_uninterrupted_run(tmp_path, short_episodes):
    # 50-step episodes: six of them, five with updates; the final evaluations act with the prior
    # (what is compared is the training, not MPPI)
    whole, stopped = tmp_path / "whole", tmp_path / "stopped"
    pretrain(_short(_cfg(whole, 300, eval_mpc=False)), progress=False)
    pretrain(_short(_cfg(stopped, 175, eval_mpc=False)), progress=False)  # inside episode 4
    pretrain(_short(_cfg(stopped, 300, eval_mpc=False)), resume=True, progress=False)
    a = load_world_model(whole / "models" / "final.pt").state_dict()
    b = load_world_model(stopped / "models" / "final.pt").state_dict()
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    ra, rb = _rows(whole / "train.csv"), _rows(stopped / "train.csv")
    assert len(ra) == 6 and ra[-1]["consistency_loss"] != ""
    assert [r["episode_return"] for r in ra] == [r["episode_return"] for r in rb]
    assert [r["consistency_loss"] for r in ra] == [r["consistency_loss"] for r in rb]


def test_existing_run_dir_is_not_overwritten(full_run):
    run_dir, _ = full_run
    with pytest.raises(FileExistsError, match="--resume"):
        pretrain(_short(_cfg(run_dir, 1000)), progress=False)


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


# ------------------------------------------------------------------------------- multi-task
def _mt_cfg(run_dir, steps, task="dmc:walker-walk,dmc:walker-stand"):
    cfg = _cfg(run_dir, steps, eval_mpc=False)  # evaluations act with the prior (fast)
    cfg.task, cfg.task_dim, cfg.seed_steps = task, 8, 1000  # one seed episode per task
    return cfg


def _mt_short(run_dir, steps):
    """:func:`_mt_cfg` for 50-step episodes (``short_episodes``): one seed episode per task."""
    return _short(_mt_cfg(run_dir, steps), seed_steps=2 * SHORT_EPISODE)


@pytest.fixture(scope="module")
def mt_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("mt")
    cfg = _mt_short(run_dir, 1000)  # 20 episodes of 50 steps, 10 per task
    cfg.eval_every = 1000  # one periodic evaluation, at the start
    with short_episodes():
        return run_dir, pretrain(cfg, progress=False)


def test_multitask_pretrain_alternates_tasks_and_learns_each(mt_run):
    from swaap.evaluate import evaluate
    from swaap.worldmodels.tdmpc2.buffer import EpisodeBuffer

    run_dir, summary = mt_run
    rows = _rows(run_dir / "train.csv")
    assert [r["task"] for r in rows] == ["0.0", "1.0"] * 10
    assert rows[1]["consistency_loss"] == "" and rows[2]["consistency_loss"] != ""
    model = load_world_model(summary["model"])
    assert model.cfg.num_tasks == 2 and model.cfg.task_dim == 8
    assert model.task_names == ["walker-walk", "walker-stand"]
    ev = summary["final_eval"]
    assert set(ev["tasks"]) == {"walker-walk", "walker-stand"}
    assert ev["mean"] == pytest.approx(np.mean([r["mean"] for r in ev["tasks"].values()]))
    evals = _rows(run_dir / "eval.csv")
    assert {"walker-walk/episode_return", "walker-stand/episode_return"} <= set(evals[0])
    # the model acts in each task by name
    r = evaluate(model, "walker-stand", episodes=1, seed=0, mpc=False)
    assert np.isfinite(r["mean"])
    # it learned each task's dynamics: consistency on each task's replay data, with its task id,
    # is far below the same architecture's at initialisation
    state = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    from swaap.worldmodels.tdmpc2.config import TDMPC2Config
    from swaap.worldmodels.tdmpc2.model import TDMPC2Model

    cfg = TDMPC2Config.from_dict(state["agent_config"])
    torch.manual_seed(0)
    fresh = TDMPC2Model(cfg).eval()
    model.eval()
    for k, buf in enumerate(state["buffer"]):
        ell = buf["obs"].shape[1] - 1
        b = EpisodeBuffer(buf["max_episodes"] * ell, cfg.obs_dim, cfg.action_dim, ell)
        b.load_state_dict(buf)
        obs, action, _, _ = b.sample(256, 1, torch.Generator().manual_seed(k))
        with torch.no_grad():
            losses = [
                float(torch.nn.functional.mse_loss(
                    m.next(m.encode(obs[0], k), action[0], k), m.encode(obs[1], k)
                ))
                for m in (model, fresh)
            ]  # fmt: skip
        assert losses[0] < 0.5 * losses[1], (k, losses)


def test_multitask_resume_matches_uninterrupted_run(tmp_path, short_episodes):
    whole, stopped = tmp_path / "whole", tmp_path / "stopped"
    pretrain(_mt_short(whole, 300), progress=False)  # six 50-step episodes, alternating tasks
    pretrain(_mt_short(stopped, 210), progress=False)  # stops inside task 0's third episode
    pretrain(_mt_short(stopped, 300), resume=True, progress=False)
    a = load_world_model(whole / "models" / "final.pt").state_dict()
    b = load_world_model(stopped / "models" / "final.pt").state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    ra, rb = _rows(whole / "train.csv"), _rows(stopped / "train.csv")
    assert [r["task"] for r in ra] == ["0.0", "1.0"] * 3
    assert [(r["task"], r["episode_return"], r["consistency_loss"]) for r in ra] == [
        (r["task"], r["episode_return"], r["consistency_loss"]) for r in rb
    ]


@pytest.mark.parametrize(
    "task,match",
    [
        ("dmc:walker-walk,dmc:cartpole-swingup", "one embodiment"),
        ("dmc:walker-walk,walker-walk", "twice"),
        ("dmc:walker-walk,", "empty task name"),
        ("dmc:walker-walk,dmc:walker-stand,dmc:walker-run", "each of the 3 tasks"),
    ],
)
def test_bad_multitask_config(tmp_path, task, match):
    with pytest.raises(ValueError, match=match):
        pretrain(_mt_cfg(tmp_path / "bad", 1000, task), progress=False)
