"""DINO-WM checkpoints in swaap's format: the config, the state dict (frozen encoder included, so
a file is self-contained; a DINOv2 encoder's weights are saved with it, under DINOv2's licence,
Apache-2.0) and the task, written atomically and read with ``weights_only=True``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from swaap.utils.io import atomic_torch_save
from swaap.worldmodels.dinowm.config import DinoWMConfig
from swaap.worldmodels.dinowm.model import DinoWM

FORMAT = "swaap-dinowm"
FORMAT_VERSION = 1
_RESERVED = ("format", "format_version", "config", "task", "model")


class CheckpointError(ValueError):
    """A DINO-WM checkpoint that cannot be read (one line: what is wrong)."""


def save_checkpoint(
    path: str | os.PathLike, model: DinoWM, task: str | None, extra: dict[str, Any] | None = None
) -> Path:
    extra = dict(extra or {})
    clash = sorted(set(extra) & set(_RESERVED))
    if clash:
        raise ValueError(f"extra uses reserved checkpoint keys {clash}")
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": model.cfg.to_dict(),
        "task": task,
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        **extra,
    }
    return atomic_torch_save(payload, path)


def _read(path: str | os.PathLike) -> dict:
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: no such file")
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a {FORMAT} checkpoint")
    if obj.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format_version {obj['format_version']} is newer than {FORMAT_VERSION}"
        )
    return obj


def _summary(obj: dict, cfg: DinoWMConfig) -> dict[str, Any]:
    out = {k: v for k, v in obj.items() if k not in ("model",)}
    out.update(
        model_size=f"{cfg.encoder}/{cfg.depth}x{cfg.token_dim + cfg.action_emb_dim}",
        num_parameters=int(sum(v.numel() for v in obj["model"].values())),
        backbone="dinowm",
        obs_dim=cfg.obs_dim,
        action_dim=cfg.action_dim,
        latent_dim=cfg.latent_dim,
        encoder=cfg.encoder,
    )
    return out


def inspect_checkpoint(path: str | os.PathLike, **kw: Any) -> dict[str, Any]:
    obj = _read(path)
    return _summary(obj, DinoWMConfig.from_dict(obj["config"]))


def load_checkpoint(
    path: str | os.PathLike, device: str | torch.device = "cpu", **kw: Any
) -> tuple[DinoWM, dict[str, Any]]:
    obj = _read(path)
    cfg = DinoWMConfig.from_dict(obj["config"])
    model = DinoWM(cfg, load_encoder_weights=False)  # the file holds the encoder's weights
    try:
        model.load_state_dict(obj["model"], strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: could not load the state dict: {e}") from e
    model.task_name = obj.get("task")
    return model.to(device).eval(), _summary(obj, cfg)
