"""A toy second backbone, written only against the contract (``swaap.worldmodels.base``) and
the registry: free (unconstrained) latents, a small MLP dynamics, linear reward, a two-head
value with a Polyak target, a tanh-Gaussian policy, and a random-shooting planner.

It exists to show (and test) that a backbone is one file plus one registry entry: nothing in
``src/swaap`` knows about it. Its numbers mean nothing."""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from swaap.utils.io import atomic_torch_save
from swaap.worldmodels.base import LatentSpace, TrainingSettings, WorldModel, WorldModelSpec
from swaap.worldmodels.registry import Backbone

FORMAT = "swaap-toy-wm"


class ToyModel(WorldModel):
    def __init__(self, obs_dim: int, action_dim: int, latent_dim: int = 8, hidden: int = 16):
        super().__init__()
        self.dims = {"obs_dim": obs_dim, "action_dim": action_dim, "latent_dim": latent_dim}
        O, A, L, H = obs_dim, action_dim, latent_dim, hidden
        self._enc = nn.Linear(O, L)
        self._dyn = nn.Sequential(nn.Linear(L + A, H), nn.Tanh(), nn.Linear(H, L))
        self._rew = nn.Linear(L + A, 1)
        self._pi = nn.Linear(L, 2 * A)
        self._q = nn.ModuleList([nn.Linear(L + A, 1) for _ in range(2)])
        self._q_target = copy.deepcopy(self._q).requires_grad_(False)
        self.plan = {"num_samples": 16, "horizon": 3, "iterations": 1}

    @property
    def spec(self) -> WorldModelSpec:
        d = self.dims
        return WorldModelSpec(
            "toy", d["obs_dim"], d["action_dim"], LatentSpace(d["latent_dim"]), 0.99
        )

    def training_settings(self) -> TrainingSettings:
        return TrainingSettings(lr=1e-3, grad_clip_norm=10.0)

    def encode(self, obs, task=None):
        return self._enc(obs)

    def next(self, z, a, task=None):
        return z + self._dyn(torch.cat([z, a], -1))

    def reward(self, z, a, task=None):
        return self._rew(torch.cat([z, a], -1))

    def _heads(self, z, a, target=False, detach=False):
        x = torch.cat([z, a], -1)
        out = []
        for head in self._q_target if target else self._q:
            w, b = head.weight, head.bias
            if detach:
                w, b = w.detach(), b.detach()
            out.append(F.linear(x, w, b))
        return torch.stack(out)

    def Q(self, z, a, task=None, return_type="min", target=False, detach=False, heads=None):
        q = self._heads(z, a, target, detach)
        if return_type == "all":
            return q
        q = q if heads is None else q[heads]
        return q.min(0).values if return_type == "min" else q.mean(0)

    def Q_heads(self, z, a, task=None, detach=False):
        return self._heads(z, a, detach=detach)

    def pi(self, z, task=None):
        mean, log_std = self._pi(z).chunk(2, -1)
        log_std = log_std.clamp(-5, 1)
        eps = torch.randn_like(mean)
        action = torch.tanh(mean + eps * log_std.exp())
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, True)
        return action, {"mean": torch.tanh(mean), "log_prob": log_prob}

    def dynamics_parameters(self):
        return list(self._dyn.parameters())

    def policy_parameters(self):
        return list(self._pi.parameters())

    def value_parameters(self):
        return list(self._q.parameters())

    def policy_objective(self, z, scale):
        a, _ = self.pi(z)
        return (self.Q(z, a, return_type="avg", detach=True) / scale).mean()

    def td_loss(self, z, a, target):
        q = self.Q(z, a, return_type="all")
        return F.mse_loss(q, target.unsqueeze(0).expand_as(q))

    @torch.no_grad()
    def update_targets(self):
        for t, s in zip(self._q_target.parameters(), self._q.parameters(), strict=True):
            t.lerp_(s, 0.01)

    def value_scale(self, values):
        return max(float(values.max() - values.min()), 1.0)

    def planner_defaults(self):
        return dict(self.plan)

    def planner_overrides(self, num_samples=None, iterations=None, horizon=None):
        over = {"num_samples": num_samples, "iterations": iterations, "horizon": horizon}
        return {k: int(v) for k, v in over.items() if v is not None}

    def make_planner(self, overrides=None):
        return RandomShooting(self, {**self.plan, **(overrides or {})})


class RandomShooting:
    """Best of ``num_samples`` uniform action sequences by imagined return + discounted Q."""

    def __init__(self, model: ToyModel, settings: dict[str, Any]):
        self.model, self.settings = model, settings

    def reset(self) -> None:
        pass

    @torch.no_grad()
    def plan(self, obs, t0, eval_mode=False, task=None):
        return self.plan_latent(self.model.encode(obs), t0, eval_mode, task)

    @torch.no_grad()
    def plan_latent(self, z, t0, eval_mode=False, task=None):
        m, n, h = self.model, self.settings["num_samples"], self.settings["horizon"]
        E, A, gamma = z.shape[0], m.spec.action_dim, m.spec.discount
        acts = torch.rand(n, h, E, A, device=z.device) * 2 - 1
        zz, value = z.unsqueeze(0).expand(n, E, -1), torch.zeros(n, E, device=z.device)
        for t in range(h):
            zz, r = m.step(zz, acts[:, t])
            value = value + gamma**t * r
        a_last, _ = m.pi(zz)
        value = value + gamma**h * m.Q(zz, a_last, return_type="avg").squeeze(-1)
        best = value.argmax(0)
        return acts[best, 0, torch.arange(E)]


def save(path, model: ToyModel, task, extra=None):
    payload = {
        "format": FORMAT,
        "task": task,
        **model.dims,
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        **(extra or {}),
    }
    return atomic_torch_save(payload, path)


def load(path, device="cpu", **kw):
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if obj.get("format") != FORMAT:
        raise ValueError(f"{path} is not a {FORMAT} checkpoint")
    model = ToyModel(obj["obs_dim"], obj["action_dim"], obj["latent_dim"])
    model.load_state_dict(obj["model"])
    return model.to(device).eval(), {"format": FORMAT, "task": obj["task"]}


def backbone() -> Backbone:
    return Backbone(
        name="toy",
        formats=(FORMAT,),
        load=load,
        save=save,
        tiny=lambda obs_dim, action_dim: ToyModel(obs_dim, action_dim),
    )
