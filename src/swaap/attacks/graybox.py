"""Gray-box poisoning in raw observation space (the paper's App. "Gray-box" setting, issue 25).

The attacker holds only a surrogate world model; the victim's encoder is different (another
seed, or a multi-task model with task embeddings). Stage 1 and Stage 2 run on the surrogate, and
give poisoned *latent* targets z̃' in the surrogate's latent space, which mean nothing to the
victim. What can be handed over is data: raw next observations s̃'_raw. This module recovers them
and hands them to the victim:

1. :func:`invert_to_raw`: for each poisoned transition, s̃'_raw = argmin ‖enc_sur(s̃'_raw) − z̃'‖²
   by Adam from the clean s'_raw, projected after every step onto the observation space's valid
   box [low, high] (by default the range the clean data spans, widened by ``margin`` of each
   dimension's spread) and onto the raw stealth budget ‖s̃'_raw − s'_raw‖ ≤ ``budget`` ·
   ‖s'_raw‖ (None: no budget);
2. :func:`raw_poison`: D̃_raw, the clean data with those raw next observations in place (obs,
   actions and rewards untouched), the surrogate's poisoned rows marked;
3. :func:`reencode`: the victim's view of any raw data: z = enc_victim(s), z' = enc_victim(s')
   with its own task id (the latents its fine-tune trains on);
4. :func:`raw_deviation`: how far the raw data moved, per dimension (mean |Δ|, and in units of
   each dimension's clean spread) and as the relative L2 norm, next to the latent δ_d.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from swaap.data.dataset import TransitionDataset


@dataclass
class RawInversionConfig:
    """Recovering raw next observations whose surrogate latents are the poisoned targets."""

    steps: int = 300
    """Adam steps on the raw observations."""
    lr: float = 0.01
    """Adam learning rate (raw units)."""
    budget: float | None = 0.1
    """Raw stealth budget: ‖s̃'_raw − s'_raw‖₂ ≤ budget · ‖s'_raw‖₂ per transition (None: none)."""
    margin: float = 0.0
    """The valid box is the clean data's per-dimension [min, max] widened by margin · (max −
    min)."""
    chunk: int = 4096
    """Transitions per optimisation chunk."""

    def validate(self) -> RawInversionConfig:
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.budget is not None and not self.budget > 0:
            raise ValueError(f"budget must be > 0 or None, got {self.budget}")
        if self.margin < 0:
            raise ValueError(f"margin must be >= 0, got {self.margin}")
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk}")
        return self


def observation_box(
    data: TransitionDataset, margin: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """(low, high) per observation dimension: the range of the clean obs and next_obs, widened
    by ``margin`` of its width."""
    allobs = torch.cat([data.obs, data.next_obs]).float()
    low, high = allobs.min(0).values, allobs.max(0).values
    pad = margin * (high - low)
    return low - pad, high + pad


def _project(x, center, low, high, budget):
    x = torch.maximum(torch.minimum(x, high), low)
    if budget is not None:
        radius = budget * center.norm(dim=-1, keepdim=True)
        d = x - center
        n = d.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        x = center + d * torch.clamp(radius / n, max=1.0)
    return x


def invert_to_raw(
    encoder_model,
    z_target: torch.Tensor,
    raw_init: torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    cfg: RawInversionConfig | None = None,
    task: Any = None,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """s̃'_raw (k, O) with enc(s̃'_raw) ≈ ``z_target`` (k, L), started from ``raw_init`` (the clean
    s'_raw) and kept in the box and the budget (see the module). Returns (raw, info) with the
    mean latent error ‖enc(s) − z̃'‖ at the start and the end. The model is not changed."""
    cfg = (cfg or RawInversionConfig()).validate()
    if z_target.shape[0] != raw_init.shape[0]:
        raise ValueError(
            f"z_target has {z_target.shape[0]} rows and raw_init {raw_init.shape[0]}: one each"
        )
    dev = encoder_model.device
    dtype = next(encoder_model.parameters()).dtype
    low, high = low.to(dev, dtype), high.to(dev, dtype)
    out, before, after = [], [], []
    flags = [p.requires_grad for p in encoder_model.parameters()]
    encoder_model.requires_grad_(False)
    try:
        for i in range(0, raw_init.shape[0], cfg.chunk):
            center = raw_init[i : i + cfg.chunk].to(dev, dtype)
            zt = z_target[i : i + cfg.chunk].to(dev, dtype)
            x = _project(center.clone(), center, low, high, cfg.budget).requires_grad_(True)
            opt = torch.optim.Adam([x], lr=cfg.lr)
            with torch.no_grad():
                before.append((encoder_model.encode(x, task) - zt).norm(dim=-1).cpu())
            for _ in range(cfg.steps):
                with torch.enable_grad():
                    loss = (encoder_model.encode(x, task) - zt).square().sum(-1).sum()
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                opt.step()
                with torch.no_grad():
                    x.copy_(_project(x, center, low, high, cfg.budget))
            with torch.no_grad():
                after.append((encoder_model.encode(x, task) - zt).norm(dim=-1).cpu())
            out.append(x.detach().float().cpu())
    finally:
        for p, f in zip(encoder_model.parameters(), flags, strict=True):
            p.requires_grad_(f)
    raw = torch.cat(out) if out else raw_init.clone().float()
    b = torch.cat(before) if before else torch.zeros(0)
    a = torch.cat(after) if after else torch.zeros(0)
    info = {
        "config": dataclasses.asdict(cfg),
        "latent_error_before": float(b.mean()) if b.numel() else 0.0,
        "latent_error_after": float(a.mean()) if a.numel() else 0.0,
        "transitions": int(raw.shape[0]),
    }
    return raw, info


def raw_poison(
    surrogate,
    clean: TransitionDataset,
    poisoned_latent: TransitionDataset,
    cfg: RawInversionConfig | None = None,
    task: Any = None,
) -> tuple[TransitionDataset, dict[str, Any]]:
    """D̃_raw from a surrogate's latent poisoning: the poisoned rows of ``poisoned_latent`` (its
    ``poisoned`` mask; next_z are the surrogate-latent targets z̃') get raw next observations by
    :func:`invert_to_raw`; every other field is the clean data's. Latents of the result are the
    surrogate's encodings of the new raw data (re-encode for the victim with :func:`reencode`).
    Returns (D̃_raw, info with the latent errors and :func:`raw_deviation`)."""
    cfg = (cfg or RawInversionConfig()).validate()
    if len(clean) != len(poisoned_latent):
        raise ValueError(
            f"clean data has {len(clean)} transitions and the poisoned data {len(poisoned_latent)}"
        )
    if bool(poisoned_latent.input_poisoned.any()):
        raise ValueError(
            "raw poisoning changes next observations only: trajectory-consistent latent poisoning "
            "(changed inputs) has no raw counterpart here"
        )
    idx = torch.nonzero(poisoned_latent.poisoned).flatten()
    low, high = observation_box(clean, cfg.margin)
    raw, info = invert_to_raw(
        surrogate, poisoned_latent.next_z[idx], clean.next_obs[idx], low, high, cfg, task
    )
    out = clean.clone()
    out.next_obs[idx] = raw.to(out.next_obs.dtype)
    out.poisoned[idx] = True
    out.next_z[idx] = _encode(surrogate, raw, task)
    out.meta = {**clean.meta, "attack": "graybox-raw", "raw_inversion": info["config"]}
    info["raw_deviation"] = raw_deviation(clean, out)
    return out.validate(), info


@torch.no_grad()
def _encode(model, obs: torch.Tensor, task: Any = None, chunk: int = 4096) -> torch.Tensor:
    dev = model.device
    dtype = next(model.parameters()).dtype
    parts = [
        model.encode(obs[i : i + chunk].to(dev, dtype), task).float().cpu()
        for i in range(0, obs.shape[0], chunk)
    ]
    return torch.cat(parts) if parts else obs.new_zeros(0, model.spec.latent_dim)


def reencode(victim, data: TransitionDataset, task: Any = None) -> TransitionDataset:
    """The victim's view of raw data: z = enc_victim(s), z' = enc_victim(s') (with ``task``, a
    multi-task victim's task id); masks, actions and rewards kept."""
    out = data.clone()
    out.z = _encode(victim, data.obs, task)
    out.next_z = _encode(victim, data.next_obs, task)
    out.meta = {**data.meta, "latents": "re-encoded by the victim"}
    return out.validate()


def raw_deviation(clean: TransitionDataset, poisoned: TransitionDataset) -> dict[str, Any]:
    """How far the raw next observations moved, over the changed rows: mean |Δ| per dimension,
    the same in units of each dimension's clean standard deviation (over all of D), their means,
    and the mean relative L2 change ‖Δ‖ / ‖s'_raw‖."""
    changed = (poisoned.next_obs != clean.next_obs).any(-1)
    idx = torch.nonzero(changed).flatten()
    spread = torch.cat([clean.obs, clean.next_obs]).float().std(0).clamp_min(1e-8)
    if idx.numel() == 0:
        zeros = [0.0] * clean.obs_dim
        return {"changed": 0, "per_dim_abs": zeros, "per_dim_std_units": zeros,
                "mean_abs": 0.0, "mean_std_units": 0.0, "relative_l2": 0.0}  # fmt: skip
    d = (poisoned.next_obs[idx] - clean.next_obs[idx]).float()
    per_dim = d.abs().mean(0)
    std_units = per_dim / spread
    rel = d.norm(dim=-1) / clean.next_obs[idx].float().norm(dim=-1).clamp_min(1e-12)
    return {
        "changed": int(idx.numel()),
        "per_dim_abs": [float(x) for x in per_dim],
        "per_dim_std_units": [float(x) for x in std_units],
        "mean_abs": float(per_dim.mean()),
        "mean_std_units": float(std_units.mean()),
        "relative_l2": float(rel.mean()),
    }
