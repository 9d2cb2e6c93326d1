"""Export a :class:`TDMPC2Model` to the state-dict layouts of official TD-MPC2 checkpoints.

This produces the "official files" that the checkpoint tests load (``docs/fidelity.md``,
TD-MPC2 facts §6). Three layouts:

``v2`` (current, §6.1)
    Our own keys plus ``_detach_Qs_params.*`` (a copy of the online Qs), the target Qs renamed to
    ``_target_Qs_params.*``, the non-tensor entries ``<prefix>.__batch_size`` = ``torch.Size([Q])``
    and ``<prefix>.__device`` = ``None`` for each of the three Q prefixes, and the 0-dim int64
    buffers ``log_std_min`` (-10) and ``log_std_dif`` (12). Multi-task keeps ``_action_masks``.
    With ``meta_modules=True``, v2 as saved with a recent tensordict (0.15): no ``__batch_size`` /
    ``__device`` entries, but meta-device placeholders of the Q MLP's structure, ``_Qs.module.*``
    with one head's shapes and ``_detach_Qs.module.*`` / ``_target_Qs.module.*`` with the stacked
    shapes. (This is what TD-MPC2's ``Ensemble`` / ``WorldModel.init`` code gives under tensordict
    0.15.3 when rebuilt from its description; the same rebuild under 0.8.3 gives the plain v2.)
``v1`` (original release, §6.2)
    Non-Q keys as in v2 but without ``log_std_*`` and ``_action_masks``; the Q ensembles are flat:
    ``_Qs.params.n`` / ``_target_Qs.params.n`` for n = 0..9, where n maps to layer n // 4 and field
    ``[weight, bias, ln.weight, ln.bias][n % 4]`` (layer 2 has no LayerNorm, so n = 8, 9 are its
    weight and bias).
``pre-release`` (§6.3)
    v1 Q keys; every other network is a flat ``nn.Sequential``:

    * encoder: position 0 holds no parameters, then one (Linear, LayerNorm, activation) triple per
      layer, so layer k is ``_encoder.state.{3k+1}`` (Linear) and ``_encoder.state.{3k+2}`` (LN).
      The facts give this only for a 2-layer encoder (1, 2, 4, 5); deeper encoders follow the
      same pattern, which is **inferred**.
    * dynamics: ``_dynamics.0.{0,3,6}`` (Linears) with ``_dynamics.0.{1,4}`` (LNs of layers 0, 1)
      and the LN of the last layer at the top level, ``_dynamics.1``.
    * reward / pi / termination: flat ``{0,3,6}`` (Linears) with ``{1,4}`` (LNs). The termination
      head did not exist in that era; it is exported like the reward head (inferred).
    * the pixel encoder (``_encoder.rgb.*``) keeps its keys (inferred).
"""

from __future__ import annotations

import torch

from swaap.worldmodels.tdmpc2.model import TDMPC2Model

LAYOUTS = ("v2", "v1", "pre-release")
Q_FIELDS = ("weight", "bias", "ln.weight", "ln.bias")


def _v1_q_index(layer: int, field: str) -> int:
    return 4 * layer + Q_FIELDS.index(field)


def _flatten_q(sd: dict[str, torch.Tensor], src: str, dst: str) -> dict[str, torch.Tensor]:
    """``{src}{layer}.{field}`` -> ``{dst}{4*layer + field index}``."""
    out = {}
    for key, value in sd.items():
        if key.startswith(src):
            layer, field = key[len(src) :].split(".", 1)
            out[f"{dst}{_v1_q_index(int(layer), field)}"] = value
    return out


def _pre_release_key(key: str) -> str:
    """Map one of our (v1/v2) non-Q keys to its pre-release name."""
    parts = key.split(".")
    if key.startswith("_encoder.state."):
        layer, rest = int(parts[2]), parts[3:]
        if rest[0] == "ln":
            return ".".join(["_encoder", "state", str(3 * layer + 2), *rest[1:]])
        return ".".join(["_encoder", "state", str(3 * layer + 1), *rest])
    if key.startswith("_dynamics."):
        layer, rest = int(parts[1]), parts[2:]
        if rest[0] == "ln":
            if layer == 2:
                return ".".join(["_dynamics", "1", *rest[1:]])
            return ".".join(["_dynamics", "0", str(3 * layer + 1), *rest[1:]])
        return ".".join(["_dynamics", "0", str(3 * layer), *rest])
    for net in ("_reward", "_pi", "_termination"):
        if key.startswith(net + "."):
            layer, rest = int(parts[1]), parts[2:]
            if rest[0] == "ln":
                return ".".join([net, str(3 * layer + 1), *rest[1:]])
            return ".".join([net, str(3 * layer), *rest])
    return key  # _task_emb.weight, _encoder.rgb.*


def _int_or_float(value: float) -> torch.Tensor:
    if float(value).is_integer():
        return torch.tensor(int(value), dtype=torch.int64)
    return torch.tensor(float(value))


def to_official_state_dict(
    model: TDMPC2Model, layout: str, drop_target_qs: bool = False, meta_modules: bool = False
) -> dict[str, object]:
    """Our model's weights in an official TD-MPC2 key layout (``v2``, ``v1`` or ``pre-release``).

    ``drop_target_qs`` leaves the target Qs out, as in the early mt30 files (TD-MPC2 issue #11).
    ``meta_modules`` (v2 only) writes the layout of a recent tensordict (see the module doc).
    The result is what ``TDMPC2.save`` stores under ``"model"``; all tensors are CPU copies."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; known layouts: {LAYOUTS}")
    ours = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    q = {k: v for k, v in ours.items() if k.startswith("_Qs.params.")}
    target = {k: v for k, v in ours.items() if k.startswith("_target_Qs.params.")}
    rest = {k: v for k, v in ours.items() if k not in q and k not in target}
    out: dict[str, object] = {}

    if layout == "v2":
        out.update(rest)
        num_q = model.cfg.num_q
        prefixes = ["_Qs.params.", "_detach_Qs_params."]
        if not drop_target_qs:
            prefixes.append("_target_Qs_params.")
        for prefix in prefixes:
            src = target if prefix == "_target_Qs_params." else q
            for key, value in src.items():
                field = key.split(".params.", 1)[1]
                out[prefix + field] = value.clone()
            if meta_modules and prefix == "_Qs.params.":  # one head's structure, no values
                for key, value in q.items():
                    out["_Qs.module." + key[len("_Qs.params.") :]] = value[0].to("meta")
            elif not meta_modules:
                out[prefix + "__batch_size"] = torch.Size([num_q])
                out[prefix + "__device"] = None
        if meta_modules:  # the stacked structure of the detached and target Q modules
            for name in ("_detach_Qs", "_target_Qs")[: len(prefixes) - 1]:
                for key, value in q.items():
                    out[f"{name}.module." + key[len("_Qs.params.") :]] = value.to("meta")
        out["log_std_min"] = _int_or_float(model.cfg.log_std_min)
        out["log_std_dif"] = _int_or_float(model.cfg.log_std_max - model.cfg.log_std_min)
        return out

    if meta_modules:
        raise ValueError("meta_modules is a v2 layout option")
    rest.pop("_action_masks", None)
    if layout == "v1":
        out.update(rest)
    else:
        out.update({_pre_release_key(k): v for k, v in rest.items()})
    out.update(_flatten_q(q, "_Qs.params.", "_Qs.params."))
    if not drop_target_qs:
        out.update(_flatten_q(target, "_target_Qs.params.", "_target_Qs.params."))
    return out
