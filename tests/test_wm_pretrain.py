"""`swaap pretrain-wm`: the buffer's makeup, resume after a stop, both training modes, zoo add."""

from __future__ import annotations

import json

import pytest
import torch

from helpers import tiny_zoo_entry
from swaap import zoo
from swaap.cli import main
from swaap.worldmodels.tdmpc2 import wm_pretrain as wp
from swaap.worldmodels.tdmpc2.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return tiny_zoo_entry(
        tmp_path_factory.mktemp("wmzoo"), "cp-wm-tiny", "cartpole-swingup", seed=4
    )


def _cfg(run_dir, **kw):
    base = dict(
        victim="cp-wm-tiny", run_dir=str(run_dir), transitions=200, chunk_episodes=1,
        num_envs=2, mpc_share=0.25, mpc_samples=8, updates=6, checkpoint_every=2, batch_size=8,
    )  # fmt: skip
    return wp.PretrainWMConfig(**{**base, **kw})


def test_chunk_schedule_spreads_the_mpc_share():
    for n, share in ((4, 0.25), (10, 0.3), (7, 0.0), (5, 1.0)):
        picks = [wp.chunk_is_mpc(k, share) for k in range(n)]
        assert sum(picks) == round(n * share)


@pytest.mark.parametrize("train", ["agent", "dynamics"])
def test_stop_and_resume_equals_one_run(base, tmp_path, monkeypatch, short_episodes, train):
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(base))
    whole = wp.pretrain_wm(_cfg(tmp_path / "whole", train=train), progress=False)
    info = whole["pretrain_wm"]
    assert info["buffer_transitions"] == 200 and info["buffer_episodes"] == 4
    assert info["mpc_chunks"] == 1 and info["train"] == train
    chunks = [
        torch.load(p, weights_only=True)["policy"]
        for p in sorted((tmp_path / "whole" / "buffer").glob("chunk-*.pt"))
    ]
    assert chunks == ["prior", "prior", "prior", "mpc"]

    # a stop after 3 updates (checkpoint at 2): the resumed run ends where the whole one did
    calls = {"n": 0}
    real = wp._dynamics_update if train == "dynamics" else None
    from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent

    real_update = TDMPC2Agent.update

    def stop_at_three(*a, **k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return (real or real_update)(*a, **k)

    if train == "dynamics":
        monkeypatch.setattr(wp, "_dynamics_update", stop_at_three)
    else:
        monkeypatch.setattr(TDMPC2Agent, "update", stop_at_three)
    with pytest.raises(KeyboardInterrupt):
        wp.pretrain_wm(_cfg(tmp_path / "cut", train=train), progress=False)
    if train == "dynamics":
        monkeypatch.setattr(wp, "_dynamics_update", real)
    else:
        monkeypatch.setattr(TDMPC2Agent, "update", real_update)
    with pytest.raises(wp.PretrainWMError, match="--resume"):
        wp.pretrain_wm(_cfg(tmp_path / "cut", train=train), progress=False)
    wp.pretrain_wm(_cfg(tmp_path / "cut", train=train), resume=True, progress=False)
    a, _ = load_checkpoint(tmp_path / "whole" / "models" / "final.pt")
    b, _ = load_checkpoint(tmp_path / "cut" / "models" / "final.pt")
    base_model, _ = load_checkpoint(zoo.zoo_path("cp-wm-tiny"))
    sa, sb, s0 = a.state_dict(), b.state_dict(), base_model.state_dict()
    bad = [k for k in sa if not torch.equal(sa[k], sb[k])]
    assert not bad, (bad, json.loads((tmp_path / "cut" / "summary.json").read_text()))
    moved = [k for k in sa if not torch.equal(sa[k], s0[k])]
    if train == "dynamics":
        assert moved and all(k.startswith("_dynamics") for k in moved)
        assert "initial_scale" not in info
    else:
        assert any(k.startswith("_pi") for k in moved) and any(k.startswith("_Qs") for k in moved)
        # the scale starts at Q's 5-95 range on a first batch, and the resumed run reports it too
        assert info["scale_init"] == "estimate" and info["initial_scale"] >= 1.0
        cut = json.loads((tmp_path / "cut" / "summary.json").read_text())["pretrain_wm"]
        assert cut["initial_scale"] == info["initial_scale"]
    # the collection time is the chunks' own, so resuming a finished run (which only loads its
    # chunks) keeps it, and the wall time still counts collection and training
    times = [
        float(torch.load(p, weights_only=True)["wall_time_s"])
        for p in sorted((tmp_path / "whole" / "buffer").glob("chunk-*.pt"))
    ]
    assert info["collect_wall_time_s"] == pytest.approx(sum(times)) and all(t > 0 for t in times)
    again = wp.pretrain_wm(_cfg(tmp_path / "whole", train=train), resume=True, progress=False)
    assert again["pretrain_wm"]["collect_wall_time_s"] == info["collect_wall_time_s"]
    assert again["pretrain_wm"]["wall_time_s"] >= info["collect_wall_time_s"]


def test_warm_started_scale_is_the_q_range_of_the_batch(base, monkeypatch):
    from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent

    monkeypatch.setenv("SWAAP_ZOO_DIR", str(base))
    model, _ = load_checkpoint(zoo.zoo_path("cp-wm-tiny"))
    agent = TDMPC2Agent(model.cfg, model=model)
    assert float(agent.scale.value) == 1.0
    torch.manual_seed(0)
    obs = torch.randn(model.cfg.horizon + 1, 64, model.cfg.obs_dim) * 3
    # Q's output layer starts at zero (TD-MPC2's init), so the tiny entry's Q is flat: give it
    # random output weights, spread over a range > 1, so the estimate is not the clamp's floor
    with torch.no_grad():
        for name, q in model._Qs.named_parameters():
            if name == "params.2.weight":
                q.normal_(0.0, 1.0)
    torch.manual_seed(1)  # π(z) samples its action, as in the policy update
    got = agent.warm_start_scale(obs)
    torch.manual_seed(1)
    z = model.encode(obs[0])
    with torch.no_grad():
        qs = model.Q(z, model.pi(z)[0], return_type="avg", detach=True)
    want = float(agent.scale.percentile_range(qs))
    assert want > 1.0  # not the clamp: the estimate is the range itself
    assert got == pytest.approx(want, rel=1e-5)
    assert float(agent.scale.value) == pytest.approx(want, rel=1e-5)
    assert float(agent.state_dict()["scale"]["value"]) == pytest.approx(want, rel=1e-5)


def test_scale_init_one_keeps_the_fresh_scale(base, tmp_path, monkeypatch, short_episodes):
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(base))
    out = wp.pretrain_wm(_cfg(tmp_path / "one", updates=1, scale_init="one"), progress=False)
    assert out["pretrain_wm"]["initial_scale"] == 1.0


def test_settings_change_is_refused_and_zoo_add_keeps_the_makeup(
    base, tmp_path, monkeypatch, short_episodes
):
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(base))
    run = tmp_path / "r"
    wp.pretrain_wm(_cfg(run, updates=2, mpc_share=0.0), progress=False)
    with pytest.raises(wp.PretrainWMError, match="other settings"):
        wp.pretrain_wm(_cfg(run, updates=3, mpc_share=0.0), resume=True, progress=False)
    entry = zoo.add_to_zoo(run, "cp-wm-tiny-wm", episodes=1, num_envs=1, directory=base)
    assert entry["pretrain_wm"]["buffer_transitions"] == 200
    assert entry["env_steps"] == 500 + 200
    assert entry["command"].startswith("swaap pretrain-wm") or "library call" in entry["command"]
    assert json.loads((base / "cp-wm-tiny-wm.json").read_text())["pretrain_wm"]["train"] == "agent"


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--updates", "0"], "updates must be >= 1"),
        (["--transitions", "0"], "transitions must be >= 1"),
        (["--mpc-share", "2"], "mpc_share must be in"),
        (["--scale-init", "zero"], "scale_init must be one of"),
    ],
)
def test_bad_input_is_one_line(tmp_path, capsys, argv, match):
    code = main(["pretrain-wm", "walker-walk-1", "--run-dir", str(tmp_path / "x"), *argv])
    err = capsys.readouterr().err
    assert code == 2 and match in err
    assert not (tmp_path / "x").exists()


def test_buffer_from_copies_another_runs_chunks(base, tmp_path, monkeypatch, short_episodes):
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(base))
    wp.pretrain_wm(_cfg(tmp_path / "a", updates=1), progress=False)

    def no_rollout(*a, **k):
        raise AssertionError("the buffer was collected again")

    import swaap.data.collect

    monkeypatch.setattr(swaap.data.collect, "rollout", no_rollout)
    b = tmp_path / "b"  # another training setting on the same buffer
    out = wp.pretrain_wm(
        _cfg(b, updates=2, scale_init="one", buffer_from=str(tmp_path / "a")), progress=False
    )
    chunks = sorted(p.name for p in (tmp_path / "a" / "buffer").glob("chunk-*.pt"))
    assert out["pretrain_wm"]["copied_chunks"] == len(chunks) == 4
    assert out["pretrain_wm"]["collect_wall_time_s"] == 0.0  # another run collected them
    for name in chunks:
        assert (b / "buffer" / name).read_bytes() == (tmp_path / "a" / "buffer" / name).read_bytes()
    with pytest.raises(wp.PretrainWMError, match="collected with other settings: mpc_share"):
        wp.pretrain_wm(
            _cfg(tmp_path / "c", mpc_share=0.5, buffer_from=str(tmp_path / "a")), progress=False
        )
    with pytest.raises(wp.PretrainWMError, match="not a pretrain-wm run"):
        wp.pretrain_wm(_cfg(tmp_path / "d", buffer_from=str(tmp_path)), progress=False)
    assert not (tmp_path / "c").exists() or not any((tmp_path / "c").iterdir())
