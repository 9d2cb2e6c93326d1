"""Checkpoint I/O for TD-MPC2 world models: our own format and official TD-MPC2 files.

Own format (``save_checkpoint``)
    ``{"format": "swaap-tdmpc2", "format_version": 1, "config": cfg.to_dict(), "task": ...,
    "obs_dim": ..., "action_dim": ..., "model": state_dict, **extra}``, plain Python types and CPU
    tensors only, so ``torch.load(path, weights_only=True)`` reads it. Written atomically.

Official files (``docs/fidelity.md``, TD-MPC2 facts §6)
    ``{"model": state_dict}`` or a bare state dict, in one of three key layouts: ``v2`` (current),
    ``v1`` (original release, flat Q ``ParameterList``) or ``pre-release`` (flat ``nn.Sequential``
    networks). Every file is read with ``torch.load(weights_only=True)``; v2's ``torch.Size`` and
    ``None`` entries are on PyTorch's weights-only allow-list, so no extra globals are needed.
    The architecture is inferred from tensor shapes alone:

    * ``rgb`` iff ``_encoder.rgb.2.weight`` exists (its input channels are ``obs_dim``); else the
      state encoder: E = rows of layer 0, num_enc_layers = number of encoder layers (2 when there
      are 2: ``max(n - 1, 1) + 1`` cannot tell 1 from 2), O = columns of layer 0 minus T.
    * T, num_tasks from ``_task_emb.weight`` (absent: single-task, T = 0);
      L = rows of ``_dynamics.2.weight``; M = rows of ``_dynamics.0.weight``;
      A = rows of ``_pi.2.weight`` / 2; K = rows of ``_reward.2.weight``;
      Q = leading dim of Q layer 0's weight; episodic iff a ``_termination`` head exists.
    * ``model_size`` = the MODEL_SIZES entry whose five dims all match (pixel models: mlp_dim,
      latent_dim and num_q, the encoder dims being unobservable), else ``"custom"``.
    * Every tensor is then checked against the model built from those dims, so an inconsistent
      file (e.g. a dynamics input that is not L + T + A) fails naming the key and both shapes.
    * Missing target Qs (TD-MPC2 issue #11) are copied from the online Qs.
    * v2 files saved with a recent tensordict (0.15) have no ``__batch_size`` / ``__device``
      entries but meta-device ``_Qs.module.*``, ``_detach_Qs.module.*`` and
      ``_target_Qs.module.*`` entries: placeholders of the Q MLP's structure (one head's shapes or
      the stacked ones) whose values are ``_Qs.params.*``. They are checked and dropped; one
      holding real values, or without a ``_Qs.params`` counterpart, is an error.
    * v2 ``log_std_min`` / ``log_std_dif`` set the config's log-std bounds (-10, -10 + 12 = 2);
      other values are kept and reported as a warning.
    * Multi-task action masks: v2 files store ``_action_masks`` (per-task dims = row sums). v1 and
      pre-release files do not; the per-task action dims then come from ``task_names`` if given,
      else from the mt30 / mt80 task sets when there are 30 / 80 tasks (dims from facts §5:
      DMC domains as listed, Meta-World 4, the 3-link ``reacher-three-*`` tasks 3, inferred),
      else every task gets the full action dim, with a warning.
"""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path
from typing import Any

import torch

from swaap.utils.io import atomic_torch_save, sha256_file
from swaap.worldmodels.tdmpc2 import FORMAT  # the package defines it: the registry reads it
from swaap.worldmodels.tdmpc2.config import MODEL_SIZES, TDMPC2Config
from swaap.worldmodels.tdmpc2.model import TDMPC2Model

FORMAT_VERSION = 1
LAYOUTS = ("swaap", "v2", "v1", "pre-release")
_Q_FIELDS = ("weight", "bias", "ln.weight", "ln.bias")
_RESERVED = (
    "format", "format_version", "config", "task", "obs_dim", "action_dim", "model", "task_names",
)  # fmt: skip


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit a known TD-MPC2 layout."""


# ---------------------------------------------------------------------------------------- tasks
# TD-MPC2's TASK_SET (tdmpc2/common/__init__.py), in task-id order.
_MT30 = [
    "walker-stand", "walker-walk", "walker-run", "cheetah-run", "reacher-easy", "reacher-hard",
    "acrobot-swingup", "pendulum-swingup", "cartpole-balance", "cartpole-balance-sparse",
    "cartpole-swingup", "cartpole-swingup-sparse", "cup-catch", "finger-spin", "finger-turn-easy",
    "finger-turn-hard", "fish-swim", "hopper-stand", "hopper-hop",
    "walker-walk-backwards", "walker-run-backwards", "cheetah-run-backwards", "cheetah-run-front",
    "cheetah-run-back", "cheetah-jump", "hopper-hop-backwards", "reacher-three-easy",
    "reacher-three-hard", "cup-spin", "pendulum-spin",
]  # fmt: skip
_MW50 = [
    "assembly", "basketball", "button-press-topdown", "button-press-topdown-wall", "button-press",
    "button-press-wall", "coffee-button", "coffee-pull", "coffee-push", "dial-turn",
    "disassemble", "door-open", "door-close", "drawer-close", "drawer-open", "faucet-open",
    "faucet-close", "hammer", "handle-press-side", "handle-press", "handle-pull-side",
    "handle-pull", "lever-pull", "peg-insert-side", "peg-unplug-side", "pick-out-of-hole",
    "pick-place", "pick-place-wall", "plate-slide", "plate-slide-side", "plate-slide-back",
    "plate-slide-back-side", "push-back", "push", "push-wall", "reach", "reach-wall",
    "shelf-place", "soccer", "stick-push", "stick-pull", "sweep-into", "sweep", "window-open",
    "window-close", "bin-picking", "box-close", "door-lock", "door-unlock", "hand-insert",
]  # fmt: skip
TASK_SETS: dict[str, list[str]] = {"mt30": _MT30, "mt80": _MT30 + ["mw-" + t for t in _MW50]}

# Action dims per DMC domain (facts §5); finger-spin and finger-turn both have A = 2.
_DMC_ACTION_DIMS = {
    "cheetah": 6, "walker": 6, "hopper": 4, "humanoid": 21, "dog": 38, "quadruped": 12,
    "cartpole": 1, "acrobot": 1, "pendulum": 1, "reacher": 2, "finger": 2, "cup": 2, "fish": 5,
}  # fmt: skip


def task_action_dim(name: str) -> int | None:
    """Action dim of a TD-MPC2 task name, or None when the facts do not determine it."""
    if name.startswith("mw-"):
        return 4
    if name.startswith("reacher-three-"):
        return 3  # 3-link reacher (inferred from "3-link")
    return _DMC_ACTION_DIMS.get(name.split("-", 1)[0])


# ---------------------------------------------------------------------------------------- saving
def _check_plain(obj: Any, where: str) -> None:
    if obj is None or isinstance(obj, bool | int | float | str | torch.Tensor):
        return
    if isinstance(obj, list | tuple):
        for i, item in enumerate(obj):
            _check_plain(item, f"{where}[{i}]")
        return
    if isinstance(obj, dict):
        for key, item in obj.items():
            if not isinstance(key, str | int):
                raise TypeError(f"{where}: key {key!r} is not a str or int")
            _check_plain(item, f"{where}[{key!r}]")
        return
    raise TypeError(f"{where} is a {type(obj).__name__}; only plain Python types and tensors")


def save_checkpoint(
    path: str | os.PathLike,
    model: TDMPC2Model,
    task: str | None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write ``model`` in our own format, atomically (temp file in the same dir + os.replace).

    ``extra`` entries are stored at the top level; they must be plain Python types or tensors."""
    extra = dict(extra or {})
    clash = sorted(set(extra) & set(_RESERVED))
    if clash:
        raise ValueError(f"extra uses reserved checkpoint keys {clash}")
    _check_plain(extra, "extra")
    cfg = model.cfg
    payload: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "task": task,
        "obs_dim": cfg.obs_dim,
        "action_dim": cfg.action_dim,
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        **extra,
    }
    if getattr(model, "task_names", None):  # a multi-task model's tasks, in task-id order
        payload["task_names"] = list(model.task_names)
    return atomic_torch_save(payload, path)


# ---------------------------------------------------------------------------------------- reading
def _read_file(path: str | os.PathLike) -> Any:
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"checkpoint not found: {p}")
    if not p.is_file():
        raise CheckpointError(f"checkpoint path is not a file: {p}")
    not_ours = f"{p} is not a swaap or TD-MPC2 checkpoint"
    try:
        return torch.load(p, map_location="cpu", weights_only=True)  # never weights_only=False
    except pickle.UnpicklingError as e:
        detail = _unpickler_detail(str(e))
        glob = re.search(r"Unsupported global: GLOBAL (\S+)", detail)
        if glob:
            raise CheckpointError(
                f"{not_ours}: it holds objects that are unsafe to unpickle (a pickled "
                f"{glob.group(1)}; swaap reads checkpoints with weights_only=True only)"
            ) from e
        raise CheckpointError(f"{not_ours} (could not unpickle: {detail})") from e
    except Exception as e:  # zip errors, EOF, invalid magic number ...
        if p.stat().st_size == 0:
            raise CheckpointError(f"{not_ours} (the file is empty)") from e
        detail = " ".join(f"{type(e).__name__}: {e}".split()) if str(e) else type(e).__name__
        raise CheckpointError(f"{not_ours} (could not unpickle: {detail})") from e


def _unpickler_detail(msg: str) -> str:
    """The reason in torch's weights-only error, without its advice to retry with
    ``weights_only=False`` (which would run arbitrary code from the file)."""
    msg = re.sub(r"\x1b\[[0-9;]*m", "", msg)
    _, sep, tail = msg.partition("WeightsUnpickler error:")
    if sep:
        msg = tail.split("Check the documentation of torch.load")[0]
        msg = msg.split(" was not an allowed global")[0]
    msg = " ".join(msg.split())
    return msg or "unknown error"


def _shape(t: Any) -> tuple[int, ...] | str:
    return tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__


def detect_layout(state_dict: dict[str, Any]) -> str:
    """Which key layout a state dict uses: ``swaap``, ``v2``, ``v1`` or ``pre-release``."""
    if not isinstance(state_dict, dict):
        raise CheckpointError(f"expected a state dict, got a {type(state_dict).__name__}")
    keys = set(state_dict)
    if "_Qs.params.0.weight" in keys:
        v2_marks = ("_detach_Qs_params.", "_target_Qs_params.", "_Qs.module.")
        if any(str(k).startswith(v2_marks) for k in keys) or "log_std_min" in keys:
            return "v2"
        if "_Qs.params.__batch_size" in keys:
            return "v2"
        return "swaap"
    if "_Qs.params.0" in keys:
        enc1 = state_dict.get("_encoder.state.1.weight")
        enc2 = state_dict.get("_encoder.state.2.weight")
        if "_dynamics.0.0.weight" in keys or (
            not any(str(k).startswith("_encoder.state.0.") for k in keys)
            and isinstance(enc1, torch.Tensor)
            and enc1.dim() == 2
            and isinstance(enc2, torch.Tensor)
            and enc2.dim() == 1
        ):
            return "pre-release"
        return "v1"
    raise CheckpointError(
        "state dict fits no known TD-MPC2 layout: missing key '_Qs.params.0.weight' "
        "(swaap / v2) and '_Qs.params.0' (v1 / pre-release)"
    )


def _pre_release_to_v1(key: str) -> str:
    """Inverse of the pre-release mapping of facts §6.3 (see official_layouts.py)."""
    parts = key.split(".")

    def pos(i: int) -> tuple[int, bool]:  # flat position in a Linear/LN/act sequence
        return i // 3, i % 3 == 1  # (layer, is_ln) for Linear at 3k, LN at 3k+1

    if key.startswith("_encoder.state.") and len(parts) >= 4 and parts[2].isdigit():
        i = int(parts[2]) - 1  # position 0 holds no parameters
        if i >= 0 and i % 3 in (0, 1):
            layer, is_ln = pos(i)
            return ".".join(["_encoder", "state", str(layer), *(["ln"] if is_ln else []), parts[3]])
        return key
    if key.startswith("_dynamics.") and len(parts) >= 3:
        if parts[1] == "1" and len(parts) == 3:
            return f"_dynamics.2.ln.{parts[2]}"
        if parts[1] == "0" and len(parts) == 4 and parts[2].isdigit():
            i = int(parts[2])
            if i % 3 in (0, 1):
                layer, is_ln = pos(i)
                return ".".join(["_dynamics", str(layer), *(["ln"] if is_ln else []), parts[3]])
        return key
    for net in ("_reward", "_pi", "_termination"):
        if key.startswith(net + ".") and len(parts) == 3 and parts[1].isdigit():
            i = int(parts[1])
            if i % 3 in (0, 1):
                layer, is_ln = pos(i)
                return ".".join([net, str(layer), *(["ln"] if is_ln else []), parts[2]])
    return key


def _convert(
    sd: dict[str, Any], layout: str, info: dict[str, Any]
) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Rename to our keys. Returns (converted, origin) where origin maps new key -> file key."""
    out: dict[str, Any] = {}
    origin: dict[str, str] = {}

    def put(new: str, old: str) -> None:
        if new in out:
            raise CheckpointError(f"keys {origin[new]!r} and {old!r} both map to {new!r}")
        out[new] = sd[old]
        origin[new] = old

    flat_q = re.compile(r"^(_Qs|_target_Qs)\.params\.(\d+)$")
    placeholder = re.compile(r"^(_Qs|_detach_Qs|_target_Qs)\.module\.(.+)$")
    for key in sd:
        if not isinstance(key, str):
            raise CheckpointError(f"state dict key {key!r} is not a string")
        value = sd[key]
        if layout == "v2":
            if key.endswith(("__batch_size", "__device")):
                continue  # tensordict metadata, dropped
            if key.startswith("_detach_Qs_params."):
                continue  # a copy of the online Qs
            m = placeholder.match(key)
            if m:
                _check_placeholder(sd, key, m.group(2))
                continue  # a recent tensordict's meta-device copy of the Q structure
            if key in ("log_std_min", "log_std_dif"):
                info["_log_std"][key] = value
                continue
            if key.startswith("_target_Qs_params."):
                put("_target_Qs.params." + key[len("_target_Qs_params.") :], key)
                continue
            put(key, key)
        elif layout in ("v1", "pre-release"):
            m = flat_q.match(key)
            if m:
                n = int(m.group(2))
                if n >= 4 * 2 + 2:
                    raise CheckpointError(
                        f"unexpected key {key!r}: a v1 Q ensemble has flat indices 0..9"
                    )
                put(f"{m.group(1)}.params.{n // 4}.{_Q_FIELDS[n % 4]}", key)
                continue
            put(_pre_release_to_v1(key) if layout == "pre-release" else key, key)
        else:
            put(key, key)
    for key, value in out.items():
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(
                f"key {origin[key]!r} holds a {type(value).__name__}, expected a tensor"
            )
    return out, origin


def _check_placeholder(sd: dict[str, Any], key: str, field: str) -> None:
    """``key`` = ``<Q prefix>.module.<field>`` of a v2 file saved with a recent tensordict (0.15):
    a meta tensor of one head's shape (``_Qs``) or of the stacked shape (``_detach_Qs``,
    ``_target_Qs``) of ``_Qs.params.<field>``, which holds the values."""
    value, real = sd[key], sd.get(f"_Qs.params.{field}")
    if not isinstance(value, torch.Tensor) or not value.is_meta:
        raise CheckpointError(
            f"unexpected key {key!r} ({_shape(value)}, not on the meta device): a recent "
            f"tensordict saves only meta-device placeholders there, the weights under '_Qs.params.'"
        )
    if not isinstance(real, torch.Tensor):
        raise CheckpointError(
            f"unexpected key {key!r}: a meta-device placeholder of '_Qs.params.{field}', which "
            "the file lacks"
        )
    if tuple(value.shape) not in (tuple(real.shape), tuple(real.shape[1:])):
        raise CheckpointError(
            f"key {key!r}: placeholder shape {tuple(value.shape)} fits neither "
            f"'_Qs.params.{field}' {tuple(real.shape)} nor one head {tuple(real.shape[1:])}"
        )


def _need(
    sd: dict[str, torch.Tensor], key: str, ndim: int, origin: dict[str, str]
) -> tuple[int, ...]:
    if key not in sd:
        raise CheckpointError(f"missing key {key!r}")
    shape = tuple(sd[key].shape)
    if len(shape) != ndim:
        raise CheckpointError(
            f"key {origin.get(key, key)!r}: expected a {ndim}-d tensor, found shape {shape}"
        )
    return shape


def _match_size(dims: dict[str, int], rgb: bool) -> str:
    names = ("mlp_dim", "latent_dim", "num_q") if rgb else tuple(MODEL_SIZES["1"])
    for name, size in MODEL_SIZES.items():
        if all(size[k] == dims[k] for k in names):
            return name
    return "custom"


def _infer_config(
    sd: dict[str, torch.Tensor],
    origin: dict[str, str],
    task_names: list[str] | None,
    info: dict[str, Any],
) -> TDMPC2Config:
    warnings: list[str] = info["warnings"]
    if "_task_emb.weight" in sd:
        num_tasks, task_dim = _need(sd, "_task_emb.weight", 2, origin)
        if num_tasks < 2:
            raise CheckpointError(
                f"key '_task_emb.weight' has shape {(num_tasks, task_dim)}: a multi-task model "
                "needs at least 2 tasks"
            )
    else:
        num_tasks, task_dim = 1, 0
    latent_dim = _need(sd, "_dynamics.2.weight", 2, origin)[0]
    mlp_dim = _need(sd, "_dynamics.0.weight", 2, origin)[0]
    pi_out = _need(sd, "_pi.2.weight", 2, origin)[0]
    if pi_out % 2:
        raise CheckpointError(
            f"key {origin['_pi.2.weight']!r}: expected 2*action_dim rows, found shape "
            f"{tuple(sd['_pi.2.weight'].shape)}"
        )
    action_dim = pi_out // 2
    num_bins = _need(sd, "_reward.2.weight", 2, origin)[0]
    num_q = _need(sd, "_Qs.params.0.weight", 3, origin)[0]
    rgb = "_encoder.rgb.2.weight" in sd
    if rgb:
        obs_dim = _need(sd, "_encoder.rgb.2.weight", 4, origin)[1]
        enc_dim, num_enc_layers = 256, 2  # not used by the pixel encoder
    else:
        enc_dim, enc_in = _need(sd, "_encoder.state.0.weight", 2, origin)
        n = 1
        while f"_encoder.state.{n}.weight" in sd:
            n += 1
        if n < 2:
            raise CheckpointError("missing key '_encoder.state.1.weight'")
        num_enc_layers = n
        obs_dim = enc_in - task_dim
        if obs_dim <= 0:
            raise CheckpointError(
                f"key {origin['_encoder.state.0.weight']!r}: expected (enc_dim, obs_dim + "
                f"task_dim={task_dim}) with obs_dim > 0, found {(enc_dim, enc_in)}"
            )
    dims = dict(
        enc_dim=enc_dim,
        mlp_dim=mlp_dim,
        latent_dim=latent_dim,
        num_enc_layers=num_enc_layers,
        num_q=num_q,
    )
    model_size = _match_size(dims, rgb)
    if rgb and model_size != "custom":
        dims["enc_dim"] = MODEL_SIZES[model_size]["enc_dim"]
        dims["num_enc_layers"] = MODEL_SIZES[model_size]["num_enc_layers"]

    action_dims: list[int] = []
    if num_tasks > 1:
        action_dims = _infer_action_dims(sd, num_tasks, action_dim, task_names, info)
    elif task_names is not None:
        info["task_names"] = list(task_names)

    cfg_kwargs: dict[str, Any] = dict(
        obs_dim=obs_dim,
        action_dim=action_dim,
        model_size=model_size,
        num_bins=num_bins,
        obs="rgb" if rgb else "state",
        episodic="_termination.0.weight" in sd,
        num_tasks=num_tasks,
        task_dim=task_dim,
        action_dims=action_dims,
        **dims,
    )
    log_std = info.pop("_log_std", {})
    if log_std:
        if set(log_std) != {"log_std_min", "log_std_dif"}:
            raise CheckpointError(
                f"v2 file has {sorted(log_std)} but not both 'log_std_min' and 'log_std_dif'"
            )
        lo = float(log_std["log_std_min"].item())
        hi = lo + float(log_std["log_std_dif"].item())
        defaults = TDMPC2Config()
        if (lo, hi) != (defaults.log_std_min, defaults.log_std_max):
            warnings.append(
                f"log_std_min={lo}, log_std_max={hi} differ from the defaults "
                f"({defaults.log_std_min}, {defaults.log_std_max}); using the file's values"
            )
        cfg_kwargs.update(log_std_min=lo, log_std_max=hi)
    try:
        return TDMPC2Config(**cfg_kwargs).validate()
    except ValueError as e:
        raise CheckpointError(f"inferred an invalid config: {e}") from e


def _infer_action_dims(
    sd: dict[str, torch.Tensor],
    num_tasks: int,
    action_dim: int,
    task_names: list[str] | None,
    info: dict[str, Any],
) -> list[int]:
    warnings: list[str] = info["warnings"]
    if task_names is not None:
        task_names = list(task_names)
        if len(task_names) != num_tasks:
            raise CheckpointError(
                f"task_names has {len(task_names)} entries but the file has {num_tasks} tasks "
                "(rows of '_task_emb.weight')"
            )
    masks = sd.get("_action_masks")
    if masks is not None:
        if tuple(masks.shape) != (num_tasks, action_dim):
            raise CheckpointError(
                f"key '_action_masks': expected shape {(num_tasks, action_dim)}, "
                f"found {tuple(masks.shape)}"
            )
        dims = [int(round(float(r.sum()))) for r in masks]
        info["action_dims_source"] = "_action_masks"
        if task_names is None:  # an official mt30 / mt80 file: its task set, if the dims agree
            for set_name, names in TASK_SETS.items():
                if len(names) != num_tasks:
                    continue
                known = [task_action_dim(n) for n in names]
                if all(k in (None, d) for k, d in zip(known, dims, strict=True)):
                    task_names = list(names)
                    info["task_names_source"] = set_name
                    break
        if task_names is not None:
            info["task_names"] = task_names
        return dims
    source = "task_names"
    if task_names is None:
        for set_name, names in TASK_SETS.items():
            if len(names) == num_tasks:
                task_names, source = list(names), set_name
                break
    if task_names is None:
        warnings.append(
            f"no action masks in the file and no task names for {num_tasks} tasks: every task "
            f"uses the full action dim {action_dim}"
        )
        info["action_dims_source"] = "full action dim (unknown tasks)"
        return [action_dim] * num_tasks
    dims = []
    for name in task_names:
        dim = task_action_dim(name)
        if dim is None:
            warnings.append(
                f"action dim of task {name!r} unknown: using the full action dim {action_dim}"
            )
            dim = action_dim
        elif dim > action_dim:
            warnings.append(
                f"task {name!r} has action dim {dim} > the model's {action_dim}: clipped"
            )
            dim = action_dim
        dims.append(dim)
    if any(n.startswith("reacher-three-") for n in task_names):
        warnings.append("action dim 3 of reacher-three-* is inferred (3-link arm)")
    info["task_names"] = task_names
    info["action_dims_source"] = source
    return dims


def _check_shapes(
    sd: dict[str, torch.Tensor], expected: dict[str, torch.Tensor], origin: dict[str, str]
) -> None:
    """Raise CheckpointError for the first missing, mis-shaped or unexpected key."""
    for key, ref in expected.items():
        name = origin.get(key, key)
        if key not in sd:
            raise CheckpointError(f"missing key {name!r} (expected shape {tuple(ref.shape)})")
        if tuple(sd[key].shape) != tuple(ref.shape):
            raise CheckpointError(
                f"key {name!r}: expected shape {tuple(ref.shape)}, found {tuple(sd[key].shape)}"
            )
    for key in sd:
        if key not in expected:
            raise CheckpointError(
                f"unexpected key {origin.get(key, key)!r} (shape {tuple(sd[key].shape)})"
            )


def _parse(
    obj: Any, task_names: list[str] | None
) -> tuple[TDMPC2Config, dict[str, torch.Tensor], dict[str, str], dict[str, Any]]:
    info: dict[str, Any] = {"warnings": [], "_log_std": {}, "task": None}
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        version = obj.get("format_version")
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise CheckpointError(
                f"unsupported {FORMAT} format_version {version!r} (this code reads <= "
                f"{FORMAT_VERSION})"
            )
        for key in ("config", "model"):
            if not isinstance(obj.get(key), dict):
                raise CheckpointError(f"{FORMAT} checkpoint without a {key!r} dict")
        try:
            cfg = TDMPC2Config.from_dict(obj["config"]).validate()
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"invalid config in checkpoint: {e}") from e
        sd, origin = _convert(obj["model"], "swaap", info)
        info.pop("_log_std")
        info.update(layout="swaap", task=obj.get("task"), format_version=version)
        if task_names is None and isinstance(obj.get("task_names"), list):
            task_names = [str(n) for n in obj["task_names"]]
        if task_names is not None:
            if cfg.multitask and len(task_names) != cfg.num_tasks:
                raise CheckpointError(
                    f"task_names has {len(task_names)} entries but the model has "
                    f"{cfg.num_tasks} tasks"
                )
            info["task_names"] = list(task_names)
        extra = {k: v for k, v in obj.items() if k not in _RESERVED}
        info["extra_keys"] = sorted(map(str, extra))
        if "task_view" in extra:  # written from a TaskView: the registry loads it as one again
            view = extra["task_view"]
            if isinstance(view, bool) or not isinstance(view, int) or not cfg.multitask:
                raise CheckpointError(
                    f"'task_view' must be a task id of a multi-task model, got {view!r}"
                )
            if not 0 <= view < cfg.num_tasks:
                raise CheckpointError(
                    f"'task_view' {view} is not a task id in [0, {cfg.num_tasks})"
                )
            info["task_view"] = view
    else:
        if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
            obj = obj["model"]
        if not isinstance(obj, dict):
            raise CheckpointError(f"expected a dict or a state dict, got a {type(obj).__name__}")
        layout = detect_layout(obj)
        info["layout"] = layout
        sd, origin = _convert(obj, layout, info)
        cfg = _infer_config(sd, origin, task_names, info)
    if not any(k.startswith("_target_Qs.params.") for k in sd):
        for key in [k for k in sd if k.startswith("_Qs.params.")]:
            new = "_target_Qs." + key[len("_Qs.") :]
            sd[new] = sd[key].clone()
            origin[new] = f"{origin[key]} (copied to the target Qs)"
        info["target_qs"] = "copied from online Qs"
        info["warnings"].append("no target Qs in the file: copied from the online Qs")
    else:
        info["target_qs"] = "present"
    if cfg.multitask and "_action_masks" not in sd:
        masks = torch.zeros(cfg.num_tasks, cfg.action_dim)
        for i, dim in enumerate(cfg.action_dims):
            masks[i, :dim] = 1.0
        sd["_action_masks"] = masks
        origin["_action_masks"] = "_action_masks (rebuilt from per-task action dims)"
    with torch.device("meta"):
        meta = TDMPC2Model(cfg)
    _check_shapes(sd, meta.state_dict(), origin)
    info["num_parameters"] = meta.num_parameters()
    return cfg, sd, origin, info


def _summary(path: str | os.PathLike, cfg: TDMPC2Config, info: dict[str, Any]) -> dict[str, Any]:
    out = {
        "path": str(Path(path).resolve()),
        "sha256": sha256_file(path),
        "layout": info["layout"],
        "multitask": cfg.multitask,
        "kind": "multi-task" if cfg.multitask else "single-task",
        "num_tasks": cfg.num_tasks,
        "task_dim": cfg.task_dim,
        "obs_dim": cfg.obs_dim,
        "action_dim": cfg.action_dim,
        "action_dims": list(cfg.action_dims),
        "latent_dim": cfg.latent_dim,
        "enc_dim": cfg.enc_dim,
        "mlp_dim": cfg.mlp_dim,
        "num_enc_layers": cfg.num_enc_layers,
        "num_q": cfg.num_q,
        "num_bins": cfg.num_bins,
        "model_size": cfg.model_size,
        "episodic": cfg.episodic,
        "obs": cfg.obs,
        "num_parameters": info["num_parameters"],
        "target_qs": info["target_qs"],
        "task": info.get("task"),
        "warnings": list(info["warnings"]),
    }
    keys = (
        "task_names", "task_names_source", "action_dims_source", "format_version", "extra_keys",
        "task_view",
    )  # fmt: skip
    for key in keys:
        if key in info:
            out[key] = info[key]
    return out


def inspect_checkpoint(path: str | os.PathLike, task_names: list[str] | None = None) -> dict:
    """A JSON-serialisable summary of a checkpoint (ours or official) without building it."""
    cfg, _, _, info = _parse(_read_file(path), task_names)
    return _summary(path, cfg, info)


def load_checkpoint(
    path: str | os.PathLike,
    device: str | torch.device = "cpu",
    task_names: list[str] | None = None,
) -> tuple[TDMPC2Model, dict[str, Any]]:
    """Load any supported checkpoint; returns (model in eval mode, :func:`inspect_checkpoint` info).

    ``task_names`` (multi-task only) names the tasks in id order, used to rebuild the action
    masks of v1 / pre-release files; it must have one entry per task."""
    cfg, sd, origin, info = _parse(_read_file(path), task_names)
    model = TDMPC2Model(cfg)
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        expected = model.state_dict()
        _check_shapes(sd, expected, origin)  # raises with the first offending key
        raise CheckpointError(f"could not load the state dict: {e}") from e
    model = model.to(device).eval()
    summary = _summary(path, cfg, info)
    model.checkpoint_info = summary
    return model, summary


def load_world_model(
    path: str | os.PathLike,
    device: str | torch.device = "cpu",
    task_names: list[str] | None = None,
) -> TDMPC2Model:
    """Load a TD-MPC2 world model (own format or any official layout), in eval mode.

    The summary of :func:`inspect_checkpoint` (layout, inferred dims, whether the target Qs were
    copied from the online Qs, warnings) is attached as ``model.checkpoint_info``."""
    model, _ = load_checkpoint(path, device, task_names)
    return model
