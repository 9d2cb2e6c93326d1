"""Environments: benchmark suites chosen by a task name's prefix (:mod:`swaap.envs.registry`);
so far the DeepMind Control Suite with TD-MPC2's semantics (:mod:`swaap.envs.dmc`)."""

from swaap.envs.dmc import DMC_TASKS, BatchedEnv, DMCEnv, scale_action
from swaap.envs.registry import (
    SUITES,
    Suite,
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
    "Suite",
    "episode_length",
    "make_env",
    "parse_task_name",
    "register_suite",
    "scale_action",
]
