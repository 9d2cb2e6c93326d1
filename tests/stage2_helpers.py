"""Small synthetic transition datasets for Stage-2 tests (real code, tiny sizes)."""

from __future__ import annotations

import torch

from swaap.data.dataset import TransitionDataset


def simplex_latents(n: int, latent_dim: int, g: int = 8, gen=None, temp: float = 1.0):
    logits = torch.randn(n, latent_dim // g, g, generator=gen) * temp
    return torch.softmax(logits, -1).reshape(n, latent_dim)


def synthetic_dataset(
    model, episodes: int = 4, length: int = 25, seed: int = 0, noise: float = 0.5
):
    """Episodes of latent transitions: z_{t+1} = SimNorm(logits of P(z_t, a_t) + noise), so
    consecutive tuples share states (obs are random stand-ins of the right size)."""
    gen = torch.Generator().manual_seed(seed)
    cfg = model.cfg
    L, A, O, g = cfg.latent_dim, cfg.action_dim, cfg.obs_dim, cfg.simnorm_dim
    zs, acts, nzs, eps, steps, dones = [], [], [], [], [], []
    for e in range(episodes):
        z = simplex_latents(1, L, g, gen)[0]
        for t in range(length):
            a = torch.rand(A, generator=gen) * 2 - 1
            with torch.no_grad():
                p = model.next(
                    z[None].to(model.dynamics_parameters()[0].dtype),
                    a[None].to(model.dynamics_parameters()[0].dtype),
                )[0].float()
            logits = p.clamp_min(1e-8).log() + noise * torch.randn(L, generator=gen)
            nz = torch.softmax(logits.view(-1, g), -1).view(L)
            zs.append(z), acts.append(a), nzs.append(nz)
            eps.append(e), steps.append(t), dones.append(t == length - 1)
            z = nz
    n = len(zs)
    obs = torch.randn(n, O, generator=gen)
    return TransitionDataset(
        obs=obs,
        z=torch.stack(zs),
        action=torch.stack(acts),
        reward=torch.rand(n, generator=gen),
        next_obs=torch.randn(n, O, generator=gen),
        next_z=torch.stack(nzs),
        done=torch.tensor(dones),
        terminal=torch.zeros(n, dtype=torch.bool),
        episode=torch.tensor(eps),
        step=torch.tensor(steps),
        meta={"task": "synthetic"},
    ).validate()
