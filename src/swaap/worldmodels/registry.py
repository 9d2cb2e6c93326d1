"""The backbone registry: every world-model family swaap can attack, and the one door to them.

Code outside a backbone's folder loads, saves and accelerates victims only through this module
(and talks to a loaded victim only through :class:`swaap.worldmodels.base.WorldModel`). Adding a
backbone is one subpackage and one :func:`register` call of a :class:`Backbone` (see
``tests/test_registry.py``, which adds a toy one). A checkpoint names its format in its
``format`` field; :func:`load_checkpoint` dispatches on it, and files without one (TD-MPC2's
official checkpoints) go to the backbones that accept foreign layouts, in registration order.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from swaap.worldmodels.base import WorldModel


class RegistryError(ValueError):
    """No backbone for a checkpoint or model (one line: what was found, what is known)."""


class AccelerationError(RuntimeError):
    """A requested fast path cannot run here (e.g. its kernels do not build)."""


@dataclass
class Backbone:
    """One world-model family: how its checkpoints are read and written, and its switches."""

    name: str
    """Registry name (a model's ``spec.backbone``)."""
    formats: tuple[str, ...]
    """Values of a checkpoint's ``format`` field this backbone reads."""
    load: Callable[..., tuple[WorldModel, dict[str, Any]]]
    """``load(path, device, **kw) -> (model in eval mode, info)``."""
    save: Callable[..., Any]
    """``save(path, model, task, extra=None) -> path``, atomically."""
    tiny: Callable[[int, int], WorldModel] | None = None
    """``tiny(obs_dim, action_dim) -> model``: a small randomly initialised model, for tests
    and quick trials (the contract test runs over every backbone's)."""
    inspect: Callable[..., dict[str, Any]] | None = None
    """``inspect(path) -> summary`` without building the model."""
    foreign: bool = False
    """Whether it also reads files without a ``format`` field (official layouts)."""
    acceleration: dict[str, tuple[Callable[[], bool], Callable[[bool], None]]] = field(
        default_factory=dict
    )
    """Named fast paths: ``name -> (is_enabled, set_enabled)``; ``set_enabled`` may raise."""
    tools: dict[str, Callable[[], Any]] = field(default_factory=dict)
    """Backbone-specific entry points the CLI exposes (``pretrain``, ``pretrain_wm``,
    ``export``): each a zero-argument loader returning the module that implements it."""


BACKBONES: dict[str, Backbone] = {}


def register(backbone: Backbone) -> Backbone:
    """Add ``backbone`` (a name already taken is refused)."""
    if backbone.name in BACKBONES and BACKBONES[backbone.name] is not backbone:
        raise RegistryError(f"a backbone named {backbone.name!r} is already registered")
    BACKBONES[backbone.name] = backbone
    return backbone


def unregister(name: str) -> None:
    """Remove a backbone (tests that add one remove it again)."""
    BACKBONES.pop(name, None)


def get(name: str) -> Backbone:
    """The backbone named ``name``."""
    _register_builtin()
    if name not in BACKBONES:
        raise RegistryError(f"unknown backbone {name!r}; known: {sorted(BACKBONES)}")
    return BACKBONES[name]


def backbone_of(model: WorldModel) -> Backbone:
    """The backbone ``model`` belongs to (by its ``spec.backbone``)."""
    if not isinstance(model, WorldModel):
        raise RegistryError(
            f"{type(model).__name__} is not a swaap WorldModel (swaap.worldmodels.base)"
        )
    return get(model.spec.backbone)


def _peek_format(path: str | os.PathLike) -> str | None:
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:  # the backbone's own reader gives the precise error
        return None
    return obj.get("format") if isinstance(obj, dict) else None


def backbone_for(path: str | os.PathLike) -> Backbone:
    """The backbone that reads the checkpoint at ``path``."""
    _register_builtin()
    fmt = _peek_format(path) if os.path.isfile(path) else None
    for bb in BACKBONES.values():
        if fmt is not None and fmt in bb.formats:
            return bb
    foreign = [bb for bb in BACKBONES.values() if bb.foreign]
    if fmt is None and foreign:
        return foreign[0]
    known = sorted(f for bb in BACKBONES.values() for f in bb.formats)
    raise RegistryError(f"{path}: checkpoint format {fmt!r} is not one of {known}")


def load_checkpoint(
    path: str | os.PathLike, device: str | torch.device = "cpu", **kw: Any
) -> tuple[WorldModel, dict[str, Any]]:
    """Load any supported checkpoint: (model in eval mode, its summary). A file written from a
    :class:`~swaap.worldmodels.taskview.TaskView` (its ``task_view`` entry) loads as that view
    of its multi-task model again."""
    model, info = backbone_for(path).load(path, device=device, **kw)
    view = info.get("task_view")
    if view is not None and model.spec.multitask:
        from swaap.worldmodels.taskview import TaskView

        model = TaskView(model, int(view))
    return model, info


def load_world_model(
    path: str | os.PathLike, device: str | torch.device = "cpu", **kw: Any
) -> WorldModel:
    """The model of :func:`load_checkpoint`."""
    return load_checkpoint(path, device, **kw)[0]


def inspect_checkpoint(path: str | os.PathLike, **kw: Any) -> dict[str, Any]:
    """What a checkpoint holds, without building its model."""
    bb = backbone_for(path)
    if bb.inspect is None:
        _, info = bb.load(path, device="cpu")
        return info
    return bb.inspect(path, **kw)


def save_checkpoint(
    path: str | os.PathLike,
    model: WorldModel,
    task: str | None,
    extra: dict[str, Any] | None = None,
) -> Any:
    """Write ``model`` in its backbone's format (atomically); returns the path written. A
    :class:`~swaap.worldmodels.taskview.TaskView` writes its multi-task model with the view's
    task id (``task_view``), so :func:`load_checkpoint` gives the view back."""
    from swaap.worldmodels.taskview import TaskView

    if isinstance(model, TaskView):
        extra = {**(extra or {}), "task_view": model.task_id}
        model = model.base
    return backbone_of(model).save(path, model, task, extra=extra)


def tool(backbone: str, name: str) -> Any:
    """A backbone-specific entry point (e.g. ``tool("tdmpc2", "pretrain")``)."""
    bb = get(backbone)
    if name not in bb.tools:
        raise RegistryError(f"backbone {backbone!r} has no {name!r}; it has {sorted(bb.tools)}")
    return bb.tools[name]()


# ---------------------------------------------------------------------------- fast paths
def acceleration() -> dict[str, bool]:
    """Which fast paths are on (``compiled_planner``, ``fused_kernels``, ...): runs record it."""
    _register_builtin()
    out: dict[str, bool] = {}
    for bb in BACKBONES.values():
        for name, (enabled, _) in bb.acceleration.items():
            out[name] = out.get(name, False) or bool(enabled())
    return out


def set_acceleration(**flags: bool | None) -> None:
    """Turn fast paths on or off by name (None leaves one as it is) in every backbone that has
    it; an unknown name is refused, a path that cannot run here raises
    :class:`AccelerationError`."""
    _register_builtin()
    known = {n for bb in BACKBONES.values() for n in bb.acceleration}
    bad = sorted(set(flags) - known)
    if bad:
        raise RegistryError(f"unknown fast paths {bad}; known: {sorted(known)}")
    for bb in BACKBONES.values():
        for name, value in flags.items():
            if value is not None and name in bb.acceleration:
                bb.acceleration[name][1](bool(value))


# ---------------------------------------------------------------------------- built-ins
_BUILTIN_DONE = False


def _register_builtin() -> None:
    global _BUILTIN_DONE
    if _BUILTIN_DONE:
        return
    _BUILTIN_DONE = True
    from swaap.worldmodels import dinowm, tdmpc2
    from swaap.worldmodels.tdmpc2 import gaussian

    register(tdmpc2.backbone())
    register(gaussian.backbone())
    register(dinowm.backbone())
