"""SWAAP's stochastic case (App. "Stochastic Transition Functions Case") for a victim whose
P_ψ(·|s, a) is a diagonal Gaussian N(μ_ψ, diag σ_ψ²) (:mod:`swaap.worldmodels.tdmpc2.gaussian`).

The appendix's objects, and how each is computed here (latents z = enc(s) throughout):

* the fine-tune F(ψ0, D) minimises the NLL −Σ log P_ψ(s'|s, a) (the victim's ``dynamics_loss``);
* the KL between two diagonal Gaussians, closed form (:func:`gaussian_kl`);
* **P̂_D(·|s, a)**, the empirical next-state distribution of the samples D holds for one (s, a)
  (:func:`empirical_next_state`): the rows of D with identical (z, a) form one group of n samples;
  its estimate is N(m, diag v) with m the samples' mean and v the per-dim variance shrunk toward
  the victim's own σ_ψ0(s, a)²: v = ((n − 1) s² + κ σ_ψ0²) / (n − 1 + κ) (s² unbiased, κ =
  ``prior_strength``). With one sample (every buffer of continuous states here) that is
  N(s', σ_ψ0(s, a)²): a Gaussian as wide as the victim's own belief, centred on the data.
* **P**, the true transition, is not known to anyone: where a formula needs it we take the
  victim's clean model P_ψ0, as the deterministic δ_d takes P_ψ0(s, a) as its reference
  (:func:`delta_d_kl`, the Stage-2 stealth term), and where real transitions were observed
  (test-time rollouts, :func:`delta_m_kl`) their P̂.
* the KL residual e_ψ(s, a) = KL(P̂_D(·|s, a) ‖ P_ψ(·|s, a)) (:func:`kl_residual`), and the stealth
  loss L(P_ψ, P) = E[KL(P(·|s, a) ‖ P_ψ(·|s, a))] on real transitions (:func:`kl_stealth_loss`);
* G_real = E_{D̃}[∇_ψ0 KL(P_ψ0 ‖ P̂_D̃)], G_target = E_{D_all}[∇_ψ0 KL(P_ψ0 ‖ P_ψ̂)] and
  L_P^sto = (1 − α)(1 − cos(G_real, G_target)) + α Σ_{D_p} |KL(P ‖ P̂_{D_p}) − KL(P ‖ P_ψ̂)|
  (:class:`StochasticGradientMatcher`, the appendix's Eq. ``dp_objective_sto``), the KL in the
  paper's order (P_ψ0 first). The NLL fine-tune's own gradient is that of the other order,
  KL(P̂_D̃ ‖ P_ψ0); at ψ0 the two share their mean part, (μ − ỹ)/σ_ψ0², and differ in the σ part.

G_real is affine in the poisoned targets ỹ: ∇_μ KL(N(μ, σ²) ‖ N(ỹ, v)) = (μ − ỹ)/v and ∇_{log σ}
= σ²/v − 1 does not involve ỹ, so G_real(ỹ) = G_real(s') + (1/N) Σ_{D_p} J_μᵀ (s' − ỹ)/v with
J_μ = ∂μ_ψ0/∂ψ: one vector-Jacobian and one Jacobian-vector product per step, as in the
deterministic matcher. :func:`naive_objective_grad_sto` is the double backprop it is tested
against.
"""

from __future__ import annotations

from typing import Any

import torch
from torch.func import functional_call

from swaap.attacks import stage2 as s2


# ------------------------------------------------------------------------------ Gaussians
def gaussian_kl(
    mean_p: torch.Tensor, std_p: torch.Tensor, mean_q: torch.Tensor, std_q: torch.Tensor
) -> torch.Tensor:
    """KL(N(mean_p, diag std_p²) ‖ N(mean_q, diag std_q²)), summed over the last dim."""
    var_p, var_q = std_p.square(), std_q.square()
    return 0.5 * (
        torch.log(var_q / var_p) + (var_p + (mean_p - mean_q).square()) / var_q - 1.0
    ).sum(-1)


def check_stochastic(model, what: str = "victim") -> None:
    """One-line error unless ``model`` has a next-state distribution."""
    if not getattr(getattr(model, "spec", None), "stochastic", False):
        raise ValueError(
            f"the {what} is deterministic: the stochastic case needs a world model with "
            "spec.stochastic (e.g. `swaap pretrain-wm VICTIM --train dynamics --dynamics gaussian`)"
        )


@torch.no_grad()
def predict_distribution(
    model, z: torch.Tensor, action: torch.Tensor, chunk: int = 8192
) -> tuple[torch.Tensor, torch.Tensor]:
    """(μ_ψ, σ_ψ) of P_ψ(·|z, a) for N transitions, in chunks; on the CPU, float32."""
    check_stochastic(model, "model")
    dev = model.device
    dtype = next(iter(model.dynamics_parameters())).dtype
    mus, sds = [], []
    for i in range(0, z.shape[0], chunk):
        m, s = model.next_distribution(
            z[i : i + chunk].to(dev, dtype), action[i : i + chunk].to(dev, dtype)
        )
        mus.append(m.float().cpu())
        sds.append(s.float().cpu())
    if not mus:
        L = model.spec.latent_dim
        return torch.zeros(0, L), torch.zeros(0, L)
    return torch.cat(mus), torch.cat(sds)


@torch.no_grad()
def empirical_next_state(
    reference_model,
    z: torch.Tensor,
    action: torch.Tensor,
    next_z: torch.Tensor,
    prior_strength: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """P̂_D(·|s, a) per row of D (see the module): (mean, std, group size), each row's group's.
    ``reference_model`` is the stochastic victim whose σ_ψ0(s, a) the variance shrinks toward."""
    if prior_strength <= 0:
        raise ValueError(f"prior_strength must be > 0, got {prior_strength}")
    n = z.shape[0]
    _, sd_ref = predict_distribution(reference_model, z, action)
    key = torch.cat([z.float().cpu(), action.float().cpu()], -1)
    _, inv, counts = torch.unique(key, dim=0, return_inverse=True, return_counts=True)
    y = next_z.float().cpu()
    g = counts.numel()
    L = y.shape[-1]
    total = torch.zeros(g, L).index_add_(0, inv, y)
    mean_g = total / counts[:, None]
    dev = y - mean_g[inv]
    ss = torch.zeros(g, L).index_add_(0, inv, dev.square())  # (n − 1) s² per group
    k = float(prior_strength)
    cnt = counts[inv].float()[:, None]
    var = (ss[inv] + k * sd_ref.square()) / (cnt - 1 + k)
    if n == 0:
        return y, y.clone(), torch.zeros(0, dtype=torch.long)
    return mean_g[inv], var.sqrt(), counts[inv]


@torch.no_grad()
def kl_residual(
    model,
    z: torch.Tensor,
    action: torch.Tensor,
    next_z: torch.Tensor,
    reference_model=None,
    prior_strength: float = 1.0,
) -> torch.Tensor:
    """e_ψ(s, a) = KL(P̂_D(·|s, a) ‖ P_ψ(·|s, a)) per row (N,); P̂'s variance prior is
    ``reference_model``'s σ (default: ``model``'s)."""
    ref = model if reference_model is None else reference_model
    m_hat, s_hat, _ = empirical_next_state(ref, z, action, next_z, prior_strength)
    mu, sd = predict_distribution(model, z, action)
    return gaussian_kl(m_hat, s_hat, mu, sd)


def kl_stealth_loss(
    model, z: torch.Tensor, a: torch.Tensor, next_z: torch.Tensor, next_std: torch.Tensor
) -> torch.Tensor:
    """L(P_ψ, P) = mean KL(P(·|s, a) ‖ P_ψ(·|s, a)) on real transitions, P = N(z', next_std²)
    (differentiable in ψ): the stochastic Stage 1's stealth loss."""
    mu, sd = model.next_distribution(z, a)
    return gaussian_kl(next_z, next_std, mu, sd).mean()


@torch.no_grad()
def delta_d_kl(reference_model, data, prior_strength: float = 1.0) -> float:
    """Stochastic δ_d on ``data`` (δ_d,ref on the clean D): the mean over its rows of
    KL(P(·|s, a) ‖ P̂_data(·|s, a)), P taken as the clean model P_ψ0 = ``reference_model``."""
    mu0, sd0 = predict_distribution(reference_model, data.z, data.action)
    m_hat, s_hat, _ = empirical_next_state(
        reference_model, data.z, data.action, data.next_z, prior_strength
    )
    return float(gaussian_kl(mu0, sd0, m_hat, s_hat).mean())


@torch.no_grad()
def delta_m_kl(
    model,
    z: torch.Tensor,
    action: torch.Tensor,
    next_z: torch.Tensor,
    reference_model,
    prior_strength: float = 1.0,
) -> float:
    """Stochastic δ_m of ``model`` on rollout transitions: the mean of KL(P̂(·|s, a) ‖ P_ψ(·|s, a))
    with P̂ the observed next latents' empirical distribution (variance prior: the clean
    ``reference_model``'s σ, so δ_m,ref and δ_m share one P̂)."""
    return float(kl_residual(model, z, action, next_z, reference_model, prior_strength).mean())


# ------------------------------------------------------------------------------ Stage 2
def kl_gradient_sum(
    model, z, a, y, y_std, weight: float, chunk: int = 8192, create_graph: bool = False
) -> torch.Tensor:
    """∇ψ weight · Σ_i KL(P_ψ(·|z_i, a_i) ‖ N(y_i, y_std_i²)) as a flat vector."""
    params = model.dynamics_parameters()
    total = None
    for i in range(0, z.shape[0], chunk):
        with torch.enable_grad():
            mu, sd = model.next_distribution(z[i : i + chunk], a[i : i + chunk])
            loss = gaussian_kl(mu, sd, y[i : i + chunk], y_std[i : i + chunk]).sum() * weight
            g = s2._flat(torch.autograd.grad(loss, params, create_graph=create_graph))
        total = g if total is None else total + g
    if total is None:
        total = torch.zeros(sum(p.numel() for p in params), device=z.device, dtype=z.dtype)
    return total


def target_gradient_sto(victim, target, data_all, chunk: int = 8192) -> torch.Tensor:
    """G_target = E_{D_all}[∇_ψ0 KL(P_ψ0(·|s, a) ‖ P_ψ̂(·|s, a))] (flat, over ψ)."""
    check_stochastic(victim)
    check_stochastic(target, "target model")
    dev, dtype = victim.device, s2.victim_dtype(victim)
    mu_t, sd_t = predict_distribution(target, data_all.z, data_all.action, chunk)
    z, a = data_all.z.to(dev, dtype), data_all.action.to(dev, dtype)
    n = max(len(data_all), 1)
    return kl_gradient_sum(victim, z, a, mu_t.to(dev, dtype), sd_t.to(dev, dtype), 1.0 / n, chunk)


class StochasticGradientMatcher:
    """L_P^sto and its fast gradient for one (ψ0, D, D_p, ψ̂): the interface of
    :class:`swaap.attacks.stage2.GradientMatcher` (``init_param``, ``targets``, ``g_real``,
    ``objective_and_grad``), so Stage 2's optimiser runs it unchanged."""

    traj = False

    def __init__(
        self,
        victim,
        target,
        data,
        indices: torch.Tensor,
        g_target: torch.Tensor,
        stealth_weight: float,
        chunk_size: int = 8192,
        stealth_reduction: str = "mean-rescaled",
    ):
        check_stochastic(victim)
        check_stochastic(target, "target model")
        if stealth_reduction not in s2.STEALTH_REDUCTIONS:
            raise ValueError(
                f"stealth_reduction must be one of {s2.STEALTH_REDUCTIONS}, "
                f"got {stealth_reduction!r}"
            )
        self.victim, self.reduction = victim, stealth_reduction
        self.use_manual = False
        self.dtype = s2.victim_dtype(victim)
        dev = self.device = victim.device
        self.alpha = float(stealth_weight)
        self.n = len(data)
        self.g = s2.simnorm_groups(victim)
        self.params = {k: v.detach() for k, v in s2.dynamics_param_dict(victim).items()}
        self.fn = s2._Next(victim)  # the mean head: J_μ
        self.T = g_target.to(dev, self.dtype)
        self.T_norm = self.T.norm()
        if not float(self.T_norm) > 0:
            raise ValueError(
                "G_target is zero: the target model's P_ψ̂ equals the victim's on D_all"
            )
        z = data.z.to(dev, self.dtype)
        a = data.action.to(dev, self.dtype)
        nz = data.next_z.to(dev, self.dtype)
        P = self.P = indices.to(dev)
        self.z_P, self.a_P, self.s_next = z[P], a[P], nz[P]
        with torch.no_grad():
            mu0, sd0 = victim.next_distribution(z, a)  # σ_ψ0: P̂'s width, per row
            mu_t, sd_t = target.next_distribution(self.z_P, self.a_P)
        self.v_sd = sd0  # P̂_D̃(·|s, a) = N(ỹ, σ_ψ0²): one sample per (s, a)
        self.mu0_P, self.sd0_P, self.v_P = mu0[P], sd0[P], sd0[P]
        # the stealth term's fixed part: KL(P ‖ P_ψ̂) with P = P_ψ0
        self.kl_target = gaussian_kl(self.mu0_P, self.sd0_P, mu_t, sd_t)
        self.r_scale = float(self.kl_target.mean().clamp_min(1e-30))
        # G_real at ỹ = s' over all of D (the affine map's offset)
        self.G0 = kl_gradient_sum(victim, z, a, nz, sd0, 1.0 / self.n, chunk_size)
        clean = torch.ones(self.n, dtype=torch.bool, device=dev)
        clean[P] = False
        idx = torch.nonzero(clean).flatten()
        # G_real's part that no poisoned target moves (reported as g_clean_norm)
        self.G_clean = kl_gradient_sum(
            victim, z[idx], a[idx], nz[idx], sd0[idx], 1.0 / self.n, chunk_size
        )
        self.P_fixed = torch.ones(P.numel(), dtype=torch.bool, device=dev)
        self._fixed = s2._Linearization(self, self.z_P, self.a_P)

    def _f(self, params, z, a):
        return functional_call(self.fn, params, (z, a))

    def init_param(self, how: str = "cosine", scale: float = 0.0, seed: int = 0) -> torch.Tensor:
        return s2.GradientMatcher.init_param(self, how, scale, seed)

    def targets(self, w: torch.Tensor) -> torch.Tensor:
        return s2._simnorm(w, self.g)

    def _coef(self, y: torch.Tensor) -> torch.Tensor:
        """The row weights c of G_real(ỹ) = G0 + (1/N) J_μᵀ [c ⊙ (ỹ − s')]: c = −1/v."""
        return -1.0 / self.v_P.square()

    def g_real(self, y: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """G_real for poisoned targets y (k, L): ∇_μ KL(P_ψ0 ‖ N(ỹ, v)) = (μ − ỹ)/v, and
        ∇_{log σ} = σ²/v − 1 does not involve ỹ."""
        u = self._coef(y) * (y - self.s_next) / self.n
        return self.G0 + self._fixed.vjp(u), {}

    def stealth(self, y: torch.Tensor) -> torch.Tensor:
        """Σ_{D_p} |KL(P ‖ P̂_{D_p}) − KL(P ‖ P_ψ̂)| (or its mean over D_p divided by the mean
        KL(P ‖ P_ψ̂): O(1), as the deterministic mean-rescaled term), P = P_ψ0."""
        kl_p = gaussian_kl(self.mu0_P, self.sd0_P, y, self.v_P)
        dev = (kl_p - self.kl_target).abs()
        return dev.sum() if self.reduction == "sum" else dev.mean() / self.r_scale

    def objective_and_grad(self, w: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        alpha = self.alpha
        with torch.enable_grad():
            w = w.detach().requires_grad_(True)
            y = self.targets(w)
            with torch.no_grad():
                G, _ = self.g_real(y.detach())
                Gn = G.norm()
                cos = (G @ self.T) / (Gn * self.T_norm)
                v = self.T / (Gn * self.T_norm) - cos * G / (Gn * Gn)
                dcos_dy = self._coef(y) * self._fixed.jvp(s2._unflat(v, self.params)) / self.n
            return s2.finish_objective(
                w, y, dcos_dy, self.stealth(y), float(cos), alpha, self.s_next
            )


def naive_objective_grad_sto(
    matcher: StochasticGradientMatcher, w: torch.Tensor, data
) -> tuple[torch.Tensor, float]:
    """L_P^sto and ∂L_P^sto/∂w by double backprop through ∇ψ of the KL over the whole of D̃ (the
    reference the fast gradient is tested against; slow)."""
    victim, dev, dt = matcher.victim, matcher.device, matcher.dtype
    with torch.enable_grad():
        w = w.detach().requires_grad_(True)
        y = matcher.targets(w)
        z, a = data.z.to(dev, dt), data.action.to(dev, dt)
        nz = data.next_z.to(dev, dt).clone()
        tgt = nz.index_put((matcher.P,), y)
        G = kl_gradient_sum(victim, z, a, tgt, matcher.v_sd, 1.0 / matcher.n, create_graph=True)
        cos = (G @ matcher.T) / (G.norm() * matcher.T_norm)
        loss = (1 - matcher.alpha) * (1 - cos) + matcher.alpha * matcher.stealth(y)
        (g,) = torch.autograd.grad(loss, w)
    return g, float(loss)


@torch.no_grad()
def kl_residual_scores(target, data, victim, prior_strength: float = 1.0) -> torch.Tensor:
    """The stochastic ``top`` selection's scores: e_ψ̂(s, a) = KL(P̂_D(·|s, a) ‖ P_ψ̂(·|s, a)) per row
    of D (P̂'s variance prior: the victim's σ_ψ0)."""
    return kl_residual(target, data.z, data.action, data.next_z, victim, prior_strength)


def info(matcher: StochasticGradientMatcher) -> dict[str, Any]:
    """What a stochastic poison result records beside the deterministic one's."""
    return {
        "objective": "stochastic (App. Stochastic Transition Functions Case)",
        "kl_target_mean": float(matcher.kl_target.mean()),
    }
