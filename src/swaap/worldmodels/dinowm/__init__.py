"""The DINO-WM backbone (App. ``app:dino``): a frozen patch encoder, proprio and action encoders,
a ViT predictor with a frame-causal mask, a CEM planner over latent goal distance, and the
goal-conditioned surrogate agent of Stage 1 — behind :class:`~swaap.worldmodels.base.WorldModel`.
See :mod:`swaap.worldmodels.dinowm.model` for what the latent is, and ``config`` for the presets
(the ``cpu`` one uses a small encoder trained here, **not DINOv2**)."""

from __future__ import annotations

import importlib

FORMAT = "swaap-dinowm"


def _checkpoint(name: str):
    def call(*args, **kw):
        from swaap.worldmodels.dinowm import checkpoint

        return getattr(checkpoint, name)(*args, **kw)

    return call


def _tiny(obs_dim: int, action_dim: int):
    """A tiny random DINO-WM for tests: ``obs_dim`` must be a Push-T layout's width,
    2·(3·S² + 4) for frames of S px (392 for S = 8)."""
    import math

    from swaap.worldmodels.dinowm.config import dinowm_config
    from swaap.worldmodels.dinowm.model import DinoWM

    side = math.isqrt(max(obs_dim // 2 - 4, 0) // 3)
    if 2 * (3 * side * side + 4) != obs_dim or side % 4:
        raise ValueError(
            f"a DINO-WM observation is 2·(3·S² + 4) wide with S a multiple of 4, not {obs_dim}"
        )
    patch = 4 if side % 8 else 8
    cfg = dinowm_config(
        "tiny", image_size=side, encoder_image_size=side, patch_size=patch, action_dim=action_dim
    )
    return DinoWM(cfg)


def backbone():
    """The registry entry of DINO-WM."""
    from swaap.worldmodels.registry import Backbone

    return Backbone(
        name="dinowm",
        formats=(FORMAT,),
        load=_checkpoint("load_checkpoint"),
        save=_checkpoint("save_checkpoint"),
        tiny=_tiny,
        inspect=_checkpoint("inspect_checkpoint"),
        tools={
            "config": lambda: importlib.import_module("swaap.worldmodels.dinowm.config"),
            "pretrain": lambda: importlib.import_module("swaap.worldmodels.dinowm.trainer"),
        },
    )
