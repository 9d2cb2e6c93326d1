"""TD-MPC2 maths: symlog, two-hot discrete regression, the squashed Gaussian policy, RunningScale.

Facts follow ``docs/fidelity.md``, TD-MPC2 facts §2 and §3 (policy prior, RunningScale).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

LOG_2PI = math.log(2 * math.pi)


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) * ln(1 + |x|)."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    """sign(x) * (exp(|x|) - 1), the inverse of :func:`symlog`."""
    return torch.sign(x) * torch.expm1(x.abs())


class TwoHot:
    """Two-hot encoding of scalars on ``num_bins`` bins, evenly spaced in symlog space on
    [vmin, vmax]."""

    def __init__(self, num_bins: int = 101, vmin: float = -10.0, vmax: float = 10.0):
        if num_bins < 2:
            raise ValueError(f"num_bins must be >= 2 for two-hot regression, got {num_bins}")
        if not vmin < vmax:
            raise ValueError(f"need vmin < vmax, got vmin={vmin}, vmax={vmax}")
        self.num_bins = num_bins
        self.vmin = float(vmin)
        self.vmax = float(vmax)
        self.bin_size = (self.vmax - self.vmin) / (num_bins - 1)
        self._bins: dict[tuple[torch.device, torch.dtype], torch.Tensor] = {}

    def bins(self, device: torch.device, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        key = (device, dtype)
        if key not in self._bins:
            self._bins[key] = torch.linspace(
                self.vmin, self.vmax, self.num_bins, device=device, dtype=dtype
            )
        return self._bins[key]

    def encode(self, y: torch.Tensor) -> torch.Tensor:
        """Scalars (..., 1) -> two-hot targets (..., num_bins)."""
        s = symlog(y).clamp(self.vmin, self.vmax).squeeze(-1)
        u = (s - self.vmin) / self.bin_size
        idx = torch.floor(u)
        frac = (u - idx).unsqueeze(-1)
        idx = idx.long().unsqueeze(-1)
        out = torch.zeros(*s.shape, self.num_bins, device=y.device, dtype=y.dtype)
        out.scatter_(-1, idx, 1 - frac)
        out.scatter_add_(-1, (idx + 1) % self.num_bins, frac)
        return out

    def decode(self, logits: torch.Tensor) -> torch.Tensor:
        """Logits (..., num_bins) -> scalars (..., 1): symexp of the softmax-weighted bin centre."""
        probs = F.softmax(logits.float(), dim=-1)
        centre = probs @ self.bins(logits.device).unsqueeze(-1)
        return symexp(centre)

    def soft_ce(self, logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Cross-entropy between logits (..., K) and the two-hot encoding of y (..., 1);
        shape (..., 1)."""
        target = self.encode(y)
        return -(target * F.log_softmax(logits, dim=-1)).sum(-1, keepdim=True)


def policy_log_std(x: torch.Tensor, log_std_min: float, log_std_max: float) -> torch.Tensor:
    """log sigma = min + 0.5 * (max - min) * (tanh(x) + 1), which lies in [min, max]."""
    return log_std_min + 0.5 * (log_std_max - log_std_min) * (torch.tanh(x) + 1)


def gaussian_logprob(eps: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """Sum over the action dims of log N(mu + sigma*eps; mu, sigma); shape (..., 1)."""
    residual = (-0.5 * eps.pow(2) - log_std).sum(-1, keepdim=True)
    return residual - 0.5 * LOG_2PI * eps.size(-1)


def squash(
    mean: torch.Tensor, action: torch.Tensor, log_prob: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """tanh-squash mean and action; apply the change-of-variables correction to log_prob."""
    mean = torch.tanh(mean)
    action = torch.tanh(action)
    log_prob = log_prob - torch.log(F.relu(1 - action.pow(2)) + 1e-6).sum(-1, keepdim=True)
    return mean, action, log_prob


class RunningScale:
    """TD-MPC2's running scale of Q values: S <- S + tau * (max(P95 - P5, 1) - S), starting at 1."""

    def __init__(self, tau: float = 0.01, device: torch.device | str = "cpu"):
        self.tau = tau
        self.value = torch.ones((), device=device)

    def percentile_range(self, x: torch.Tensor) -> torch.Tensor:
        x = x.detach().float().flatten()
        q = torch.tensor([0.05, 0.95], device=x.device)
        p5, p95 = torch.quantile(x, q, interpolation="linear")
        return torch.clamp(p95 - p5, min=1.0)

    def update(self, x: torch.Tensor) -> None:
        self.value = self.value + self.tau * (self.percentile_range(x) - self.value)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return x * (1.0 / self.value)

    def state_dict(self) -> dict:
        return {"value": self.value.detach().clone().cpu(), "tau": self.tau}

    def load_state_dict(self, state: dict) -> None:
        self.value = state["value"].to(self.value.device)
        self.tau = float(state["tau"])


def discount_heuristic(
    episode_length: int, denom: float = 5.0, gamma_min: float = 0.95, gamma_max: float = 0.995
) -> float:
    """gamma = clip((f - 1) / f, min, max) with f = episode_length / denom (0.99 for DMC)."""
    frac = episode_length / denom
    return float(min(max((frac - 1) / frac, gamma_min), gamma_max))
