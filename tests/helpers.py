"""Shared test helpers."""

from __future__ import annotations

import contextlib

import pytest
import torch

from swaap.worldmodels.tdmpc2.config import make_config
from swaap.worldmodels.tdmpc2.model import TDMPC2Model


@torch.no_grad()
def randomize_(model: TDMPC2Model, std: float = 0.3) -> TDMPC2Model:
    """Give every network informative random weights (LayerNorm gains near 1, the task embedding
    untouched) so outputs differ from the zero-initialised heads; targets copy the online Qs."""
    for name, p in model.named_parameters():
        if ".ln." in name and name.endswith("weight"):
            p.normal_(1.0, 0.1)
        elif name != "_task_emb.weight":
            p.normal_(0.0, std)
    model._target_Qs.load_state_dict(model._Qs.state_dict())
    return model


SHORT_EPISODE = 50
"""Agent steps of a DMC episode under :func:`short_episodes` (the tasks' own: 500)."""


@contextlib.contextmanager
def short_episodes():
    """DMC episodes of :data:`SHORT_EPISODE` agent steps while the block runs (``BatchedEnv``
    takes its copies' length): the ``short_episodes`` fixture, and module fixtures' way to it."""
    from swaap.envs import dmc

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(dmc.DMCEnv, "episode_length", SHORT_EPISODE)
        yield SHORT_EPISODE


def tiny_model(obs_dim: int, action_dim: int, seed: int = 0, randomize: bool = True, **kw):
    torch.manual_seed(seed)
    model = TDMPC2Model(make_config(obs_dim, action_dim, preset="tiny", **kw))
    return randomize_(model) if randomize else model


def tiny_zoo_entry(root, name: str, task: str, seed: int, steps: int = 500):
    """A zoo directory under ``root`` holding one entry ``name``: a tiny agent of ``task`` trained
    for ``steps`` prior-acting steps (the first 500 are random). Returns the directory."""
    from swaap import zoo
    from swaap.worldmodels.tdmpc2.trainer import PretrainConfig, pretrain

    cfg = PretrainConfig(
        task=task, model_size="tiny", preset="tiny", steps=steps, seed=seed, mpc=False,
        seed_steps=500, eval_every=0, eval_episodes=1, eval_mpc=False, checkpoint_every=500,
        run_dir=str(root / "run"),
    )  # fmt: skip
    pretrain(cfg, progress=False)
    directory = root / "checkpoints"
    zoo.add_to_zoo(root / "run", name, episodes=1, num_envs=1, directory=directory)
    return directory


def fitted_targets(model, data, seed: int, noise: float = 0.01):
    """``data`` with the targets a model that fits it well would see, P_ψ0(z, a) + small noise
    (an untrained tiny model's own targets are far from its predictions)."""
    out = data.clone()
    with torch.no_grad():
        pred = model.next(out.z, out.action)
    gen = torch.Generator().manual_seed(seed)
    out.next_z = pred + noise * torch.randn(pred.shape, generator=gen)
    return out
