"""The TD-MPC2 agent: world model + optimisers + RunningScale + MPPI planner (facts §3, §4)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from swaap.worldmodels.tdmpc2 import fused
from swaap.worldmodels.tdmpc2.config import TDMPC2Config
from swaap.worldmodels.tdmpc2.math import RunningScale
from swaap.worldmodels.tdmpc2.model import TDMPC2Model
from swaap.worldmodels.tdmpc2.planner import MPPIPlanner


class TDMPC2Agent:
    """``act(obs, t0, eval_mode)`` plans (or acts with the prior if ``cfg.mpc`` is False);
    ``update(batch)`` is one TD-MPC2 gradient step of model and policy."""

    def __init__(
        self,
        cfg: TDMPC2Config,
        device: torch.device | str = "cpu",
        model: TDMPC2Model | None = None,
    ):
        self.cfg = cfg.validate()
        self.device = torch.device(device)
        self.model = (model if model is not None else TDMPC2Model(cfg)).to(self.device)
        self.model.eval()
        m = self.model
        # fused Adam (one kernel for all parameters) is the same update as the per-tensor loop
        opt_kw = {"fused": True} if self.device.type in ("cpu", "cuda") else {}
        groups = [
            {"params": m._encoder.parameters(), "lr": cfg.lr * cfg.enc_lr_scale},
            {"params": m._dynamics.parameters()},
            {"params": m._reward.parameters()},
            {"params": m._Qs.parameters()},
        ]
        if m._termination is not None:
            groups.append({"params": m._termination.parameters()})
        if cfg.multitask:
            groups.append({"params": m._task_emb.parameters()})
        self.optim = torch.optim.Adam(groups, lr=cfg.lr, **opt_kw)
        self.pi_optim = torch.optim.Adam(m._pi.parameters(), lr=cfg.lr, eps=1e-5, **opt_kw)
        self.scale = RunningScale(cfg.tau, self.device)
        self.discount = cfg.discount
        self.planner = MPPIPlanner(self.model, self.discount)

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(
        self,
        obs: np.ndarray | torch.Tensor,
        t0: bool | np.ndarray | torch.Tensor = False,
        eval_mode: bool = False,
        task: int | torch.Tensor | None = None,
    ) -> torch.Tensor:
        """obs (O,) or (E, O) -> action (A,) or (E, A) in [-1, 1]."""
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        single = obs.dim() == 1
        if single:
            obs = obs.unsqueeze(0)
        if self.cfg.mpc:
            a = self.planner.plan(obs, torch.as_tensor(t0), eval_mode, task)
        else:
            z = self.model.encode(obs, task)
            a, info = self.model.pi(z, task)
            if eval_mode:
                a = info["mean"]
        return a[0] if single else a

    # ------------------------------------------------------------------ learning
    @torch.no_grad()
    def td_target(
        self, next_z: torch.Tensor, reward: torch.Tensor, terminated: torch.Tensor, task=None
    ) -> torch.Tensor:
        """y = r + gamma (1 - term) min of 2 random target heads of Q(z', a' ~ pi(z'))."""
        action, _ = self.model.pi(next_z, task)
        q = self.model.Q(next_z, action, task, return_type="min", target=True)
        return reward + self.discount * (1 - terminated) * q

    def update(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        terminated: torch.Tensor | None = None,
        task=None,
    ) -> dict[str, float]:
        """One update on a batch of sub-trajectories: obs (H+1, B, O), action (H, B, A),
        reward (H, B, 1), terminated (H, B, 1). Returns the losses (namespaced by the caller).
        Its gradients are taken once, so the fused training kernels may run (``swaap
        --fused``)."""
        with fused.first_order():
            return self._update(obs, action, reward, terminated, task)

    def _update(self, obs, action, reward, terminated, task) -> dict[str, float]:
        cfg, model = self.cfg, self.model
        H = action.shape[0]
        if terminated is None:
            terminated = torch.zeros_like(reward)
        with torch.no_grad():
            next_z = model.encode(obs[1:], task)
            td_targets = self.td_target(next_z, reward, terminated, task)

        model.train()
        z = model.encode(obs[0], task)
        zs = [z]
        consistency_loss = 0.0
        for t in range(H):
            z = model.next(z, action[t], task)
            consistency_loss = consistency_loss + F.mse_loss(z, next_z[t]) * cfg.rho**t
            zs.append(z)
        zs_t = torch.stack(zs)  # (H+1, B, L)
        _zs = zs_t[:-1]
        qs = model.Q(_zs, action, task, return_type="all")  # (Q, H, B, K)
        reward_preds = model.reward_logits(_zs, action, task)
        rho = cfg.rho ** torch.arange(H, device=self.device, dtype=torch.float32)
        two_hot = model.two_hot
        reward_loss = (two_hot.soft_ce(reward_preds, reward).mean(dim=(1, 2)) * rho).sum()
        value_ce = two_hot.soft_ce(qs, td_targets.unsqueeze(0).expand(qs.shape[0], -1, -1, -1))
        value_loss = (value_ce.mean(dim=(2, 3)) * rho).sum()
        consistency_loss = consistency_loss / H
        reward_loss = reward_loss / H
        value_loss = value_loss / (H * cfg.num_q)
        total = (
            cfg.consistency_coef * consistency_loss
            + cfg.reward_coef * reward_loss
            + cfg.value_coef * value_loss
        )
        termination_loss = torch.zeros((), device=self.device)
        if cfg.episodic:
            logits = model.termination(zs_t[1:], task, unnormalized=True)
            termination_loss = F.binary_cross_entropy_with_logits(logits, terminated)
            total = total + cfg.termination_coef * termination_loss
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm)
        self.optim.step()
        self.optim.zero_grad(set_to_none=True)

        pi_info = self.update_pi(zs_t.detach(), task)
        model.soft_update_target_Q()
        model.eval()
        return {
            "consistency_loss": consistency_loss.item(),
            "reward_loss": reward_loss.item(),
            "value_loss": value_loss.item(),
            "termination_loss": termination_loss.item(),
            "total_loss": total.item(),
            "grad_norm": grad_norm.item(),
            **pi_info,
        }

    @torch.no_grad()
    def warm_start_scale(self, obs: torch.Tensor, task=None) -> float:
        """Set the RunningScale to the 5–95 percentile range of Q(z, π(z)) on ``obs`` (a batch of
        sub-trajectories, (H+1, B, O); its first step, as the policy update's ``qs[0]``): the
        value a scale carried over from the agent's own training would be near. A checkpoint
        without its scale (the zoo's) otherwise restarts it at 1, and with Q in the hundreds the
        first policy updates then weigh Q against the entropy term ~100 times more than they
        should. Returns the scale."""
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        z = self.model.encode(obs[0], task)
        action, _ = self.model.pi(z, task)
        qs = self.model.Q(z, action, task, return_type="avg", detach=True)
        self.scale.value = self.scale.percentile_range(qs).to(self.scale.value.device)
        return float(self.scale.value)

    def update_pi(self, zs: torch.Tensor, task=None) -> dict[str, float]:
        """Policy loss: mean over t of rho^t * mean_B[-(entropy_coef * scaled_entropy + Q/S)]."""
        cfg = self.cfg
        action, info = self.model.pi(zs, task)
        qs = self.model.Q(zs, action, task, return_type="avg", detach=True)
        self.scale.update(qs[0])
        qs = self.scale(qs)
        rho = cfg.rho ** torch.arange(zs.shape[0], device=self.device, dtype=torch.float32)
        per_t = -(cfg.entropy_coef * info["scaled_entropy"] + qs).mean(dim=(1, 2))
        pi_loss = (per_t * rho).mean()
        pi_loss.backward()
        pi_grad_norm = torch.nn.utils.clip_grad_norm_(
            self.model._pi.parameters(), cfg.grad_clip_norm
        )
        self.pi_optim.step()
        self.pi_optim.zero_grad(set_to_none=True)
        # gradients also reached the Q ensemble's inputs only; clear any stray grads
        self.model.zero_grad(set_to_none=True)
        return {
            "pi_loss": pi_loss.item(),
            "pi_grad_norm": pi_grad_norm.item(),
            "pi_entropy": info["entropy"].detach().mean().item(),
            "pi_scale": float(self.scale.value),
        }

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {
            "model": {k: v.cpu() for k, v in self.model.state_dict().items()},
            "optim": self.optim.state_dict(),
            "pi_optim": self.pi_optim.state_dict(),
            "scale": self.scale.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optim.load_state_dict(state["optim"])
        self.pi_optim.load_state_dict(state["pi_optim"])
        self.scale.load_state_dict(state["scale"])
