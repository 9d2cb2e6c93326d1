"""The experiment runner: staged, resumable pipelines, Ray sweeps, a results store, reports."""

from swaap.runner.config import ConfigError, ExperimentConfig, experiment_config, load_config
from swaap.runner.pipeline import run_experiment
from swaap.runner.report import build_report
from swaap.runner.store import ResultStore

__all__ = [
    "ConfigError",
    "ExperimentConfig",
    "ResultStore",
    "build_report",
    "experiment_config",
    "load_config",
    "run_experiment",
]
