"""TD-MPC2-style victim: world model, MPPI planner, agent, online trainer, checkpoint I/O.

Outside this folder, code reaches it through :func:`backbone` (the registry entry) and the
:class:`swaap.worldmodels.base.WorldModel` contract its model implements."""

from __future__ import annotations

import importlib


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


def backbone():
    """The registry entry of TD-MPC2 (:class:`swaap.worldmodels.registry.Backbone`)."""
    from swaap.worldmodels.registry import Backbone
    from swaap.worldmodels.tdmpc2 import checkpoint

    return Backbone(
        name="tdmpc2",
        formats=(checkpoint.FORMAT,),
        load=checkpoint.load_checkpoint,
        save=checkpoint.save_checkpoint,
        tiny=_tiny,
        inspect=checkpoint.inspect_checkpoint,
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
