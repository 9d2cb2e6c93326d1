"""A stochastic TD-MPC2 victim: diagonal-Gaussian latent dynamics (App. "Stochastic Transition
Functions Case").

P_ψ(·|z, a) = N(μ_ψ(z, a), diag σ_ψ(z, a)²). The mean head μ_ψ is TD-MPC2's dynamics MLP with
its SimNorm output (state-dict keys ``_dynamics.*``, so a deterministic victim converts by
copying its weights: :func:`from_deterministic`); the log-std head ``_dynamics_log_std`` is a
one-hidden-layer MLP on the same input whose output is squashed into [log_std_min, log_std_max]
(TD-MPC2's own tanh bound for the policy's log-std) and starts at log ``std_init`` everywhere.
Samples leave the simplex by σ; the reward, value and policy heads take them as they are.

ψ is both heads. The victim trains and fine-tunes by the negative log-likelihood of the next
latent (per latent dim, so its scale is that of the deterministic MSE); :meth:`next` is the mean
(what the deterministic parts of swaap, and the mean-only planner, use); the planner draws its
imagined next latents from P_ψ in ``plan_mode="sample"``.

Checkpoints: ``{"format": "swaap-tdmpc2-gaussian", "format_version": 1, "config": TD-MPC2
config, "gaussian": GaussianDynamicsConfig, "model": state dict, ...}`` (the base TD-MPC2
checkpoint's fields plus ``gaussian``), read with ``weights_only=True``.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn as nn

from swaap.utils.io import atomic_torch_save
from swaap.worldmodels.base import LatentSpace, WorldModelSpec
from swaap.worldmodels.tdmpc2.config import TDMPC2Config
from swaap.worldmodels.tdmpc2.layers import mlp, weight_init
from swaap.worldmodels.tdmpc2.model import TDMPC2Model

FORMAT = "swaap-tdmpc2-gaussian"
FORMAT_VERSION = 1
BACKBONE = "tdmpc2-gaussian"
PLAN_MODES = ("sample", "mean")
LOG_STD_KEY = "_dynamics_log_std."


@dataclass
class GaussianDynamicsConfig:
    """The Gaussian dynamics head of a stochastic TD-MPC2 victim."""

    std_init: float = 0.02
    """σ of every latent dim at initialisation (SimNorm latents lie in [0, 1]; a converted
    deterministic victim's one-step error on its own data is of this order)."""
    log_std_min: float = -10.0
    """Lower bound of log σ (TD-MPC2's policy uses -10)."""
    log_std_max: float = 0.0
    """Upper bound of log σ (σ ≤ 1, the width of a simplex entry)."""
    plan_mode: str = "sample"
    """What the planner's imagined rollouts use: ``sample`` draws z' ~ P_ψ(·|z, a), ``mean``
    takes μ_ψ(z, a)."""

    def validate(self) -> GaussianDynamicsConfig:
        if not self.log_std_min < self.log_std_max:
            raise ValueError(
                f"log_std_min {self.log_std_min} must be below log_std_max {self.log_std_max}"
            )
        if not math.exp(self.log_std_min) < self.std_init < math.exp(self.log_std_max):
            raise ValueError(
                f"std_init {self.std_init} must lie strictly inside (exp(log_std_min), "
                f"exp(log_std_max)) = ({math.exp(self.log_std_min):.3g}, "
                f"{math.exp(self.log_std_max):.3g})"
            )
        if self.plan_mode not in PLAN_MODES:
            raise ValueError(f"plan_mode must be one of {PLAN_MODES}, got {self.plan_mode!r}")
        return self

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GaussianDynamicsConfig:
        from swaap.utils.cliargs import check_fields

        check_fields(cls, d, "Gaussian dynamics")
        return cls(**d).validate()


def gaussian_nll(x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """−log N(x; mean, diag exp(log_std)²) per row, summed over the last dim (..., )."""
    return (
        0.5 * ((x - mean) * torch.exp(-log_std)) ** 2 + log_std + 0.5 * math.log(2 * math.pi)
    ).sum(-1)


class GaussianTDMPC2Model(TDMPC2Model):
    """TD-MPC2 with P_ψ(·|z, a) = N(μ_ψ, diag σ_ψ²): the stochastic victim (see the module)."""

    def __init__(self, cfg: TDMPC2Config, gaussian: GaussianDynamicsConfig | None = None):
        super().__init__(cfg)
        self.gaussian = (gaussian or GaussianDynamicsConfig()).validate()
        g = self.gaussian
        L, A, M, T = cfg.latent_dim, cfg.action_dim, cfg.mlp_dim, cfg.task_dim
        self._dynamics_log_std = mlp(L + T + A, [M], L)
        self._dynamics_log_std.apply(weight_init)
        last = self._dynamics_log_std[-1]
        nn.init.zeros_(last.weight)
        # bias so that the squashed output is log(std_init): tanh(b) = 2 u - 1
        u = (math.log(g.std_init) - g.log_std_min) / (g.log_std_max - g.log_std_min)
        with torch.no_grad():
            last.bias.fill_(math.atanh(2 * u - 1))

    # ------------------------------------------------------------------ contract
    @property
    def spec(self) -> WorldModelSpec:
        cfg = self.cfg
        return WorldModelSpec(
            backbone=BACKBONE,
            obs_dim=cfg.obs_dim,
            action_dim=cfg.action_dim,
            latent=LatentSpace(cfg.latent_dim, cfg.simnorm_dim),
            discount=cfg.discount,
            multitask=cfg.multitask,
            stochastic=True,
        )

    def next_distribution(
        self, z: torch.Tensor, a: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(μ_ψ(z, a), σ_ψ(z, a)), each (..., L)."""
        mean, log_std = self.next_mean_log_std(z, a, task)
        return mean, log_std.exp()

    def next_mean_log_std(
        self, z: torch.Tensor, a: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(μ_ψ(z, a), log σ_ψ(z, a)) from one concatenated input."""
        x = torch.cat([self.with_task(z, task), a], dim=-1)
        return self._dynamics(x), self._log_std(x)

    def _log_std(self, x: torch.Tensor) -> torch.Tensor:
        g = self.gaussian
        raw = torch.tanh(self._dynamics_log_std(x))
        return g.log_std_min + 0.5 * (g.log_std_max - g.log_std_min) * (raw + 1)

    def log_prob(
        self,
        z: torch.Tensor,
        a: torch.Tensor,
        next_z: torch.Tensor,
        task: int | torch.Tensor | None = None,
    ) -> torch.Tensor:
        """log P_ψ(z' | z, a), summed over the latent dims, shape (...,)."""
        mean, log_std = self.next_mean_log_std(z, a, task)
        return -gaussian_nll(next_z, mean, log_std)

    def sample_next(
        self,
        z: torch.Tensor,
        a: torch.Tensor,
        task: int | torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """z' = μ + σ ε, ε ~ N(0, I) (reparameterised: gradients reach ψ through μ and σ)."""
        mean, log_std = self.next_mean_log_std(z, a, task)
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return mean + log_std.exp() * eps

    def dynamics_loss_and_next(
        self,
        z: torch.Tensor,
        a: torch.Tensor,
        next_z: torch.Tensor,
        task: int | torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(the NLL of z' per latent dim, averaged over the batch; μ_ψ(z, a))."""
        mean, log_std = self.next_mean_log_std(z, a, task)
        nll = gaussian_nll(next_z, mean, log_std) / mean.shape[-1]
        return nll.mean(), mean

    def dynamics_parameters(self) -> list[nn.Parameter]:
        """ψ: the mean head's and the log-std head's parameters."""
        return list(self._dynamics.parameters()) + list(self._dynamics_log_std.parameters())

    def linearized_dynamics(self, z: torch.Tensor, a: torch.Tensor):
        return None  # ψ has two heads: Stage 2 uses torch.func

    # ------------------------------------------------------------------ planning
    def imagine_next(
        self, z: torch.Tensor, a: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> torch.Tensor:
        if self.gaussian.plan_mode == "mean":
            return self.next(z, a, task)
        mean, log_std = self.next_mean_log_std(z, a, task)
        return mean + log_std.exp() * torch.randn_like(mean)

    def imagine_next_and_reward(
        self, z: torch.Tensor, a: torch.Tensor, task: int | torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self.with_task(z, task), a], dim=-1)
        mean = self._dynamics(x)
        if self.gaussian.plan_mode == "sample":
            mean = mean + self._log_std(x).exp() * torch.randn_like(mean)
        return mean, self._reward(x)


# ------------------------------------------------------------------------------ conversion
def from_deterministic(
    model: TDMPC2Model, gaussian: GaussianDynamicsConfig | None = None
) -> GaussianTDMPC2Model:
    """A stochastic victim whose mean head, encoder, reward, value and policy are ``model``'s
    (copied) and whose σ starts at ``std_init`` everywhere: P_ψ's mean is the deterministic
    P_ψ0."""
    if isinstance(model, GaussianTDMPC2Model):
        raise ValueError("the model is already a Gaussian-dynamics TD-MPC2 victim")
    if type(model) is not TDMPC2Model:
        raise ValueError(f"expected a deterministic TD-MPC2 model, got {type(model).__name__}")
    out = GaussianTDMPC2Model(model.cfg, gaussian).to(model.device)
    missing, unexpected = out.load_state_dict(model.state_dict(), strict=False)
    if unexpected or any(not k.startswith(LOG_STD_KEY) for k in missing):
        raise ValueError(f"state dicts do not match: missing {missing}, unexpected {unexpected}")
    for name in ("checkpoint_info", "_task_names"):
        if hasattr(model, name):
            setattr(out, name, getattr(model, name))
    return out.train(model.training)


# ------------------------------------------------------------------------------ checkpoints
def save_checkpoint(
    path: str | os.PathLike,
    model: GaussianTDMPC2Model,
    task: str | None,
    extra: dict[str, Any] | None = None,
):
    """Write ``model`` atomically in the ``swaap-tdmpc2-gaussian`` format."""
    from swaap.worldmodels.tdmpc2 import checkpoint as base

    extra = dict(extra or {})
    clash = sorted(set(extra) & {*base._RESERVED, "gaussian"})
    if clash:
        raise ValueError(f"extra uses reserved checkpoint keys {clash}")
    base._check_plain(extra, "extra")
    cfg = model.cfg
    payload: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "gaussian": dataclasses.asdict(model.gaussian),
        "task": task,
        "obs_dim": cfg.obs_dim,
        "action_dim": cfg.action_dim,
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        **extra,
    }
    if getattr(model, "task_names", None):
        payload["task_names"] = list(model.task_names)
    return atomic_torch_save(payload, path)


def _parse(obj: Any, task_names: list[str] | None):
    from swaap.worldmodels.tdmpc2 import FORMAT as BASE_FORMAT
    from swaap.worldmodels.tdmpc2 import checkpoint as base

    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise base.CheckpointError(f"not a {FORMAT} checkpoint")
    version = obj.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise base.CheckpointError(
            f"unsupported {FORMAT} format_version {version!r} (this code reads <= {FORMAT_VERSION})"
        )
    for key in ("gaussian", "model"):
        if not isinstance(obj.get(key), dict):
            raise base.CheckpointError(f"{FORMAT} checkpoint without a {key!r} dict")
    try:
        gcfg = GaussianDynamicsConfig.from_dict(obj["gaussian"])
    except (TypeError, ValueError) as e:
        raise base.CheckpointError(f"invalid Gaussian dynamics config in checkpoint: {e}") from e
    head = {k: v for k, v in obj["model"].items() if k.startswith(LOG_STD_KEY)}
    rest = {k: v for k, v in obj["model"].items() if not k.startswith(LOG_STD_KEY)}
    inner = {k: v for k, v in obj.items() if k != "gaussian"}
    inner.update(format=BASE_FORMAT, format_version=1, model=rest)
    cfg, sd, origin, info = base._parse(inner, task_names)
    info["extra_keys"] = [k for k in info.get("extra_keys", []) if k != "gaussian"]
    with torch.device("meta"):
        meta = GaussianTDMPC2Model(cfg, gcfg)
    want = {k: v for k, v in meta.state_dict().items() if k.startswith(LOG_STD_KEY)}
    if set(head) != set(want):
        raise base.CheckpointError(
            f"{FORMAT} checkpoint: log-std head keys {sorted(set(head) ^ set(want))[:4]} do not "
            "match the model's"
        )
    for k, v in head.items():
        if not isinstance(v, torch.Tensor) or tuple(v.shape) != tuple(want[k].shape):
            raise base.CheckpointError(
                f"{k}: shape {base._shape(v)} in the file, {tuple(want[k].shape)} expected"
            )
    sd.update(head)
    info["layout"] = "swaap-gaussian"
    info["format_version"] = version
    info["num_parameters"] = meta.num_parameters()
    return cfg, gcfg, sd, info


def inspect_checkpoint(path: str | os.PathLike, task_names: list[str] | None = None) -> dict:
    """:func:`swaap.worldmodels.tdmpc2.checkpoint.inspect_checkpoint`'s summary plus the
    Gaussian head's config."""
    from swaap.worldmodels.tdmpc2 import checkpoint as base

    cfg, gcfg, _, info = _parse(base._read_file(path), task_names)
    out = base._summary(path, cfg, info)
    out.update(backbone=BACKBONE, stochastic=True, gaussian=dataclasses.asdict(gcfg))
    return out


def load_checkpoint(
    path: str | os.PathLike,
    device: str | torch.device = "cpu",
    task_names: list[str] | None = None,
) -> tuple[GaussianTDMPC2Model, dict[str, Any]]:
    """(model in eval mode, :func:`inspect_checkpoint` summary)."""
    from swaap.worldmodels.tdmpc2 import checkpoint as base

    cfg, gcfg, sd, info = _parse(base._read_file(path), task_names)
    model = GaussianTDMPC2Model(cfg, gcfg)
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        raise base.CheckpointError(f"could not load the state dict: {e}") from e
    model = model.to(device).eval()
    summary = base._summary(path, cfg, info)
    summary.update(backbone=BACKBONE, stochastic=True, gaussian=dataclasses.asdict(gcfg))
    model.checkpoint_info = summary
    return model, summary


def _tiny(obs_dim: int, action_dim: int) -> GaussianTDMPC2Model:
    from swaap.worldmodels.tdmpc2.config import make_config

    return GaussianTDMPC2Model(make_config(obs_dim, action_dim, preset="tiny"))


def backbone():
    """The registry entry of the Gaussian-dynamics TD-MPC2 variant."""
    from swaap.worldmodels.registry import Backbone

    return Backbone(
        name=BACKBONE,
        formats=(FORMAT,),
        load=load_checkpoint,
        save=save_checkpoint,
        tiny=_tiny,
        inspect=inspect_checkpoint,
    )
