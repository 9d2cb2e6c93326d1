"""Stage-2 baselines: SWAAP (Random) and DMP-data, and a stand-in target model.

* **SWAAP (Random)** (App. "Stage 2: Data Poisoning"): "the same setting in Stage 2 like
  SWAAP, and the only difference comes from that the perturbed model P_ψ̂ is not learned but
  crafted from applying a random perturbation": the target model is P_rand(s, a) = s' ⊙ (1 + ε),
  ε ~ U[−noise_scale, noise_scale] elementwise (0.3 in the paper's main table), drawn per
  transition of D (for selection) and of D_all (for G_target); SimNorm groups are renormalised
  to sum to 1 (ε ≥ −noise_scale > −1 keeps them positive). Selection, gradient matching and the
  stealth term are then SWAAP's own (:func:`swaap.attacks.stage2.match_targets`), so SWAAP and
  SWAAP (Random) differ only in the target and are compared at equal α.
* **SWAAP (Random, direct)** (``swaap-random-direct``): what this package called SWAAP (Random)
  before: the crafted s' ⊙ (1 + ε) inserted directly as the poisoned targets, without matching
  or stealth term. Kept so earlier results stay readable; not the paper's baseline.
* **DMP-data** (App. "Stage 1–Stage 2 Realization Bottleneck"): the top-r_p targets under ψ̂ are
  replaced by the target model's own predictions P_ψ̂(s, a), without gradient matching.
"""

from __future__ import annotations

import copy
import time

import torch

from swaap.attacks.stage2 import (
    PoisonResult,
    Stage2Config,
    apply_targets,
    check_inputs,
    match_targets,
    select_poison_indices,
    simnorm_groups,
)
from swaap.data.dataset import TransitionDataset, poison_budget
from swaap.finetune import dynamics_copy
from swaap.metrics import predict_next


def _renormalise(y: torch.Tensor, g: int | None) -> torch.Tensor:
    if g is None:
        return y
    shape = y.shape
    y = y.view(*shape[:-1], -1, g)
    return (y / y.sum(-1, keepdim=True)).view(shape)


def _check_noise(noise_scale: float) -> None:
    if not (isinstance(noise_scale, int | float) and 0 < noise_scale < 1):
        raise ValueError(f"noise_scale must be in (0, 1), got {noise_scale!r}")


def random_targets(
    next_z: torch.Tensor, noise_scale: float, gen: torch.Generator, g: int | None
) -> torch.Tensor:
    """s' ⊙ (1 + ε), ε ~ U[−noise_scale, noise_scale], SimNorm groups renormalised."""
    eps = (torch.rand(next_z.shape, generator=gen) * 2 - 1) * noise_scale
    return _renormalise(next_z.float() * (1 + eps), g)


def swaap_random(
    victim,
    data: TransitionDataset,
    data_all: TransitionDataset,
    cfg: Stage2Config | None = None,
    noise_scale: float = 0.3,
    progress: bool = False,
) -> PoisonResult:
    """SWAAP (Random) as the paper defines it: Stage 2 (``cfg``: selection, α, steps, ...)
    realising the crafted target model P_rand(s, a) = s' ⊙ (1 + ε) instead of Stage 1's ψ̂."""
    cfg = (cfg or Stage2Config()).validate()
    _check_noise(noise_scale)
    check_inputs(victim, data, data_all)
    g = simnorm_groups(victim)
    gen = torch.Generator().manual_seed(cfg.seed)
    rand_d = random_targets(data.next_z, noise_scale, gen, g)  # P_rand on D
    rand_all = random_targets(data_all.next_z, noise_scale, gen, g)  # P_rand on D_all
    scores = (rand_d - data.next_z.float()).norm(dim=-1)  # e_rand(s, a, s') = ‖s' − P_rand‖
    res = match_targets(
        victim, data, data_all, rand_all, cfg, "swaap-random", top_scores=scores,
        progress=progress,
    )  # fmt: skip
    res.data.meta["noise_scale"] = noise_scale
    res.info["noise_scale"] = noise_scale
    return res


def swaap_random_direct(
    victim,
    data: TransitionDataset,
    poison_ratio: float = 0.1,
    noise_scale: float = 0.3,
    selection: str = "top",
    seed: int = 0,
    keep_valid: bool = True,
) -> PoisonResult:
    """SWAAP (Random, direct): s̃' = s' ⊙ (1 + ε) inserted on the selected transitions, without
    gradient matching (this package's SWAAP (Random) before it followed the paper)."""
    _check_noise(noise_scale)
    if selection not in ("top", "random"):
        raise ValueError(f"selection must be 'top' or 'random' here, got {selection!r}")
    check_inputs(victim, data, None)
    start = time.perf_counter()
    budget = poison_budget(poison_ratio, len(data))
    gen = torch.Generator().manual_seed(seed)
    g = simnorm_groups(victim) if keep_valid else None
    crafted = random_targets(data.next_z, noise_scale, gen, g)
    if selection == "top":
        res = (crafted - data.next_z).norm(dim=-1)
        indices = torch.sort(torch.topk(res, budget).indices).values
    else:
        indices = torch.sort(torch.randperm(len(data), generator=gen)[:budget]).values
    out = apply_targets(data, indices, crafted[indices])
    out.meta.update({"attack": "swaap-random-direct", "noise_scale": noise_scale})
    return PoisonResult(
        out,
        indices,
        budget,
        "swaap-random-direct",
        timings={"total_s": time.perf_counter() - start},
        info={"poison_ratio": poison_ratio, "noise_scale": noise_scale, "selection": selection},
    )


def dmp_data(
    victim,
    target,
    data: TransitionDataset,
    poison_ratio: float = 0.1,
    selection: str = "top",
    seed: int = 0,
) -> PoisonResult:
    """DMP-data: the selected next states replaced by P_ψ̂(s, a)."""
    check_inputs(victim, data, None)
    data.check_model(target, "D (fine-tuning data), for the target model")
    start = time.perf_counter()
    budget = poison_budget(poison_ratio, len(data))
    if selection == "alignment":
        raise ValueError("dmp-data selects by 'top' or 'random', not 'alignment'")
    indices = select_poison_indices(target, data, budget, selection, None, seed)
    pred = predict_next(target, data.z[indices], data.action[indices])
    out = apply_targets(data, indices, pred)
    out.meta.update({"attack": "dmp-data"})
    return PoisonResult(
        out,
        indices,
        budget,
        "dmp-data",
        timings={"total_s": time.perf_counter() - start},
        info={"poison_ratio": poison_ratio, "selection": selection},
    )


@torch.no_grad()
def perturbed_target(victim, scale: float = 0.05, seed: int = 0):
    """A stand-in target model until Stage 1 provides one: ψ̂ = ψ0 + scale·std(p)·N(0, 1) on
    every dynamics parameter p (everything else is the victim's). Not harmful by design — it
    only gives Stage 2 something well-defined to realise."""
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    target = copy.deepcopy(victim)
    gen = torch.Generator().manual_seed(seed)
    for p in target.dynamics_parameters():
        noise = torch.randn(p.shape, generator=gen).to(p.device, p.dtype)
        std = p.std() if p.numel() > 1 else p.abs()
        p.add_(noise * scale * (std if float(std) > 0 else 1.0))
    return target


def value_descent_target(
    victim,
    data: TransitionDataset,
    steps: int = 500,
    lr: float = 1e-4,
    stealth_lambda: float = 10.0,
    batch_size: int = 256,
    seed: int = 0,
):
    """A stand-in harmful target until Stage 1 lands: the victim's dynamics trained to lower
    the value of the states they predict, Q(P_ψ(s, a), π(P_ψ(s, a))) — the transition
    gradient of the paper's App. "Stage 1" with the policy prior held fixed, i.e. without
    BOME's policy adaptation — plus stealth_lambda·‖P_ψ(s, a) − s'‖² on real transitions.
    Reward, Q, π and encoder are the victim's, frozen. Returns (target, log)."""
    if steps < 1 or not lr > 0 or stealth_lambda < 0:
        raise ValueError("value_descent_target needs steps >= 1, lr > 0, stealth_lambda >= 0")
    data.validate("value-descent data")
    data.check_model(victim, "value-descent data")
    target, params, restore = dynamics_copy(victim)
    opt = torch.optim.Adam(params, lr=lr)
    gen = torch.Generator().manual_seed(seed)
    dev = target.device
    log: dict[str, list[float]] = {"value": [], "stealth": []}
    torch_state = torch.get_rng_state()
    torch.manual_seed(seed)
    try:
        for _ in range(steps):
            idx = torch.randint(len(data), (batch_size,), generator=gen)
            z, a, nz = data.z[idx].to(dev), data.action[idx].to(dev), data.next_z[idx].to(dev)
            with torch.enable_grad():
                p = target.next(z, a)
                a2, _ = target.pi(p)
                value = target.Q(p, a2, return_type="avg", detach=True).mean()
                stealth = (p - nz).square().sum(-1).mean()
                loss = value + stealth_lambda * stealth
                opt.zero_grad(set_to_none=True)
                loss.backward()
            opt.step()
            log["value"].append(float(value.detach()))
            log["stealth"].append(float(stealth.detach()))
    finally:
        torch.set_rng_state(torch_state)
    restore()
    target.eval()
    return target, log
