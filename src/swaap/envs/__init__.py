"""Environments: the :class:`~swaap.envs.base.Env` contract (Gymnasium-style ``step`` with
``terminated`` / ``truncated`` and ``info["success"]``), benchmark suites chosen by a task name's
prefix (:mod:`swaap.envs.registry`), the DeepMind Control Suite with TD-MPC2's semantics
(:mod:`swaap.envs.dmc`), any Gymnasium env (:mod:`swaap.envs.gym`, ``gym:Pendulum-v1``), and
:class:`~swaap.envs.batched.BatchedEnv`, N copies of one task stepped together."""

from swaap.envs.base import Env, check_env, default_discount, scale_action
from swaap.envs.batched import BatchedEnv
from swaap.envs.dmc import DMC_TASKS, DMCEnv
from swaap.envs.registry import (
    SUITES,
    Suite,
    discount,
    episode_length,
    make_env,
    parse_task_name,
    register_suite,
)

__all__ = [
    "DMC_TASKS",
    "SUITES",
    "BatchedEnv",
    "DMCEnv",
    "Env",
    "Suite",
    "check_env",
    "default_discount",
    "discount",
    "episode_length",
    "make_env",
    "parse_task_name",
    "register_suite",
    "scale_action",
]
