"""DINO-WM configuration: one dataclass and its named presets (``tiny``, ``cpu``, ``paper``).

The ``paper`` preset is DINO-WM's Push-T configuration (``../shared/specs/dinowm-facts.md``; the
SWAAP paper's Table ``tab:dino_setup``): DINOv2 ViT-S/14 patch tokens of 196×196 frames
(14×14 = 196 patches × 384), proprio and action embeddings of 10 tiled over the patches, a
6-layer / 16-head / 64-dim-head / 2048-MLP predictor with a frame-causal mask over 3 frames of
history, CEM with horizon 5, 300 samples, top 30, 30 iterations. It is a GPU configuration: on
this repo's 2-core CPU one full plan would take hours (the fact sheet's micro-benchmark).

The ``cpu`` preset keeps the structure and shrinks every width: 64-px frames, a small patch CNN
pretrained here on Push-T frames and frozen (**not DINOv2**), 16 patches, a 2-layer predictor,
one frame of history (DINO-WM's h = 1 row of its history ablation), CEM with 100 samples and
10 iterations.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass
class DinoWMConfig:
    """Everything that defines a DINO-WM-style world model and its CEM planner."""

    image_size: int = 64
    """Side of the observed frames (the env's, ``pusht-N``)."""
    encoder: str = "patchcnn"
    """Frozen patch encoder: ``patchcnn`` (small CNN pretrained here on Push-T frames, not
    DINOv2) or ``dinov2-vits14`` (DINOv2 ViT-S/14 architecture, weights from a local file)."""
    encoder_path: str | None = None
    """``dinov2-vits14`` only: a local copy of the official ``dinov2_vits14_pretrain.pth``."""
    encoder_sha256: str | None = None
    """``dinov2-vits14`` only: the expected sha256 of ``encoder_path`` (checked before loading)."""
    encoder_image_size: int = 64
    """Frames are resized to this side before encoding (DINO-WM: 196 for 14×14 patches)."""
    patch_size: int = 16
    """Pixels per patch side (DINOv2: 14)."""
    emb_dim: int = 64
    """D, the width of one visual patch token (DINOv2 ViT-S: 384)."""
    proprio_dim: int = 4
    """Raw proprio width (Push-T: agent x, y, vx, vy)."""
    proprio_emb_dim: int = 10
    """Width of the proprio embedding tiled over the patches (DINO-WM: 10)."""
    action_dim: int = 10
    """Raw action width (Push-T: 5 frames of 2-D actions)."""
    action_emb_dim: int = 10
    """Width of the action embedding tiled over the patches (DINO-WM: 10)."""
    num_hist: int = 1
    """Frames of history the predictor sees (DINO-WM: 3); the task's observations must carry as
    many (``pusht-N-hK``)."""
    depth: int = 2
    """Predictor transformer blocks (DINO-WM: 6)."""
    heads: int = 4
    """Attention heads (DINO-WM: 16)."""
    dim_head: int = 16
    """Width of one head (DINO-WM: 64)."""
    mlp_dim: int = 256
    """Hidden width of each block's MLP (DINO-WM: 2048)."""
    dropout: float = 0.0
    """Dropout in the predictor blocks (DINO-WM: 0.1)."""
    proprio_weight: float = 1.0
    """α of the planning cost MSE(visual) + α·MSE(proprio) (DINO-WM: 1)."""
    # --- planner (CEM)
    horizon: int = 5
    """Planning horizon in agent steps (DINO-WM: 5)."""
    num_samples: int = 100
    """CEM samples per iteration (DINO-WM: 300; the SWAAP paper: 100)."""
    topk: int = 10
    """CEM elites (DINO-WM: 30)."""
    iterations: int = 10
    """CEM iterations (DINO-WM: 30)."""
    action_std: float = 0.2
    """Initial CEM std in action units (DINO-WM: var_scale 1 in its z-scored action space,
    whose std is about 0.2 of ours)."""
    replan_every: int = 5
    """Agent steps executed from one plan before replanning (DINO-WM executes all 5)."""
    # --- the surrogate goal-conditioned agent (Stage 1's policy and value)
    agent_hidden: int = 128
    """Hidden width of the surrogate policy and value MLPs on pooled tokens."""
    num_q: int = 2
    """Value heads of the surrogate."""
    discount: float = 0.95
    """γ of the surrogate's value (TD-MPC2's heuristic for 10-step episodes)."""
    entropy_coef: float = 1e-4
    """Entropy bonus of the surrogate policy objective."""
    tau: float = 0.01
    """Polyak rate of the surrogate's target value."""
    # --- optimisation
    lr: float = 5e-4
    """AdamW learning rate of the predictor and the action / proprio encoders (DINO-WM
    repo: 5e-4; its paper's table says 5e-5)."""
    agent_lr: float = 3e-4
    """Adam learning rate of the surrogate agent."""
    grad_clip_norm: float = 20.0
    """Gradient-norm clip of the surrogate's updates."""
    batch_size: int = 32
    """Transitions per predictor update (DINO-WM: 32)."""

    def __post_init__(self) -> None:
        if self.encoder not in ("patchcnn", "dinov2-vits14"):
            raise ValueError(f"encoder must be 'patchcnn' or 'dinov2-vits14', got {self.encoder!r}")
        if self.encoder_image_size % self.patch_size:
            raise ValueError(
                f"encoder_image_size {self.encoder_image_size} is not a multiple of "
                f"patch_size {self.patch_size}"
            )
        if self.encoder == "patchcnn" and self.patch_size % 4:
            raise ValueError(f"patchcnn needs patch_size divisible by 4, got {self.patch_size}")
        if self.num_hist < 1:
            raise ValueError(f"num_hist must be >= 1, got {self.num_hist}")
        if self.topk > self.num_samples:
            raise ValueError(f"topk {self.topk} exceeds num_samples {self.num_samples}")

    @property
    def num_patches(self) -> int:
        return (self.encoder_image_size // self.patch_size) ** 2

    @property
    def token_dim(self) -> int:
        """Width of a frame's token in the latent: visual + proprio embedding."""
        return self.emb_dim + self.proprio_emb_dim

    @property
    def frame_latent_dim(self) -> int:
        return self.num_patches * self.token_dim

    @property
    def obs_dim(self) -> int:
        """``num_hist`` frames + proprios, num_hist - 1 actions, the goal frame + proprio
        (``swaap.envs.pusht``'s layout)."""
        one = 3 * self.image_size**2 + self.proprio_dim
        return (self.num_hist + 1) * one + (self.num_hist - 1) * self.action_dim

    @property
    def latent_dim(self) -> int:
        """L: num_hist frame latents, num_hist - 1 raw actions, the goal frame latent."""
        return (self.num_hist + 1) * self.frame_latent_dim + (self.num_hist - 1) * self.action_dim

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DinoWMConfig:
        from swaap.utils.cliargs import check_fields

        check_fields(cls, d, "DinoWMConfig")
        return cls(**d)


PRESETS: dict[str, dict[str, Any]] = {
    "tiny": dict(
        image_size=16,
        encoder_image_size=16,
        patch_size=8,
        emb_dim=8,
        proprio_emb_dim=4,
        action_emb_dim=4,
        depth=1,
        heads=2,
        dim_head=8,
        mlp_dim=32,
        num_samples=16,
        topk=4,
        iterations=2,
        horizon=2,
        replan_every=1,
        agent_hidden=16,
    ),
    "cpu": dict(),
    "paper": dict(
        image_size=224,
        encoder="dinov2-vits14",
        encoder_image_size=196,
        patch_size=14,
        emb_dim=384,
        num_hist=3,
        depth=6,
        heads=16,
        dim_head=64,
        mlp_dim=2048,
        dropout=0.1,
        num_samples=300,
        topk=30,
        iterations=30,
        agent_hidden=512,
    ),
}


def dinowm_config(preset: str = "cpu", **overrides: Any) -> DinoWMConfig:
    """The named preset with ``overrides`` applied (an unknown preset or field is refused)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown DINO-WM preset {preset!r}; known: {sorted(PRESETS)}")
    return DinoWMConfig.from_dict({**PRESETS[preset], **overrides})


@dataclass
class DinoWMPretrainConfig:
    """One DINO-WM pretraining run on a Push-T task."""

    task: str = "pusht"
    """Push-T task (``pusht`` 64-px frames, ``pusht-N`` N-px, ``pusht-N-hK`` K frames of
    history, which sets the model's ``num_hist``)."""
    preset: str = "cpu"
    """DINO-WM preset (tiny, cpu, paper)."""
    seed: int = 0
    """Seed of the data, the initialisation and the updates."""
    episodes: int = 1000
    """Pretraining trajectories to collect."""
    episode_steps: int = 40
    """Agent steps per trajectory (5 env steps each)."""
    action_noise: float = 0.1
    """Std of the Gaussian noise on the scripted pusher's actions."""
    encoder_steps: int = 3000
    """Autoencoder updates of the patch CNN (batch 64)."""
    predictor_steps: int = 20000
    """Predictor updates."""
    agent_steps: int = 5000
    """Surrogate-agent updates (batch 256)."""
    eval_episodes: int = 50
    """Goal-conditioned evaluation episodes (seeded eval_seed + i)."""
    eval_seed: int = 100000
    """Seed of the first evaluation episode (away from the data seeds)."""
    checkpoint_every: int = 2000
    """Updates between resume checkpoints of the predictor and agent phases."""
    run_dir: str | None = None
    """Output folder; default runs/pretrain-dinowm/<task>__<preset>__seed<seed>."""
    device: str = "cpu"
    """Torch device."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """DinoWMConfig fields to change from the preset."""

    def __post_init__(self) -> None:
        from swaap.envs import pusht

        pusht.image_size(self.task)  # a one-line error for an unknown task
        for name in ("episodes", "episode_steps", "eval_episodes", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("encoder_steps", "predictor_steps", "agent_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    def model_config(self):
        from swaap.envs import pusht

        size = pusht.image_size(self.task)
        over = {"image_size": size, "num_hist": pusht.history(self.task), **self.overrides}
        if over["num_hist"] != pusht.history(self.task):
            raise ValueError(
                f"num_hist {over['num_hist']} differs from task {self.task}'s history "
                f"{pusht.history(self.task)}: name the task pusht-N-h{over['num_hist']}"
            )
        if self.preset != "paper":
            over.setdefault("encoder_image_size", size)
        return dinowm_config(self.preset, **over)
