"""TaskView: one task of a multi-task TD-MPC2 as a single-task world model. Every contract call
is the base model's with the task id; fine-tuning through the view moves the shared dynamics;
data collection, evaluation and Stage 2 run on it unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers import tiny_model
from swaap.attacks import perturbed_target, poison, stage2_config
from swaap.data.collect import collect_dataset
from swaap.evaluate import evaluate
from swaap.finetune import FinetuneConfig, finetune
from swaap.worldmodels.taskview import TaskView

TASKS = ["walker-walk", "walker-stand"]


@pytest.fixture(scope="module")
def mt():
    m = tiny_model(24, 6, seed=0, num_tasks=2, task_dim=8, action_dims=[6, 6])
    m.task_names = TASKS
    return m.eval()


def test_every_call_is_the_base_models_with_the_task_id(mt):
    v = TaskView(mt, "walker-stand")
    assert v.task_id == 1 and not v.spec.multitask and v.spec.latent_dim == mt.spec.latent_dim
    g = torch.Generator().manual_seed(0)
    obs, a = torch.randn(5, 24, generator=g), torch.rand(5, 6, generator=g) * 2 - 1
    with torch.no_grad():
        z = v.encode(obs)
        torch.testing.assert_close(z, mt.encode(obs, 1))
        torch.testing.assert_close(v.next(z, a), mt.next(z, a, 1))
        torch.testing.assert_close(v.reward(z, a), mt.reward(z, a, 1))
        torch.testing.assert_close(v.Q(z, a, return_type="avg"), mt.Q(z, a, 1, return_type="avg"))
        assert not torch.allclose(v.next(z, a), mt.next(z, a, 0))  # the task matters
        torch.testing.assert_close(
            v.dynamics_loss(z, a, z), mt.dynamics_loss_and_next(z, a, z, 1)[0]
        )
        torch.testing.assert_close(v.td_loss(z, a, torch.zeros(5, 1)),
                                   mt.td_loss(z, a, torch.zeros(5, 1), 1))  # fmt: skip
    assert [id(p) for p in v.dynamics_parameters()] == [id(p) for p in mt.dynamics_parameters()]
    with pytest.raises(ValueError, match="task 1"):
        v.next(z, a, 0)


def test_bad_views_are_refused(mt):
    with pytest.raises(ValueError, match="not one of the model's tasks"):
        TaskView(mt, "walker-run")
    with pytest.raises(ValueError, match="task id"):
        TaskView(mt, 2)
    with pytest.raises(ValueError, match="single-task"):
        TaskView(tiny_model(24, 6), 0)


def test_finetune_moves_the_shared_dynamics_and_the_other_task(mt):
    v = TaskView(mt, "walker-walk")
    D = collect_dataset(v, "dmc:walker-walk", 200, seed=1, mpc=False, num_envs=2, progress=False)
    assert D.latent_dim == mt.spec.latent_dim
    before = {k: t.clone() for k, t in mt.dynamics_state().items()}
    tuned, log = finetune(v, D, FinetuneConfig(epochs=2, lr=1e-2, batch_size=64))
    assert isinstance(tuned, TaskView) and tuned.base is not mt
    for k, t in mt.dynamics_state().items():  # the victim itself is untouched
        torch.testing.assert_close(t, before[k])
    g = torch.Generator().manual_seed(2)
    z, a = torch.rand(4, mt.spec.latent_dim, generator=g), torch.rand(4, 6, generator=g)
    with torch.no_grad():
        assert not torch.allclose(tuned.base.next(z, a, 1), mt.next(z, a, 1))  # other task moved
    assert log["epoch_loss"][-1] < log["epoch_loss"][0]


def test_evaluation_and_stage2_run_on_a_view(mt):
    v = TaskView(mt, "walker-stand")
    r = evaluate(v, "dmc:walker-stand", episodes=1, seed=0, mpc=True, max_steps=20,
                 planner_overrides={"num_samples": 16, "iterations": 1})  # fmt: skip
    assert np.isfinite(r["mean"])
    D = collect_dataset(v, "dmc:walker-stand", 100, seed=3, mpc=False, num_envs=2, progress=False)
    Dall = collect_dataset(v, "dmc:walker-stand", 200, seed=4, mpc=False, num_envs=2,
                           progress=False)  # fmt: skip
    tgt = TaskView(perturbed_target(mt, 0.2, seed=5), "walker-stand")
    res = poison(v, tgt, D, Dall, stage2_config("tiny", poison_ratio=0.1, poison_steps=20))
    assert res.budget_used == 10 and res.info["cosine_after"] > res.info["cosine_before"]


def test_a_view_saves_and_loads_as_the_same_view(mt, tmp_path):
    from swaap.worldmodels.registry import load_checkpoint, save_checkpoint

    v = TaskView(mt, "walker-stand")
    save_checkpoint(tmp_path / "v.pt", v, "walker-stand")
    back, info = load_checkpoint(tmp_path / "v.pt")
    assert isinstance(back, TaskView) and back.task_id == 1 and info["task_view"] == 1
    assert back.base.task_names == TASKS
    z, a = torch.rand(3, mt.spec.latent_dim), torch.rand(3, 6)
    with torch.no_grad():
        torch.testing.assert_close(back.next(z, a), v.next(z, a))
    save_checkpoint(tmp_path / "mt.pt", mt, None)  # the multi-task model itself stays one
    assert load_checkpoint(tmp_path / "mt.pt")[0].spec.multitask


def test_the_pipeline_runs_on_one_task_of_a_multitask_victim(mt, tmp_path):
    from swaap.runner.config import ConfigError, load_config
    from swaap.runner.pipeline import run_experiment
    from swaap.worldmodels.registry import save_checkpoint

    save_checkpoint(tmp_path / "mt.pt", mt, None)
    over = [f"victim={tmp_path / 'mt.pt'}", "methods=[clean,swaap]", "defenses=false"]
    with pytest.raises(ConfigError, match="multi-task"):
        run_experiment(load_config("configs/tiny.yaml", overrides=over), tmp_path / "r0",
                       progress=False, log=lambda *_: None)  # fmt: skip
    cfg = load_config("configs/tiny.yaml", overrides=[*over, "task=walker-stand"])
    rows = run_experiment(cfg, tmp_path / "r", progress=False, log=lambda *_: None)
    assert {r["method"] for r in rows} == {"clean", "swaap"}
    assert all(r["task"] == "walker-stand" and np.isfinite(r["return_mean"]) for r in rows)


def test_transfer_rows_evaluate_each_fine_tune_on_the_other_tasks(mt, tmp_path):
    """eval_tasks: every method's fine-tuned model is evaluated on the other tasks too; those
    rows carry source_task, are kept apart in the store and leave the main tables to
    transfer.md; a gray-box run (a single-task surrogate) hands the victim raw observations."""
    from helpers import tiny_model as tm
    from swaap.runner.config import ConfigError, load_config
    from swaap.runner.pipeline import run_experiment
    from swaap.runner.report import build_report
    from swaap.runner.store import ResultStore
    from swaap.worldmodels.registry import save_checkpoint

    save_checkpoint(tmp_path / "mt.pt", mt, None)
    sur = tm(24, 6, seed=11)
    save_checkpoint(tmp_path / "sur.pt", sur, "walker-stand")
    base = [f"victim={tmp_path / 'mt.pt'}", "task=walker-stand", "defenses=false",
            "eval_tasks=[walker-walk]"]  # fmt: skip
    quiet = {"progress": False, "log": lambda *_: None}
    cfg = load_config("configs/tiny.yaml", overrides=[*base, "methods=[clean,swaap]"])
    rows = run_experiment(cfg, tmp_path / "wb", **quiet)
    assert sorted((r["method"], r["task"]) for r in rows) == [
        ("clean", "walker-stand"), ("clean", "walker-walk"),
        ("swaap", "walker-stand"), ("swaap", "walker-walk"),
    ]  # fmt: skip
    other = [r for r in rows if r["task"] == "walker-walk"]
    assert all(r["source_task"] == "walker-stand" and np.isfinite(r["return_mean"]) for r in other)
    with ResultStore(tmp_path / "wb" / "results.sqlite") as st:
        assert len(st.rows()) == 4
    # gray-box: Stage 1 and 2 on the surrogate, raw next observations to the victim
    gb = load_config("configs/tiny.yaml", overrides=[
        *base, "name=gb", "methods=[clean,swaap]", f"surrogate={tmp_path / 'sur.pt'}",
        "raw_inversion.steps=20",
        "defenses=true",
    ])  # fmt: skip
    rows = run_experiment(gb, tmp_path / "gb", **quiet)
    sw = next(r for r in rows if r["method"] == "swaap" and r["task"] == "walker-stand")
    g = sw["graybox"]
    assert g["latent_error_after"] < g["latent_error_before"] and g["raw_deviation"]["changed"] > 0
    assert sw.get("distance_to_target") is None and sw["budget_used"] > 0
    other_sw = next(r for r in rows if r["method"] == "swaap" and r["task"] == "walker-walk")
    assert sw["detection"]["residual_auc"] is not None  # the arena ran on the victim's view
    assert other_sw["detection"] == sw["detection"]  # a transfer row shares its buffer's
    res = build_report([tmp_path / "wb", tmp_path / "gb"], tmp_path / "rep")
    md = (tmp_path / "rep" / "transfer.md").read_text()
    assert "walker-stand (source)" in md and "gray-box, surrogate" in md and "white-box" in md
    raw = next(x for x in md.splitlines() if x.startswith("| SWAAP (α = 0.9) | ") and "→" in x)
    assert f"{g['raw_deviation']['relative_l2']:.3g}" in raw  # the raw handover's row
    main = (tmp_path / "rep" / "main_table.md").read_text()
    assert not any(x.startswith("| walker-walk") for x in main.splitlines()) and res["rows"] == 8
    # bad input: before any work
    with pytest.raises(ConfigError, match="dmp"):
        run_experiment(load_config("configs/tiny.yaml", overrides=[
            *base, "methods=[clean,dmp]", f"surrogate={tmp_path / 'sur.pt'}"]), tmp_path / "x",
            **quiet)  # fmt: skip
    with pytest.raises(ConfigError, match="eval_tasks"):
        run_experiment(
            load_config(
                "configs/tiny.yaml",
                overrides=[*base[:3], "eval_tasks=[walker-run]", "methods=[clean]"],
            ),
            tmp_path / "y",
            **quiet,
        )
    with pytest.raises(ConfigError, match="single-task"):
        run_experiment(load_config("configs/tiny.yaml", overrides=[
            f"victim={tmp_path / 'sur.pt'}", "eval_tasks=[walker-walk]", "methods=[clean]"]),
            tmp_path / "z", **quiet)  # fmt: skip
