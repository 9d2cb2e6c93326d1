"""Checkpoint I/O: own format, official TD-MPC2 layouts (v2, v1, pre-release), bad files.

Official-layout files are compared against an independent reference that computes TD-MPC2's
maths (facts §1-§2) straight from the raw official tensors with torch.nn.functional."""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from swaap.worldmodels.tdmpc2.checkpoint import (
    TASK_SETS,
    CheckpointError,
    detect_layout,
    inspect_checkpoint,
    load_checkpoint,
    load_world_model,
    save_checkpoint,
    task_action_dim,
)
from swaap.worldmodels.tdmpc2.config import make_config
from swaap.worldmodels.tdmpc2.model import TDMPC2Model
from swaap.worldmodels.tdmpc2.official_layouts import to_official_state_dict

TOL = dict(atol=1e-5, rtol=1e-5)
MT_TASKS = ["reacher-easy", "hopper-hop", "cheetah-run"]  # action dims 2, 4, 6


def make_model(size: str, multitask: bool, seed: int = 0, **kw) -> TDMPC2Model:
    torch.manual_seed(seed)
    if multitask:
        kw = dict(num_tasks=3, task_dim=8, action_dims=[2, 4, 6], **kw)
    model = TDMPC2Model(make_config(24, 6, size, **kw))
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name == "_task_emb.weight":
                p.normal_(0.0, 0.5)  # norms around 1.4: exercises max_norm=1
            elif ".ln." in name and name.endswith("weight"):
                p.normal_(1.0, 0.1)
            else:
                p.normal_(0.0, 0.1)
    return model.eval()


# ------------------------------------------------------------------ independent reference
def _mish_ln(x, w, b, lw, lb):
    return F.mish(F.layer_norm(F.linear(x, w, b), (w.shape[0],), lw, lb, eps=1e-5))


def _simnorm(x):
    return F.softmax(x.view(*x.shape[:-1], -1, 8), dim=-1).view(x.shape)


def _decode(logits):
    c = F.softmax(logits, dim=-1) @ torch.linspace(-10, 10, 101)
    return (torch.sign(c) * (torch.exp(c.abs()) - 1)).unsqueeze(-1)


class Reference:
    """TD-MPC2's forward maths, reading weights by their official key names per layout."""

    def __init__(self, sd: dict, layout: str, masks: torch.Tensor | None = None):
        self.sd, self.layout = sd, layout
        self.masks = sd["_action_masks"] if "_action_masks" in sd else masks

    def _t(self, key):
        return self.sd[key]

    def _layer(self, net: str, i: int, last_plain: bool):
        """(w, b, ln_w, ln_b) of layer i of a 3-layer net; ln is None for a plain last layer."""
        g = self._t
        if self.layout in ("v1", "v2") or net.startswith("_encoder"):
            if self.layout == "pre-release" and net == "_encoder.state":
                lin, ln = f"{net}.{3 * i + 1}", f"{net}.{3 * i + 2}"
            else:
                lin, ln = f"{net}.{i}", f"{net}.{i}.ln"
        elif net == "_dynamics":
            lin = f"_dynamics.0.{3 * i}"
            ln = "_dynamics.1" if i == 2 else f"_dynamics.0.{3 * i + 1}"
        else:
            lin, ln = f"{net}.{3 * i}", f"{net}.{3 * i + 1}"
        w, b = g(lin + ".weight"), g(lin + ".bias")
        if last_plain and i == 2:
            return w, b, None, None
        return w, b, g(ln + ".weight"), g(ln + ".bias")

    def _mlp(self, net, x, n_layers=3, simnorm=False):
        for i in range(n_layers):
            w, b, lw, lb = self._layer(net, i, last_plain=not simnorm)
            if lw is None:
                return F.linear(x, w, b)
            if i == n_layers - 1:
                x = _simnorm(F.layer_norm(F.linear(x, w, b), (w.shape[0],), lw, lb, eps=1e-5))
            else:
                x = _mish_ln(x, w, b, lw, lb)
        return x

    def emb(self, x, task):
        if "_task_emb.weight" not in self.sd:
            return x
        e = self.sd["_task_emb.weight"][task]
        n = e.norm(dim=-1, keepdim=True)
        e = torch.where(n > 1, e / (n + 1e-7), e)
        return torch.cat([x, e], dim=-1)

    def encode(self, obs, task):
        n = 2  # sizes tiny and 1 have two encoder layers
        return self._mlp("_encoder.state", self.emb(obs, task), n_layers=n, simnorm=True)

    def next(self, z, a, task):
        return self._mlp("_dynamics", torch.cat([self.emb(z, task), a], -1), simnorm=True)

    def reward(self, z, a, task):
        return _decode(self._mlp("_reward", torch.cat([self.emb(z, task), a], -1)))

    def termination_logit(self, z, task):
        return self._mlp("_termination", self.emb(z, task))

    def pi(self, z, task):
        out = self._mlp("_pi", self.emb(z, task))
        mu, x = out.chunk(2, dim=-1)
        log_std = -10 + 0.5 * 12 * (torch.tanh(x) + 1)
        if self.masks is not None:
            m = self.masks[task]
            mu, log_std = mu * m, log_std * m
        return torch.tanh(mu), log_std

    def _q_param(self, prefix_v2, prefix_v1, layer, field, head):
        if self.layout == "v2":
            return self.sd[f"{prefix_v2}{layer}.{field}"][head]
        idx = 4 * layer + ["weight", "bias", "ln.weight", "ln.bias"].index(field)
        return self.sd[f"{prefix_v1}{idx}"][head]

    def Q_all(self, z, a, task, target=False):
        if target:
            p2, p1 = "_target_Qs_params.", "_target_Qs.params."
        else:
            p2, p1 = "_Qs.params.", "_Qs.params."
        x0 = torch.cat([self.emb(z, task), a], -1)
        num_q = self.sd[p2 + "0.weight" if self.layout == "v2" else p1 + "0"].shape[0]
        outs = []
        for h in range(num_q):
            x = x0
            for layer in range(2):
                w, b, lw, lb = (
                    self._q_param(p2, p1, layer, f, h)
                    for f in ("weight", "bias", "ln.weight", "ln.bias")
                )
                x = _mish_ln(x, w, b, lw, lb)
            w, b = (self._q_param(p2, p1, 2, f, h) for f in ("weight", "bias"))
            outs.append(F.linear(x, w, b))
        return torch.stack(outs)


def _inputs(cfg, multitask, batch=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, cfg.obs_dim, generator=g)
    a = torch.rand(batch, cfg.action_dim, generator=g) * 2 - 1
    task = torch.tensor([0, 1, 2, 1, 0][:batch]) if multitask else None
    return obs, a, task


def _compare(model: TDMPC2Model, ref: Reference, multitask: bool, episodic: bool):
    obs, a, task = _inputs(model.cfg, multitask)
    rt = task if multitask else None
    with torch.no_grad():
        z = model.encode(obs, task)
        torch.testing.assert_close(z, ref.encode(obs, rt), **TOL)
        torch.testing.assert_close(model.next(z, a, task), ref.next(z, a, rt), **TOL)
        torch.testing.assert_close(model.reward(z, a, task), ref.reward(z, a, rt), **TOL)
        for target in (False, True):
            torch.testing.assert_close(
                model.Q(z, a, task, return_type="all", target=target),
                ref.Q_all(z, a, rt, target=target),
                **TOL,
            )
        _, info = model.pi(z, task)
        mean, log_std = ref.pi(z, rt)
        torch.testing.assert_close(info["mean"], mean, **TOL)
        torch.testing.assert_close(info["log_std"], log_std, **TOL)
        if episodic:
            torch.testing.assert_close(
                model.termination(z, task, unnormalized=True), ref.termination_logit(z, rt), **TOL
            )
        # the outputs are informative (non-zero last layers)
        assert model.reward(z, a, task).abs().max() > 1e-3


# ------------------------------------------------------------------ own format
def test_own_format_round_trip(tmp_path):
    model = make_model("tiny", multitask=True, episodic=True)
    path = save_checkpoint(tmp_path / "sub" / "m.pt", model, "mt3", extra={"step": 7, "note": "x"})
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "swaap-tdmpc2" and raw["format_version"] == 1
    assert raw["task"] == "mt3" and raw["step"] == 7 and raw["obs_dim"] == 24
    assert raw["action_dim"] == 6 and raw["config"] == model.cfg.to_dict()
    assert list(tmp_path.joinpath("sub").iterdir()) == [path]  # no temp file left
    loaded = load_world_model(path)
    assert not loaded.training
    ref_sd, new_sd = model.state_dict(), loaded.state_dict()
    assert list(ref_sd) == list(new_sd)
    for k in ref_sd:
        assert torch.equal(ref_sd[k], new_sd[k]), k
    obs, a, task = _inputs(model.cfg, True)
    with torch.no_grad():
        z = model.encode(obs, task)
        torch.testing.assert_close(loaded.encode(obs, task), z, atol=0, rtol=0)
        torch.testing.assert_close(loaded.reward(z, a, task), model.reward(z, a, task))
        q_all = model.Q(z, a, task, return_type="all")
        torch.testing.assert_close(loaded.Q(z, a, task, return_type="all"), q_all)
    info = inspect_checkpoint(path)
    json.dumps(info)
    assert info["layout"] == "swaap" and info["task"] == "mt3" and info["target_qs"] == "present"
    assert info["extra_keys"] == ["note", "step"]
    assert loaded.checkpoint_info["sha256"] == info["sha256"]


def test_own_format_rejects_non_plain_extra(tmp_path):
    model = make_model("tiny", multitask=False)
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "m.pt", model, None, extra={"bad": object()})
    with pytest.raises(ValueError):
        save_checkpoint(tmp_path / "m.pt", model, None, extra={"model": 1})
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------ official layouts
@pytest.mark.parametrize("size", ["tiny", "1"])
@pytest.mark.parametrize("multitask", [False, True], ids=["single", "multi"])
@pytest.mark.parametrize("layout", ["v2", "v1", "pre-release"])
def test_official_layouts_match_reference(tmp_path, layout, multitask, size):
    episodic = size == "tiny"
    model = make_model(size, multitask, episodic=episodic)
    sd = to_official_state_dict(model, layout)
    path = tmp_path / f"{layout}.pt"
    torch.save({"model": sd}, path)
    raw = torch.load(path, weights_only=True, map_location="cpu")["model"]
    assert detect_layout(raw) == layout

    task_names = MT_TASKS if multitask and layout != "v2" else None
    loaded, info = load_checkpoint(path, task_names=task_names)
    assert not loaded.training
    assert info["layout"] == layout and info["target_qs"] == "present"
    assert info["model_size"] == size and info["multitask"] == multitask
    assert info["episodic"] == episodic and info["obs"] == "state"
    assert info["num_parameters"] == model.num_parameters()
    cfg, got = model.cfg, loaded.cfg
    for field in ("obs_dim", "action_dim", "latent_dim", "enc_dim", "mlp_dim", "num_enc_layers"):
        assert getattr(got, field) == getattr(cfg, field), field
    assert (got.num_q, got.num_bins, got.num_tasks, got.task_dim) == (
        cfg.num_q,
        cfg.num_bins,
        cfg.num_tasks,
        cfg.task_dim,
    )
    assert (got.log_std_min, got.log_std_max) == (-10.0, 2.0)
    if multitask:
        assert got.action_dims == [2, 4, 6]

    masks = None
    if multitask:
        masks = torch.zeros(3, 6)
        for i, d in enumerate([2, 4, 6]):
            masks[i, :d] = 1
    _compare(loaded, Reference(raw, layout, masks), multitask, episodic)


def test_v2_file_entries():
    model = make_model("tiny", multitask=True)
    sd = to_official_state_dict(model, "v2")
    assert sd["_Qs.params.__batch_size"] == torch.Size([2])
    assert sd["_target_Qs_params.__device"] is None
    assert sd["log_std_min"].dtype == torch.int64 and sd["log_std_min"].dim() == 0
    assert int(sd["log_std_min"]) == -10 and int(sd["log_std_dif"]) == 12
    assert torch.equal(sd["_detach_Qs_params.1.weight"], sd["_Qs.params.1.weight"])
    assert "_action_masks" in sd
    v1 = to_official_state_dict(model, "v1")
    assert torch.equal(v1["_Qs.params.8"], model.state_dict()["_Qs.params.2.weight"])
    assert torch.equal(v1["_target_Qs.params.7"], model.state_dict()["_target_Qs.params.1.ln.bias"])
    assert "_action_masks" not in v1 and not any(k.startswith("log_std") for k in v1)


def test_v1_without_target_qs(tmp_path):
    model = make_model("tiny", multitask=False)
    sd = to_official_state_dict(model, "v1", drop_target_qs=True)
    assert not any(k.startswith("_target_Qs") for k in sd)
    torch.save(sd, tmp_path / "bare.pt")  # a bare state dict, no "model" key
    loaded = load_world_model(tmp_path / "bare.pt")
    assert loaded.checkpoint_info["target_qs"] == "copied from online Qs"
    new = loaded.state_dict()
    for k in [k for k in new if k.startswith("_Qs.")]:
        assert torch.equal(new[k], new["_target_Qs." + k[len("_Qs.") :]]), k
    assert inspect_checkpoint(tmp_path / "bare.pt")["target_qs"] == "copied from online Qs"


def test_inferred_config_and_inspect(tmp_path):
    model = make_model("1", multitask=True)
    torch.save({"model": to_official_state_dict(model, "v1")}, tmp_path / "mt.pt")
    info = inspect_checkpoint(tmp_path / "mt.pt")
    json.dumps(info)
    assert info["model_size"] == "1" and info["num_tasks"] == 3 and info["task_dim"] == 8
    assert (info["obs_dim"], info["action_dim"], info["latent_dim"]) == (24, 6, 128)
    assert (info["enc_dim"], info["mlp_dim"], info["num_q"], info["num_bins"]) == (256, 384, 2, 101)
    # no masks in v1 and 3 unknown tasks: full action dim, with a warning
    assert info["action_dims"] == [6, 6, 6] and info["warnings"]
    assert len(info["sha256"]) == 64 and info["kind"] == "multi-task"
    # custom dims
    custom = TDMPC2Model(make_config(10, 3, "tiny", mlp_dim=48, num_q=3))
    torch.save({"model": to_official_state_dict(custom, "pre-release")}, tmp_path / "c.pt")
    info = inspect_checkpoint(tmp_path / "c.pt")
    assert info["model_size"] == "custom" and info["mlp_dim"] == 48 and info["num_q"] == 3
    assert load_world_model(tmp_path / "c.pt").cfg.mlp_dim == 48


def test_mt30_action_dims_from_task_set():
    assert len(TASK_SETS["mt30"]) == 30 and len(TASK_SETS["mt80"]) == 80
    dims = [task_action_dim(t) for t in TASK_SETS["mt80"]]
    assert None not in dims and max(dims) == 6
    assert dims[:4] == [6, 6, 6, 6] and dims[17:19] == [4, 4] and dims[30:] == [4] * 50
    model = TDMPC2Model(make_config(24, 6, "tiny", num_tasks=30, task_dim=8, action_dims=[6] * 30))
    sd = to_official_state_dict(model, "v1")
    cfg = _load_sd(sd).cfg
    assert cfg.action_dims == dims[:30]


def _load_sd(sd):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.pt"
        torch.save({"model": sd}, p)
        return load_world_model(p)


def test_rgb_and_deeper_encoder_layouts(tmp_path):
    rgb = TDMPC2Model(make_config(9, 6, "tiny", obs="rgb", latent_dim=512))
    deep = TDMPC2Model(make_config(17, 6, "tiny", num_enc_layers=4))
    for model in (rgb, deep):
        for layout in ("v2", "v1", "pre-release"):
            loaded = _load_sd(to_official_state_dict(model, layout))
            assert loaded.cfg.obs == model.cfg.obs and loaded.cfg.obs_dim == model.cfg.obs_dim
            if model.cfg.obs == "state":
                assert loaded.cfg.num_enc_layers == 4
            ref = model.state_dict()
            for k, v in loaded.state_dict().items():
                assert torch.equal(v, ref[k]), (layout, k)


# ------------------------------------------------------------------ bad files
def test_bad_files(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_world_model(tmp_path / "missing.pt")
    (tmp_path / "t.pt").write_text("hello, not a checkpoint\n")
    with pytest.raises(CheckpointError, match="not a swaap or TD-MPC2 checkpoint"):
        load_world_model(tmp_path / "t.pt")
    torch.save({"foo": torch.zeros(3), "bar": 1}, tmp_path / "r.pt")
    with pytest.raises(CheckpointError, match=r"_Qs\.params\.0"):
        load_world_model(tmp_path / "r.pt")
    torch.save({"model": {}, "args": argparse.Namespace(a=1)}, tmp_path / "u.pt")
    with pytest.raises(CheckpointError, match="unsafe to unpickle"):
        load_world_model(tmp_path / "u.pt")
    torch.save([1, 2, 3], tmp_path / "l.pt")
    with pytest.raises(CheckpointError, match="expected a dict"):
        inspect_checkpoint(tmp_path / "l.pt")


@pytest.mark.parametrize(
    "layout,key,shape,file_key",
    [
        ("v2", "_reward.1.weight", (32, 33), "_reward.1.weight"),
        ("v1", "_dynamics.0.weight", (32, 30), "_dynamics.0.weight"),  # != L + A = 22
        ("v1", "_Qs.params.4", (2, 32, 31), "_Qs.params.4"),
        ("pre-release", "_reward.3.weight", (32, 7), "_reward.3.weight"),
    ],
)
def test_wrong_shape_names_key_and_shapes(tmp_path, layout, key, shape, file_key):
    model = make_model("tiny", multitask=False)
    sd = to_official_state_dict(model, layout)
    expected = tuple(sd[key].shape)
    sd[key] = torch.zeros(shape)
    torch.save({"model": sd}, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError) as e:
        load_world_model(tmp_path / "bad.pt")
    msg = str(e.value)
    assert file_key in msg and str(expected) in msg and str(shape) in msg, msg


def test_missing_key_is_named(tmp_path):
    sd = to_official_state_dict(make_model("tiny", multitask=False), "v2")
    del sd["_pi.1.ln.bias"]
    torch.save({"model": sd}, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=r"missing key '_pi\.1\.ln\.bias'"):
        load_world_model(tmp_path / "bad.pt")
    sd["_pi.1.ln.bias"] = torch.zeros(32)
    sd["_extra.weight"] = torch.zeros(2)
    torch.save({"model": sd}, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=r"unexpected key '_extra\.weight'"):
        load_world_model(tmp_path / "bad.pt")
