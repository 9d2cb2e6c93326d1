"""A DINO-WM-style world model behind swaap's :class:`~swaap.worldmodels.base.WorldModel`
contract, with a CEM planner over latent goal distance.

**The latent.** z = enc(s) is the current frame's tokens followed by the goal frame's, flattened
(with history, see below):
each frame is P patch tokens of the frozen visual encoder (width D) with the proprio embedding
(width E_p) tiled over the patches and concatenated, DINO-WM's ``concat_dim: 1`` layout
(Push-T's observation carries its goal, ``swaap.envs.pusht``). P_ψ(z, a) tiles the action
embedding φ(a) over the patches of the current frame, runs the predictor and keeps the visual and
proprio slices of its output; the goal half passes through unchanged. So every deviation and
poisoned target lives on patch latents, and the dynamics loss, δ_d and δ_m see the current
frame's part only (the goal half is a constant of the episode).

**ψ** (what fine-tuning and the attacks move) is the predictor and the action encoder; the
visual encoder is frozen as in DINO-WM, and the proprio encoder, trained with the predictor at
pretraining, is frozen with it afterwards (a swaap choice: z = enc(s) must not move while ψ
does).

**Stage 1's policy and value.** DINO-WM plans without a prior or a value; the SWAAP paper's
Stage 1 on it uses "a goal-conditioned RL agent as the surrogate policy". That agent lives here:
a tanh-Gaussian policy and a twin value on pooled tokens (current, goal and their difference),
with the reward R(z, a) = −[MSE_vis(P_ψ(z, a), z_g) + α·MSE_proprio(P_ψ(z, a), z_g)], the
planning cost of DINO-WM's objective with its sign flipped. It never acts in the victim's own
MPC.

**History.** With ``num_hist`` = h > 1 (the paper preset: 3), z is Markov in the window: the h
latest frames (oldest first), the h - 1 actions between them (raw; the action encoder is part of
ψ), then the goal frame; the observation carries the same window (``pusht-N-hK``). P_ψ runs the
predictor over the h frames under the frame-causal mask and shifts the window by its newest
slot's prediction, as DINO-WM's rollout does; deviations and the loss see the newest frame.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from swaap.worldmodels.base import LatentSpace, TrainingSettings, WorldModel, WorldModelSpec
from swaap.worldmodels.dinowm.config import DinoWMConfig
from swaap.worldmodels.dinowm.layers import (
    DinoV2ViTS14,
    PatchCNN,
    ViTPredictor,
    init_linear_,
    load_dinov2_weights,
)


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(i, h),
        nn.LayerNorm(h),
        nn.Mish(),
        nn.Linear(h, h),
        nn.LayerNorm(h),
        nn.Mish(),
        nn.Linear(h, o),
    )


class DinoWM(WorldModel):
    """Frozen patch encoder + proprio / action encoders + ViT predictor, and the surrogate
    goal-conditioned agent of Stage 1 (see the module docstring)."""

    def __init__(self, cfg: DinoWMConfig, load_encoder_weights: bool = True):
        super().__init__()
        self.cfg = cfg
        if cfg.encoder == "patchcnn":
            self.encoder = PatchCNN(cfg.encoder_image_size, cfg.patch_size, cfg.emb_dim)
        else:
            if (cfg.emb_dim, cfg.patch_size) != (DinoV2ViTS14.dim, DinoV2ViTS14.patch):
                raise ValueError("dinov2-vits14 needs emb_dim 384 and patch_size 14")
            self.encoder = DinoV2ViTS14(cfg.encoder_image_size)
            if load_encoder_weights:
                self.encoder_sha256 = load_dinov2_weights(
                    self.encoder, cfg.encoder_path, cfg.encoder_sha256
                )
        self.encoder.requires_grad_(False)
        self.proprio_enc = nn.Linear(cfg.proprio_dim, cfg.proprio_emb_dim)
        self.proprio_enc.requires_grad_(False)
        self.action_enc = nn.Linear(cfg.action_dim, cfg.action_emb_dim)
        self.predictor = ViTPredictor(cfg)
        feat, A, H = 3 * cfg.token_dim, cfg.action_dim, cfg.agent_hidden
        self._pi = _mlp(feat, H, 2 * A)
        self._q = nn.ModuleList([_mlp(feat + A, H, 1) for _ in range(cfg.num_q)])
        init_linear_(self._pi)
        init_linear_(self._q)
        self._q_target = copy.deepcopy(self._q).requires_grad_(False)
        self.task_name: str | None = None

    # ------------------------------------------------------------------ what it is
    @property
    def spec(self) -> WorldModelSpec:
        c = self.cfg
        return WorldModelSpec(
            backbone="dinowm",
            obs_dim=c.obs_dim,
            action_dim=c.action_dim,
            latent=LatentSpace(c.latent_dim),
            discount=c.discount,
        )

    def training_settings(self) -> TrainingSettings:
        return TrainingSettings(lr=self.cfg.agent_lr, grad_clip_norm=self.cfg.grad_clip_norm)

    def state_slice(self) -> slice:
        """The part of z that P_ψ predicts: the newest frame (the older ones of the history
        are copies of what z held, the actions are given, the goal is a constant)."""
        F_, h = self.cfg.frame_latent_dim, self.cfg.num_hist
        return slice((h - 1) * F_, h * F_)

    # ------------------------------------------------------------------ the latent's parts
    def _parts(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(frames (..., h, F), past actions (..., h - 1, A), goal (..., F)) of latents z."""
        c = self.cfg
        F_, h, A = c.frame_latent_dim, c.num_hist, c.action_dim
        lead = z.shape[:-1]
        frames = z[..., : h * F_].reshape(*lead, h, F_)
        past = z[..., h * F_ : h * F_ + (h - 1) * A].reshape(*lead, h - 1, A)
        return frames, past, z[..., h * F_ + (h - 1) * A :]

    @staticmethod
    def _join(frames: torch.Tensor, past: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return torch.cat([frames.flatten(-2), past.flatten(-2), goal], -1)

    def newest(self, z: torch.Tensor) -> torch.Tensor:
        """The newest frame's latent (..., F)."""
        return z[..., self.state_slice()]

    def goal(self, z: torch.Tensor) -> torch.Tensor:
        """The goal frame's latent (..., F)."""
        return z[..., -self.cfg.frame_latent_dim :]

    # ------------------------------------------------------------------ encoding
    def frame_tokens(self, visual: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """A frame's tokens (..., P, D+E_p): its visual patch tokens (..., P, D) with the
        proprio embedding of ``proprio`` (..., 4) tiled over the patches."""
        prop = self.proprio_enc(proprio)
        return torch.cat([visual, prop.unsqueeze(-2).expand(*visual.shape[:-1], -1)], -1)

    def encode_frame(self, frames: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Frame latents (..., P·(D+E_p)) from frames (..., 3, S, S) and proprio (..., 4)."""
        lead = frames.shape[:-3]
        vis = self.encoder(frames.reshape(-1, *frames.shape[-3:]))
        tok = self.frame_tokens(vis, proprio.reshape(-1, proprio.shape[-1]))
        return tok.reshape(*lead, -1)

    def encode(self, obs: torch.Tensor, task: Any = None) -> torch.Tensor:
        from swaap.envs.pusht import split_obs

        c = self.cfg
        if obs.shape[-1] != c.obs_dim:
            raise ValueError(f"observations have width {obs.shape[-1]}, expected {c.obs_dim}")
        o = split_obs(obs, c.image_size, c.num_hist)
        frames = torch.cat([o["frames"], o["goal_frame"].unsqueeze(-4)], -4)
        prop = torch.cat([o["proprio"], o["goal_proprio"].unsqueeze(-2)], -2)
        lat = self.encode_frame(frames, prop)  # (..., h + 1, F)
        return self._join(lat[..., :-1, :], o["actions"], lat[..., -1, :])

    # ------------------------------------------------------------------ the model
    def tokens(self, frame_latent: torch.Tensor) -> torch.Tensor:
        """(..., P, D+E_p) tokens of a frame latent (..., P·(D+E_p))."""
        c = self.cfg
        return frame_latent.reshape(*frame_latent.shape[:-1], c.num_patches, c.token_dim)

    def predict_frames(self, frame_tokens: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The predictor on T frames: tokens (..., T, P, D+E_p) and actions (..., T, A) to the
        predicted next frames (..., T, P, D+E_p) (slot i predicts frame i + 1)."""
        c = self.cfg
        *lead, T, P, W = frame_tokens.shape
        act = self.action_enc(actions).unsqueeze(-2).expand(*lead, T, P, c.action_emb_dim)
        x = torch.cat([frame_tokens, act], -1).reshape(*lead, T * P, W + c.action_emb_dim)
        return self.predictor(x).reshape(*lead, T, P, -1)[..., : c.token_dim]

    def next(self, z: torch.Tensor, a: torch.Tensor, task: Any = None) -> torch.Tensor:
        """P_ψ(z, a): the predictor on the history's frames with their actions (a the newest
        frame's); the newest slot's output becomes the new frame, the window shifts by one."""
        frames, past, goal = self._parts(z)
        acts = torch.cat([past, a.unsqueeze(-2)], -2)
        out = self.predict_frames(self.tokens(frames), acts)[..., -1, :, :]
        new = torch.cat([frames[..., 1:, :], out.flatten(-2).unsqueeze(-2)], -2)
        return self._join(new, acts[..., 1:, :], goal)

    def goal_cost(self, frame: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """DINO-WM's planning cost (..., ): MSE of the visual tokens + α·MSE of the proprio
        embedding, between a frame latent and the goal's."""
        c = self.cfg
        d = (self.tokens(frame) - self.tokens(goal)).pow(2)
        vis = d[..., : c.emb_dim].mean((-2, -1))
        prop = d[..., c.emb_dim :].mean((-2, -1))
        return vis + c.proprio_weight * prop

    def step(self, z: torch.Tensor, a: torch.Tensor, task: Any = None):
        nz = self.next(z, a)
        return nz, -self.goal_cost(self.newest(nz), self.goal(z))

    def reward(self, z: torch.Tensor, a: torch.Tensor, task: Any = None) -> torch.Tensor:
        return self.step(z, a)[1].unsqueeze(-1)

    def dynamics_loss_and_next(self, z, a, next_z, task=None):
        """MSE on the newest frame (visual and proprio, as DINO-WM's ``z_loss``); the rest of
        z is not predicted. Returns the full next latent for multi-step losses."""
        pred = self.next(z, a)
        return F.mse_loss(self.newest(pred), self.newest(next_z)), pred

    # ------------------------------------------------------------------ the surrogate agent
    def _features(self, z: torch.Tensor) -> torch.Tensor:
        c, g = self.tokens(self.newest(z)).mean(-2), self.tokens(self.goal(z)).mean(-2)
        return torch.cat([c, g, g - c], -1)

    def _heads(self, z, a, target=False, detach=False):
        x = torch.cat([self._features(z), a], -1)
        nets = self._q_target if target else self._q
        if not detach:
            return torch.stack([q(x) for q in nets])
        out = []
        for q in nets:
            params = {k: v.detach() for k, v in q.named_parameters()}
            out.append(torch.func.functional_call(q, params, (x,)))
        return torch.stack(out)

    def Q(self, z, a, task=None, return_type="min", target=False, detach=False, heads=None):
        q = self._heads(z, a, target, detach)
        if return_type == "all":
            return q
        if heads is None and self.cfg.num_q > 2:
            heads = torch.randperm(self.cfg.num_q, device=q.device)[:2]
        q = q if heads is None else q[heads]
        if return_type == "min":
            return q.min(0).values
        if return_type == "avg":
            return q.mean(0)
        raise ValueError(f"return_type must be min, avg or all, got {return_type!r}")

    def Q_heads(self, z, a, task=None, detach=False):
        return self._heads(z, a, detach=detach)

    def pi(self, z, task=None):
        mean, log_std = self._pi(self._features(z)).chunk(2, -1)
        log_std = log_std.clamp(-5.0, 1.0)
        eps = torch.randn_like(mean)
        pre = mean + eps * log_std.exp()
        action = torch.tanh(pre)
        gauss = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, True)
        log_prob = gauss - torch.log(F.relu(1 - action.pow(2)) + 1e-6).sum(-1, True)
        return action, {"mean": torch.tanh(mean), "log_prob": log_prob, "log_std": log_std}

    def policy_objective(self, z, scale, task=None):
        a, info = self.pi(z)
        q = self.Q(z, a, return_type="avg", detach=True)
        return (self.cfg.entropy_coef * -info["log_prob"] + q / scale).mean()

    def td_loss(self, z, a, target, task=None):
        q = self.Q(z, a, return_type="all")
        return F.mse_loss(q, target.unsqueeze(0).expand_as(q))

    @torch.no_grad()
    def update_targets(self) -> None:
        for t, s in zip(self._q_target.parameters(), self._q.parameters(), strict=True):
            t.lerp_(s, self.cfg.tau)

    def value_scale(self, values: torch.Tensor) -> float:
        v = values.detach().float().flatten()
        if v.numel() < 2:
            return 1.0
        spread = float(torch.quantile(v, 0.95) - torch.quantile(v, 0.05))
        return max(spread, 1e-2)

    # ------------------------------------------------------------------ parameter groups
    def dynamics_parameters(self) -> list[nn.Parameter]:
        return list(self.predictor.parameters()) + list(self.action_enc.parameters())

    def policy_parameters(self) -> list[nn.Parameter]:
        return list(self._pi.parameters())

    def value_parameters(self) -> list[nn.Parameter]:
        return list(self._q.parameters())

    def encoder_parameters(self) -> list[nn.Parameter]:
        """The frozen encoders (visual and proprio): trained only at pretraining."""
        return list(self.encoder.parameters()) + list(self.proprio_enc.parameters())

    # ------------------------------------------------------------------ planning
    def planner_defaults(self) -> dict[str, Any]:
        c = self.cfg
        return {
            "num_samples": c.num_samples,
            "horizon": c.horizon,
            "iterations": c.iterations,
            "topk": c.topk,
            "action_std": c.action_std,
            "replan_every": c.replan_every,
        }

    def planner_overrides(self, num_samples=None, iterations=None, horizon=None):
        over: dict[str, Any] = {}
        if num_samples is not None:
            over["num_samples"] = int(num_samples)
            # keep DINO-WM's elite share (30 of 300) when the sample budget changes
            over["topk"] = max(
                1, min(int(num_samples), round(num_samples * self.cfg.topk / self.cfg.num_samples))
            )
        if iterations is not None:
            over["iterations"] = int(iterations)
        if horizon is not None:
            over["horizon"] = int(horizon)
            over["replan_every"] = min(self.cfg.replan_every, int(horizon))
        return over

    def make_planner(self, overrides: dict[str, Any] | None = None) -> CEMPlanner:
        settings = {**self.planner_defaults(), **(overrides or {})}
        unknown = sorted(set(settings) - set(self.planner_defaults()))
        if unknown:
            raise ValueError(f"unknown CEM settings {unknown}; known: {sorted(settings)}")
        return CEMPlanner(self, settings)


class CEMPlanner:
    """DINO-WM's CEM (``planning/cem.py``): μ = 0 (or the unexecuted tail of the last plan),
    σ = ``action_std``; each iteration samples N sequences ~ 𝒩(μ, σ²) with sample 0 set to μ,
    rolls them out for ``horizon`` steps, scores the last predicted frame by the goal cost and
    refits μ, σ (diagonal) to the ``topk`` cheapest. Executes ``replan_every`` planned actions
    before planning again (DINO-WM: all 5). No oracle early stop (DINO-WM's ``eval_every``
    checks success in the simulator between iterations; a clean protocol does not)."""

    def __init__(self, model: DinoWM, settings: dict[str, Any]):
        self.model, self.settings = model, settings
        self.reset()

    def reset(self) -> None:
        self._queue: torch.Tensor | None = None  # (E, k, A) planned, not yet executed
        self._tail: torch.Tensor | None = None  # (E, H-k, A) warm start

    @torch.no_grad()
    def plan(self, obs, t0, eval_mode=False, task=None):
        if self._queue is not None and not bool(torch.as_tensor(t0).any()):
            return self.plan_latent(None, t0, eval_mode, task)
        return self.plan_latent(self.model.encode(obs), t0, eval_mode, task)

    @torch.no_grad()
    def plan_latent(self, z, t0, eval_mode=False, task=None):
        if bool(torch.as_tensor(t0).any()):
            self.reset()
        if self._queue is not None and self._queue.shape[1] > 0:
            a, self._queue = self._queue[:, 0], self._queue[:, 1:]
            if self._queue.shape[1] == 0:
                self._queue = None
            return a
        if z is None:
            raise RuntimeError("the plan queue is empty: plan_latent needs z")
        mu = self._cem(z)
        k = max(1, min(int(self.settings["replan_every"]), mu.shape[1]))
        self._queue = mu[:, 1:k] if k > 1 else None
        self._tail = mu[:, k:]
        return mu[:, 0]

    def _cem(self, z: torch.Tensor) -> torch.Tensor:
        m, s = self.model, self.settings
        N, H, K, iters = s["num_samples"], s["horizon"], s["topk"], s["iterations"]
        E, A = z.shape[0], m.spec.action_dim
        mu = torch.zeros(E, H, A, device=z.device, dtype=z.dtype)
        if self._tail is not None and self._tail.shape[1] > 0:
            n = min(H, self._tail.shape[1])
            mu[:, :n] = self._tail[:, :n]
        std = torch.full_like(mu, float(s["action_std"]))
        z0 = z.unsqueeze(0).expand(N, *z.shape)
        goal = m.goal(z0)
        for _ in range(iters):
            acts = mu.unsqueeze(0) + std.unsqueeze(0) * torch.randn(N, E, H, A, device=z.device)
            acts[0] = mu
            acts = acts.clamp(-1.0, 1.0)
            zz = z0
            for t in range(H):
                zz = m.next(zz, acts[:, :, t])
            cost = m.goal_cost(m.newest(zz), goal)  # (N, E)
            elite = cost.topk(K, dim=0, largest=False).indices  # (K, E)
            chosen = acts.gather(0, elite[:, :, None, None].expand(K, E, H, A))
            mu, std = chosen.mean(0), chosen.std(0, unbiased=False).clamp_min(1e-3)
        return mu
