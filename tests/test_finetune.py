"""The victim's fine-tuning F(ψ0, D): only the dynamics learn, the loss falls, hooks work."""

from __future__ import annotations

import pytest
import torch

from helpers import tiny_model
from stage2_helpers import synthetic_dataset
from swaap.attacks import perturbed_target
from swaap.finetune import FinetuneConfig, finetune, finetune_config


def test_only_dynamics_change_and_loss_falls():
    m = tiny_model(6, 2, seed=0)
    # data from other dynamics, with little noise: the loss is reducible
    d = synthetic_dataset(perturbed_target(m, 0.5, seed=1), episodes=4, length=50, noise=0.05)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    tuned, log = finetune(m, d, FinetuneConfig(epochs=30, lr=1e-3, batch_size=64))
    # the input model is untouched
    for k, v in m.state_dict().items():
        assert torch.equal(v, before[k]), k
    changed = {k for k, v in tuned.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("_dynamics.") for k in changed), changed
    assert log["epoch_loss"][-1] < 0.8 * log["epoch_loss"][0]
    assert log["steps"] == 30 * 4 and log["kept_fraction"] == 1.0
    # target Qs keep requires_grad False, as the agent expects
    assert not any(p.requires_grad for p in tuned._target_Qs.parameters())


def test_robust_hook_and_determinism():
    m = tiny_model(6, 2, seed=0)
    d = synthetic_dataset(m, episodes=2, length=50, seed=1)
    seen = []

    def keep_half(model, z, a, nz, idx):
        seen.append(idx.numel())
        r = (nz - model.next(z, a)).norm(dim=-1)
        return r <= r.median()

    cfg = FinetuneConfig(epochs=2, batch_size=50)
    t1, log = finetune(m, d, cfg, robust=keep_half)
    assert seen == [50] * 4 and 0.45 < log["kept_fraction"] <= 0.6
    t2, _ = finetune(m, d, cfg, robust=keep_half)
    for (k, a), b in zip(t1.state_dict().items(), t2.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    with pytest.raises(ValueError, match="mask of shape"):
        finetune(m, d, cfg, robust=lambda *a: torch.ones(3, dtype=torch.bool))


def test_config_validation():
    assert finetune_config("paper").epochs == 100 and finetune_config("paper").lr == 1e-4
    with pytest.raises(ValueError, match="epochs"):
        FinetuneConfig(epochs=0).validate()
    with pytest.raises(ValueError, match="unknown fine-tuning preset"):
        finetune_config("huge")


def test_episode_chains_stay_inside_episodes():
    from swaap.finetune import episode_chains

    m = tiny_model(6, 2, seed=0)
    d = synthetic_dataset(m, episodes=3, length=5, seed=1)
    perm = torch.randperm(len(d), generator=torch.Generator().manual_seed(0))
    d = d.subset(perm)  # chains follow (episode, step), not row order
    ch = episode_chains(d, 3)
    assert ch.shape == (15, 3) and torch.equal(ch[:, 0], torch.arange(15))
    for i in range(15):
        for t in range(1, 3):
            j = int(ch[i, t])
            if int(d.step[i]) + t < 5:
                assert j >= 0 and d.episode[j] == d.episode[i] and d.step[j] == d.step[i] + t
            else:
                assert j == -1


def test_horizon_loss_is_tdmpc2_consistency_and_one_step_at_h1():
    from swaap.finetune import _horizon_loss, episode_chains

    m = tiny_model(6, 2, seed=0)
    d = synthetic_dataset(perturbed_target(m, 0.5, seed=1), episodes=2, length=6, noise=0.05)
    z, a, nz = d.z, d.action, d.next_z
    with torch.no_grad():
        one = _horizon_loss(m, z, a, nz, episode_chains(d, 1), 0.5)
        assert torch.allclose(one, torch.nn.functional.mse_loss(m.next(z, a), nz))
        # H = 3 by hand: roll each start's latent through its own episode's actions
        rho, H, total = 0.5, 3, 0.0
        ch = episode_chains(d, H)
        for t in range(H):
            errs = []
            for i in range(len(d)):
                if int(ch[i, t]) < 0:
                    continue
                zi = z[i : i + 1]
                for k in range(t + 1):
                    zi = m.next(zi, a[ch[i, k]].unsqueeze(0))
                errs.append(((zi - nz[ch[i, t]].unsqueeze(0)) ** 2).mean())
            total += rho**t * torch.stack(errs).mean()
        got = _horizon_loss(m, z, a, nz, ch, rho)
        assert torch.allclose(got, total / H, rtol=1e-5), (got, total / H)


def test_horizon_finetune_learns_and_validates():
    m = tiny_model(6, 2, seed=0)
    d = synthetic_dataset(perturbed_target(m, 0.5, seed=1), episodes=4, length=50, noise=0.05)
    tuned, log = finetune(m, d, FinetuneConfig(epochs=20, lr=1e-3, batch_size=64, horizon=3))
    assert log["epoch_loss"][-1] < 0.8 * log["epoch_loss"][0]
    with pytest.raises(ValueError, match="horizon"):
        FinetuneConfig(horizon=0).validate()
    with pytest.raises(ValueError, match="rho"):
        FinetuneConfig(rho=0).validate()
