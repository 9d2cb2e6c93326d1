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
    """A tiny random DINO-WM for the contract test. Its observations are 8-px Push-T-layout
    vectors; ``obs_dim`` must be that layout's width (2·(3·8² + 4) = 392) unless it is the
    contract test's generic 5 (then a 392-wide model is returned anyway: check ``spec``)."""
    from swaap.worldmodels.dinowm.config import dinowm_config
    from swaap.worldmodels.dinowm.model import DinoWM

    cfg = dinowm_config(
        "tiny", image_size=8, encoder_image_size=8, patch_size=4, action_dim=action_dim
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
