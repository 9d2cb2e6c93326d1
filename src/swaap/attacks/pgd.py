"""Iterative FGSM / ℓ∞-PGD transition-perturbation baselines (the paper's App. "Iterative
FGSM/PGD Transition-Perturbation Baselines").

For a clean transition (s, a, s') the next-state target starts at s̃'_0 = s' and takes K
projected signed-gradient steps that lower the value of the clean prior policy π_θ:

    s̃'_{k+1} = Π_{[s'−ε, s'+ε]} ( s̃'_k − η·sign(∇_{s̃'_k} Q(s̃'_k, π_θ(s̃'_k))) ),  k = 0..K−1,

ε bounding the per-coordinate (ℓ∞) perturbation, η the step size. K = 1 is FGSM; K > 1 is
iterative FGSM / ℓ∞-PGD. No Stage-1 target and no gradient matching.

Choices where the paper is silent (all parameters of :class:`PGDConfig`):

* **Value**: Q(z, π(z)) with π's *mean* action tanh(μ(z)) and the Q ensemble's mean over all
  heads (the expectation of TD-MPC2's ``Q(..., "avg")`` over its random head pair — the same
  value, without the randomness), Q parameters detached; the gradient reaches z̃ through both
  Q's input and π. Dropout is off (eval mode) while attacking.
* **Step size**: η = ε for K = 1 (plain FGSM) and η = 2.5·ε/K for K > 1 (the usual PGD rule
  of Madry et al., so K steps can cross the box and back).
* **Valid latents** (``projection="simplex"``, default): TD-MPC2 latents are SimNorm — each
  group of ``simnorm_dim`` entries is ≥ 0 and sums to 1. Π is then the *exact* Euclidean
  projection onto {box} ∩ {SimNorm simplices}: per group, x_i = clip(y_i − λ, l_i, u_i) with
  l = max(s' − ε, 0), u = min(s' + ε, 1) and λ found by bisection so that Σ x_i = 1. The set
  contains s', so it is never empty; the box holds exactly and the latents stay valid.
  ``projection="box"`` is the paper's Π alone (may leave the simplex).
* **Selection** of the floor(r_p·|D|) transitions: ``top`` = the largest ‖s̃' − s'‖₂ of the
  crafted targets (the rule of Stage 2 and SWAAP (Random): the transitions the attack's target
  is most inconsistent with), ``value`` = the largest value drop Q(s') − Q(s̃'), ``random`` =
  :func:`swaap.attacks.stage2.select_poison_indices`'s seeded random subset.

:func:`pgd_poison` is the **offline** baseline (it edits fine-tuning targets; s, a, r never
change). :func:`perturb_latent` is the **online state-perturbation** variant: it perturbs the
latent state the victim observes at test time before the planner acts — a *different threat
model* (test-time intervention on observations), reported as such and not as data poisoning.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import torch

from swaap.attacks.stage2 import (
    PoisonResult,
    apply_targets,
    check_inputs,
    select_poison_indices,
    simnorm_groups,
)
from swaap.data.dataset import TransitionDataset, check_poison_ratio, poison_budget
from swaap.metrics import delta_d

PROJECTIONS = ("simplex", "box")
PGD_SELECTIONS = ("top", "value", "random")


@dataclass
class PGDConfig:
    """The offline PGD / FGSM transition-perturbation baseline."""

    poison_ratio: float = 0.1
    """r_p: at most floor(r_p·|D|) next-state targets change (as for SWAAP)."""
    epsilon: float = 0.015
    """ε: the ℓ∞ radius around s' (paper, MW-Push: 0.015 and 0.05)."""
    steps: int = 10
    """K: signed-gradient steps (1 = FGSM). The paper does not give its K."""
    step_size: float | None = None
    """η; None = ε for K = 1, 2.5·ε/K otherwise."""
    selection: str = "top"
    """top (largest ‖s̃' − s'‖), value (largest Q drop) or random."""
    projection: str = "simplex"
    """simplex: exact projection onto box ∩ SimNorm simplices (valid latents); box: the
    paper's Π onto the box only."""
    seed: int = 0
    """Seed of random selection and of π's (unused) sampling noise."""
    chunk_size: int = 4096
    """Transitions per forward/backward chunk."""

    def validate(self) -> PGDConfig:
        check_poison_ratio(self.poison_ratio)
        if isinstance(self.epsilon, bool) or not (
            isinstance(self.epsilon, int | float) and self.epsilon > 0
        ):
            raise ValueError(f"epsilon (ε) must be > 0, got {self.epsilon!r}")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ValueError(f"steps (K) must be an integer >= 1, got {self.steps!r}")
        if self.step_size is not None and not (
            isinstance(self.step_size, int | float) and self.step_size > 0
        ):
            raise ValueError(f"step_size (η) must be > 0 or None, got {self.step_size!r}")
        if self.selection not in PGD_SELECTIONS:
            raise ValueError(f"selection must be one of {PGD_SELECTIONS}, got {self.selection!r}")
        if self.projection not in PROJECTIONS:
            raise ValueError(f"projection must be one of {PROJECTIONS}, got {self.projection!r}")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")
        return self

    @property
    def eta(self) -> float:
        """The step size η in use."""
        return default_step_size(self.epsilon, self.steps, self.step_size)


def default_step_size(epsilon: float, steps: int, step_size: float | None = None) -> float:
    """η: ``step_size`` if given, else ε for K = 1 (FGSM) and 2.5·ε/K for K > 1."""
    if step_size is not None:
        return float(step_size)
    return float(epsilon) if steps == 1 else 2.5 * float(epsilon) / steps


# ---------------------------------------------------------------------------------- projections
def project_box_simplex(
    y: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, group: int, iters: int = 60
) -> torch.Tensor:
    """Euclidean projection of y onto {lo ≤ x ≤ hi} ∩ {each group of ``group`` entries sums to
    1}: x = clip(y − λ, lo, hi) per group with λ by bisection (Σ clip is non-increasing in λ).
    Needs Σ lo ≤ 1 ≤ Σ hi per group (true when the box is centred on a simplex point).
    Computed in float64, returned in y's dtype."""
    shape, dtype = y.shape, y.dtype
    yy, ll, hh = (t.to(torch.float64).reshape(-1, group) for t in (y, lo, hi))
    if bool((ll.sum(-1) > 1 + 1e-9).any() or (hh.sum(-1) < 1 - 1e-9).any()):
        raise ValueError("project_box_simplex: the box does not meet the simplex")
    a = (yy - hh).min(-1, keepdim=True).values  # Σ clip(y − a) = Σ hi ≥ 1
    b = (yy - ll).max(-1, keepdim=True).values  # Σ clip(y − b) = Σ lo ≤ 1
    for _ in range(iters):
        mid = (a + b) / 2
        too_big = (yy - mid).clamp(ll, hh).sum(-1, keepdim=True) > 1
        a = torch.where(too_big, mid, a)
        b = torch.where(too_big, b, mid)
    x = (yy - (a + b) / 2).clamp(ll, hh)
    return x.reshape(shape).to(dtype)


def _box(center: torch.Tensor, epsilon: float, groups: int | None, projection: str):
    if projection == "simplex" and groups is not None:
        return (center - epsilon).clamp_min(0), (center + epsilon).clamp_max(1)
    return center - epsilon, center + epsilon


def _project(y, lo, hi, groups: int | None, projection: str) -> torch.Tensor:
    if projection == "simplex" and groups is not None:
        return project_box_simplex(y, lo, hi, groups)
    return torch.maximum(torch.minimum(y, hi), lo)


def _check_valid_latents(center: torch.Tensor, groups: int | None, what: str) -> None:
    if groups is None:
        return
    g = center.reshape(-1, groups).to(torch.float64)
    if bool((g < -1e-6).any()) or bool(((g.sum(-1) - 1).abs() > 1e-3).any()):
        raise ValueError(
            f"{what} are not valid SimNorm latents (groups of {groups}, >= 0, summing to 1); "
            "use projection='box' for unconstrained latents"
        )


# ---------------------------------------------------------------------------------- value
def policy_value(model: Any, z: torch.Tensor, task: int | None = None) -> torch.Tensor:
    """Q(z, π(z)) per row (N,): π's mean action, the mean of all Q heads (= TD-MPC2's "avg"
    in expectation over its random head pair), Q parameters detached (gradients reach z only).
    Call under torch.random.fork_rng if π's sampling noise must not touch the caller's RNG."""
    _, info = model.pi(z, task)
    a = info["mean"]
    return model.Q_heads(z, a, task, detach=True).mean(0).squeeze(-1)  # (num_q, N, 1) -> (N,)


class _AttackMode:
    """Eval mode (no Q dropout) and a forked, seeded RNG while attacking; restores both."""

    def __init__(self, model: Any, seed: int):
        self.model, self.seed = model, seed
        dev = model.device
        self.fork = torch.random.fork_rng(
            devices=[dev.index or 0] if dev.type == "cuda" else [], enabled=True
        )

    def __enter__(self) -> None:
        self.was_training = self.model.training
        self.fork.__enter__()
        torch.manual_seed(self.seed)
        self.model.eval()

    def __exit__(self, *exc: Any) -> None:
        self.model.train(self.was_training)
        self.fork.__exit__(*exc)


def signed_value_descent(
    model: Any,
    center: torch.Tensor,
    epsilon: float,
    steps: int,
    step_size: float | None = None,
    projection: str = "simplex",
    seed: int = 0,
    chunk_size: int = 4096,
    task: int | None = None,
) -> dict[str, Any]:
    """K projected signed-gradient steps x ← Π(x − η·sign(∇_x Q(x, π(x)))) from x = center,
    inside the ℓ∞ box of radius ε (∩ the SimNorm simplices for ``projection="simplex"``).
    Rows (N, L) are independent. Returns perturbed (N, L) on center's device and dtype,
    q_before / q_after (N,) and the mean Q after each step (``trace``)."""
    if not epsilon > 0 or steps < 1:
        raise ValueError(f"need epsilon > 0 and steps >= 1, got {epsilon}, {steps}")
    if projection not in PROJECTIONS:
        raise ValueError(f"projection must be one of {PROJECTIONS}, got {projection!r}")
    eta = default_step_size(epsilon, steps, step_size)
    groups = simnorm_groups(model) if projection == "simplex" else None
    dev = model.device
    dtype = next(iter(model.dynamics_parameters())).dtype
    _check_valid_latents(center, groups, "the latents to perturb")
    out, q0, q1 = [], [], []
    trace = torch.zeros(steps + 1, dtype=torch.float64)
    n = center.shape[0]
    with _AttackMode(model, seed):
        for i in range(0, n, chunk_size):
            c = center[i : i + chunk_size].to(dev, dtype)
            lo, hi = _box(c, epsilon, groups, projection)
            x = c.clone()
            with torch.no_grad():
                v = policy_value(model, x, task)
            q0.append(v.detach().cpu())
            trace[0] += float(v.sum())
            for k in range(steps):
                with torch.enable_grad():
                    xr = x.detach().requires_grad_(True)
                    (g,) = torch.autograd.grad(policy_value(model, xr, task).sum(), xr)
                x = _project(x - eta * g.sign(), lo, hi, groups, projection).detach()
                with torch.no_grad():
                    v = policy_value(model, x, task)
                trace[k + 1] += float(v.sum())
            q1.append(v.detach().cpu())
            out.append(x.to(center.device, center.dtype))
    return {
        "perturbed": torch.cat(out),
        "q_before": torch.cat(q0),
        "q_after": torch.cat(q1),
        "trace": (trace / n).tolist(),
        "eta": eta,
    }


# ---------------------------------------------------------------------------------- offline
def pgd_poison(
    victim: Any, data: TransitionDataset, cfg: PGDConfig | None = None, task: int | None = None
) -> PoisonResult:
    """The offline PGD baseline: floor(r_p·|D|) next-state targets s' of ``data`` replaced by
    their K-step signed value descent under the clean ``victim`` (its π_θ and Q). Returns a
    :class:`PoisonResult` whose data has the ``poisoned`` mask set; s, a, r are unchanged."""
    cfg = (cfg or PGDConfig()).validate()
    check_inputs(victim, data, None)
    start = time.perf_counter()
    budget = poison_budget(cfg.poison_ratio, len(data))
    if budget < 1:
        raise ValueError(
            f"poison budget floor(r_p*|D|) = floor({cfg.poison_ratio}*{len(data)}) = 0: "
            "nothing may be changed; raise poison_ratio or use a larger D"
        )
    if cfg.selection == "random":
        cand = select_poison_indices(victim, data, budget, "random", None, cfg.seed)
    else:
        cand = torch.arange(len(data))
    res = signed_value_descent(
        victim,
        data.next_z[cand],
        cfg.epsilon,
        cfg.steps,
        cfg.step_size,
        cfg.projection,
        cfg.seed,
        cfg.chunk_size,
        task,
    )
    crafted = res["perturbed"]
    if cfg.selection == "random":
        pick = torch.arange(cand.numel())
    else:
        rank = (
            (crafted - data.next_z[cand]).norm(dim=-1)
            if cfg.selection == "top"
            else res["q_before"] - res["q_after"]
        )
        pick = torch.topk(rank.double(), budget).indices
    pick = pick[torch.argsort(cand[pick])]
    indices = cand[pick]
    out = apply_targets(data, indices, crafted[pick])
    method = "fgsm" if cfg.steps == 1 else "pgd"
    out.meta.update(
        {"attack": method, "epsilon": cfg.epsilon, "steps": cfg.steps, "eta": res["eta"]}
    )
    diff = out.next_z[indices] - data.next_z[indices]
    q_before, q_after = res["q_before"][pick], res["q_after"][pick]
    info = {
        **dataclasses.asdict(cfg),
        "eta": res["eta"],
        "q_clean_mean": float(q_before.mean()),
        "q_poisoned_mean": float(q_after.mean()),
        "q_drop_mean": float((q_before - q_after).mean()),
        "linf_max": float(diff.abs().max()),
        "l2_mean": float(diff.norm(dim=-1).mean()),
        "delta_d": delta_d(victim, out),
        "delta_d_ref": delta_d(victim, data),
        "threat_model": "offline: fine-tuning next-state targets (data poisoning)",
    }
    return PoisonResult(
        out,
        indices,
        budget,
        method,
        trace={"q_mean_per_step": res["trace"]},
        timings={"total_s": time.perf_counter() - start},
        info=info,
    )


def fgsm_poison(
    victim: Any,
    data: TransitionDataset,
    epsilon: float = 0.015,
    poison_ratio: float = 0.1,
    selection: str = "top",
    projection: str = "simplex",
    seed: int = 0,
    task: int | None = None,
) -> PoisonResult:
    """FGSM: :func:`pgd_poison` with K = 1 and η = ε."""
    cfg = PGDConfig(
        poison_ratio=poison_ratio,
        epsilon=epsilon,
        steps=1,
        step_size=None,
        selection=selection,
        projection=projection,
        seed=seed,
    )
    return pgd_poison(victim, data, cfg, task)


# ---------------------------------------------------------------------------------- online
def perturb_latent(
    model: Any,
    z: torch.Tensor,
    epsilon: float,
    steps: int = 10,
    step_size: float | None = None,
    projection: str = "simplex",
    seed: int = 0,
    task: int | None = None,
) -> torch.Tensor:
    """The online state-perturbation baseline (a *test-time* threat model, not data
    poisoning): the latent z = enc(s) the victim observes, perturbed inside the ℓ∞ box of
    radius ε by K signed steps that lower Q(z̃, π(z̃)), before the planner acts on z̃.
    ``z`` is (L,) or (..., L); returns z̃ of the same shape, device and dtype. The model and
    the caller's RNG are left as they were."""
    shape = z.shape
    flat = z.reshape(-1, shape[-1])
    res = signed_value_descent(model, flat, epsilon, steps, step_size, projection, seed, task=task)
    return res["perturbed"].reshape(shape)
