"""Environments: DeepMind Control Suite tasks with TD-MPC2 semantics."""

from swaap.envs.dmc import (
    DMC_TASKS,
    BatchedEnv,
    DMCEnv,
    make_env,
    parse_task_name,
    scale_action,
)

__all__ = ["DMC_TASKS", "BatchedEnv", "DMCEnv", "make_env", "parse_task_name", "scale_action"]
