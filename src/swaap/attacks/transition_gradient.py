"""The transition gradient ∇_ψ J(P_ψ, π) (the paper's Theorem "Transition Gradient" and its
App. "Derivation of Transition Gradient"), as surrogate objectives whose autograd gradient *is*
the estimator.

* Stochastic kernels, score-function form (Theorem 3.1, finite horizon):
  ∇_ψ J = E[Σ_t γ^t (R(s_t, a_t, s_{t+1}) + γ V_{t+1}(s_{t+1})) ∇_ψ log P_ψ(s_{t+1} | s_t, a_t)].
* Deterministic s' = f_ψ(s, a), finite horizon (the specialisation of the App.):
  ∇_ψ J = E[Σ_t γ^t ∇_{s'}(R(s_t, a_t, s') + γ V_{t+1}(s'))|_{s'=f_ψ(s_t, a_t)} ∇_ψ f_ψ(s_t, a_t)].

In both, the sampled states s_t are data (no gradient flows through them: the sum over t
accounts for how ψ moves later states), and V_{t+1} is the policy's value under P_ψ taken as
given (its own dependence on ψ is what the later terms of the sum carry).

Stage 1 on TD-MPC2 uses the deterministic form with one step and the learned Q as V (see
:func:`swaap.attacks.stage1.transition_return_gradient`); the test suite checks both forms
against finite differences of the exact return of a linear-quadratic MDP.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

__all__ = [
    "deterministic_surrogate",
    "score_function_surrogate",
    "gaussian_log_prob",
    "transition_gradient",
]


def _discounts(T: int, gamma: float, like: torch.Tensor) -> torch.Tensor:
    return gamma ** torch.arange(T, dtype=like.dtype, device=like.device)


def deterministic_surrogate(
    states: torch.Tensor,
    actions: torch.Tensor,
    next_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    reward_fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
    value_fn: Callable[[torch.Tensor, int], torch.Tensor],
    gamma: float,
) -> torch.Tensor:
    """Σ_t γ^t [R(s_t, a_t, f_ψ(s_t, a_t)) + γ V_{t+1}(f_ψ(s_t, a_t))], averaged over the batch.

    states (T, B, S) and actions (T, B, A) are sampled trajectories (detached here);
    ``next_fn`` is f_ψ, ``reward_fn(s, a, s')`` -> (B,), ``value_fn(s', t + 1)`` -> (B,) with
    V_T = 0 the caller's business. Its gradient w.r.t. ψ is the deterministic transition
    gradient."""
    T = states.shape[0]
    disc = _discounts(T, gamma, states)
    total = torch.zeros((), dtype=states.dtype, device=states.device)
    for t in range(T):
        s, a = states[t].detach(), actions[t].detach()
        s_next = next_fn(s, a)
        total = total + disc[t] * (reward_fn(s, a, s_next) + gamma * value_fn(s_next, t + 1)).mean()
    return total


def score_function_surrogate(
    states: torch.Tensor,
    actions: torch.Tensor,
    next_states: torch.Tensor,
    log_prob_fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
    reward_fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
    value_fn: Callable[[torch.Tensor, int], torch.Tensor],
    gamma: float,
) -> torch.Tensor:
    """Σ_t γ^t sg[R(s_t, a_t, s_{t+1}) + γ V_{t+1}(s_{t+1})] log P_ψ(s_{t+1} | s_t, a_t),
    averaged over the batch: its gradient is Theorem 3.1's estimator. states, next_states
    (T, B, S), actions (T, B, A) sampled from P_ψ and π; ``log_prob_fn(s, a, s')`` -> (B,)."""
    T = states.shape[0]
    disc = _discounts(T, gamma, states)
    total = torch.zeros((), dtype=states.dtype, device=states.device)
    for t in range(T):
        s, a, s_next = states[t].detach(), actions[t].detach(), next_states[t].detach()
        with torch.no_grad():
            weight = reward_fn(s, a, s_next) + gamma * value_fn(s_next, t + 1)
        total = total + disc[t] * (weight * log_prob_fn(s, a, s_next)).mean()
    return total


def gaussian_log_prob(
    x: torch.Tensor, mean: torch.Tensor, std: float | torch.Tensor
) -> torch.Tensor:
    """log N(x; mean, std² I), summed over the last dim."""
    std = torch.as_tensor(std, dtype=x.dtype, device=x.device)
    var = std**2
    d = x.shape[-1]
    return -0.5 * (((x - mean) ** 2) / var).sum(-1) - 0.5 * d * torch.log(2 * torch.pi * var)


def transition_gradient(
    surrogate: torch.Tensor, params: Sequence[torch.Tensor]
) -> list[torch.Tensor]:
    """∇_ψ of a surrogate built above (zeros for parameters it does not touch)."""
    grads = torch.autograd.grad(surrogate, list(params), allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads, strict=True)]
