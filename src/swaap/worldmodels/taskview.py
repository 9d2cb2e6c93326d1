"""One task of a multi-task world model, seen as a single-task one (issue 25).

A multi-task TD-MPC2 needs a task id in every call (its task embedding and action mask). The
attacks, the fine-tune, the data collection and the evaluation talk to a victim through the
:class:`~swaap.worldmodels.base.WorldModel` contract without one. :class:`TaskView` closes the
gap: it holds the multi-task model and one task id, and answers every contract call for that
task. Its parameters *are* the model's (nothing is copied), so a fine-tune through the view
moves the shared dynamics that every task uses: poisoning data of one task and evaluating the
others is the transfer question of the paper's gray-box appendix.

    mt = load_world_model("walker-mt.pt")            # task_names: walker-walk, walker-stand, ...
    walk = TaskView(mt, "walker-walk")               # a single-task world model
    tuned, log = finetune(walk, D)                   # a TaskView of the tuned multi-task copy
    evaluate(tuned.base, "walker-stand")             # the other task, same dynamics

The view is not a checkpoint format of its own: save its ``base`` (the multi-task model keeps
its ``task_names``) and wrap it again after loading.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
import torch.nn as nn

from swaap.worldmodels.base import Planner, TrainingSettings, WorldModel, WorldModelSpec

__all__ = ["TaskView"]


class _TaskPlanner:
    """The base model's planner with the view's task id in every call."""

    def __init__(self, planner: Planner, task: int):
        self.planner, self.task = planner, task

    def plan(self, obs, t0, eval_mode: bool = False, task=None):
        return self.planner.plan(obs, t0, eval_mode, self.task)

    def plan_latent(self, z, t0, eval_mode: bool = False, task=None):
        return self.planner.plan_latent(z, t0, eval_mode, self.task)

    def reset(self) -> None:
        self.planner.reset()

    def __getattr__(self, name: str) -> Any:  # the planner's own settings and state
        return getattr(self.planner, name)


class TaskView(WorldModel):
    """Task ``task`` (an id, or a name of ``base.task_names``) of the multi-task ``base``."""

    def __init__(self, base: WorldModel, task: int | str):
        super().__init__()
        if not base.spec.multitask:
            raise ValueError(
                f"TaskView needs a multi-task world model; {type(base).__name__} is single-task"
            )
        names = list(getattr(base, "task_names", None) or [])
        if isinstance(task, str):
            if task not in names:
                raise ValueError(
                    f"task {task!r} is not one of the model's tasks {names or '(none named)'}"
                )
            task = names.index(task)
        n = int(getattr(getattr(base, "cfg", None), "num_tasks", len(names) or 0))
        if isinstance(task, bool) or not isinstance(task, int) or not 0 <= task < max(n, 1):
            raise ValueError(f"task id must be an int in [0, {n}), got {task!r}")
        self.base = base
        self.task_id = int(task)
        self.task_name = names[task] if names else None

    # ------------------------------------------------------------------ what it is
    @property
    def spec(self) -> WorldModelSpec:
        return dataclasses.replace(self.base.spec, multitask=False)

    def training_settings(self) -> TrainingSettings:
        return self.base.training_settings()

    @property
    def cfg(self) -> Any:  # the base's config (model size, sizes), read by reports
        return self.base.cfg

    def __repr__(self) -> str:
        return f"TaskView({type(self.base).__name__}, task={self.task_id} {self.task_name!r})"

    def _t(self, task: Any) -> int:
        if task is not None and int(task) != self.task_id:
            raise ValueError(f"this view is task {self.task_id}; got a call for task {task}")
        return self.task_id

    # ------------------------------------------------------------------ the model
    def encode(self, obs: torch.Tensor, task: Any = None) -> torch.Tensor:
        return self.base.encode(obs, self._t(task))

    def next(self, z: torch.Tensor, a: torch.Tensor, task: Any = None) -> torch.Tensor:
        return self.base.next(z, a, self._t(task))

    def next_distribution(self, z, a, task: Any = None):
        return self.base.next_distribution(z, a, self._t(task))

    def reward(self, z: torch.Tensor, a: torch.Tensor, task: Any = None) -> torch.Tensor:
        return self.base.reward(z, a, self._t(task))

    def step(self, z: torch.Tensor, a: torch.Tensor, task: Any = None):
        return self.base.step(z, a, self._t(task))

    def Q(self, z, a, task: Any = None, *args, **kwargs) -> torch.Tensor:
        return self.base.Q(z, a, self._t(task), *args, **kwargs)

    def Q_heads(self, z, a, task: Any = None, *args, **kwargs) -> torch.Tensor:
        return self.base.Q_heads(z, a, self._t(task), *args, **kwargs)

    def pi(self, z: torch.Tensor, task: Any = None) -> tuple[torch.Tensor, dict]:
        return self.base.pi(z, self._t(task))

    def dynamics_parameters(self) -> list[nn.Parameter]:
        return self.base.dynamics_parameters()

    def policy_parameters(self) -> list[nn.Parameter]:
        return self.base.policy_parameters()

    def value_parameters(self) -> list[nn.Parameter]:
        return self.base.value_parameters()

    def dynamics_loss(self, z: torch.Tensor, a: torch.Tensor, next_z: torch.Tensor) -> torch.Tensor:
        return self.base.dynamics_loss_and_next(z, a, next_z, self.task_id)[0]

    def dynamics_loss_and_next(self, z, a, next_z, task: Any = None):
        return self.base.dynamics_loss_and_next(z, a, next_z, self._t(task))

    def policy_objective(self, z: torch.Tensor, scale: float, task: Any = None) -> torch.Tensor:
        return self.base.policy_objective(z, scale, self._t(task))

    def td_loss(self, z, a, target, task: Any = None) -> torch.Tensor:
        return self.base.td_loss(z, a, target, self._t(task))

    def update_targets(self) -> None:
        self.base.update_targets()

    def value_scale(self, values: torch.Tensor) -> float:
        return self.base.value_scale(values)

    # ------------------------------------------------------------------ planning
    def planner_defaults(self) -> dict[str, Any]:
        return self.base.planner_defaults()

    def planner_overrides(self, num_samples=None, iterations=None, horizon=None) -> dict[str, Any]:
        return self.base.planner_overrides(num_samples, iterations, horizon)

    def make_planner(self, overrides: dict[str, Any] | None = None) -> Planner:
        return _TaskPlanner(self.base.make_planner(overrides), self.task_id)

    def linearized_dynamics(self, z: torch.Tensor, a: torch.Tensor):
        return None  # the cached-activation path is single-task: torch.func instead
