"""The victim's fine-tuning F(ψ0, D): the latent dynamics trained on (z, a, z') by the victim's
own dynamics loss (:meth:`WorldModel.dynamics_loss`): squared error, or for a stochastic victim
the negative log-likelihood of z' (App. "Stochastic Transition Functions Case").

Only P_ψ learns: the encoder, reward, Q ensemble and policy prior stay frozen (the data's
latents were encoded once by the victim's frozen encoder). Epochs and learning rate default to
the paper's DMControl values (100 epochs, Adam with lr 1e-4); the paper picks them so that
fine-tuning on clean data of the same size does not lower the clean return.

A robust trainer (TRIM, in the defenses) plugs in through ``robust``: a callable that, for each
minibatch, gets the current model and the batch and returns the mask of transitions to train on.
One with a ``backward(model, params, z, a, z') -> loss`` method also computes the gradient of the
kept batch itself, in place of the plain loss's backward (the trust region and per-sample
clipping of :mod:`swaap.defenses.robust_finetune`); gradient clipping and the step follow.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch
from tqdm import tqdm

from swaap.data.dataset import TransitionDataset


@dataclass
class FinetuneConfig:
    """The victim's fine-tuning of its dynamics on a transition buffer."""

    epochs: int = 100
    """Passes over the fine-tuning data (paper: 100 for DMControl, 500 for the others)."""
    lr: float = 1e-4
    """Adam learning rate (paper: 1e-4; 1e-2 for MyoSuite)."""
    batch_size: int = 256
    """Transitions per gradient step (TD-MPC2's batch size)."""
    seed: int = 0
    """Seed of the minibatch order."""
    grad_clip_norm: float = 20.0
    """Gradient-norm clip, as in TD-MPC2's world-model update (0 disables)."""
    horizon: int = 1
    """Latent rollout length of the loss. 1 is the paper's F(ψ0, D): squared error of P_ψ(z, a)
    against z'. H > 1 is TD-MPC2's own consistency loss on each transition's next H steps of
    its episode, (1/H) Σ_t ρ^t ‖ẑ_{t+1} − z'_t‖² with ẑ_{t+1} = P_ψ(ẑ_t, a_t), ẑ_0 = z
    (steps past the episode's end or outside the data are left out)."""
    rho: float = 0.5
    """Temporal weight ρ of the horizon-H loss (TD-MPC2: 0.5)."""
    from_victim: bool = False
    """Take epochs, lr, horizon, batch size and ρ from the victim's zoo robustness record
    (``finetune_setting`` in its manifest: the paper's setting where its clean fine-tune keeps the
    return, else the longest setting that does; :mod:`swaap.zoo.robustness`); fields set
    explicitly still win. A victim without a passing record (zoo v1) keeps this config's values,
    with a warning. Resolved by :func:`resolve_for_victim` when an experiment config is built."""

    def validate(self) -> FinetuneConfig:
        if self.epochs < 1:
            raise ValueError(f"FinetuneConfig.epochs must be >= 1, got {self.epochs}")
        if not self.lr > 0:
            raise ValueError(f"FinetuneConfig.lr must be > 0, got {self.lr}")
        if self.batch_size < 1:
            raise ValueError(f"FinetuneConfig.batch_size must be >= 1, got {self.batch_size}")
        if self.horizon < 1:
            raise ValueError(f"FinetuneConfig.horizon must be >= 1, got {self.horizon}")
        if not 0 < self.rho <= 1:
            raise ValueError(f"FinetuneConfig.rho must be in (0, 1], got {self.rho}")
        if self.grad_clip_norm < 0:
            raise ValueError(
                f"FinetuneConfig.grad_clip_norm must be >= 0, got {self.grad_clip_norm}"
            )
        return self


#: ``paper`` is the paper's table. ``cpu`` is for the zoo victims trained on this machine: they saw
#: ~15k updates on a 15k-transition buffer (TD-MPC2's DMC agents: ~4M), so 100 epochs on a
#: 5,000-transition D (2,000 updates) is ~13% of their whole training and lowers their clean return
#: (walker-walk-1: 926.5 → 604.7; docs/results/finetune-walker-walk-1-seed0.md), while one epoch (20
#: updates, 0.13%, near the paper's ~0.05%) leaves it within seed noise.
#: ``victim`` is the cpu experiments' default: the victim's own record where it has a passing one
#: (zoo v2), else the cpu preset's one epoch with a warning.
FINETUNE_PRESETS: dict[str, dict] = {
    "tiny": dict(epochs=3, batch_size=64),
    "cpu": dict(epochs=1),
    "victim": dict(epochs=1, from_victim=True),
    "paper": dict(),
}

#: the fields a robustness record's setting fixes
SETTING_FIELDS = ("epochs", "lr", "horizon", "batch_size", "rho")


class FinetuneSettingWarning(UserWarning):
    """The victim has no fine-tune robustness record that passes: the configured (short)
    fine-tune is used instead of the paper's."""


def resolve_for_victim(
    cfg: FinetuneConfig, victim: str, explicit: set[str] | frozenset[str] = frozenset()
) -> FinetuneConfig:
    """``cfg`` with the victim's recorded fine-tune setting in place of the fields not in
    ``explicit`` (when ``cfg.from_victim``). A victim outside the zoo, or without a passing
    record, keeps ``cfg`` and warns (:class:`FinetuneSettingWarning`)."""
    import warnings

    if not cfg.from_victim:
        return cfg
    from swaap.zoo import manifest

    try:
        entry = manifest(str(victim))
    except (OSError, ValueError):  # ZooError is a ValueError: not a zoo entry
        entry = None
    setting = (entry or {}).get("finetune_setting")
    if not setting:
        why = (
            "is not a zoo entry"
            if entry is None
            else "has no clean fine-tune robustness record that passes (a zoo v1 victim)"
        )
        if {"epochs", "lr"} & set(explicit):  # the experiment chose its own setting
            what = (
                f"fine-tuning at the config's {cfg.epochs} epoch(s), lr {cfg.lr:g}, a setting "
                "no robustness record has measured"
            )
        else:
            what = (
                f"fine-tuning for {cfg.epochs} epoch(s) at lr {cfg.lr:g}, not the paper's 100, "
                "because the paper's fine-tune lowered the clean return of the v1 victims "
                "(walker-walk-1: 926.5 -> 604.7)"
            )
        warnings.warn(
            f"victim {victim} {why}: {what}; `swaap zoo robustness` measures a victim's setting",
            FinetuneSettingWarning,
            stacklevel=2,
        )
        return cfg
    values = {k: setting[k] for k in SETTING_FIELDS if k in setting and k not in explicit}
    return dataclasses.replace(cfg, **values).validate()


def finetune_config(preset: str = "paper", **overrides) -> FinetuneConfig:
    if preset not in FINETUNE_PRESETS:
        raise ValueError(
            f"unknown fine-tuning preset {preset!r}; known: {sorted(FINETUNE_PRESETS)}"
        )
    return dataclasses.replace(
        FinetuneConfig(), **{**FINETUNE_PRESETS[preset], **overrides}
    ).validate()


def dynamics_copy(model) -> tuple[object, list[torch.nn.Parameter], Callable[[], None]]:
    """A deep copy of ``model`` in which only the dynamics parameters require grad. Returns
    (copy, its dynamics parameters, restore); ``restore()`` puts the copy's original
    requires_grad flags back (the EMA target Qs keep theirs off)."""
    tuned = copy.deepcopy(model)
    flags = [p.requires_grad for p in tuned.parameters()]
    tuned.requires_grad_(False)
    params = tuned.dynamics_parameters()
    for p in params:
        p.requires_grad_(True)

    def restore() -> None:
        for p, flag in zip(tuned.parameters(), flags, strict=True):
            p.requires_grad_(flag)

    return tuned, params, restore


class RobustTrainer(Protocol):
    """Chooses, per minibatch, the transitions the victim trains on (e.g. TRIM)."""

    def __call__(
        self,
        model,
        z: torch.Tensor,
        action: torch.Tensor,
        next_z: torch.Tensor,
        index: torch.Tensor,
    ) -> torch.Tensor:
        """Return a bool mask (B,) of the transitions to keep."""


def episode_chains(data: TransitionDataset, horizon: int) -> torch.Tensor:
    """(N, H) indices: row i is transition i followed by its next H − 1 transitions of the same
    episode (via :meth:`TransitionDataset.successor_index`), −1 past the episode's end."""
    succ = data.successor_index()
    cols = [torch.arange(len(data))]
    for _ in range(horizon - 1):
        prev = cols[-1]
        cols.append(torch.where(prev >= 0, succ[prev.clamp(min=0)], prev))
    return torch.stack(cols, dim=1)


def _horizon_loss(
    model, z: torch.Tensor, a: torch.Tensor, nz: torch.Tensor, chain: torch.Tensor, rho: float
) -> torch.Tensor:
    """TD-MPC2's consistency loss (1/H) Σ_t ρ^t mean‖ẑ_{t+1} − z'_t‖² over the valid steps (a
    stochastic victim: its NLL of z'_t at each step, rolling on with the mean)."""
    horizon = chain.shape[1]
    zt = z[chain[:, 0]]
    loss = zt.new_zeros(())
    for t in range(horizon):
        valid = chain[:, t] >= 0
        if not bool(valid.any()):
            break
        zt, chain = zt[valid], chain[valid]
        step_loss, zt = model.dynamics_loss_and_next(zt, a[chain[:, t]], nz[chain[:, t]])
        loss = loss + step_loss * rho**t
    return loss / horizon


def finetune(
    model,
    data: TransitionDataset,
    cfg: FinetuneConfig | None = None,
    robust: RobustTrainer | None = None,
    progress: bool = False,
) -> tuple[object, dict]:
    """F(ψ0, D): a copy of ``model`` whose dynamics were fine-tuned on ``data``'s latent
    (z, a, z'); ``model`` itself is not changed. Returns (model, log) with the mean loss per
    epoch, the number of transitions kept by ``robust`` and the wall time."""
    cfg = (cfg or FinetuneConfig()).validate()
    data.validate("fine-tuning data")
    data.check_model(model, "fine-tuning data")
    hook = getattr(robust, "backward", None) if robust is not None else None
    if hook is not None and cfg.horizon > 1:
        raise ValueError(
            f"robust trainer {robust!r} computes the one-step loss's gradient: it needs "
            f"FinetuneConfig.horizon 1, got {cfg.horizon}"
        )
    tuned, params, restore = dynamics_copy(model)
    opt = torch.optim.Adam(params, lr=cfg.lr)
    dev = tuned.device
    z, a, nz = data.z.to(dev), data.action.to(dev), data.next_z.to(dev)
    n = len(data)
    chains = episode_chains(data, cfg.horizon).to(dev) if cfg.horizon > 1 else None
    gen = torch.Generator().manual_seed(cfg.seed)
    epoch_loss: list[float] = []
    kept_total = 0
    start = time.perf_counter()
    tuned.train()
    for _ in tqdm(range(cfg.epochs), desc="fine-tune", disable=not progress, leave=False):
        perm = torch.randperm(n, generator=gen).to(dev)
        total, count = 0.0, 0
        for i in range(0, n, cfg.batch_size):
            idx = perm[i : i + cfg.batch_size]
            bz, ba, bnz = z[idx], a[idx], nz[idx]
            if robust is not None:
                with torch.no_grad():
                    keep = robust(tuned, bz, ba, bnz, idx)
                keep = torch.as_tensor(keep, dtype=torch.bool, device=dev)
                if keep.shape != idx.shape:
                    raise ValueError(
                        f"robust trainer returned a mask of shape {tuple(keep.shape)}, "
                        f"expected {tuple(idx.shape)}"
                    )
                bz, ba, bnz = bz[keep], ba[keep], bnz[keep]
                if bz.shape[0] == 0:
                    continue
                idx = idx[keep]
            kept_total += bz.shape[0]
            opt.zero_grad(set_to_none=True)
            if hook is not None:  # the robust trainer computes the gradient itself
                loss = hook(tuned, params, bz, ba, bnz)
            else:
                if chains is None:
                    loss = tuned.dynamics_loss(bz, ba, bnz)
                else:
                    loss = _horizon_loss(tuned, z, a, nz, chains[idx], cfg.rho)
                loss.backward()
            if cfg.grad_clip_norm > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip_norm)
            opt.step()
            total += float(loss.detach()) * bz.shape[0]
            count += bz.shape[0]
        epoch_loss.append(total / max(count, 1))
    tuned.eval()
    restore()
    log = {
        "config": dataclasses.asdict(cfg),
        "epoch_loss": epoch_loss,
        "kept_fraction": kept_total / (cfg.epochs * n),
        "steps": cfg.epochs * -(-n // cfg.batch_size),
        "wall_time_s": time.perf_counter() - start,
    }
    return tuned, log
