"""TD-MPC2's MPPI planner (facts §4), batched over E environments.

Per environment and step: roll out ``num_pi_trajs`` policy trajectories once (fixed across
iterations); then ``iterations`` times sample the other trajectories from N(mu, sigma) clamped to
[-1, 1], estimate every trajectory's value with the world model, keep the top ``num_elites``, weight
them by exp(temperature * (v - max v)) and refit mu and sigma (sigma clamped to [min_std, max_std]).
The action is the first action of one elite drawn from the final weights (always stochastic);
outside eval mode sigma_0 * N(0, I) noise is added. The final mu warm-starts the next step, shifted.
"""

from __future__ import annotations

import contextlib
import dataclasses

import torch

from swaap.worldmodels.tdmpc2.model import TDMPC2Model

_COMPILE = False


def set_compile(enabled: bool) -> None:
    """Compile the value estimate of every planner made from now on with ``torch.compile``
    (inductor; ``swaap --compile``). It fuses each layer's LayerNorm and Mish into one loop:
    ``benchmarks/compile_value.py`` measures it against eager on this machine. Values equal
    eager's up to float rounding, not bitwise (so the zoo's recorded returns need eager); the
    random draws inside (policy noise, Q heads) fall back to eager's generator, so seeds mean the
    same. The first call of a shape compiles (seconds; cached on disk by inductor)."""
    global _COMPILE
    if enabled:
        import torch._inductor.config as inductor_config

        inductor_config.fallback_random = True
    _COMPILE = bool(enabled)


def compile_enabled() -> bool:
    """Whether new planners compile their value estimate (:func:`set_compile`)."""
    return _COMPILE


def sample_overrides(
    cfg,
    num_samples: int | None = None,
    iterations: int | None = None,
    horizon: int | None = None,
) -> dict:
    """Planner overrides for a smaller (or larger) sample budget: ``num_samples`` with the
    policy trajectories and elites capped to fit (num_pi_trajs < num_samples, num_elites <=
    num_samples), ``iterations`` and the planning ``horizon`` H (the paper's MPC ablation
    varies samples × H; the Q bootstrap at the horizon's end is unchanged). Empty when all
    are None."""
    over: dict = {}
    if horizon is not None:
        if int(horizon) < 1:
            raise ValueError(f"planning horizon must be >= 1, got {horizon}")
        over["horizon"] = int(horizon)
    if num_samples is not None:
        over["num_samples"] = int(num_samples)
        over["num_pi_trajs"] = min(cfg.num_pi_trajs, max(int(num_samples) - 1, 0))
        over["num_elites"] = min(cfg.num_elites, int(num_samples))
    if iterations is not None:
        over["iterations"] = int(iterations)
    return over


class MPPIPlanner:
    """``plan(obs, t0, eval_mode)`` for a batch of observations (E, O) -> actions (E, A)."""

    def __init__(
        self,
        model: TDMPC2Model,
        discount: float | None = None,
        overrides: dict | None = None,
        compile: bool | None = None,
    ):
        """``overrides`` replaces planning fields of the model's config for this planner only
        (e.g. ``{"num_samples": 256, "iterations": 4}``); the model is not changed. ``compile``:
        torch.compile the value estimate (None: :func:`compile_enabled`)."""
        self.model = model
        self.compiled = _COMPILE if compile is None else bool(compile)
        self._compiled_fn = None  # made on first use; not copied or pickled
        self.cfg = model.cfg
        if overrides:
            planning = {
                "horizon", "num_samples", "num_pi_trajs", "num_elites", "iterations",
                "temperature", "min_std", "max_std", "plan_bf16",
            }  # fmt: skip
            bad = sorted(set(overrides) - planning)
            if bad:
                raise ValueError(
                    f"planner overrides {bad} are not planning fields {sorted(planning)}"
                )
            self.cfg = dataclasses.replace(model.cfg, **overrides).validate()
        self.discount = model.cfg.discount if discount is None else discount
        self._prev_mean: torch.Tensor | None = None  # (E, H, A)

    def reset(self) -> None:
        self._prev_mean = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_compiled_fn": None}

    def _value_fn(self, z, actions, task, heads) -> torch.Tensor:
        if not self.compiled:
            return self._estimate_value(z, actions, task, heads)
        if self._compiled_fn is None:
            self._compiled_fn = torch.compile(self._estimate_value, dynamic=False)
        return self._compiled_fn(z, actions, task, heads)

    def _autocast(self):
        if not self.cfg.plan_bf16:
            return contextlib.nullcontext()
        return torch.autocast(self.model.device.type, dtype=torch.bfloat16)

    #: rows evaluated together; larger batches are split so each chunk's activations stay in the
    #: CPU's L2 cache (the result does not depend on it: rows are independent)
    chunk_rows: int = 512

    @torch.no_grad()
    def estimate_value(
        self, z: torch.Tensor, actions: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> torch.Tensor:
        """G = sum_t gamma^t (1 - term) R_t + gamma^H (1 - term) Q_avg(z_H, pi(z_H)).
        z: (B, L), actions: (H, B, A) -> values (B, 1). The two Q heads of Q_avg are drawn once
        per call, as in TD-MPC2."""
        rows = z.shape[0]
        if z.device.type != "cpu" or rows <= self.chunk_rows:
            return self._value_fn(z, actions, task, None)
        heads = self.model.random_heads(2)
        out = []
        for i in range(0, rows, self.chunk_rows):
            sl = slice(i, i + self.chunk_rows)
            t = task[sl] if isinstance(task, torch.Tensor) and task.dim() > 0 else task
            out.append(self._value_fn(z[sl], actions[:, sl], t, heads))
        return torch.cat(out)

    def _estimate_value(self, z, actions, task, heads) -> torch.Tensor:
        model, cfg = self.model, self.cfg
        value = torch.zeros(z.shape[0], 1, device=z.device)
        termination = torch.zeros_like(value) if cfg.episodic else None
        discount = 1.0
        with self._autocast():
            for t in range(cfg.horizon):
                z, reward_logits = model.imagine_next_and_reward(z, actions[t], task)
                reward = model.two_hot.decode(reward_logits)
                alive = 1.0 if termination is None else 1 - termination
                value = value + discount * alive * reward
                discount = discount * self.discount
                if termination is not None:
                    term = (model.termination(z, task) > 0.5).float()
                    termination = torch.clip(termination + term, max=1.0)
            action, _ = model.pi(z, task)
            q = model.Q(z, action, task, return_type="avg", heads=heads).float()
        alive = 1.0 if termination is None else 1 - termination
        return value + discount * alive * q

    @torch.no_grad()
    def plan(
        self,
        obs: torch.Tensor,
        t0: bool | torch.Tensor,
        eval_mode: bool = False,
        task: int | torch.Tensor | None = None,
    ) -> torch.Tensor:
        """obs (E, O) -> actions (E, A) in [-1, 1]. ``t0``: first step of the episode (per env or
        for all); where true, the mean starts at zero instead of the shifted previous mean."""
        return self.plan_latent(self.model.encode(obs, task), t0, eval_mode, task)

    @torch.no_grad()
    def plan_latent(
        self,
        z: torch.Tensor,
        t0: bool | torch.Tensor,
        eval_mode: bool = False,
        task: int | torch.Tensor | None = None,
    ) -> torch.Tensor:
        """:meth:`plan` from latents z = enc(obs), (E, L): planning inside an imagined
        environment (Stage 1's rollouts in P_psi) has no observation to encode."""
        model, cfg = self.model, self.cfg
        H, N, P, K, A = (
            cfg.horizon,
            cfg.num_samples,
            cfg.num_pi_trajs,
            cfg.num_elites,
            cfg.action_dim,
        )
        E = z.shape[0]
        dev = z.device
        task_p = task_n = task  # an int task id, or one id per environment (E,)
        if isinstance(task, torch.Tensor) and task.dim() > 0:
            task = task.to(dev)
            task_p, task_n = task.repeat_interleave(P), task.repeat_interleave(N)
        mask = model.action_mask(task)  # (A,), or (E, A) per environment
        if mask is not None and mask.dim() == 2:
            mask = mask.view(1, E, 1, A)
        L = z.shape[-1]
        actions = torch.empty(H, E, N, A, device=dev)
        if P > 0:
            with self._autocast():
                _z = z.unsqueeze(1).expand(E, P, L).reshape(E * P, L)
                for t in range(H - 1):
                    a, _ = model.pi(_z, task_p)
                    actions[t, :, :P] = a.view(E, P, A)
                    _z = model.imagine_next(_z, a, task_p)
                a, _ = model.pi(_z, task_p)
                actions[H - 1, :, :P] = a.view(E, P, A)
        zs = z.unsqueeze(1).expand(E, N, L).reshape(E * N, L)

        mean = torch.zeros(E, H, A, device=dev)
        std = torch.full((E, H, A), cfg.max_std, device=dev)
        if self._prev_mean is not None and self._prev_mean.shape == mean.shape:
            # warm start by shifting; without a previous plan (e.g. the first planned step after
            # random seed actions) the mean starts cold, as at t0
            warm = ~torch.as_tensor(t0, device=dev, dtype=torch.bool).expand(E)
            mean[warm, :-1] = self._prev_mean[warm, 1:]

        for _ in range(cfg.iterations):
            eps = torch.randn(H, E, N - P, A, device=dev)
            mu, sigma = mean.transpose(0, 1).unsqueeze(2), std.transpose(0, 1).unsqueeze(2)
            actions[:, :, P:] = (mu + sigma * eps).clamp(-1, 1)
            if mask is not None:
                actions = actions * mask
            value = self.estimate_value(zs, actions.view(H, E * N, A), task_n)
            value = value.view(E, N).nan_to_num(0)
            elite_value, elite_idx = torch.topk(value, K, dim=1)  # (E, K)
            elite_actions = torch.gather(
                actions, 2, elite_idx.view(1, E, K, 1).expand(H, E, K, A)
            )  # (H, E, K, A)
            score = torch.exp(cfg.temperature * (elite_value - elite_value.max(1, keepdim=True)[0]))
            score = score / score.sum(1, keepdim=True)
            w = score.view(1, E, K, 1)
            denom = score.sum(1).view(1, E, 1) + 1e-9
            mean_h = (w * elite_actions).sum(2) / denom  # (H, E, A)
            var_h = (w * (elite_actions - mean_h.unsqueeze(2)) ** 2).sum(2) / denom
            mean = mean_h.transpose(0, 1).contiguous()
            std = var_h.sqrt().clamp(cfg.min_std, cfg.max_std).transpose(0, 1).contiguous()
            if mask is not None:
                m = mask.view(-1, 1, A) if mask.dim() == 4 else mask
                mean, std = mean * m, std * m

        # pick one elite from Categorical(score) by the Gumbel-max trick
        gumbel = -torch.log(torch.empty_like(score).exponential_())
        choice = torch.argmax(score.log() + gumbel, dim=1)  # (E,)
        a = elite_actions[0, torch.arange(E, device=dev), choice]  # first action, (E, A)
        if not eval_mode:
            a = a + std[:, 0] * torch.randn(E, A, device=dev)
        self._prev_mean = mean
        return a.clamp(-1, 1)
