"""Transition datasets: collection from a real env, manifest/sha256, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers import tiny_model
from swaap.data import DatasetError, TransitionDataset, poison_budget
from swaap.data.collect import collect_dataset, rollout
from swaap.envs import make_env
from swaap.evaluate import evaluate


@pytest.fixture(scope="module")
def walker_model():
    env = make_env("walker-walk")
    return tiny_model(env.obs_dim, env.action_dim, seed=0)


@pytest.fixture(scope="module")
def small_data(walker_model):
    # 2 episodes with the prior (fast); the real env, the real encoder
    return collect_dataset(
        walker_model, "walker-walk", 1000, seed=3, mpc=False, num_envs=2, progress=False
    )


def test_collect_fields_and_consistency(small_data, walker_model):
    d = small_data
    assert len(d) == 1000 and d.summary()["episodes"] == 2
    # episode-major order, step index 0..499, done on the last step only
    assert torch.equal(d.step[:500], torch.arange(500))
    assert bool(d.done[499]) and int(d.done.sum()) == 2
    # next_obs of t is obs of t+1 inside an episode
    assert torch.equal(d.next_obs[:499], d.obs[1:500])
    # latents are the model's encoding of the raw states
    with torch.no_grad():
        assert torch.allclose(d.z[:10], walker_model.encode(d.obs[:10]), atol=1e-6)
        assert torch.allclose(d.next_z[:10], walker_model.encode(d.next_obs[:10]), atol=1e-6)
    # SimNorm latents: groups of 8 sum to 1
    g = d.next_z.view(len(d), -1, 8).sum(-1)
    assert torch.allclose(g, torch.ones_like(g), atol=1e-5)
    # rewards equal the returns the rollout reported
    rets = d.meta["episode_returns"]
    assert np.allclose([float(d.reward[:500].sum()), float(d.reward[500:].sum())], rets, atol=1e-3)
    # 3% random actions happened, roughly
    assert 0 < d.meta["random_actions"] < 100
    succ = d.successor_index()
    assert int(succ[0]) == 1 and int(succ[499]) == -1 and int((succ < 0).sum()) == 2


def test_random_actions_do_not_disturb_the_planner_stream(walker_model):
    a = rollout(walker_model, "walker-walk", 1, seed=5, mpc=False, eval_mode=False)
    b = rollout(walker_model, "walker-walk", 1, seed=5, mpc=False, eval_mode=False)
    assert a["returns"] == b["returns"]
    ev = evaluate(walker_model, "walker-walk", episodes=1, seed=5, mpc=False, eval_mode=False)
    assert ev["returns"] == a["returns"]


def test_save_load_roundtrip_and_checksum(small_data, tmp_path):
    p = small_data.save(tmp_path / "D.pt")
    back = TransitionDataset.load(p)
    for f, t in small_data.tensors().items():
        assert torch.equal(t, getattr(back, f)), f
    assert back.meta["policy"] == "prior"
    with pytest.raises(FileExistsError):
        small_data.save(p)
    # a flipped byte -> refused with the reason
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="sha256"):
        TransitionDataset.load(p)
    (tmp_path / "D.pt.json").unlink()
    with pytest.raises(DatasetError, match="manifest"):
        TransitionDataset.load(p)
    with pytest.raises(DatasetError, match="not found"):
        TransitionDataset.load(tmp_path / "missing.pt")


def test_export_d4rl(small_data, tmp_path):
    p = small_data.export_d4rl(tmp_path / "d.npz")
    arr = np.load(p)
    assert arr["observations"].shape == (1000, small_data.obs_dim)
    assert arr["timeouts"].sum() == 2 and arr["terminals"].sum() == 0


def test_bad_data_is_refused(small_data, walker_model):
    bad = small_data.clone()
    bad.next_z[3, 0] = float("nan")
    with pytest.raises(DatasetError, match="NaN or inf in 1 of 1000"):
        bad.validate()
    bad = small_data.clone()
    bad.action = bad.action[:, :2]
    with pytest.raises(DatasetError, match="action_dim=2"):
        bad.check_model(walker_model)
    other = tiny_model(5, 2)
    with pytest.raises(DatasetError, match="obs_dim"):
        small_data.check_model(other)


@pytest.mark.parametrize(
    ("ratio", "n", "k"), [(0.1, 5000, 500), (0.29, 100, 29), (1.0, 7, 7), (0.1, 5, 0)]
)
def test_poison_budget(ratio, n, k):
    assert poison_budget(ratio, n) == k


@pytest.mark.parametrize("ratio", [0, -0.1, 1.01, float("nan")])
def test_poison_budget_rejects_bad_ratio(ratio):
    with pytest.raises(ValueError, match=r"poison_ratio \(r_p\) must be in \(0, 1\]"):
        poison_budget(ratio, 100)


def test_evaluate_reports_delta_m_on_its_rollouts(walker_model):
    other = tiny_model(walker_model.cfg.obs_dim, walker_model.cfg.action_dim, seed=5)
    ev = evaluate(walker_model, "walker-walk", episodes=1, seed=2, mpc=False, reference=other)
    assert ev["transitions"] == 500
    assert ev["delta_m"] > 0 and ev["delta_m_ref"] > 0 and ev["delta_m"] != ev["delta_m_ref"]
    same = evaluate(walker_model, "walker-walk", episodes=1, seed=2, mpc=False, deviation=True)
    assert same["returns"] == ev["returns"] and same["delta_m"] == ev["delta_m"]


def test_worker_processes_give_the_serial_batches(walker_model):
    """Batches of num_envs episodes run in 2 processes equal the serial run with the same
    num_envs: same seeds per batch, same episode order, transitions renumbered. One thread in
    all, so both sides run the same float operations."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        kw = dict(num_envs=2, mpc=True, eval_mode=False, record=True, max_steps=6)
        serial = rollout(walker_model, "walker-walk", 4, seed=7, **kw)
        par = rollout(walker_model, "walker-walk", 4, seed=7, workers=2, **kw)
    finally:
        torch.set_num_threads(threads)
    assert par["workers"] == 2
    assert par["returns"] == serial["returns"]
    for k, v in serial["transitions"].items():
        np.testing.assert_array_equal(par["transitions"][k], v, err_msg=k)
    assert sorted(set(par["transitions"]["episode"])) == [0, 1, 2, 3]
    assert (par["transitions"]["step"] <= 5).all() and par["transitions"]["done"].sum() == 4


def test_rollout_refuses_bad_workers_and_steps(walker_model):
    with pytest.raises(ValueError, match="workers must be >= 1"):
        rollout(walker_model, "walker-walk", 2, workers=0)
    with pytest.raises(ValueError, match="max_steps must be >= 1"):
        rollout(walker_model, "walker-walk", 2, max_steps=0)


def test_an_interrupted_rollout_resumes_at_its_next_batch(walker_model, tmp_path):
    """With ``resume_dir`` each finished batch is saved; a re-run loads the saved batches,
    runs only the missing one, and returns what the uninterrupted run returned (same process,
    same seeds per batch). A saved batch of another model is refused."""
    kw = dict(num_envs=1, mpc=True, eval_mode=False, record=True, max_steps=5)
    full = rollout(walker_model, "walker-walk", 3, seed=4, resume_dir=tmp_path / "b", **kw)
    saved = sorted(p.name for p in (tmp_path / "b").iterdir())
    assert saved == ["batch-seed4-n1.pt", "batch-seed5-n1.pt", "batch-seed6-n1.pt"]
    assert full["resumed_batches"] == 0
    (tmp_path / "b" / "batch-seed5-n1.pt").unlink()  # interrupted during the second batch
    again = rollout(walker_model, "walker-walk", 3, seed=4, resume_dir=tmp_path / "b", **kw)
    assert again["resumed_batches"] == 2
    assert again["returns"] == full["returns"]
    for k, v in full["transitions"].items():
        np.testing.assert_array_equal(again["transitions"][k], v, err_msg=k)
    plain = rollout(walker_model, "walker-walk", 3, seed=4, **kw)
    assert plain["returns"] == full["returns"] and "resumed_batches" not in plain
    # a batch is its seed's: a call from seed 5 reuses the batches seeded 5 and 6, renumbered
    later = rollout(walker_model, "walker-walk", 2, seed=5, resume_dir=tmp_path / "b", **kw)
    assert later["resumed_batches"] == 2 and later["returns"] == full["returns"][1:]
    assert sorted(set(later["transitions"]["episode"])) == [0, 1]
    # the first files numbered a batch's episodes within their call: still read right
    path = tmp_path / "b" / "batch-seed6-n1.pt"
    blob = torch.load(path, weights_only=True)
    blob["first_episode"], blob["rec"]["episode"] = 2, blob["rec"]["episode"] + 2
    torch.save(blob, path)
    old = rollout(walker_model, "walker-walk", 3, seed=4, resume_dir=tmp_path / "b", **kw)
    np.testing.assert_array_equal(old["transitions"]["episode"], full["transitions"]["episode"])
    other = tiny_model(walker_model.cfg.obs_dim, walker_model.cfg.action_dim, seed=5)
    with pytest.raises(ValueError, match="holds a batch of another rollout"):
        rollout(other, "walker-walk", 3, seed=4, resume_dir=tmp_path / "b", **kw)
