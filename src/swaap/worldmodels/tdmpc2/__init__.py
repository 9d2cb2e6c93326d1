"""TD-MPC2-style victim: world model, MPPI planner, agent, online trainer, checkpoint I/O.

Outside this folder, code reaches it through :func:`backbone` (the registry entry) and the
:class:`swaap.worldmodels.base.WorldModel` contract its model implements."""

from __future__ import annotations

import importlib

FORMAT = "swaap-tdmpc2"
"""The ``format`` field of our own TD-MPC2 checkpoints (:mod:`.checkpoint`)."""


def _set_fused(enabled: bool) -> None:
    from swaap.worldmodels.registry import AccelerationError
    from swaap.worldmodels.tdmpc2.fused import FusedKernelError, set_fused

    try:
        set_fused(enabled)
    except FusedKernelError as e:
        raise AccelerationError(str(e)) from e


def _flag(module: str, name: str):
    def get():
        return getattr(importlib.import_module(f"swaap.worldmodels.tdmpc2.{module}"), name)()

    return get


def _set(module: str, name: str):
    def put(value: bool) -> None:
        getattr(importlib.import_module(f"swaap.worldmodels.tdmpc2.{module}"), name)(value)

    return put


def _module(name: str):
    return lambda: importlib.import_module(f"swaap.worldmodels.tdmpc2.{name}")


def _tiny(obs_dim: int, action_dim: int):
    from swaap.worldmodels.tdmpc2.config import make_config
    from swaap.worldmodels.tdmpc2.model import TDMPC2Model

    return TDMPC2Model(make_config(obs_dim, action_dim, preset="tiny"))


def _checkpoint(name: str):
    """``checkpoint.NAME``, imported on first call (building the model class loads torch's
    compiler, seconds that registering the backbone, e.g. for ``swaap --help``, need not pay)."""

    def call(*args, **kwargs):
        return getattr(importlib.import_module("swaap.worldmodels.tdmpc2.checkpoint"), name)(
            *args, **kwargs
        )

    return call


def backbone():
    """The registry entry of TD-MPC2 (:class:`swaap.worldmodels.registry.Backbone`)."""
    from swaap.worldmodels.registry import Backbone

    return Backbone(
        name="tdmpc2",
        formats=(FORMAT,),
        load=_checkpoint("load_checkpoint"),
        save=_checkpoint("save_checkpoint"),
        tiny=_tiny,
        inspect=_checkpoint("inspect_checkpoint"),
        foreign=True,  # TD-MPC2's official checkpoints carry no format field
        acceleration={
            "compiled_planner": (
                _flag("planner", "compile_enabled"),
                _set("planner", "set_compile"),
            ),
            "fused_kernels": (_flag("fused", "fused_enabled"), _set_fused),
        },
        tools={
            "config": _module("config"),
            "pretrain": _module("trainer"),
            "pretrain_wm": _module("wm_pretrain"),
            "agent": _module("agent"),
        },
    )
