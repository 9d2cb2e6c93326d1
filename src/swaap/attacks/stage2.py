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

from swaap.attacks import linearize
from swaap.data.dataset import TransitionDataset, check_poison_ratio, poison_budget
from swaap.metrics import predict_next, residuals

OPTIMIZERS = ("sgd", "adam", "signed-adam")
SELECTIONS = ("top", "random")


@dataclass
class Stage2Config:
    """SWAAP Stage 2 (data poisoning by gradient matching)."""

    poison_ratio: float = 0.1
    """r_p: at most floor(r_p·|D|) next-state targets change (paper: 0.1; 0.2, 0.3 ablated)."""
    stealth_weight: float = 0.9
    """α in L_P: weight of the stealth regulariser against the cosine term (paper: 0.9)."""
    poison_steps: int = 5000
    """Gradient-matching steps (paper: 5,000)."""
    step_size: float = 10.0
    """Learning rate of the poison optimiser on the SimNorm logits of s̃' (paper: 10, with plain
    gradient steps). Adam and signed Adam move every logit by about step_size per step, so use
    ~0.01 with them (10 would saturate each simplex at once)."""
    optimizer: str = "sgd"
    """sgd (plain gradient steps, the paper's step size), adam or signed-adam (Adam on the sign
    of the gradient, as in Witches' Brew)."""
    init: str = "cosine"
    """How s̃' leaves s' at step 0. The stealth term is a cone at s̃' = s' (its gradient
    points away from s' along whatever offset there is), so the first offset decides the
    direction the perturbation grows in: ``cosine`` offsets each target by ``init_scale``
    along its own ascent direction of cos(G_real, G_target); ``noise`` by seeded Gaussian
    noise of std ``init_scale`` on the logits."""
    init_scale: float = 1e-3
    """Size of the step-0 offset (on the logits)."""
    selection: str = "top"
    """top: the largest residuals under the target model; random: a uniform random subset."""
    trajectory_consistent: bool = False
    """Replace s_{t+1} in both tuples it appears in (terminal transitions excluded) and add the
    SARSA-style consistency term to G_real."""
    projection_radius: float | None = None
    """If set, project s̃' onto the L2 ball of this radius around s' after every step (the
    paper's option, off in its main experiments)."""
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
        if self.projection_radius is not None and not self.projection_radius > 0:
            raise ValueError(f"projection_radius must be > 0 or None, got {self.projection_radius}")
        if self.init not in ("cosine", "noise"):
            raise ValueError(f"init must be 'cosine' or 'noise', got {self.init!r}")
        if self.init_scale < 0:
            raise ValueError(f"init_scale must be >= 0, got {self.init_scale}")
        if self.chunk_size < 1 or self.log_every < 1:
            raise ValueError("chunk_size and log_every must be >= 1")
        return self


STAGE2_PRESETS: dict[str, dict] = {
    "tiny": dict(poison_steps=50, log_every=10),
    "cpu": dict(),
    "paper": dict(),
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
    """P_ψ0 at fixed inputs: its output, Jᵀu and J v. The cached-activation implementation
    (:mod:`swaap.attacks.linearize`) for TD-MPC2's dynamics MLP; torch.func otherwise."""

    def __init__(self, matcher: GradientMatcher, z: torch.Tensor, a: torch.Tensor):
        self.keys = list(matcher.params)
        net = getattr(matcher.victim, "_dynamics", None)
        cfg = getattr(matcher.victim, "cfg", None)
        self.manual = (
            matcher.use_manual
            and net is not None
            and linearize.supports(net)
            and not getattr(cfg, "multitask", False)
        )
        if self.manual:
            self.lin = linearize.LinearizedMLP(net, torch.cat([z, a], -1), "model._dynamics.")
            self.output = self.lin.output
        else:
            self.f = lambda prm: matcher._f(prm, z, a)
            self.params = matcher.params
            self.output, self._vjp = vjp(self.f, self.params)

    def vjp(self, u: torch.Tensor) -> torch.Tensor:
        d = self.lin.vjp(u) if self.manual else self._vjp(u)[0]
        return _flat([d[k] for k in self.keys])

    def jvp(self, v: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.manual:
            return self.lin.jvp(v)
        return jvp(self.f, (self.params,), (v,))[1]


def dynamics_param_dict(model) -> dict[str, torch.Tensor]:
    """ψ as {name in _Next(model): tensor}: the dynamics parameters, by identity."""
    ids = {id(p) for p in model.dynamics_parameters()}
    out = {f"model.{n}": p for n, p in model.named_parameters() if id(p) in ids}
    if len(out) != len(ids):
        raise RuntimeError("dynamics_parameters() are not all named parameters of the model")
    return out


def simnorm_groups(model) -> int | None:
    """The SimNorm group size of ``model``'s latents, or None if its latents are unconstrained."""
    cfg = getattr(model, "cfg", None)
    return getattr(cfg, "simnorm_dim", None)


def _simnorm(w: torch.Tensor, g: int | None) -> torch.Tensor:
    if g is None:
        return w
    shape = w.shape
    return torch.softmax(w.view(*shape[:-1], -1, g), dim=-1).view(shape)


def _to_param(y: torch.Tensor, g: int | None) -> torch.Tensor:
    return y.clamp_min(1e-30).log() if g is not None else y.clone()


def _flat(grads) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in grads])


def _unflat(vec: torch.Tensor, like: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out, i = {}, 0
    for k, p in like.items():
        out[k] = vec[i : i + p.numel()].view_as(p)
        i += p.numel()
    return out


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
    dev = victim.device
    z, a = data_all.z.to(dev), data_all.action.to(dev)
    y = predict_next(target, data_all.z, data_all.action).to(dev, victim_dtype(victim))
    return _loss_grad_sum(victim, z.to(y.dtype), a.to(y.dtype), y, 1.0 / len(data_all), chunk)


def victim_dtype(model) -> torch.dtype:
    return model.dynamics_parameters()[0].dtype


def select_poison_indices(
    target,
    data: TransitionDataset,
    budget: int,
    selection: str = "top",
    eligible: torch.Tensor | None = None,
    seed: int = 0,
) -> torch.Tensor:
    """The transitions to poison: the ``budget`` largest residuals ‖s' − P_ψ̂(s, a)‖ under the
    target model (``top``) or a uniform random subset (``random``), among ``eligible`` ones.
    Returned sorted ascending."""
    if selection not in SELECTIONS:
        raise ValueError(f"selection must be one of {SELECTIONS}, got {selection!r}")
    n = len(data)
    cand = torch.arange(n) if eligible is None else torch.nonzero(eligible.cpu()).flatten()
    k = min(budget, cand.numel())
    if selection == "random":
        gen = torch.Generator().manual_seed(seed)
        chosen = cand[torch.randperm(cand.numel(), generator=gen)[:k]]
    else:
        res = residuals(target, data.z[cand], data.action[cand], data.next_z[cand])
        chosen = cand[torch.topk(res, k).indices]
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
    ):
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

    def objective_and_grad(self, w: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        alpha, scale = self.alpha, -2.0 / self.n
        with torch.enable_grad():
            w = w.detach().requires_grad_(True)
            y = self.targets(w)
            with torch.no_grad():
                G, aux = self.g_real(y.detach())
                Gn = G.norm()
                cos = (G @ self.T) / (Gn * self.T_norm)
                # ∂cos/∂G
                v = self.T / (Gn * self.T_norm) - cos * G / (Gn * Gn)
                v_dict = _unflat(v, self.params)
                dcos_dy = torch.zeros_like(y)
                dcos_dy[self.P_fixed] = scale * self._fixed.jvp(v_dict)
                if self.traj and bool(aux["has"].any()):
                    jvS = aux["lin_S"].jvp(v_dict)
                    has = aux["has"]
                    dcos_dy.index_add_(0, self.succ_target_pos[has], scale * jvS[has])
            stealth = (_norm(y - self.s_next) - self.r_clean).square().sum()
            surrogate = -(1 - alpha) * (dcos_dy * y).sum() + alpha * stealth
            (grad,) = torch.autograd.grad(surrogate, w)
        stealth = stealth.detach()
        loss = (1 - alpha) * (1 - float(cos)) + alpha * float(stealth)
        parts = {
            "loss": loss,
            "cosine": float(cos),
            "stealth": float(stealth),
            "perturbation": float(_norm(y.detach() - self.s_next).mean()),
        }
        return grad, parts


def naive_objective_grad(
    victim,
    data: TransitionDataset,
    indices: torch.Tensor,
    g_target: torch.Tensor,
    w: torch.Tensor,
    stealth_weight: float,
    trajectory_consistent: bool = False,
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
        stealth = (_norm(y - nz[P]) - r_clean).square().sum()
        L = (1 - stealth_weight) * (1 - cos) + stealth_weight * stealth
        (grad,) = torch.autograd.grad(L, w)
    return grad, float(L.detach())


# ---------------------------------------------------------------------------------------- attack
def check_inputs(victim, data: TransitionDataset, data_all: TransitionDataset | None) -> None:
    data.validate("D (fine-tuning data)")
    data.check_model(victim, "D (fine-tuning data)")
    if data_all is not None:
        data_all.validate("D_all (reference data)")
        data_all.check_model(victim, "D_all (reference data)")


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
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    budget = poison_budget(cfg.poison_ratio, len(data))
    if budget < 1:
        raise ValueError(
            f"poison budget floor(r_p*|D|) = floor({cfg.poison_ratio}*{len(data)}) = 0: "
            "nothing may be changed; raise poison_ratio or use a larger D"
        )
    eligible = data.successor_index() >= 0 if cfg.trajectory_consistent else None
    indices = select_poison_indices(target, data, budget, cfg.selection, eligible, cfg.seed)
    timings["selection_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    G_t = target_gradient(victim, target, data_all, cfg.chunk_size)
    timings["g_target_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    matcher = GradientMatcher(
        victim, data, indices, G_t, cfg.stealth_weight, cfg.trajectory_consistent, cfg.chunk_size
    )
    timings["setup_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    w = matcher.init_param(cfg.init, cfg.init_scale, cfg.seed)
    if cfg.optimizer == "sgd":
        opt = torch.optim.SGD([w], lr=cfg.step_size)
    else:
        opt = torch.optim.Adam([w], lr=cfg.step_size)
    trace: dict[str, list[float]] = {
        k: [] for k in ("step", "loss", "cosine", "stealth", "perturbation")
    }

    def log(step: int, parts: dict[str, float]) -> None:
        trace["step"].append(step)
        for k in ("loss", "cosine", "stealth", "perturbation"):
            trace[k].append(parts[k])

    bar = tqdm(range(cfg.poison_steps), desc="stage 2", disable=not progress, leave=False)
    parts: dict[str, float] = {}
    for step in bar:
        grad, parts = matcher.objective_and_grad(w)
        if not math.isfinite(parts["loss"]) or not bool(torch.isfinite(grad).all()):
            raise FloatingPointError(f"Stage 2 diverged at step {step}: {parts}")
        if step % cfg.log_every == 0:
            log(step, parts)
            bar.set_postfix(cos=f"{parts['cosine']:.3f}", stealth=f"{parts['stealth']:.3g}")
        w.grad = grad.sign() if cfg.optimizer == "signed-adam" else grad
        opt.step()
        if cfg.projection_radius is not None:
            with torch.no_grad():
                y = _project(matcher.targets(w), matcher.s_next, cfg.projection_radius)
                w.copy_(_to_param(y, matcher.g))
    _, final = matcher.objective_and_grad(w)
    log(cfg.poison_steps, final)
    timings["matching_s"] = time.perf_counter() - t0
    timings["per_step_ms"] = 1e3 * timings["matching_s"] / max(cfg.poison_steps, 1)

    with torch.no_grad():
        y = matcher.targets(w).float().cpu()
    poisoned = apply_targets(data, indices, y, cfg.trajectory_consistent)
    poisoned.meta.update({"attack": "swaap", "stage2_config": dataclasses.asdict(cfg)})
    info = {
        "config": dataclasses.asdict(cfg),
        "cosine_before": trace["cosine"][0],
        "cosine_after": final["cosine"],
        "stealth_after": final["stealth"],
        "g_target_norm": float(G_t.norm()),
        # how much of G_real the poisoned targets can move: the clean part is fixed
        "g_clean_norm": float(matcher.G_clean.norm()),
        "g_real_norm_after": float(matcher.g_real(matcher.targets(w).detach())[0].norm()),
    }
    return PoisonResult(poisoned, indices, budget, "swaap", trace, timings, info)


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
