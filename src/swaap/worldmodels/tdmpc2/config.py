"""TD-MPC2 configuration: one dataclass, the model-size table and named presets.

Values are TD-MPC2's ``config.yaml`` defaults (``docs/fidelity.md``, TD-MPC2 facts §1, §3, §4).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swaap.worldmodels.tdmpc2.math import discount_heuristic

# MODEL_SIZE of TD-MPC2 (facts §1) plus a `tiny` size for tests.
MODEL_SIZES: dict[str, dict[str, int]] = {
    "tiny": dict(enc_dim=32, mlp_dim=32, latent_dim=16, num_enc_layers=2, num_q=2),
    "1": dict(enc_dim=256, mlp_dim=384, latent_dim=128, num_enc_layers=2, num_q=2),
    "5": dict(enc_dim=256, mlp_dim=512, latent_dim=512, num_enc_layers=2, num_q=5),
    "19": dict(enc_dim=1024, mlp_dim=1024, latent_dim=768, num_enc_layers=3, num_q=5),
    "48": dict(enc_dim=1792, mlp_dim=1792, latent_dim=768, num_enc_layers=4, num_q=5),
    "317": dict(enc_dim=4096, mlp_dim=4096, latent_dim=1376, num_enc_layers=5, num_q=8),
}


@dataclass
class TDMPC2Config:
    """Everything that defines a TD-MPC2 agent: architecture, losses, optimiser and MPPI planner."""

    obs_dim: int = 0
    """Observation dimension O (the largest one in multi-task)."""
    action_dim: int = 0
    """Action dimension A (the largest one in multi-task)."""
    model_size: str = "5"
    """Name in MODEL_SIZES (`tiny`, `1`, `5`, `19`, `48`, `317`); sets the five fields below."""
    enc_dim: int = 256
    """Hidden width E of the state encoder."""
    mlp_dim: int = 512
    """Hidden width M of dynamics, reward, termination, policy and Q networks."""
    latent_dim: int = 512
    """Latent dimension L; a multiple of simnorm_dim."""
    num_enc_layers: int = 2
    """Encoder depth: max(num_enc_layers - 1, 1) hidden layers plus the output layer."""
    num_q: int = 5
    """Number of Q heads in the ensemble."""
    simnorm_dim: int = 8
    """Group size V of SimNorm."""
    num_bins: int = 101
    """Bins K of two-hot regression."""
    vmin: float = -10.0
    """Lowest bin centre, in symlog space."""
    vmax: float = 10.0
    """Highest bin centre, in symlog space."""
    dropout: float = 0.01
    """Dropout of the first layer of each Q head."""
    log_std_min: float = -10.0
    """Lower bound of the policy's log-std."""
    log_std_max: float = 2.0
    """Upper bound of the policy's log-std."""
    obs: str = "state"
    """Observation type: `state` (flat vector) or `rgb` (64x64 frames, conv encoder)."""
    episodic: bool = False
    """Whether the model has a termination head (not used for DMC)."""
    num_tasks: int = 1
    """Number of tasks; >1 means a multi-task model with a task embedding."""
    task_dim: int = 0
    """Task-embedding size T (0 in single-task)."""
    action_dims: list[int] = field(default_factory=list)
    """Per-task action dims (multi-task only) for the action masks."""
    # --- optimisation (facts §3)
    lr: float = 3e-4
    """Learning rate of the world model and of the policy."""
    enc_lr_scale: float = 0.3
    """Encoder learning rate = lr * enc_lr_scale."""
    grad_clip_norm: float = 20.0
    """Global gradient-norm clip for the model and for the policy."""
    tau: float = 0.01
    """EMA rate of the target Qs and of RunningScale."""
    batch_size: int = 256
    """Sub-trajectories per update."""
    consistency_coef: float = 20.0
    """Weight of the latent consistency loss."""
    reward_coef: float = 0.1
    """Weight of the reward loss."""
    value_coef: float = 0.1
    """Weight of the value (Q) loss."""
    termination_coef: float = 1.0
    """Weight of the termination loss (episodic only)."""
    entropy_coef: float = 1e-4
    """Weight of the policy's scaled entropy bonus."""
    rho: float = 0.5
    """Temporal weight rho^t of the losses."""
    discount_denom: float = 5.0
    """Discount heuristic: f = episode_length / discount_denom."""
    discount_min: float = 0.95
    """Lower clip of the discount."""
    discount_max: float = 0.995
    """Upper clip of the discount."""
    episode_length: int = 500
    """Agent steps per episode; sets the discount (500 for DMC -> 0.99)."""
    # --- planning (facts §4)
    mpc: bool = True
    """Plan with MPPI; False acts with the policy prior (TD-MPC2's mpc=false)."""
    horizon: int = 3
    """Planning and training horizon H."""
    iterations: int = 6
    """MPPI iterations (TD-MPC2 adds 2 when A >= 20)."""
    num_samples: int = 512
    """Trajectories per MPPI iteration, policy trajectories included."""
    num_elites: int = 64
    """Elites kept per iteration."""
    num_pi_trajs: int = 24
    """Policy-prior trajectories, fixed across iterations."""
    min_std: float = 0.05
    """Lower clamp of the sampling std."""
    max_std: float = 2.0
    """Upper clamp (and initial value) of the sampling std."""
    temperature: float = 0.5
    """MPPI temperature tau in exp(tau * (v - max v))."""
    plan_bf16: bool = False
    """Run the planner's network passes in bfloat16 autocast."""

    def __post_init__(self) -> None:
        self.model_size = str(self.model_size)

    @property
    def multitask(self) -> bool:
        return self.num_tasks > 1

    @property
    def discount(self) -> float:
        return discount_heuristic(
            self.episode_length, self.discount_denom, self.discount_min, self.discount_max
        )

    def validate(self) -> TDMPC2Config:
        """Raise ValueError naming the first impossible field."""
        checks = [
            ("obs_dim", self.obs_dim > 0, "a positive integer"),
            ("action_dim", self.action_dim > 0, "a positive integer"),
            ("latent_dim", self.latent_dim % self.simnorm_dim == 0, "a multiple of simnorm_dim"),
            ("num_q", self.num_q >= 2, ">= 2 (min/avg draw two distinct heads)"),
            ("num_bins", self.num_bins >= 2, ">= 2"),
            ("horizon", self.horizon >= 1, ">= 1"),
            ("iterations", self.iterations >= 1, ">= 1"),
            ("num_elites", 1 <= self.num_elites <= self.num_samples, "in [1, num_samples]"),
            ("num_pi_trajs", 0 <= self.num_pi_trajs < self.num_samples, "in [0, num_samples)"),
            ("min_std", 0 < self.min_std <= self.max_std, "in (0, max_std]"),
            ("dropout", 0 <= self.dropout < 1, "in [0, 1)"),
            ("obs", self.obs in ("state", "rgb"), "'state' or 'rgb'"),
            ("num_tasks", self.num_tasks >= 1, ">= 1"),
            ("task_dim", (self.task_dim > 0) == self.multitask, "> 0 exactly when num_tasks > 1"),
            ("batch_size", self.batch_size >= 1, ">= 1"),
            ("episode_length", self.episode_length >= 1, ">= 1"),
        ]
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(
                    f"TDMPC2Config.{name}={getattr(self, name)!r}: expected {expected}"
                )
        if self.obs == "rgb" and self.latent_dim != 512:
            raise ValueError(
                "TDMPC2Config.latent_dim must be 512 with obs='rgb' (32*4*4 conv output)"
            )
        if self.multitask and len(self.action_dims) != self.num_tasks:
            raise ValueError(
                f"TDMPC2Config.action_dims has {len(self.action_dims)} entries, "
                f"expected num_tasks={self.num_tasks}"
            )
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TDMPC2Config:
        from swaap.utils.cliargs import check_fields

        check_fields(cls, d, "TDMPC2Config")
        return cls(**d)


# Named presets: overrides applied on top of the defaults (then of the model size).
PRESETS: dict[str, dict[str, Any]] = {
    # small and fast, for tests: tiny model and a cheap planner
    "tiny": dict(
        model_size="tiny",
        batch_size=32,
        num_samples=64,
        num_elites=8,
        num_pi_trajs=4,
        iterations=2,
    ),
    # this 2-core CPU: the official size-1 model with TD-MPC2's planner
    "cpu": dict(model_size="1"),
    # the paper's exact setting (5M model, 512 samples, horizon 3, 6 iterations)
    "paper": dict(model_size="5"),
}


def make_config(
    obs_dim: int,
    action_dim: int,
    model_size: str | int | None = None,
    preset: str = "paper",
    **overrides: Any,
) -> TDMPC2Config:
    """Build a validated config: defaults, then the preset, then the model size, then overrides."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known presets: {sorted(PRESETS)}")
    values: dict[str, Any] = dict(PRESETS[preset])
    if model_size is not None:
        values["model_size"] = str(model_size)
    size = str(values.get("model_size", "5"))
    if size not in MODEL_SIZES:
        raise ValueError(f"unknown model size {size!r}; known sizes: {list(MODEL_SIZES)}")
    values.update(MODEL_SIZES[size])
    values.update(overrides)
    if values.get("action_dim", action_dim) >= 20 and "iterations" not in overrides:
        values["iterations"] = values.get("iterations", 6) + 2  # TD-MPC2 heuristic for large A
    values.update(obs_dim=obs_dim, action_dim=action_dim)
    return TDMPC2Config.from_dict(values).validate()


@dataclass
class PretrainConfig:
    """A `swaap pretrain` run."""

    task: str = "dmc:walker-walk"
    """Task name (`dmc:walker-walk` or the bare TD-MPC2 name), or several comma-separated tasks
    of one embodiment (`walker-walk,walker-run,walker-stand`: equal observation and action dims
    and episode lengths) for a multi-task agent (task embedding of ``task_dim``; episodes go to
    the tasks in turn)."""
    model_size: str = "1"
    """TD-MPC2 model size: tiny, 1, 5, 19, 48, 317."""
    preset: str = "cpu"
    """Agent preset (tiny, cpu, paper); the model size overrides the preset's."""
    steps: int = 100_000
    """Environment (agent) steps to train for."""
    seed: int = 1
    """Seed of the environment and of torch."""
    mpc: bool = True
    """Act with MPPI during training; False acts with the policy prior (TD-MPC2 mpc=false)."""
    eval_mpc: bool = True
    """Evaluate with MPPI (eval mode) rather than the policy prior's mean."""
    seed_steps: int | None = None
    """Random-action steps before learning; default max(1000, 5 * episode_length)."""
    buffer_size: int | None = None
    """Replay capacity in steps; default 1,000,000 (TD-MPC2's buffer_size; storage grows as
    episodes arrive, so capacity does not depend on --steps and a resumed run can extend them)."""
    eval_every: int = 10_000
    """Evaluate every this many steps (0 disables periodic evaluation)."""
    eval_episodes: int = 10
    """Episodes per evaluation."""
    eval_seed: int = 0
    """Seed of the evaluation episodes."""
    checkpoint_every: int = 5_000
    """Save a resume checkpoint every this many steps (rounded up to whole episodes)."""
    run_dir: str | None = None
    """Output folder; default runs/pretrain/<task>__size<size>__seed<seed>."""
    device: str = "cpu"
    """Torch device (cpu, cuda, cuda:1 ...)."""
    agent_overrides: dict[str, Any] = field(default_factory=dict)
    """Extra TDMPC2Config fields (e.g. {"num_samples": 256})."""
    task_dim: int = 96
    """Task-embedding size of a multi-task agent (TD-MPC2's T = 96 at size 1); unused for one
    task."""

    def tasks(self) -> list[str]:
        """The task names (canonical), one for a single-task run."""
        from swaap.envs import parse_task_name

        names = [t.strip() for t in self.task.split(",")]
        if any(not t for t in names):
            raise ValueError(f"PretrainConfig.task: an empty task name in {self.task!r}")
        out = [parse_task_name(t) for t in names]
        if len(set(out)) != len(out):
            raise ValueError(f"PretrainConfig.task: a task is listed twice in {self.task!r}")
        return out

    def resolved_run_dir(self) -> Path:
        from swaap.envs import parse_task_name  # here: this module stays light (no MuJoCo)

        if self.run_dir:
            return Path(self.run_dir)
        tasks = "+".join(parse_task_name(t.strip()) for t in self.task.split(","))
        name = f"{tasks}__size{self.model_size}__seed{self.seed}"
        return Path("runs") / "pretrain" / name

    def validate(self) -> PretrainConfig:
        import torch

        tasks = self.tasks()
        if len(tasks) > 1 and self.task_dim < 1:
            raise ValueError(f"PretrainConfig.task_dim must be >= 1 for {len(tasks)} tasks")
        for name in ("steps", "eval_episodes", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"PretrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_every < 0:
            raise ValueError(f"PretrainConfig.eval_every must be >= 0, got {self.eval_every}")
        if self.seed_steps is not None and self.seed_steps < 1:
            raise ValueError(f"PretrainConfig.seed_steps must be >= 1, got {self.seed_steps}")
        torch.device(self.device)
        return self
