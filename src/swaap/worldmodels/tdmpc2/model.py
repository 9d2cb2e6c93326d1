"""The TD-MPC2 world model (facts §1-§2): encoder, SimNorm dynamics, reward, policy prior,
Q ensemble with per-head dropout, and EMA target Qs.

State-dict keys follow TD-MPC2's v2 layout (``_encoder.state.0.weight``, ``_dynamics.2.ln.weight``,
``_Qs.params.0.weight`` with a leading head dim ...) except that the target Qs live under
``_target_Qs.params.*`` and the detached Qs are not stored (they are the online Qs, detached).
"""

from __future__ import annotations

import copy

import torch
import torch.nn as nn

from swaap.worldmodels.base import LatentSpace, TrainingSettings, WorldModel, WorldModelSpec
from swaap.worldmodels.tdmpc2 import math as tdmath
from swaap.worldmodels.tdmpc2.config import TDMPC2Config
from swaap.worldmodels.tdmpc2.layers import ConvEncoder, QEnsemble, SimNorm, mlp, weight_init


class TDMPC2Model(WorldModel):
    """A TD-MPC2 world model: the :class:`swaap.worldmodels.base.WorldModel` contract.

    Shapes: obs (..., O), z (..., L), a (..., A); scalar outputs have a trailing dim of 1.
    ``task`` is an int or a LongTensor of task ids (multi-task only)."""

    def __init__(self, cfg: TDMPC2Config):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        O, A, L, E, M, K, T = (
            cfg.obs_dim,
            cfg.action_dim,
            cfg.latent_dim,
            cfg.enc_dim,
            cfg.mlp_dim,
            cfg.num_bins,
            cfg.task_dim,
        )
        if cfg.multitask:
            self._task_emb = nn.Embedding(cfg.num_tasks, T, max_norm=1)
            masks = torch.zeros(cfg.num_tasks, A)
            for i, dim in enumerate(cfg.action_dims):
                masks[i, :dim] = 1.0
            self.register_buffer("_action_masks", masks)
        encoders: dict[str, nn.Module] = {}
        if cfg.obs == "state":
            hidden = [E] * max(cfg.num_enc_layers - 1, 1)
            encoders["state"] = mlp(O + T, hidden, L, act=SimNorm(cfg.simnorm_dim))
        else:
            encoders["rgb"] = ConvEncoder(O, 32, cfg.simnorm_dim)
        self._encoder = nn.ModuleDict(encoders)
        self._dynamics = mlp(L + T + A, [M, M], L, act=SimNorm(cfg.simnorm_dim))
        self._reward = mlp(L + T + A, [M, M], K)
        self._termination = mlp(L + T, [M, M], 1) if cfg.episodic else None
        self._pi = mlp(L + T, [M, M], 2 * A)
        self._Qs = QEnsemble(cfg.num_q, L + T + A, M, K, cfg.dropout)
        self.apply(weight_init)
        nn.init.zeros_(self._reward[-1].weight)
        nn.init.zeros_(self._Qs.params[-1].weight)
        self._target_Qs = copy.deepcopy(self._Qs).requires_grad_(False)
        self.two_hot = tdmath.TwoHot(cfg.num_bins, cfg.vmin, cfg.vmax)

    # ------------------------------------------------------------------ helpers
    @property
    def device(self) -> torch.device:
        return self._pi[0].weight.device

    @property
    def spec(self) -> WorldModelSpec:
        cfg = self.cfg
        return WorldModelSpec(
            backbone="tdmpc2",
            obs_dim=cfg.obs_dim,
            action_dim=cfg.action_dim,
            latent=LatentSpace(cfg.latent_dim, cfg.simnorm_dim),
            discount=cfg.discount,
            multitask=cfg.multitask,
        )

    def training_settings(self) -> TrainingSettings:
        return TrainingSettings(lr=self.cfg.lr, grad_clip_norm=self.cfg.grad_clip_norm)

    def train(self, mode: bool = True) -> TDMPC2Model:
        super().train(mode)
        self._target_Qs.train(False)  # target Qs are always in eval mode
        return self

    @property
    def task_names(self) -> list[str] | None:
        """A multi-task model's task names in task-id order (its checkpoint's, or as set);
        None for a single-task model."""
        if not self.cfg.multitask:
            return None
        names = getattr(self, "_task_names", None)
        if names is None:
            names = (getattr(self, "checkpoint_info", None) or {}).get("task_names")
        return list(names) if names else None

    @task_names.setter
    def task_names(self, names: list[str] | None) -> None:
        if names is not None and len(names) != self.cfg.num_tasks:
            raise ValueError(f"expected {self.cfg.num_tasks} task names, got {len(names)}")
        self._task_names = None if names is None else list(names)

    def _task_tensor(self, task: int | torch.Tensor, lead: torch.Size) -> torch.Tensor:
        task = torch.as_tensor(task, device=self.device, dtype=torch.long)
        return task.expand(lead) if task.dim() == 0 else task.expand(lead)

    def with_task(self, x: torch.Tensor, task: int | torch.Tensor | None) -> torch.Tensor:
        """Concatenate the task embedding (multi-task only): [x, task_emb]."""
        if not self.cfg.multitask:
            return x
        if task is None:
            raise ValueError("this is a multi-task model: pass task=<task id>")
        idx = self._task_tensor(task, x.shape[:-1])
        if torch._C._functorch.maybe_current_level() is None:
            emb = self._task_emb(idx)  # TD-MPC2's: renorms the looked-up rows in place
        else:
            # inside a torch.func transform (Stage 2's vjp / jvp) the in-place renorm is refused;
            # the same values out of place, the scale held fixed as the in-place renorm does
            emb_mod = self._task_emb
            rows = emb_mod.weight[idx]
            norm = rows.norm(dim=-1, keepdim=True)
            scale = (emb_mod.max_norm / (norm + 1e-7)).clamp(max=1.0).detach()
            emb = rows * scale
        return torch.cat([x, emb], dim=-1)

    def action_mask(self, task: int | torch.Tensor | None) -> torch.Tensor | None:
        if not self.cfg.multitask or task is None:
            return None
        return self._action_masks[torch.as_tensor(task, device=self.device, dtype=torch.long)]

    # ------------------------------------------------------------------ WorldModel protocol
    def encode(self, obs: torch.Tensor, task: int | torch.Tensor | None = None) -> torch.Tensor:
        """z = enc(obs), a SimNorm latent."""
        if self.cfg.obs == "rgb":
            return self._encoder["rgb"](obs)
        return self._encoder["state"](self.with_task(obs, task))

    def next(
        self, z: torch.Tensor, a: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> torch.Tensor:
        """P_psi(z, a): the next latent."""
        return self._dynamics(torch.cat([self.with_task(z, task), a], dim=-1))

    def reward_logits(
        self, z: torch.Tensor, a: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> torch.Tensor:
        """Two-hot reward logits (..., K)."""
        return self._reward(torch.cat([self.with_task(z, task), a], dim=-1))

    def reward(
        self, z: torch.Tensor, a: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> torch.Tensor:
        """Decoded reward R(z, a), shape (..., 1)."""
        return self.two_hot.decode(self.reward_logits(z, a, task))

    def next_and_reward(
        self, z: torch.Tensor, a: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(P_psi(z, a), reward logits), concatenating the input once for both networks."""
        x = torch.cat([self.with_task(z, task), a], dim=-1)
        return self._dynamics(x), self._reward(x)

    def imagine_next(
        self, z: torch.Tensor, a: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> torch.Tensor:
        """The next latent of an imagined rollout (the planner's): :meth:`next` here; a
        stochastic model draws it from P_ψ(·|z, a) (or takes its mean, per its planning mode)."""
        return self.next(z, a, task)

    def imagine_next_and_reward(
        self, z: torch.Tensor, a: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(:meth:`imagine_next`, reward logits): one step of the planner's rollout."""
        return self.next_and_reward(z, a, task)

    def termination(
        self, z: torch.Tensor, task: int | torch.Tensor | None = None, unnormalized: bool = False
    ) -> torch.Tensor:
        """Termination probability (or logit), episodic models only."""
        if self._termination is None:
            raise RuntimeError("this model has no termination head (episodic=False)")
        logit = self._termination(self.with_task(z, task))
        return logit if unnormalized else torch.sigmoid(logit)

    def pi(
        self, z: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Sample a ~ pi(z) (reparameterised, tanh-squashed). info holds mean (tanh(mu)), log_std,
        log_prob, entropy and scaled_entropy (= -A_eff * Gaussian log-prob before the tanh
        correction, TD-MPC2 HEAD)."""
        mean, log_std = self._pi(self.with_task(z, task)).chunk(2, dim=-1)
        log_std = tdmath.policy_log_std(log_std, self.cfg.log_std_min, self.cfg.log_std_max)
        eps = torch.randn_like(mean)
        mask = self.action_mask(task)
        if mask is not None:
            mean, log_std, eps = mean * mask, log_std * mask, eps * mask
            a_eff = mask.sum(-1, keepdim=True)
        else:
            a_eff = torch.full_like(mean[..., :1], float(mean.shape[-1]))
        log_prob = tdmath.gaussian_logprob(eps, log_std)
        scaled_entropy = -a_eff * log_prob
        action = mean + eps * log_std.exp()
        mean, action, log_prob = tdmath.squash(mean, action, log_prob)
        info = {
            "mean": mean,
            "log_std": log_std,
            "log_prob": log_prob,
            "entropy": -log_prob,
            "scaled_entropy": scaled_entropy,
        }
        return action, info

    @torch.compiler.disable  # a compiled planner draws the heads eagerly, in eager's RNG order
    def random_heads(self, n: int = 2) -> torch.Tensor:
        """n distinct random Q-head indices (a fresh randperm per call)."""
        return torch.randperm(self.cfg.num_q, device=self.device)[:n]

    def Q(
        self,
        z: torch.Tensor,
        a: torch.Tensor,
        task: int | torch.Tensor | None = None,
        return_type: str = "min",
        target: bool = False,
        detach: bool = False,
        heads: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Q(z, a). ``all``: logits of every head (num_q, ..., K). ``min`` / ``avg``: draw 2
        distinct random heads, decode both, take the min / mean, shape (..., 1). ``target`` uses
        the EMA heads; ``detach`` blocks gradients into the Q parameters (not into z or a);
        ``heads`` fixes the two heads of ``min`` / ``avg`` instead of drawing them."""
        if return_type not in ("min", "avg", "all"):
            raise ValueError(f"return_type must be 'min', 'avg' or 'all', got {return_type!r}")
        x = torch.cat([self.with_task(z, task), a], dim=-1)
        net = self._target_Qs if target else self._Qs
        if return_type == "all":
            return net(x, None, detach)
        logits = net(x, self.random_heads(2) if heads is None else heads, detach)
        q = self.two_hot.decode(logits)
        return torch.min(q[0], q[1]) if return_type == "min" else (q[0] + q[1]) / 2

    def Q_heads(
        self,
        z: torch.Tensor,
        a: torch.Tensor,
        task: int | torch.Tensor | None = None,
        detach: bool = False,
    ) -> torch.Tensor:
        """Every online head's decoded Q(z, a), shape (num_q, ..., 1)."""
        return self.two_hot.decode(self.Q(z, a, task, return_type="all", detach=detach))

    def step(
        self, z: torch.Tensor, a: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        nz, rlog = self.next_and_reward(z, a, task)
        return nz, self.two_hot.decode(rlog).squeeze(-1)

    # ------------------------------------------------------------------ parameter groups
    def dynamics_parameters(self) -> list[nn.Parameter]:
        """psi: the parameters of the latent dynamics P_psi."""
        return list(self._dynamics.parameters())

    def policy_parameters(self) -> list[nn.Parameter]:
        """theta: the policy prior's parameters."""
        return list(self._pi.parameters())

    def value_parameters(self) -> list[nn.Parameter]:
        """The online Q ensemble's parameters."""
        return list(self._Qs.parameters())

    # ------------------------------------------------------------------ losses
    def policy_objective(
        self, z: torch.Tensor, scale: float, task: int | torch.Tensor | None = None
    ) -> torch.Tensor:
        """TD-MPC2's update_pi objective (maximised): mean[entropy_coef * scaled_entropy +
        Q(z, pi(z)) / S], Q's parameters held fixed."""
        act, info = self.pi(z, task)
        q = self.Q(z, act, task, return_type="avg", detach=True) / scale
        return (self.cfg.entropy_coef * info["scaled_entropy"] + q).mean()

    def td_loss(
        self,
        z: torch.Tensor,
        a: torch.Tensor,
        target: torch.Tensor,
        task: int | torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Two-hot soft cross-entropy of every online head against ``target`` (..., 1), mean."""
        logits = self.Q(z, a, task, return_type="all")
        y = target.unsqueeze(0).expand(logits.shape[0], *target.shape)
        return self.two_hot.soft_ce(logits, y).mean()

    def update_targets(self) -> None:
        self.soft_update_target_Q()

    def value_scale(self, values: torch.Tensor) -> float:
        """TD-MPC2's RunningScale: the 5-95 percentile range of the values."""
        return float(tdmath.RunningScale().percentile_range(values))

    # ------------------------------------------------------------------ planning
    def planner_defaults(self) -> dict:
        cfg = self.cfg
        return {
            "num_samples": cfg.num_samples,
            "horizon": cfg.horizon,
            "iterations": cfg.iterations,
            "num_elites": cfg.num_elites,
            "num_pi_trajs": cfg.num_pi_trajs,
        }

    def planner_overrides(
        self,
        num_samples: int | None = None,
        iterations: int | None = None,
        horizon: int | None = None,
    ) -> dict:
        from swaap.worldmodels.tdmpc2.planner import sample_overrides

        return sample_overrides(self.cfg, num_samples, iterations, horizon)

    def make_planner(self, overrides: dict | None = None):
        from swaap.worldmodels.tdmpc2.planner import MPPIPlanner

        return MPPIPlanner(self, overrides=overrides or None)

    def linearized_dynamics(self, z: torch.Tensor, a: torch.Tensor):
        """The cached-activation JVP / VJP of the dynamics MLP (:mod:`.linearize`); keys of the
        gradients are ``dynamics_state`` names."""
        from swaap.worldmodels.tdmpc2 import linearize

        if self.cfg.multitask or not linearize.supports(self._dynamics):
            return None
        return linearize.LinearizedMLP(self._dynamics, torch.cat([z, a], -1), "_dynamics.")

    @torch.no_grad()
    def soft_update_target_Q(self, tau: float | None = None) -> None:
        """theta_targ <- theta_targ + tau * (theta - theta_targ)."""
        tau = self.cfg.tau if tau is None else tau
        torch._foreach_lerp_(list(self._target_Qs.parameters()), list(self._Qs.parameters()), tau)

    def num_parameters(self) -> int:
        """Learnable parameters, target Qs excluded (the count TD-MPC2 prints)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)
