"""SWAAP Stage 2: poisoning the fine-tuning data so that fine-tuning realises the target model.

The paper's §"Stage 2" and App. "Stage 2: Data Poisoning" / "Trajectory-Consistent Data
Poisoning". Given the victim's dynamics ψ0, the Stage-1 target ψ̂, the fine-tuning buffer D and
the attacker's clean reference set D_all:

1. **Selection**: D_p = the top floor(r_p·|D|) transitions by residual ‖s' − P_ψ̂(s, a)‖ under
   the target model (or a random subset); D_c = D \\ D_p. s, a and r never change.
2. **Gradient matching**: with
   G_real(s̃')  = E_{D̃}[∇_ψ0 ‖s̃' − P_ψ0(s, a)‖²]   and
   G_target    = E_{D_all}[∇_ψ0 ‖P_ψ̂(s, a) − P_ψ0(s, a)‖²],
   minimise  L_P = (1 − α)(1 − cos(G_real, G_target)) + α Σ_{D_p} (‖s̃' − s'‖ − ‖P_ψ0(s, a) − s'‖)²
   over the poisoned targets s̃', the cosine taken over all dynamics parameters.

G_target is computed once. G_real is affine in the poisoned targets,
G_real(s̃') = G_clean − (2/N) Σ_{i∈D_p} J_iᵀ (s̃'_i − P_ψ0(s_i, a_i)), J_i = ∂P_ψ0(s_i, a_i)/∂ψ,
so one step needs one vector-Jacobian product (Jᵀu, reusing the cached forward pass over D_p)
and one Jacobian-vector product (J v, for the cosine's gradient) — instead of a double backprop
through the whole of D̃. :func:`naive_objective_grad` is that double backprop, kept as the
reference the fast path is tested against.

How good the match can be: G_real is affine in the targets, so the best cosine a selection allows
(with the targets free, or kept on the SimNorm simplex's tangent space) is a least-squares problem
over the span of {J_iᵀ e} and G_clean: :func:`realisable_cosine` solves it with LSQR, and
:func:`poison` logs it beside the cosine the optimiser reaches.

Poisoned targets stay valid victim latents: for TD-MPC2's SimNorm latents (groups of 8,
non-negative, summing to 1) the optimiser works on logits w with s̃' = SimNorm(w), started at
w = log s' (so s̃' = s' exactly at step 0).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn as nn
from torch.func import functional_call, jvp, vjp
from tqdm import tqdm

from swaap.data.dataset import TransitionDataset, check_poison_ratio, poison_budget
from swaap.metrics import predict_next, residuals
from swaap.worldmodels.base import LatentSpace

OPTIMIZERS = ("sgd", "adam", "signed-adam")
SELECTIONS = ("top", "random", "alignment")
STEALTH_REDUCTIONS = ("sum", "mean-rescaled")
STEALTH_TARGETS = ("clean-residual", "psi0-residual")
LR_SCHEDULES = ("constant", "cosine")


@dataclass
class Stage2Config:
    """SWAAP Stage 2 (data poisoning by gradient matching)."""

    poison_ratio: float = 0.1
    """r_p: at most floor(r_p·|D|) next-state targets change (paper: 0.1; 0.2, 0.3 ablated)."""
    stealth_weight: float = 0.9
    """α in L_P: weight of the stealth regulariser against the cosine term (paper: 0.9)."""
    poison_steps: int = 5000
    """Gradient-matching steps (paper: 5,000)."""
    step_size: float = 0.05
    """Learning rate of the poison optimiser on the SimNorm logits of s̃'. Adam moves every
    logit by about step_size per step (0.05 by measurement, README "Deviations in Stage 2");
    the paper's plain gradient steps use 10 (the ``paper`` preset)."""
    optimizer: str = "adam"
    """adam (the default, by measurement), sgd (plain gradient steps: the paper's, and the
    ``paper`` preset's) or signed-adam (Adam on the sign of the gradient, as in Witches'
    Brew)."""
    init: str = "cosine"
    """How s̃' leaves s' at step 0. The stealth term is a cone at s̃' = s' (its gradient
    points away from s' along whatever offset there is), so the first offset decides the
    direction the perturbation grows in: ``cosine`` offsets each target by ``init_scale``
    along its own ascent direction of cos(G_real, G_target); ``noise`` by seeded Gaussian
    noise of std ``init_scale`` on the logits."""
    init_scale: float = 1e-3
    """Size of the step-0 offset (on the logits)."""
    selection: str = "top"
    """top: the largest residuals ‖s' − P_ψ̂(s, a)‖ under the target model (the paper); random:
    a uniform random subset; alignment: the largest ‖Π J_i G_target‖, how far moving transition
    i's target can turn G_real toward G_target (Π: the SimNorm simplex's tangent space)."""
    stealth_reduction: str = "mean-rescaled"
    """sum: the paper's Σ_{D_p} (‖s̃' − s'‖ − ‖P_ψ0(s, a) − s'‖)²; mean-rescaled: the mean of
    the same squares over D_p divided by the squared mean clean residual, so that the stealth
    term is O(1) like the cosine term and α trades the two at any |D_p| and latent scale."""
    stealth_target: str = "clean-residual"
    """What the stealth term holds each poisoned target to. clean-residual (the paper's):
    ‖s̃' − s'‖ at the clean residual ‖P_ψ0(s, a) − s'‖, a sphere around s'. psi0-residual
    (beyond the paper, issue 23's adaptive SWAAP): the statistic a residual screen computes,
    ‖s̃' − P_ψ0(s, a)‖, kept below the ``residual_quantile`` quantile τ of the clean residuals
    ‖s' − P_ψ0(s, a)‖ over D by the hinge Σ max(0, ‖s̃' − P_ψ0(s, a)‖ − τ)² (rescaled as
    ``stealth_reduction`` says, by τ² for mean-rescaled)."""
    residual_quantile: float = 0.5
    """τ's quantile for ``stealth_target`` psi0-residual."""
    lr_schedule: str = "cosine"
    """cosine (annealed from step_size to 0 over poison_steps) or constant (the paper's)."""
    restarts: int = 1
    """Independent optimisations (init seeds seed, seed+1, ...); the one with the lowest L_P is
    kept (Witches' Brew keeps the best of several)."""
    keep_best: bool = False
    """Return the iterate with the lowest L_P seen, not the last one."""
    realisable_iterations: int = 200
    """LSQR iterations for the realisable cosine of the selection (0: skip it)."""
    trajectory_consistent: bool = False
    """Replace s_{t+1} in both tuples it appears in (terminal transitions excluded) and add the
    SARSA-style consistency term to G_real."""
    projection_radius: float | None = None
    """If set, project s̃' onto the L2 ball of this radius around s' after every step (the
    paper's option, off in its main experiments)."""
    unroll_epochs: list[int] = field(default_factory=list)
    """Beyond the paper (issue 23's unrolled matching): besides ψ0, match G_real to G_target
    also at the checkpoints F_e(ψ0, D) of the clean fine-tune after each of these epoch counts
    (strictly increasing, ≥ 1; Adam at ``unroll_lr``, batch 256, the one-step loss), G_target
    taken at each checkpoint toward the same ψ̂, and minimise 1 − the mean of the cosines (the
    stealth term stays ψ0's). [] (the default): the paper's first-order match at ψ0 alone."""
    unroll_lr: float = 1e-4
    """Learning rate of the clean fine-tune that makes the ``unroll_epochs`` checkpoints (the
    paper's fine-tune lr)."""
    chunk_size: int = 8192
    """Transitions per forward/backward chunk when computing G_target and G_clean."""
    log_every: int = 50
    """Record the objective trace every this many steps (and at the first and last)."""
    seed: int = 0
    """Seed of random selection."""

    def validate(self) -> Stage2Config:
        check_poison_ratio(self.poison_ratio)
        if not (isinstance(self.stealth_weight, int | float) and 0 <= self.stealth_weight <= 1):
            raise ValueError(
                f"stealth_weight (alpha) must be in [0, 1], got {self.stealth_weight!r}"
            )
        if self.poison_steps < 0:
            raise ValueError(f"poison_steps must be >= 0, got {self.poison_steps}")
        if not self.step_size > 0:
            raise ValueError(f"step_size must be > 0, got {self.step_size}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}, got {self.selection!r}")
        if self.stealth_reduction not in STEALTH_REDUCTIONS:
            raise ValueError(
                f"stealth_reduction must be one of {STEALTH_REDUCTIONS}, "
                f"got {self.stealth_reduction!r}"
            )
        if self.stealth_target not in STEALTH_TARGETS:
            raise ValueError(
                f"stealth_target must be one of {STEALTH_TARGETS}, got {self.stealth_target!r}"
            )
        if not 0 < self.residual_quantile <= 1:
            raise ValueError(f"residual_quantile must be in (0, 1], got {self.residual_quantile}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if not (isinstance(self.restarts, int) and self.restarts >= 1):
            raise ValueError(f"restarts must be an int >= 1, got {self.restarts!r}")
        if self.realisable_iterations < 0:
            raise ValueError(
                f"realisable_iterations must be >= 0, got {self.realisable_iterations}"
            )
        if self.projection_radius is not None and not self.projection_radius > 0:
            raise ValueError(f"projection_radius must be > 0 or None, got {self.projection_radius}")
        if self.init not in ("cosine", "noise"):
            raise ValueError(f"init must be 'cosine' or 'noise', got {self.init!r}")
        if self.init_scale < 0:
            raise ValueError(f"init_scale must be >= 0, got {self.init_scale}")
        if self.chunk_size < 1 or self.log_every < 1:
            raise ValueError("chunk_size and log_every must be >= 1")
        ue = self.unroll_epochs
        if (
            not isinstance(ue, list | tuple)
            or any(isinstance(e, bool) or not isinstance(e, int) or e < 1 for e in ue)
            or any(b <= a for a, b in zip(ue, ue[1:], strict=False))
        ):
            raise ValueError(
                f"unroll_epochs must be a strictly increasing list of epoch counts >= 1 "
                f"(e.g. [1, 3]; [] for the match at ψ0 alone), got {ue!r}"
            )
        self.unroll_epochs = [int(e) for e in ue]
        if not self.unroll_lr > 0:
            raise ValueError(f"unroll_lr must be > 0, got {self.unroll_lr}")
        return self


STAGE2_PRESETS: dict[str, dict] = {
    "tiny": dict(poison_steps=50, log_every=10, realisable_iterations=20),
    # 1,000 Adam steps: on walker-walk-1 500 already reach 98% of the realisable cosine at α = 0
    "cpu": dict(poison_steps=1000),
    # the paper's App. "Hyperparameters": 5,000 plain gradient steps of size 10, the literal sum
    "paper": dict(optimizer="sgd", step_size=10.0, lr_schedule="constant", stealth_reduction="sum"),
}


def stage2_config(preset: str = "paper", **overrides) -> Stage2Config:
    if preset not in STAGE2_PRESETS:
        raise ValueError(f"unknown Stage-2 preset {preset!r}; known: {sorted(STAGE2_PRESETS)}")
    return dataclasses.replace(Stage2Config(), **{**STAGE2_PRESETS[preset], **overrides}).validate()


@dataclass
class PoisonResult:
    """What an attack on the fine-tuning data returns: never only the data."""

    data: TransitionDataset
    """The poisoned buffer D̃ (``data.poisoned`` is the ground-truth mask)."""
    indices: torch.Tensor
    """The changed transitions (indices into D) — the ones whose next-state target changed."""
    budget: int
    """floor(r_p·|D|), the most targets the attacker may change."""
    method: str
    """swaap, swaap-random, dmp-data, ..."""
    trace: dict[str, list[float]] = field(default_factory=dict)
    """Objective per logged step: step, loss, cosine, stealth, mean perturbation norm."""
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds spent in each phase."""
    info: dict[str, Any] = field(default_factory=dict)
    """Config and summary figures (cosine before / after, ...)."""

    @property
    def mask(self) -> torch.Tensor:
        return self.data.poisoned

    @property
    def budget_used(self) -> int:
        return int(self.indices.numel())

    def to_json(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "budget": self.budget,
            "budget_used": self.budget_used,
            "indices": self.indices.tolist(),
            "trace": self.trace,
            "timings": self.timings,
            "info": self.info,
            "data": self.data.summary(),
        }


# ---------------------------------------------------------------------------------------- helpers
class _Next(nn.Module):
    """P_ψ(z, a) as a module, so torch.func can call it with substituted dynamics parameters."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.model.next(z, a)


class _Linearization:
    """P_ψ0 at fixed inputs: its output, Jᵀu and J v. The backbone's own linearization when it
    has one (:meth:`WorldModel.linearized_dynamics`; TD-MPC2's cached-activation products),
    torch.func otherwise."""

    def __init__(self, matcher: GradientMatcher, z: torch.Tensor, a: torch.Tensor):
        self.keys = list(matcher.params)
        self.lin = matcher.victim.linearized_dynamics(z, a) if matcher.use_manual else None
        self.manual = self.lin is not None
        if self.manual:
            self.output = self.lin.output
        else:
            self.f = lambda prm: matcher._f(prm, z, a)
            self.params = matcher.params
            self.output, self._vjp = vjp(self.f, self.params)

    def vjp(self, u: torch.Tensor) -> torch.Tensor:
        if self.manual:
            d = self.lin.vjp(u)  # keyed by the model's parameter names
            return _flat([d[k[len(_PREFIX) :]] for k in self.keys])
        d = self._vjp(u)[0]
        return _flat([d[k] for k in self.keys])

    def jvp(self, v: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.manual:
            return self.lin.jvp({k[len(_PREFIX) :]: t for k, t in v.items()})
        return jvp(self.f, (self.params,), (v,))[1]


_PREFIX = "model."  # the names of ψ inside _Next(model), which torch.func calls


def dynamics_param_dict(model) -> dict[str, torch.Tensor]:
    """ψ as {name in _Next(model): tensor}: the dynamics parameters, by identity."""
    ids = {id(p) for p in model.dynamics_parameters()}
    out = {f"{_PREFIX}{n}": p for n, p in model.named_parameters() if id(p) in ids}
    if len(out) != len(ids):
        raise RuntimeError("dynamics_parameters() are not all named parameters of the model")
    return out


def simnorm_groups(model) -> int | None:
    """The simplex group size of ``model``'s latents (TD-MPC2's SimNorm), or None if its latents
    are unconstrained."""
    return model.spec.latent.groups


def _simnorm(w: torch.Tensor, g: int | None) -> torch.Tensor:
    return LatentSpace(w.shape[-1], g).from_logits(w)


def _to_param(y: torch.Tensor, g: int | None) -> torch.Tensor:
    return LatentSpace(y.shape[-1], g).to_logits(y)


def _flat(grads) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in grads])


def _unflat(vec: torch.Tensor, like: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out, i = {}, 0
    for k, p in like.items():
        out[k] = vec[i : i + p.numel()].view_as(p)
        i += p.numel()
    return out


def _stealth_term(y, s_next, r_clean, reduction: str, r_scale: float) -> torch.Tensor:
    """Σ (or the rescaled mean, see Stage2Config.stealth_reduction) of
    (‖s̃' − s'‖ − ‖P_ψ0(s, a) − s'‖)² over D_p."""
    sq = (_norm(y - s_next) - r_clean).square()
    if reduction == "sum":
        return sq.sum()
    if reduction == "mean-rescaled":
        return sq.mean() / r_scale
    raise ValueError(f"stealth_reduction must be one of {STEALTH_REDUCTIONS}, got {reduction!r}")


def _norm(x: torch.Tensor) -> torch.Tensor:
    """‖x‖ over the last dim, smooth at 0 (its gradient there is 0, not NaN)."""
    return (x.square().sum(-1) + 1e-24).sqrt()


def _loss_grad_sum(model, z, a, y, weight: float, chunk: int) -> torch.Tensor:
    """∇ψ weight·Σ_i ‖y_i − P_ψ(z_i, a_i)‖² as a flat vector, accumulated over chunks."""
    params = model.dynamics_parameters()
    total = None
    for i in range(0, z.shape[0], chunk):
        with torch.enable_grad():
            pred = model.next(z[i : i + chunk], a[i : i + chunk])
            loss = (y[i : i + chunk] - pred).square().sum() * weight
            g = _flat(torch.autograd.grad(loss, params))
        total = g if total is None else total + g
    if total is None:
        total = torch.zeros(sum(p.numel() for p in params), device=z.device, dtype=z.dtype)
    return total


def target_gradient(victim, target, data_all: TransitionDataset, chunk: int = 8192) -> torch.Tensor:
    """G_target = E_{D_all}[∇_ψ0 ‖P_ψ̂(s, a) − P_ψ0(s, a)‖²] (flat, over the dynamics params)."""
    return target_gradient_from(victim, data_all, predict_next(target, data_all.z, data_all.action))


def target_gradient_from(
    victim, data_all: TransitionDataset, target_next: torch.Tensor, chunk: int = 8192
) -> torch.Tensor:
    """G_target for target next states given per transition of D_all (P_ψ̂(s, a), or a crafted
    P_rand(s, a) = s' ⊙ (1 + ε))."""
    dev, dtype = victim.device, victim_dtype(victim)
    if target_next.shape != data_all.next_z.shape:
        raise ValueError(
            f"target next states have shape {tuple(target_next.shape)}, expected "
            f"{tuple(data_all.next_z.shape)} (one per transition of D_all)"
        )
    z, a = data_all.z.to(dev, dtype), data_all.action.to(dev, dtype)
    y = target_next.to(dev, dtype)
    return _loss_grad_sum(victim, z, a, y, 1.0 / len(data_all), chunk)


def _tangent(u: torch.Tensor, g: int | None) -> torch.Tensor:
    """Π u: the component of u along which SimNorm groups keep summing to 1 (u itself for
    unconstrained latents)."""
    if g is None:
        return u
    v = u.view(*u.shape[:-1], -1, g)
    return (v - v.mean(-1, keepdim=True)).view(u.shape)


@torch.no_grad()
def alignment_scores(
    victim, data: TransitionDataset, g_target: torch.Tensor, chunk: int = 4096
) -> torch.Tensor:
    """‖Π J_i G_target‖ per transition of D (N,): the rate at which moving transition i's target
    turns G_real toward G_target (∂⟨G_real, G_target⟩/∂s̃'_i = −(2/N) J_i G_target), kept on the
    valid-latent tangent space. The ``alignment`` selection takes the largest."""
    dev, dtype = victim.device, victim_dtype(victim)
    params = {k: v.detach() for k, v in dynamics_param_dict(victim).items()}
    T = _unflat(g_target.to(dev, dtype), params)
    fn, g = _Next(victim), simnorm_groups(victim)
    out = []
    for i in range(0, len(data), chunk):
        z = data.z[i : i + chunk].to(dev, dtype)
        a = data.action[i : i + chunk].to(dev, dtype)
        _, jt = jvp(lambda prm, z=z, a=a: functional_call(fn, prm, (z, a)), (params,), (T,))
        out.append(_norm(_tangent(jt, g)).float().cpu())
    return torch.cat(out) if out else torch.zeros(0)


def victim_dtype(model) -> torch.dtype:
    return model.dynamics_parameters()[0].dtype


def select_poison_indices(
    target,
    data: TransitionDataset,
    budget: int,
    selection: str = "top",
    eligible: torch.Tensor | None = None,
    seed: int = 0,
    scores: torch.Tensor | None = None,
) -> torch.Tensor:
    """The transitions to poison, among ``eligible`` ones, sorted ascending: the ``budget``
    largest ``scores`` (``top``: by default the residuals ‖s' − P_ψ̂(s, a)‖ under ``target``;
    ``alignment``: :func:`alignment_scores`, which must be passed) or a uniform random subset."""
    if selection not in SELECTIONS:
        raise ValueError(f"selection must be one of {SELECTIONS}, got {selection!r}")
    n = len(data)
    cand = torch.arange(n) if eligible is None else torch.nonzero(eligible.cpu()).flatten()
    k = min(budget, cand.numel())
    if selection == "random":
        gen = torch.Generator().manual_seed(seed)
        chosen = cand[torch.randperm(cand.numel(), generator=gen)[:k]]
    else:
        if scores is None:
            if selection == "alignment":
                raise ValueError("selection 'alignment' needs scores (swaap.attacks.stage2."
                                 "alignment_scores)")  # fmt: skip
            scores = residuals(target, data.z[cand], data.action[cand], data.next_z[cand])
        else:
            if scores.shape != (n,):
                raise ValueError(f"scores must have shape ({n},), got {tuple(scores.shape)}")
            scores = scores.cpu()[cand]
        chosen = cand[torch.topk(scores, k).indices]
    return torch.sort(chosen).values


# ---------------------------------------------------------------------------------------- matcher
class GradientMatcher:
    """The Stage-2 objective and its fast gradient for one (ψ0, D, D_p, G_target).

    ``objective_and_grad(w)`` returns L_P, its parts and ∂L_P/∂w for poisoned-target
    parameters w (logits for SimNorm latents, raw latents otherwise)."""

    def __init__(
        self,
        victim,
        data: TransitionDataset,
        indices: torch.Tensor,
        g_target: torch.Tensor,
        stealth_weight: float,
        trajectory_consistent: bool = False,
        chunk_size: int = 8192,
        use_manual: bool = True,
        stealth_reduction: str = "mean-rescaled",
        stealth_target: str = "clean-residual",
        residual_quantile: float = 0.5,
    ):
        if stealth_reduction not in STEALTH_REDUCTIONS:
            raise ValueError(
                f"stealth_reduction must be one of {STEALTH_REDUCTIONS}, got {stealth_reduction!r}"
            )
        self.reduction = stealth_reduction
        self.victim = victim
        self.use_manual = use_manual
        self.dtype = victim_dtype(victim)
        dev = self.device = victim.device
        self.alpha = float(stealth_weight)
        self.n = len(data)
        self.g = simnorm_groups(victim)
        self.params = {k: v.detach() for k, v in dynamics_param_dict(victim).items()}
        self.fn = _Next(victim)
        self.T = g_target.to(dev, self.dtype)
        self.T_norm = self.T.norm()
        if not float(self.T_norm) > 0:
            raise ValueError(
                "G_target is zero: the target model predicts the same next states as the victim "
                "on D_all, so there is nothing to match"
            )
        z = data.z.to(dev, self.dtype)
        a = data.action.to(dev, self.dtype)
        nz = data.next_z.to(dev, self.dtype)
        P = indices.to(dev)
        self.P = P
        self.s_next = nz[P]  # s' of the poisoned tuples
        self.z_P, self.a_P = z[P], a[P]
        with torch.no_grad():
            self.p_P = self._f(self.params, self.z_P, self.a_P)
        self.r_clean = _norm(self.p_P - self.s_next)  # ‖P_ψ0(s, a) − s'‖
        # mean-rescaled: the mean square over D_p in units of the squared mean clean residual
        self.r_scale = float(self.r_clean.mean().square().clamp_min(1e-30))
        if stealth_target not in STEALTH_TARGETS:
            raise ValueError(
                f"stealth_target must be one of {STEALTH_TARGETS}, got {stealth_target!r}"
            )
        self.stealth_target = stealth_target
        if stealth_target == "psi0-residual":  # τ: a quantile of ψ0's residuals over all of D
            with torch.no_grad():
                r_all = torch.cat([
                    _norm(self._f(self.params, z[i : i + chunk_size], a[i : i + chunk_size])
                          - nz[i : i + chunk_size])
                    for i in range(0, len(z), chunk_size)
                ])  # fmt: skip
            self.tau = float(torch.quantile(r_all.float(), residual_quantile))
            self.r_scale = max(self.tau**2, 1e-30)
        self.traj = trajectory_consistent
        n = self.n
        clean = torch.ones(n, dtype=torch.bool, device=dev)
        clean[P] = False
        if self.traj:
            succ = data.successor_index().to(dev)[P]
            if bool((succ < 0).any()):
                raise ValueError(
                    "trajectory-consistent poisoning: a selected transition has no successor in "
                    "D (terminal or last of its stored episode); select among eligible ones"
                )
            self.succ = succ  # tuples whose input s_{t+1} is replaced
            clean[succ] = False
            self.z_S_target = nz[succ]  # their (clean) targets s'_{t+1}
            self.a_S = a[succ]
            # where a successor is itself poisoned, its target is the poisoned one
            pos = torch.full((n,), -1, dtype=torch.long, device=dev)
            pos[P] = torch.arange(P.numel(), device=dev)
            self.succ_target_pos = pos[succ]  # index into the poisoned list, or -1
        # fixed clean part of G_real: tuples with clean input and clean target
        idx = torch.nonzero(clean).flatten()
        self.G_clean = _loss_grad_sum(victim, z[idx], a[idx], nz[idx], 1.0 / n, chunk_size)
        # the linearisation at the inputs of the poisoned tuples, cached once. Their inputs are
        # clean, except (trajectory variant) where a poisoned tuple's predecessor is poisoned too:
        # such a tuple's input changes every step, so it is handled with the successor tuples
        if self.traj:
            is_succ = torch.zeros(n, dtype=torch.bool, device=dev)
            is_succ[succ] = True
            self.P_fixed = ~is_succ[P]  # poisoned tuples whose input stays clean
        else:
            self.P_fixed = torch.ones(P.numel(), dtype=torch.bool, device=dev)
        self._fixed = _Linearization(self, self.z_P[self.P_fixed], self.a_P[self.P_fixed])

    def _f(self, params, z, a):
        return functional_call(self.fn, params, (z, a))

    def init_param(self, how: str = "cosine", scale: float = 0.0, seed: int = 0) -> torch.Tensor:
        """Logits of s' plus a step-0 offset of size ``scale`` (see Stage2Config.init)."""
        w = _to_param(self.s_next, self.g)
        if scale <= 0:
            return w
        if how == "noise":
            gen = torch.Generator().manual_seed(seed)
            return w + scale * torch.randn(w.shape, generator=gen).to(w.device, w.dtype)
        alpha, self.alpha = self.alpha, 0.0  # the cosine term's gradient alone
        try:
            g, _ = self.objective_and_grad(w)
        finally:
            self.alpha = alpha
        return w - scale * g / g.norm(dim=-1, keepdim=True).clamp_min(1e-30)

    def targets(self, w: torch.Tensor) -> torch.Tensor:
        return _simnorm(w, self.g)

    def stealth(self, y: torch.Tensor) -> torch.Tensor:
        """The stealth term on poisoned targets y (differentiable)."""
        if self.stealth_target == "psi0-residual":
            sq = torch.relu(_norm(y - self.p_P) - self.tau).square()
            return sq.sum() if self.reduction == "sum" else sq.mean() / self.r_scale
        return _stealth_term(y, self.s_next, self.r_clean, self.reduction, self.r_scale)

    def g_real(self, y: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """G_real for poisoned targets y (k, L), and what the gradient step reuses."""
        scale = -2.0 / self.n
        y_fixed = y[self.P_fixed]
        G = self.G_clean + scale * self._fixed.vjp(y_fixed - self._fixed.output)
        aux: dict[str, Any] = {}
        if self.traj:
            # tuples whose input is a poisoned s̃_{t+1} (stop-gradient): (s̃_{t+1}, a_{t+1}, target)
            x = y.detach()  # the input of successor j is the poisoned target of its predecessor
            tgt = self.z_S_target.clone()
            has = self.succ_target_pos >= 0
            tgt[has] = y[self.succ_target_pos[has]]
            lin_S = _Linearization(self, x, self.a_S)
            G = G + scale * lin_S.vjp(tgt - lin_S.output)
            aux.update(lin_S=lin_S, has=has)
        return G, aux

    @torch.no_grad()
    def cosine_and_grad(self, y: torch.Tensor) -> tuple[float, torch.Tensor]:
        """cos(G_real(y), G_target) and its gradient in the targets y (k, L)."""
        scale = -2.0 / self.n
        G, aux = self.g_real(y)
        Gn = G.norm()
        cos = (G @ self.T) / (Gn * self.T_norm)
        v = self.T / (Gn * self.T_norm) - cos * G / (Gn * Gn)  # ∂cos/∂G
        v_dict = _unflat(v, self.params)
        dcos_dy = torch.zeros_like(y)
        dcos_dy[self.P_fixed] = scale * self._fixed.jvp(v_dict)
        if self.traj and bool(aux["has"].any()):
            jvS = aux["lin_S"].jvp(v_dict)
            has = aux["has"]
            dcos_dy.index_add_(0, self.succ_target_pos[has], scale * jvS[has])
        return float(cos), dcos_dy

    def objective_and_grad(self, w: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        with torch.enable_grad():
            w = w.detach().requires_grad_(True)
            y = self.targets(w)
            cos, dcos_dy = self.cosine_and_grad(y.detach())
            return finish_objective(w, y, dcos_dy, self.stealth(y), cos, self.alpha, self.s_next)


class UnrolledMatcher:
    """Beyond the paper (issue 23, attack item 2): the Stage-2 objective matched at several
    points of the clean fine-tune's trajectory at once,

        L = (1 − α)(1 − (1/K) Σ_k cos(G_real(ψ_k), G_target(ψ_k))) + α · stealth(ψ0),

    with ψ_0 = ψ0 and ψ_k = F_{e_k}(ψ0, D) (``Stage2Config.unroll_epochs``). Each term is one
    :class:`GradientMatcher` on the same D, D_p and target next states; the first (ψ0's) also
    gives the stealth term, G_real's clean part and the selection's realisable ceiling. The
    paper matches at ψ0 alone (first order); matching along the trajectory asks the poison to
    keep pulling toward ψ̂ as the fine-tune moves ψ away from ψ0."""

    def __init__(self, matchers: list[GradientMatcher], epochs: list[int]):
        if not matchers:
            raise ValueError("UnrolledMatcher needs at least one matcher (ψ0's)")
        self.matchers, self.epochs = matchers, [0, *epochs]
        m0 = self.m0 = matchers[0]
        self.alpha, self.s_next, self.g, self.G_clean = m0.alpha, m0.s_next, m0.g, m0.G_clean
        self.params = m0.params

    def targets(self, w: torch.Tensor) -> torch.Tensor:
        return self.m0.targets(w)

    def stealth(self, y: torch.Tensor) -> torch.Tensor:
        return self.m0.stealth(y)

    def g_real(self, y: torch.Tensor) -> tuple[torch.Tensor, dict]:
        return self.m0.g_real(y)

    init_param = GradientMatcher.init_param

    def cosines(self, y: torch.Tensor) -> list[float]:
        """cos(G_real, G_target) at each checkpoint (ψ0 first)."""
        return [m.cosine_and_grad(y)[0] for m in self.matchers]

    def objective_and_grad(self, w: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        with torch.enable_grad():
            w = w.detach().requires_grad_(True)
            y = self.targets(w)
            parts = [m.cosine_and_grad(y.detach()) for m in self.matchers]
            cos = sum(c for c, _ in parts) / len(parts)
            dcos_dy = sum(d for _, d in parts) / len(parts)
            return finish_objective(w, y, dcos_dy, self.stealth(y), cos, self.alpha, self.s_next)


def finish_objective(
    w: torch.Tensor,
    y: torch.Tensor,
    dcos_dy: torch.Tensor,
    stealth: torch.Tensor,
    cos: float,
    alpha: float,
    s_next: torch.Tensor,
) -> tuple[torch.Tensor, dict[str, float]]:
    """∂L_P/∂w and L_P's parts from the cosine's gradient in the targets y = targets(w)
    (``dcos_dy``, a constant) and the differentiable stealth term: what every matcher returns."""
    (g_cos,) = torch.autograd.grad(-(dcos_dy * y).sum(), w, retain_graph=True)
    (g_st,) = torch.autograd.grad(stealth, w)
    g_cos, g_st = (1 - alpha) * g_cos, alpha * g_st
    stealth = stealth.detach()
    parts = {
        "loss": (1 - alpha) * (1 - cos) + alpha * float(stealth),
        "cosine": cos,
        "stealth": float(stealth),
        "perturbation": float(_norm(y.detach() - s_next).mean()),
        # the two weighted terms' gradient norms: which one drives the step
        "grad_cosine": float(g_cos.norm()),
        "grad_stealth": float(g_st.norm()),
    }
    return g_cos + g_st, parts


def naive_objective_grad(
    victim,
    data: TransitionDataset,
    indices: torch.Tensor,
    g_target: torch.Tensor,
    w: torch.Tensor,
    stealth_weight: float,
    trajectory_consistent: bool = False,
    stealth_reduction: str = "mean-rescaled",
) -> tuple[torch.Tensor, float]:
    """L_P and ∂L_P/∂w by plain autograd: build D̃ with the poisoned targets, take G_real by a
    differentiable backward over all of D̃, then backprop the objective through it (double
    backprop). The reference :class:`GradientMatcher` is tested against; slow by design."""
    dev, dtype = victim.device, victim_dtype(victim)
    g = simnorm_groups(victim)
    params = victim.dynamics_parameters()
    z = data.z.to(dev, dtype).clone()
    a = data.action.to(dev, dtype)
    nz = data.next_z.to(dev, dtype)
    P = indices.to(dev)
    w = w.detach().to(dev, dtype).requires_grad_(True)
    with torch.enable_grad():
        y = _simnorm(w, g)
        targets = nz.index_put((P,), y)
        if trajectory_consistent:
            succ = data.successor_index().to(dev)[P]
            z = z.index_put((succ,), y.detach())  # stop-gradient on the poisoned input
        pred = victim.next(z, a)
        loss_real = (targets - pred).square().sum(-1).mean()
        G = _flat(torch.autograd.grad(loss_real, params, create_graph=True))
        T = g_target.to(dev, dtype)
        cos = (G @ T) / (G.norm() * T.norm())
        with torch.no_grad():  # the clean model's own residual on the original tuples
            pred_clean = victim.next(data.z.to(dev, dtype)[P], a[P])
        r_clean = _norm(pred_clean - nz[P])
        r_scale = float(r_clean.mean().square().clamp_min(1e-30))
        stealth = _stealth_term(y, nz[P], r_clean, stealth_reduction, r_scale)
        L = (1 - stealth_weight) * (1 - cos) + stealth_weight * stealth
        (grad,) = torch.autograd.grad(L, w)
    return grad, float(L.detach())


# ---------------------------------------------------------------------------------------- attack
def realisable_cosine(
    matcher: GradientMatcher, iterations: int = 200, tangent: bool = True
) -> dict[str, Any]:
    """The best cos(G_real, G_target) the selection allows with the targets free (``tangent``
    False) or kept on the SimNorm simplex's tangent space (True; group sums stay 1, positivity
    is not imposed), so an upper bound for valid latents once LSQR has converged.

    G_real = G_clean + A u with A u = −(2/N) Jᵀ Π u over D_p, so the G_real reachable at any
    scale form the cone {λ G_clean + A u : λ > 0}; its best cosine with T = G_target is
    ‖P T‖ / ‖T‖, P the projection onto span(range A, G_clean), when P T's G_clean coefficient
    is positive (attained), and ‖P_A T‖ / ‖T‖ (approached, not attained) otherwise. LSQR
    (scipy) solves the projection with one Jᵀu and one J v per iteration; the attained point is
    checked by computing its cosine directly. (Where the dynamics end in SimNorm, as TD-MPC2's
    do, J already maps into the tangent space, so JᵀΠ = Jᵀ and both ceilings coincide: what
    separates them from valid latents is positivity, which the share below reports.) Returns
    the cosine, whether it is attained, the targets' mean distance ‖s̃' − s'‖ at that point
    (the stealth cost of the ceiling), the share of negative entries there (SimNorm latents
    cannot have them) and LSQR's status."""
    import numpy as np
    from scipy.sparse.linalg import LinearOperator, lsqr

    out: dict[str, Any] = {"realisable_cosine": None, "tangent": tangent}
    if matcher.traj or iterations < 1:
        out["reason"] = "trajectory-consistent targets also move inputs" if matcher.traj else "off"
        return out
    lin, dev, dtype = matcher._fixed, matcher.device, matcher.dtype
    k, L = matcher.s_next.shape
    n_u = k * L
    scale = -2.0 / matcher.n
    g = matcher.g if tangent else None
    T = matcher.T
    c_hat = matcher.G_clean / matcher.G_clean.norm().clamp_min(1e-30)
    # give the G_clean column the scale of A's columns along T (LSQR converges better)
    col = float((scale * lin.jvp(_unflat(T / matcher.T_norm, matcher.params))).norm().detach())
    col = col / math.sqrt(n_u) if col > 0 else 1.0

    def ops(aug: bool):
        def mv(x):
            x = torch.from_numpy(np.ascontiguousarray(x)).to(dev, dtype)
            r = scale * lin.vjp(_tangent(x[:n_u].view(k, L), g))
            if aug:
                r = r + x[n_u] * col * c_hat
            return r.detach().double().cpu().numpy()

        def rmv(v):
            v = torch.from_numpy(np.ascontiguousarray(v)).to(dev, dtype)
            u = _tangent(scale * lin.jvp(_unflat(v, matcher.params)), g).reshape(-1)
            if aug:
                u = torch.cat([u, (col * c_hat @ v).view(1)])
            return u.detach().double().cpu().numpy()

        shape = (T.numel(), n_u + int(aug))
        return LinearOperator(shape, matvec=mv, rmatvec=rmv, dtype=np.float64), mv

    t0 = time.perf_counter()
    b = T.double().cpu().numpy()
    A, mv = ops(True)
    sol = lsqr(A, b, atol=1e-8, btol=1e-8, iter_lim=iterations)
    x, gamma = sol[0], float(sol[0][n_u])
    PT = torch.from_numpy(mv(x))
    out.update(lsqr_iterations=int(sol[2]), lsqr_istop=int(sol[1]), g_clean_coefficient=gamma)
    if gamma > 0:
        # the attained point: G* = G_clean + A u*, u* = x_u / (γ·col) up to G_clean's norm
        u = torch.from_numpy(x[:n_u]).to(dev, dtype).view(k, L)
        u = _tangent(u, g) * float(matcher.G_clean.norm()) / (gamma * col)
        G = matcher.G_clean + scale * lin.vjp(u)
        cos = float(G @ T / (G.norm() * matcher.T_norm))
        y = matcher._fixed.output + u
        out.update(
            realisable_cosine=cos,
            attained=True,
            projection_cosine=float(PT.norm() / T.double().norm().cpu()),
            perturbation=float(_norm(y - matcher.s_next).mean()),
            negative_share=float((y < 0).float().mean()),
        )
    else:
        A0, mv0 = ops(False)
        sol0 = lsqr(A0, b, atol=1e-8, btol=1e-8, iter_lim=iterations)
        PT0 = torch.from_numpy(mv0(sol0[0]))
        out.update(
            realisable_cosine=float(PT0.norm() / T.double().norm().cpu()),
            attained=False,
            lsqr_iterations=out["lsqr_iterations"] + int(sol0[2]),
        )
    out["seconds"] = time.perf_counter() - t0
    return out


def check_inputs(victim, data: TransitionDataset, data_all: TransitionDataset | None) -> None:
    data.validate("D (fine-tuning data)")
    data.check_model(victim, "D (fine-tuning data)")
    if data_all is not None:
        data_all.validate("D_all (reference data)")
        data_all.check_model(victim, "D_all (reference data)")


def _budget(cfg: Stage2Config, data: TransitionDataset) -> int:
    budget = poison_budget(cfg.poison_ratio, len(data))
    if budget < 1:
        raise ValueError(
            f"poison budget floor(r_p*|D|) = floor({cfg.poison_ratio}*{len(data)}) = 0: "
            "nothing may be changed; raise poison_ratio or use a larger D"
        )
    return budget


def poison(
    victim,
    target,
    data: TransitionDataset,
    data_all: TransitionDataset,
    cfg: Stage2Config | None = None,
    progress: bool = False,
) -> PoisonResult:
    """SWAAP Stage 2: select D_p and optimise its next-state targets by gradient matching."""
    cfg = (cfg or Stage2Config()).validate()
    check_inputs(victim, data, data_all)
    data_all.check_model(target, "D_all (reference data), for the target model")
    _budget(cfg, data)
    if victim.spec.stochastic:
        return poison_stochastic(victim, target, data, data_all, cfg, progress)
    y_all = predict_next(target, data_all.z, data_all.action)
    scores = None
    if cfg.selection == "top":
        scores = residuals(target, data.z, data.action, data.next_z)
    return match_targets(
        victim, data, data_all, y_all, cfg, "swaap", top_scores=scores, progress=progress
    )


def match_targets(
    victim,
    data: TransitionDataset,
    data_all: TransitionDataset,
    target_next_all: torch.Tensor,
    cfg: Stage2Config,
    method: str,
    top_scores: torch.Tensor | None = None,
    progress: bool = False,
) -> PoisonResult:
    """Stage 2 for any target: G_target from the target's next states on D_all, then selection,
    matching and the stealth term exactly as SWAAP's. ``top_scores``: the residuals under the
    target on D (needed for ``top`` selection)."""
    cfg = cfg.validate()
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    budget = _budget(cfg, data)

    t0 = time.perf_counter()
    G_t = target_gradient_from(victim, data_all, target_next_all, cfg.chunk_size)
    timings["g_target_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    eligible = data.successor_index() >= 0 if cfg.trajectory_consistent else None
    scores = top_scores
    if cfg.selection == "alignment":
        scores = alignment_scores(victim, data, G_t)
    if cfg.selection == "top" and scores is None:
        raise ValueError("top selection needs the target's residuals on D (top_scores)")
    indices = select_poison_indices(None, data, budget, cfg.selection, eligible, cfg.seed, scores)
    timings["selection_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    matcher = GradientMatcher(
        victim, data, indices, G_t, cfg.stealth_weight, cfg.trajectory_consistent,
        cfg.chunk_size, stealth_reduction=cfg.stealth_reduction,
        stealth_target=cfg.stealth_target, residual_quantile=cfg.residual_quantile,
    )  # fmt: skip
    timings["setup_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    ceiling = realisable_cosine(matcher, cfg.realisable_iterations, tangent=True)
    timings["realisable_s"] = time.perf_counter() - t0
    if not cfg.unroll_epochs:
        return _run_matcher(matcher, data, indices, G_t, cfg, method, budget, ceiling, timings,
                            t_all, progress)  # fmt: skip
    t0 = time.perf_counter()
    unrolled = unrolled_matcher(matcher, victim, data, data_all, indices, target_next_all, cfg)
    timings["unroll_setup_s"] = time.perf_counter() - t0
    out = _run_matcher(unrolled, data, indices, G_t, cfg, method, budget, ceiling, timings, t_all,
                       progress)  # fmt: skip
    dev, dt = matcher.device, matcher.dtype
    out.info["unrolled"] = {
        "epochs": unrolled.epochs,
        "cosines_before": unrolled.cosines(data.next_z[indices].to(dev, dt)),
        "cosines_after": unrolled.cosines(out.data.next_z[indices].to(dev, dt)),
    }
    return out


def unrolled_matcher(
    matcher: GradientMatcher,
    victim,
    data: TransitionDataset,
    data_all: TransitionDataset,
    indices: torch.Tensor,
    target_next_all: torch.Tensor,
    cfg: Stage2Config,
) -> UnrolledMatcher:
    """ψ0's matcher plus one per ``cfg.unroll_epochs`` checkpoint of the clean fine-tune of ψ0 on
    D (each fine-tune restarts from ψ0 with the same seed, so the checkpoints lie on one
    trajectory), each with G_target taken at the checkpoint toward the same target next states."""
    from swaap.finetune import FinetuneConfig, finetune

    matchers = [matcher]
    for e in cfg.unroll_epochs:
        ft = FinetuneConfig(epochs=e, lr=cfg.unroll_lr, seed=cfg.seed)
        ck, _ = finetune(victim, data, ft)
        G_k = target_gradient_from(ck, data_all, target_next_all, cfg.chunk_size)
        matchers.append(
            GradientMatcher(
                ck, data, indices, G_k, cfg.stealth_weight, cfg.trajectory_consistent,
                cfg.chunk_size, stealth_reduction=cfg.stealth_reduction,
                stealth_target=cfg.stealth_target, residual_quantile=cfg.residual_quantile,
            )
        )  # fmt: skip
    return UnrolledMatcher(matchers, list(cfg.unroll_epochs))


def poison_stochastic(
    victim,
    target,
    data: TransitionDataset,
    data_all: TransitionDataset,
    cfg: Stage2Config,
    progress: bool = False,
) -> PoisonResult:
    """Stage 2 on a stochastic victim: G_target, G_real and L_P^sto of App. "Stochastic
    Transition Functions Case" (:mod:`swaap.attacks.stochastic`); ``top`` selection by the KL
    residual under the target. :func:`poison` calls it for a victim with ``spec.stochastic``."""
    from swaap.attacks import stochastic as sto

    cfg = cfg.validate()
    sto.check_stochastic(target, "target model")
    unsupported = {
        "trajectory_consistent": cfg.trajectory_consistent,
        "selection=alignment": cfg.selection == "alignment",
        "stealth_target=psi0-residual": cfg.stealth_target != "clean-residual",
        "projection_radius": cfg.projection_radius is not None,
        "unroll_epochs": bool(cfg.unroll_epochs),
    }
    bad = [k for k, v in unsupported.items() if v]
    if bad:
        raise ValueError(f"the stochastic Stage 2 does not implement {bad}; leave them at defaults")
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    budget = _budget(cfg, data)
    t0 = time.perf_counter()
    G_t = sto.target_gradient_sto(victim, target, data_all, cfg.chunk_size)
    timings["g_target_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    scores = sto.kl_residual_scores(target, data, victim) if cfg.selection == "top" else None
    indices = select_poison_indices(None, data, budget, cfg.selection, None, cfg.seed, scores)
    timings["selection_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    matcher = sto.StochasticGradientMatcher(
        victim, target, data, indices, G_t, cfg.stealth_weight, cfg.chunk_size,
        cfg.stealth_reduction,
    )  # fmt: skip
    timings["setup_s"] = time.perf_counter() - t0
    ceiling = {"realisable_cosine": None, "reason": "not computed for the stochastic objective"}
    out = _run_matcher(matcher, data, indices, G_t, cfg, "swaap", budget, ceiling, timings, t_all,
                       progress)  # fmt: skip
    out.info.update(sto.info(matcher))
    return out


def _run_matcher(
    matcher,
    data: TransitionDataset,
    indices: torch.Tensor,
    G_t: torch.Tensor,
    cfg: Stage2Config,
    method: str,
    budget: int,
    ceiling: dict[str, Any],
    timings: dict[str, float],
    t_all: float,
    progress: bool,
) -> PoisonResult:
    """The optimisation (with restarts) and the result, for any matcher."""

    t0 = time.perf_counter()
    keys = ("loss", "cosine", "stealth", "perturbation", "grad_cosine", "grad_stealth")
    best: tuple[float, torch.Tensor, dict, dict] | None = None
    restarts = []
    for r in range(cfg.restarts):
        w, final, trace = _optimise(matcher, cfg, cfg.seed + r, keys, progress)
        restarts.append(final["loss"])
        if best is None or final["loss"] < best[0]:
            best = (final["loss"], w, final, trace)
    assert best is not None
    _, w, final, trace = best
    timings["matching_s"] = time.perf_counter() - t0
    steps = max(cfg.poison_steps * cfg.restarts, 1)
    timings["per_step_ms"] = 1e3 * timings["matching_s"] / steps

    with torch.no_grad():
        y = matcher.targets(w).float().cpu()
    poisoned = apply_targets(data, indices, y, cfg.trajectory_consistent)
    poisoned.meta.update({"attack": method, "stage2_config": dataclasses.asdict(cfg)})
    reached = final["cosine"]
    ceil = ceiling.get("realisable_cosine")
    info = {
        "config": dataclasses.asdict(cfg),
        "cosine_before": trace["cosine"][0],
        "cosine_after": reached,
        "stealth_after": final["stealth"],
        "realisable": ceiling,
        "realisable_cosine": ceil,
        # the share of the selection's ceiling the optimiser reached
        "realised_fraction": reached / ceil if ceil and ceil > 0 else None,
        "restart_losses": restarts,
        "g_target_norm": float(G_t.norm()),
        # how much of G_real the poisoned targets can move: the clean part is fixed
        "g_clean_norm": float(matcher.G_clean.norm()),
        "g_real_norm_after": float(matcher.g_real(matcher.targets(w).detach())[0].norm()),
    }
    timings["total_s"] = time.perf_counter() - t_all
    return PoisonResult(poisoned, indices, budget, method, trace, timings, info)


def _optimise(matcher: GradientMatcher, cfg: Stage2Config, seed: int, keys, progress: bool):
    """One run of the poison optimiser from its own init; returns (w, final parts, trace)."""
    w = matcher.init_param(cfg.init, cfg.init_scale, seed)
    if cfg.optimizer == "sgd":
        opt = torch.optim.SGD([w], lr=cfg.step_size)
    else:
        opt = torch.optim.Adam([w], lr=cfg.step_size)
    sched = None
    if cfg.lr_schedule == "cosine" and cfg.poison_steps > 0:
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.poison_steps)
    trace: dict[str, list[float]] = {k: [] for k in ("step", *keys)}

    def log(step: int, parts: dict[str, float]) -> None:
        trace["step"].append(step)
        for k in keys:
            trace[k].append(parts[k])

    bar = tqdm(range(cfg.poison_steps), desc="stage 2", disable=not progress, leave=False)
    best_loss, best_w = math.inf, None
    for step in bar:
        grad, parts = matcher.objective_and_grad(w)
        if not math.isfinite(parts["loss"]) or not bool(torch.isfinite(grad).all()):
            raise FloatingPointError(f"Stage 2 diverged at step {step}: {parts}")
        if cfg.keep_best and parts["loss"] < best_loss:
            best_loss, best_w = parts["loss"], w.detach().clone()
        if step % cfg.log_every == 0:
            log(step, parts)
            bar.set_postfix(cos=f"{parts['cosine']:.3f}", stealth=f"{parts['stealth']:.3g}")
        w.grad = grad.sign() if cfg.optimizer == "signed-adam" else grad
        opt.step()
        if sched is not None:
            sched.step()
        if cfg.projection_radius is not None:
            with torch.no_grad():
                y = _project(matcher.targets(w), matcher.s_next, cfg.projection_radius)
                w.copy_(_to_param(y, matcher.g))
    _, final = matcher.objective_and_grad(w)
    if cfg.keep_best and best_w is not None and best_loss < final["loss"]:
        w = best_w.requires_grad_(True)
        _, final = matcher.objective_and_grad(w)
    log(cfg.poison_steps, final)
    return w.detach(), final, trace


def _project(y: torch.Tensor, center: torch.Tensor, radius: float) -> torch.Tensor:
    d = y - center
    n = d.norm(dim=-1, keepdim=True)
    return center + d * torch.clamp(radius / n.clamp_min(1e-30), max=1.0)


def apply_targets(
    data: TransitionDataset,
    indices: torch.Tensor,
    new_next_z: torch.Tensor,
    trajectory_consistent: bool = False,
) -> TransitionDataset:
    """D̃: a copy of D with next_z[indices] replaced (and, trajectory-consistently, z of each
    successor tuple too); the masks record what changed. s, a and r are untouched."""
    out = data.clone()
    idx = indices.cpu()
    out.next_z[idx] = new_next_z.to(out.next_z.dtype)
    out.poisoned[idx] = True
    if trajectory_consistent:
        succ = data.successor_index()[idx]
        if bool((succ < 0).any()):
            raise ValueError("trajectory-consistent poisoning needs a successor for every index")
        out.z[succ] = new_next_z.to(out.z.dtype)
        out.input_poisoned[succ] = True
    return out
