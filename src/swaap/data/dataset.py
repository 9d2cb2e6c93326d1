"""Transition datasets: raw and latent, saved with a sha256 manifest, loaded safely.

A :class:`TransitionDataset` holds N transitions of a victim in a real environment. Every field
is a tensor with a leading dim N:

==============  =========  ==============================================================
field           dtype      meaning
==============  =========  ==============================================================
obs             float32    raw observation s (N, O)
z               float32    latent z = enc(s) under the victim's encoder (N, L)
action          float32    action a in [-1, 1] (N, A)
reward          float32    reward r (N,)
next_obs        float32    raw next observation s' (N, O)
next_z          float32    latent next state z' = enc(s') — the target the victim fits (N, L)
done            bool       the episode ended after this transition (time limit or terminal)
terminal        bool       a true termination (never in DMControl)
episode         int64      episode id (consecutive transitions of one episode share it)
step            int64      step index t within the episode
poisoned        bool       next_z was changed by an attacker (the ground-truth mask)
input_poisoned  bool       z was changed (trajectory-consistent poisoning only)
==============  =========  ==============================================================

Poisoning happens in latent space (as in the paper): an attack edits ``next_z`` (and ``z`` for
the trajectory-consistent variant); raw observations are kept as recorded.

Files: ``NAME.pt`` (a dict of tensors, loaded with ``weights_only=True``) next to
``NAME.pt.json``, the manifest (sizes, dims, metadata and the file's sha256). Loading verifies
the hash and refuses a file that does not match.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from swaap.utils.io import atomic_torch_save, atomic_write_json, sha256_file

FORMAT = "swaap-transitions"
FORMAT_VERSION = 1
TENSOR_FIELDS = (
    "obs",
    "z",
    "action",
    "reward",
    "next_obs",
    "next_z",
    "done",
    "terminal",
    "episode",
    "step",
    "poisoned",
    "input_poisoned",
)
_FLOAT = ("obs", "z", "action", "reward", "next_obs", "next_z")
_BOOL = ("done", "terminal", "poisoned", "input_poisoned")
_LONG = ("episode", "step")


class DatasetError(ValueError):
    """A dataset file or its contents are unusable (missing, corrupt, inconsistent)."""


class ProvenanceWarning(UserWarning):
    """A dataset was collected by another checkpoint than the victim it is used with."""


def _canonical_task(task: str) -> str:
    from swaap.envs import parse_task_name

    try:
        return parse_task_name(task)
    except (TypeError, ValueError):
        return str(task)


def _is_sha256(value: Any) -> bool:
    return isinstance(value, str) and len(value) == 64 and set(value) <= set("0123456789abcdef")


def manifest_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".json")


@dataclass
class TransitionDataset:
    """N transitions (see the module docstring for the fields). ``meta`` is plain JSON data:
    task, how it was collected, the victim's checkpoint hash, seeds ..."""

    obs: torch.Tensor
    z: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    next_z: torch.Tensor
    done: torch.Tensor
    terminal: torch.Tensor
    episode: torch.Tensor
    step: torch.Tensor
    poisoned: torch.Tensor | None = None
    input_poisoned: torch.Tensor | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.obs.shape[0]
        if self.poisoned is None:
            self.poisoned = torch.zeros(n, dtype=torch.bool)
        if self.input_poisoned is None:
            self.input_poisoned = torch.zeros(n, dtype=torch.bool)

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def latent_dim(self) -> int:
        return int(self.z.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.action.shape[1])

    def tensors(self) -> dict[str, torch.Tensor]:
        return {name: getattr(self, name) for name in TENSOR_FIELDS}

    def validate(self, name: str = "dataset") -> TransitionDataset:
        """Raise :class:`DatasetError` on inconsistent shapes, wrong dtypes or NaN / inf."""
        n = len(self)
        if n == 0:
            raise DatasetError(f"{name} is empty")
        for f, t in self.tensors().items():
            if not isinstance(t, torch.Tensor):
                raise DatasetError(f"{name}.{f} is a {type(t).__name__}, expected a tensor")
            if t.shape[0] != n:
                raise DatasetError(f"{name}.{f} has {t.shape[0]} rows, expected {n}")
            want = torch.float32 if f in _FLOAT else torch.bool if f in _BOOL else torch.int64
            if t.dtype != want:
                raise DatasetError(f"{name}.{f} has dtype {t.dtype}, expected {want}")
            if f in _FLOAT and not bool(torch.isfinite(t).all()):
                bad = int((~torch.isfinite(t)).reshape(n, -1).any(1).sum())
                raise DatasetError(f"{name}.{f} has NaN or inf in {bad} of {n} transitions")
        for f, d in (("obs", 2), ("z", 2), ("action", 2), ("next_obs", 2), ("next_z", 2)):
            if getattr(self, f).dim() != d:
                raise DatasetError(
                    f"{name}.{f} must be 2-D (N, dim), got {tuple(getattr(self, f).shape)}"
                )
        if self.next_obs.shape != self.obs.shape or self.next_z.shape != self.z.shape:
            raise DatasetError(f"{name}: next_obs / next_z must have the shapes of obs / z")
        for f in ("reward", "done", "terminal", "episode", "step", "poisoned", "input_poisoned"):
            if getattr(self, f).dim() != 1:
                raise DatasetError(f"{name}.{f} must be 1-D (N,)")
        return self

    def check_model(self, model, name: str = "dataset") -> None:
        """Raise :class:`DatasetError` unless the dims fit ``model`` (obs, latent, action)."""
        spec = model.spec
        for what, have, want in (
            ("obs_dim", self.obs_dim, spec.obs_dim),
            ("latent_dim", self.latent_dim, spec.latent_dim),
            ("action_dim", self.action_dim, spec.action_dim),
        ):
            if have != want:
                raise DatasetError(
                    f"{name} has {what}={have} but the model expects {what}={want}: the data "
                    "was collected for another task or model"
                )

    def check_provenance(
        self, task: str | None, victim_sha256: str | None, name: str = "dataset"
    ) -> None:
        """Check what the manifest says about where the data came from against the victim it is
        used with. Data recorded in another task than ``task`` (the victim's) is refused with a
        :class:`DatasetError`: equal dims do not make walker-walk data walker-run data. Data
        collected by another checkpoint than ``victim_sha256`` only warns
        (:class:`ProvenanceWarning`): its latents z, z' come from that checkpoint's encoder, which
        is right for a checkpoint sharing it (a fine-tuned or re-saved copy of the victim) and
        wrong otherwise. Unknown values (old manifests, checkpoints without a task) are not
        checked."""
        have_task = self.meta.get("task")
        if task and have_task and _canonical_task(have_task) != _canonical_task(task):
            raise DatasetError(
                f"{name} was recorded in task {have_task!r}, but the victim is for task "
                f"{_canonical_task(task)!r}: equal dims do not make it that task's data; collect "
                f"data in {_canonical_task(task)!r} (swaap collect --victim ...) or check the "
                "checkpoint's task"
            )
        have = self.meta.get("victim")
        if (
            victim_sha256
            and _is_sha256(have)
            and _is_sha256(victim_sha256)
            and have != victim_sha256
        ):
            by = f" ({self.meta['victim_name']})" if self.meta.get("victim_name") else ""
            warnings.warn(
                f"{name} was collected by another checkpoint (sha256 {have[:12]}…{by}) than this "
                f"victim (sha256 {victim_sha256[:12]}…): its latents come from that checkpoint's "
                "encoder, which is right if the two share it (e.g. a fine-tuned copy) and wrong "
                "otherwise (then collect the data with this victim)",
                ProvenanceWarning,
                stacklevel=2,
            )

    def subset(self, index: torch.Tensor | np.ndarray | slice) -> TransitionDataset:
        if isinstance(index, np.ndarray):
            index = torch.as_tensor(index)
        return dataclasses.replace(
            self, **{f: t[index] for f, t in self.tensors().items()}, meta=dict(self.meta)
        )

    def clone(self) -> TransitionDataset:
        return dataclasses.replace(
            self,
            **{f: t.clone() for f, t in self.tensors().items()},
            meta=json.loads(json.dumps(self.meta)),
        )

    def to(self, device: str | torch.device) -> TransitionDataset:
        return dataclasses.replace(
            self, **{f: t.to(device) for f, t in self.tensors().items()}, meta=dict(self.meta)
        )

    def successor_index(self) -> torch.Tensor:
        """For each transition t, the index of transition t+1 of the same episode (the tuple
        whose input is s_{t+1}), or -1 where there is none (episode end or not in the data)."""
        n = len(self)
        key = self.episode * (int(self.step.max()) + 2) + self.step  # unique per (episode, t)
        order = torch.argsort(key, stable=True)
        sorted_key = key[order]
        pos = torch.searchsorted(sorted_key, key + 1).clamp(max=n - 1)
        found = (sorted_key[pos] == key + 1) & ~self.done
        return torch.where(found, order[pos], torch.full_like(pos, -1))

    def summary(self) -> dict[str, Any]:
        return {
            "transitions": len(self),
            "episodes": int(torch.unique(self.episode).numel()),
            "obs_dim": self.obs_dim,
            "latent_dim": self.latent_dim,
            "action_dim": self.action_dim,
            "poisoned": int(self.poisoned.sum()),
            "input_poisoned": int(self.input_poisoned.sum()),
            "mean_reward": float(self.reward.mean()),
        }

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write ``path`` (tensors) and ``path.json`` (manifest with the sha256), atomically.
        An existing file is refused unless ``overwrite``."""
        self.validate()
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        payload = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            **{f: t.detach().cpu().contiguous() for f, t in self.tensors().items()},
        }
        atomic_torch_save(payload, path)
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "file": path.name,
            "sha256": sha256_file(path),
            **self.summary(),
            "meta": self.meta,
        }
        atomic_write_json(manifest, manifest_path(path))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, verify: bool = True) -> TransitionDataset:
        """Load a dataset written by :meth:`save`; its sha256 must match the manifest."""
        path = Path(path)
        if not path.exists():
            raise DatasetError(f"dataset not found: {path}")
        mpath = manifest_path(path)
        if not mpath.exists():
            raise DatasetError(
                f"{path} has no manifest {mpath.name}: a dataset must carry its sha256 manifest"
            )
        try:
            manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"manifest {mpath} is not valid JSON: {e}") from e
        if verify:
            digest = sha256_file(path)
            if digest != manifest.get("sha256"):
                raise DatasetError(
                    f"{path} has sha256 {digest}, but its manifest says {manifest.get('sha256')}; "
                    "the file is corrupt or was replaced — refusing to load it"
                )
        try:
            payload = torch.load(path, weights_only=True, map_location="cpu")
        except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
            raise DatasetError(f"{path} could not be loaded safely: {e}") from e
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            raise DatasetError(f"{path} is not a swaap transition dataset")
        missing = [f for f in TENSOR_FIELDS if f not in payload]
        if missing:
            raise DatasetError(f"{path} lacks fields {missing}")
        data = cls(**{f: payload[f] for f in TENSOR_FIELDS}, meta=manifest.get("meta", {}))
        return data.validate(str(path))

    def export_d4rl(self, path: str | os.PathLike) -> Path:
        """Write a D4RL-style ``.npz`` (observations, actions, rewards, next_observations,
        terminals, timeouts) plus the latents (latents, next_latents) and the poison mask."""
        arrays = {
            "observations": self.obs.numpy(),
            "actions": self.action.numpy(),
            "rewards": self.reward.numpy(),
            "next_observations": self.next_obs.numpy(),
            "terminals": self.terminal.numpy(),
            "timeouts": (self.done & ~self.terminal).numpy(),
            "latents": self.z.numpy(),
            "next_latents": self.next_z.numpy(),
            "episode_ids": self.episode.numpy(),
            "steps": self.step.numpy(),
            "poisoned": self.poisoned.numpy(),
        }
        path = Path(path)
        if path.suffix != ".npz":
            raise ValueError(f"export_d4rl writes .npz files, got {path}")
        from swaap.utils.io import _atomic_write

        _atomic_write(path, lambda f: np.savez(f, **arrays))
        return path


def concat(datasets: list[TransitionDataset], renumber_episodes: bool = True) -> TransitionDataset:
    """Concatenate datasets (episode ids renumbered so they stay distinct)."""
    if not datasets:
        raise DatasetError("nothing to concatenate")
    parts: dict[str, list[torch.Tensor]] = {f: [] for f in TENSOR_FIELDS}
    offset = 0
    for d in datasets:
        for f, t in d.tensors().items():
            if f == "episode" and renumber_episodes:
                t = t - t.min() + offset if len(d) else t
            parts[f].append(t)
        if len(d) and renumber_episodes:
            offset = int(parts["episode"][-1].max()) + 1
    return TransitionDataset(
        **{f: torch.cat(v) for f, v in parts.items()}, meta=dict(datasets[0].meta)
    )


def poison_budget(poison_ratio: float, n: int) -> int:
    """floor(r_p * |D|): the most next-state targets an attacker may change."""
    check_poison_ratio(poison_ratio)
    return int(math.floor(poison_ratio * n + 1e-9))


def check_poison_ratio(poison_ratio: float) -> None:
    if not (isinstance(poison_ratio, int | float) and 0 < poison_ratio <= 1):
        raise ValueError(f"poison_ratio (r_p) must be in (0, 1], got {poison_ratio!r}")
