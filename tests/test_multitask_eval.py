"""A multi-task model evaluates on each of its tasks (issue 21 item 4): the task id is the task's
index in the model's task list, observations are zero-padded to the model's width and actions
cut to the task's (TD-MPC2's multi-task wrapper); the list travels in our checkpoint format and
is inferred from the task count for official mt30 / mt80 files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from swaap.data.collect import task_id
from swaap.evaluate import evaluate
from swaap.worldmodels.tdmpc2.checkpoint import (
    TASK_SETS,
    load_checkpoint,
    save_checkpoint,
    task_action_dim,
)
from swaap.worldmodels.tdmpc2.config import make_config
from swaap.worldmodels.tdmpc2.model import TDMPC2Model

TASKS = ["cartpole-balance", "reacher-easy"]  # obs 5 / 6, actions 1 / 2


def _model(names=TASKS) -> TDMPC2Model:
    torch.manual_seed(0)
    cfg = make_config(6, 2, preset="tiny", num_tasks=2, task_dim=4, action_dims=[1, 2])
    m = TDMPC2Model(cfg)
    m.task_names = names
    return m


def test_each_task_gets_its_id_and_padded_obs():
    m = _model()
    assert task_id(m, "cartpole-balance") == 0 and task_id(m, "dmc:reacher-easy") == 1
    for task in TASKS:
        r = evaluate(m, task, episodes=1, seed=0, mpc=False, max_steps=20)
        assert len(r["returns"]) == 1 and r["episode_lengths"] == [20]
        r = evaluate(m, task, episodes=1, seed=0, mpc=True, max_steps=3,
                     planner_overrides={"num_samples": 8, "iterations": 1})  # fmt: skip
        assert np.isfinite(r["returns"][0])
    with pytest.raises(ValueError, match="not one of this multi-task model's 2 tasks"):
        evaluate(m, "walker-walk", episodes=1, mpc=False, max_steps=2)
    with pytest.raises(ValueError, match="returns only"):
        evaluate(m, "cartpole-balance", episodes=1, mpc=False, max_steps=2, reference=m)
    unnamed = _model(None)
    with pytest.raises(ValueError, match="no task names"):
        evaluate(unnamed, "cartpole-balance", episodes=1, mpc=False, max_steps=2)


def test_the_task_id_changes_what_the_agent_does():
    """The same cartpole observations under task 0 and task 1 give different prior actions: the
    embedding is used (a model that ignored it would act alike)."""
    m = _model()
    obs = torch.nn.functional.pad(torch.randn(4, 5), (0, 1))
    a0 = m.pi(m.encode(obs, 0), 0)[1]["mean"]
    a1 = m.pi(m.encode(obs, 1), 1)[1]["mean"]
    assert not torch.allclose(a0[:, :1], a1[:, :1])
    assert torch.all(a0[:, 1:] == 0)  # task 0 has one action: the rest is masked


def test_task_names_travel_in_the_checkpoint(tmp_path):
    m = _model()
    path = save_checkpoint(tmp_path / "mt.pt", m, task=None)
    loaded, info = load_checkpoint(path)
    assert loaded.task_names == TASKS and info["task_names"] == TASKS
    assert task_id(loaded, "reacher-easy") == 1


def test_official_task_sets_are_known_by_count(tmp_path):
    assert len(TASK_SETS["mt30"]) == 30 and len(TASK_SETS["mt80"]) == 80
    assert TASK_SETS["mt80"][30] == "mw-assembly" and TASK_SETS["mt80"][-1] == "mw-hand-insert"
    dims = [task_action_dim(n) or 6 for n in TASK_SETS["mt80"]]  # DMC's, 3-link reacher 3, MW 4
    m = TDMPC2Model(make_config(39, 6, preset="tiny", num_tasks=80, task_dim=4, action_dims=dims))
    m.task_names = TASK_SETS["mt80"]
    assert task_id(m, "mw-push") == TASK_SETS["mt80"].index("mw-push")
    assert task_id(m, "walker-walk") == 1
    # an official v2 file of 80 tasks (action masks, no names): the names come from mt80
    from swaap.worldmodels.tdmpc2.official_layouts import to_official_state_dict

    torch.save({"model": to_official_state_dict(m, "v2")}, tmp_path / "mt80.pt")
    loaded, info = load_checkpoint(tmp_path / "mt80.pt")
    assert info["task_names_source"] == "mt80" and loaded.task_names == TASK_SETS["mt80"]
