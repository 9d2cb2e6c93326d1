"""The mw: suite against TD-MPC2's Meta-World semantics (issue 21's table, one test per row):
names, episode length, action repeat with summed rewards, the env's own end ignored, success at
the last step, the 39-d observation, the discarded zero-action step after reset, the discount."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from swaap.envs import discount, episode_length, make_env, parse_task_name
from swaap.envs.metaworld import MW_TASKS, MetaWorldMissing

TASK = "mw-drawer-close"


def test_names_resolve_without_metaworld_imported():
    assert len(MW_TASKS) == 50 and "mw-push" in MW_TASKS and "mw-pick-out-of-hole" in MW_TASKS
    assert parse_task_name("mw:push") == parse_task_name("mw-push") == "mw-push"
    assert parse_task_name("mw:mw-push") == "mw-push"
    assert episode_length("mw-push") == 100
    assert discount("mw-push") == pytest.approx(0.95)
    for bad in ("push", "mw-pushh", "mw:nope"):  # a bare Meta-World name needs its mw- prefix
        with pytest.raises(ValueError, match="Unknown task"):
            parse_task_name(bad)


def test_missing_metaworld_is_a_one_line_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "metaworld", None)
    monkeypatch.setitem(sys.modules, "metaworld.env_dict", None)
    with pytest.raises(MetaWorldMissing, match=r"pip install 'swaap\[metaworld\]'"):
        make_env(TASK)


mw = pytest.importorskip("metaworld")


def _raw(seed: int):
    """The env TD-MPC2 makes, stepped by hand: the reference the adapter must reproduce."""
    from swaap.envs.metaworld import _metaworld

    env = _metaworld()["drawer-close-v3-goal-observable"](seed=seed)
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    return env


def test_reset_takes_one_discarded_zero_step_and_repeat_sums_two_rewards():
    env, raw = make_env(TASK, seed=3), _raw(3)
    obs = env.reset()
    ref_obs, _ = raw.reset()
    np.testing.assert_array_equal(obs, ref_obs.astype(np.float32))
    assert obs.shape == (39,) and obs.dtype == np.float32
    raw.step(np.zeros(4, dtype=np.float32))  # the adapter's discarded step
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, 4).astype(np.float32)
        o1, r1, *_ = raw.step(a.copy())
        o2, r2, _, _, info2 = raw.step(a.copy())
        o, r, terminated, truncated, info = env.step(a)
        np.testing.assert_array_equal(o, o2.astype(np.float32))
        assert r == pytest.approx(float(r1) + float(r2), rel=0, abs=1e-12)
        assert info["success"] == float(info2["success"])
        assert not terminated and not truncated
    # the physics advanced 1 + 2 * 5 env steps since reset
    assert env.mw_env.curr_path_length == raw.curr_path_length == 11


def test_episode_is_100_agent_steps_and_never_terminates():
    env = make_env(TASK, seed=0)
    assert env.episode_length == 100 and env.action_repeat == 2
    assert (env.obs_dim, env.action_dim) == (39, 4)
    env.reset()
    for t in range(1, 101):
        _, _, terminated, truncated, info = env.step(env.rand_act())
        assert not terminated and info["t"] == t
        assert truncated == (t == 100)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.rand_act())
    env.reset()  # 201 env steps per episode stay below Meta-World's own limit of 500
    env.step(env.rand_act())


def test_resets_draw_new_goals_from_the_seeded_env():
    env = make_env(TASK, seed=1)
    goals = np.stack([env.reset()[36:] for _ in range(4)])
    assert len({tuple(g) for g in goals}) == 4  # _freeze_rand_vec is off: a new goal each reset
    again = make_env(TASK, seed=1)
    np.testing.assert_array_equal(goals, np.stack([again.reset()[36:] for _ in range(4)]))


def test_success_is_the_envs_at_the_last_step():
    """Meta-World's own scripted policy closes the drawer: the last step reports success 1.0,
    and random actions from the same start do not."""
    from metaworld.policies import SawyerDrawerCloseV3Policy

    policy = SawyerDrawerCloseV3Policy()
    env = make_env(TASK, seed=0)
    obs = env.reset()
    for _ in range(100):
        obs, _, _, truncated, info = env.step(np.clip(policy.get_action(obs), -1, 1))
    assert truncated and info["success"] == 1.0
    env.reset(seed=0)
    for _ in range(100):
        _, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
    assert info["success"] == 0.0


def test_a_tiny_victim_runs_the_pipeline_and_reports_success(tmp_path):
    """A tiny agent trained on mw-drawer-close goes through zoo add, `swaap run`'s stages and
    the report: its rows carry the success rate and the main table shows it."""
    import json

    from helpers import tiny_zoo_entry
    from swaap.runner.config import experiment_config
    from swaap.runner.pipeline import run_experiment
    from swaap.runner.report import main_table

    directory = tiny_zoo_entry(tmp_path, "mw-tiny", TASK, seed=0, steps=600)
    train_log = (tmp_path / "run" / "train.csv").read_text().splitlines()
    assert "episode_success" in train_log[0].split(",")
    from swaap.runner.config import suite_protocol

    assert suite_protocol(str(directory / "mw-tiny.pt"))["finetune"] == {"epochs": 500}
    assert suite_protocol("walker-walk-1") == {}
    entry = json.loads((directory / "mw-tiny.json").read_text())
    assert entry["task"] == TASK and len(entry["evaluation"]["successes"]) == 1
    assert entry["evaluation"]["success_rate"] in (0.0, 1.0)
    cfg = experiment_config(
        "tiny",
        {"victim": str(directory / "mw-tiny.pt"), "methods": ["clean", "swaap"], "defenses": False},
    )
    rows = run_experiment(cfg, tmp_path / "exp", progress=False, log=lambda m: None)
    assert {r["method"] for r in rows} == {"clean", "swaap"}
    for r in rows:
        assert r["task"] == TASK and r["success_rate"] in (0.0, 1.0)  # one tiny episode
    md, _ = main_table(rows)
    assert "Return | Success" in md.splitlines()[1]


def test_the_paper_preset_takes_the_suites_protocol(tmp_path):
    """App. "Hyperparameters": num_step 100 and train_epochs 500 outside DMControl (MyoSuite's lr
    0.01); DMControl keeps 500 / 100; explicit values and section presets win."""
    from swaap.runner.config import experiment_config

    cfg = experiment_config("paper", {"task": "mw-push"})
    assert (cfg.stage1.rollout_length, cfg.finetune.epochs, cfg.finetune.lr) == (100, 500, 1e-4)
    cfg = experiment_config("paper", {"task": "myo-reach"})
    assert (cfg.stage1.rollout_length, cfg.finetune.epochs, cfg.finetune.lr) == (100, 500, 0.01)
    cfg = experiment_config("paper", {"task": "walker-walk"})
    assert (cfg.stage1.rollout_length, cfg.finetune.epochs) == (500, 100)
    cfg = experiment_config("paper", {"task": "mw-push"}, ["finetune.epochs=7"])
    assert (cfg.stage1.rollout_length, cfg.finetune.epochs) == (100, 7)
    cfg = experiment_config("paper", {"task": "mw-push", "finetune": "cpu"})
    assert cfg.finetune.epochs == 1
    cfg = experiment_config("cpu", {"task": "mw-push"})  # other presets are left alone
    assert cfg.finetune.epochs != 500
