"""The DINO-WM backbone and the pusht: suite: the env's semantics (relative actions, frameskip,
reachable goals, DINO-WM's success rule), the predictor's frame-causal mask, the DINOv2 weight
loader's checks, CEM, the pretraining phases and their resume, and the generic attack code
running on it through the contract alone."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("gym_pusht")

from swaap.envs import make_env  # noqa: E402
from swaap.envs.base import check_env  # noqa: E402
from swaap.envs.pusht import (  # noqa: E402
    ACTION_SCALE,
    FRAMESKIP,
    PushTEnv,
    obs_layout,
    split_obs,
    success,
)
from swaap.worldmodels import registry  # noqa: E402
from swaap.worldmodels.dinowm.config import DinoWMPretrainConfig, dinowm_config  # noqa: E402
from swaap.worldmodels.dinowm.layers import (  # noqa: E402
    DinoV2ViTS14,
    EncoderWeightsError,
    ViTPredictor,
    frame_causal_mask,
    load_dinov2_weights,
)
from swaap.worldmodels.dinowm.model import DinoWM  # noqa: E402

TASK = "pusht-8"


# ---------------------------------------------------------------------------- the env
def test_pusht_env_keeps_the_contract_and_its_layout():
    env = make_env("pusht-16", seed=0)
    check_env(env)
    lay = obs_layout(16)
    assert env.obs_dim == lay["obs"] == 2 * (3 * 16 * 16 + 4) and env.action_dim == 2 * FRAMESKIP
    obs = env.reset()
    o = split_obs(obs, 16)
    frame, prop, gframe, gprop = o["frames"][0], o["proprio"][0], o["goal_frame"], o["goal_proprio"]
    assert frame.shape == gframe.shape == (3, 16, 16) and prop.shape == gprop.shape == (4,)
    assert o["actions"].shape == (0, 10)
    assert frame.min() >= -1 and frame.max() <= 1 and not np.array_equal(frame, gframe)
    # the goal half is the same for every step of the episode
    obs2, *_ = env.step(env.rand_act())
    np.testing.assert_array_equal(obs2[lay["current"] :], obs[lay["current"] :])
    assert env.discount == 0.95 and env.episode_length == 10


def test_pusht_reset_is_reproducible_and_seeded():
    a, b = PushTEnv("pusht-16", seed=4), PushTEnv("pusht-16", seed=4)
    np.testing.assert_array_equal(a.reset(), b.reset())
    np.testing.assert_array_equal(a.goal_state, b.goal_state)
    c = PushTEnv("pusht-16", seed=5)
    c.reset()
    assert not np.array_equal(a.goal_state, c.goal_state)
    a.reset(seed=9)
    b.reset(seed=9)
    np.testing.assert_array_equal(a.goal_state, b.goal_state)


def test_pusht_actions_are_relative_targets():
    env = PushTEnv("pusht-16", seed=1)
    env.reset()
    start = env.state()[:2]
    # five sub-steps toward +x: the agent moves right and not far in y
    env.step(np.tile([0.3, 0.0], FRAMESKIP).astype(np.float32))
    moved = env.state()[:2] - start
    assert moved[0] > 20 and abs(moved[1]) < 0.25 * moved[0]
    assert moved[0] < FRAMESKIP * ACTION_SCALE * 0.3 + 1


def test_pusht_success_rule_is_dino_wms():
    goal = np.array([100.0, 100.0, 200.0, 200.0, 0.5])
    assert success(goal + [5, 5, 5, 5, 0.1], goal)
    assert not success(goal + [15, 15, 0, 0, 0.0], goal)  # 21.2 px
    assert not success(goal + [0, 0, 0, 0, math.pi / 9 + 0.01], goal)
    assert success(goal + [0, 0, 0, 0, 2 * math.pi], goal)  # angles wrap


def test_pusht_goal_is_where_the_scripted_pusher_went():
    """The goal is reachable: replaying the pusher's actions from the start reaches it."""
    env = PushTEnv("pusht-16", seed=3)
    env.reset()
    goal, start = env.goal_state, env.state()
    # replay with the same generator state as the reset used: re-seed and rebuild by hand
    twin = PushTEnv("pusht-16", seed=3)
    r = twin._rng
    s0 = [r.integers(50, 450), r.integers(50, 450), r.integers(100, 400), r.integers(100, 400),
          r.uniform(-np.pi, np.pi)]  # fmt: skip
    np.testing.assert_allclose(s0[:2], start[:2])  # (the block settles: pymunk's COG shift)
    twin._env.reset(options={"reset_to_state": np.array(s0, float)})
    twin._push = twin._new_push()
    for _ in range(5):
        for rel in twin.scripted_act().reshape(FRAMESKIP, 2):
            twin._env_step(rel)
    np.testing.assert_allclose(twin.state(), goal)


def test_pusht_bad_names_are_one_line_errors():
    with pytest.raises(ValueError, match="pusht, pusht-N or pusht-N-hK"):
        PushTEnv("pusht-3")
    with pytest.raises(ValueError, match="episode_length"):
        PushTEnv("pusht-16", episode_length=0)


# ---------------------------------------------------------------------------- the networks
def test_frame_causal_mask_and_predictor_causality():
    m = frame_causal_mask(3, 2)
    assert m.shape == (6, 6)
    assert m[0, :2].all() and not m[0, 2:].any() and m[5].all() and m[3, :4].all()
    cfg = dinowm_config("tiny", num_hist=3)
    pred = ViTPredictor(cfg).eval()
    W = cfg.token_dim + cfg.action_emb_dim
    x = torch.randn(2, 3 * cfg.num_patches, W)
    y = pred(x)
    x2 = x.clone()
    x2[:, -cfg.num_patches :] += torch.randn_like(x2[:, -cfg.num_patches :])  # the last frame
    y2 = pred(x2)
    P = cfg.num_patches
    torch.testing.assert_close(y[:, : 2 * P], y2[:, : 2 * P])  # earlier slots do not see it
    assert not torch.allclose(y[:, 2 * P :], y2[:, 2 * P :])
    with pytest.raises(ValueError, match="frames of"):
        pred(torch.randn(1, 4 * P, W))


def test_dinov2_layout_loads_official_shaped_weights_and_refuses_others(tmp_path):
    vit = DinoV2ViTS14(image_size=196)
    torch.save(vit.state_dict(), tmp_path / "w.pth")
    other = DinoV2ViTS14(image_size=196)
    digest = load_dinov2_weights(other, tmp_path / "w.pth", None)
    assert len(digest) == 64
    torch.testing.assert_close(other.pos_embed, vit.pos_embed)
    assert other.pos_embed.shape == (1, 1 + 37 * 37, 384)
    with torch.no_grad():
        out = other(torch.zeros(1, 3, 224, 224))
    assert out.shape == (1, 196, 384)  # DINO-WM: 224 frames resized to 196, 14x14 patches
    with pytest.raises(EncoderWeightsError, match="does not match"):
        load_dinov2_weights(other, tmp_path / "w.pth", "0" * 64)
    with pytest.raises(EncoderWeightsError, match="not found"):
        load_dinov2_weights(other, tmp_path / "missing.pth", None)
    sd = vit.state_dict()
    sd["norm.weight"] = torch.ones(10)
    torch.save(sd, tmp_path / "bad.pth")
    with pytest.raises(EncoderWeightsError, match="norm.weight has shape"):
        load_dinov2_weights(other, tmp_path / "bad.pth", None)
    with pytest.raises(EncoderWeightsError, match="not found"):
        DinoWM(dinowm_config("paper"))  # no local weights given


def test_cem_finds_cheaper_plans_than_random_samples():
    torch.manual_seed(0)
    model = registry.get("dinowm").tiny(392, 10).eval()
    z = model.encode(torch.randn(3, 392))
    planner = model.make_planner({"num_samples": 64, "topk": 8, "iterations": 4, "horizon": 2})

    def cost(acts):  # (N, E, H, A)
        zz = z.unsqueeze(0).expand(acts.shape[0], *z.shape)
        for t in range(acts.shape[2]):
            zz = model.next(zz, acts[:, :, t])
        return model.goal_cost(model.newest(zz), model.goal(zz))

    with torch.no_grad():
        mu = planner._cem(z)
        random = (torch.randn(256, 3, 2, 10) * 0.2).clamp(-1, 1)
        assert bool((cost(mu.unsqueeze(0))[0] <= cost(random).median(0).values).all())
    # replan_every: the planner executes its queue before planning again
    planner = model.make_planner({"num_samples": 8, "topk": 2, "iterations": 1, "horizon": 3,
                                  "replan_every": 3})  # fmt: skip
    obs = torch.randn(2, 392)
    a0 = planner.plan(obs, t0=True)
    queued = planner._queue.clone()
    torch.testing.assert_close(planner.plan(obs, t0=False), queued[:, 0])
    assert a0.shape == (2, 10)
    with pytest.raises(ValueError, match="unknown CEM settings"):
        model.make_planner({"elites": 3})


def test_deviations_leave_the_goal_half_out():
    from swaap.metrics import delta_m, residuals

    torch.manual_seed(0)
    model = registry.get("dinowm").tiny(392, 10).eval()
    z = model.encode(torch.randn(5, 392))
    a = torch.rand(5, 10) * 2 - 1
    nz = model.next(z, a)
    shifted = nz.clone()
    shifted[:, model.state_slice().stop :] += 100.0  # the goal half: no deviation
    assert float(residuals(model, z, a, shifted).abs().max()) < 1e-5
    assert delta_m(model, z, a, shifted) < 1e-6


# ---------------------------------------------------------------------------- pretraining
def _tiny_run(tmp_path, **kw):
    base = dict(task="pusht-16", preset="tiny", episodes=6, episode_steps=5, encoder_steps=10,
                predictor_steps=12, agent_steps=8, eval_episodes=2, checkpoint_every=5,
                run_dir=str(tmp_path / "run"))  # fmt: skip
    return DinoWMPretrainConfig(**{**base, **kw})


def test_pretrain_runs_every_phase_and_resumes_identically(tmp_path):
    from swaap.worldmodels.dinowm.trainer import pretrain

    cfg = _tiny_run(tmp_path)
    s = pretrain(cfg, progress=False)
    assert 0 <= s["evaluation"]["success_rate"] <= 1 and "success_rate" in s["random_policy"]
    assert all((tmp_path / "run" / f"{p}.csv").exists() for p in ("encoder", "predictor", "agent"))
    loaded, info = registry.load_checkpoint(s["checkpoint"])
    assert isinstance(loaded, DinoWM) and info["task"] == "pusht-16"
    with pytest.raises(FileExistsError, match="--resume"):
        pretrain(cfg, progress=False)
    with pytest.raises(ValueError, match="different config"):
        pretrain(_tiny_run(tmp_path, predictor_steps=13), resume=True, progress=False)
    # a run stopped after the predictor's checkpoint ends where an uninterrupted one does
    fresh = _tiny_run(tmp_path, run_dir=str(tmp_path / "b"))
    import swaap.worldmodels.dinowm.trainer as tr

    real = tr.train_agent
    calls = {"n": 0}

    def stop(*a, **k):
        calls["n"] += 1
        raise KeyboardInterrupt

    tr.train_agent = stop
    try:
        with pytest.raises(KeyboardInterrupt):
            pretrain(fresh, progress=False)
    finally:
        tr.train_agent = real
    s2 = pretrain(fresh, resume=True, progress=False)
    assert calls["n"] == 1 and s2["sha256"] == s["sha256"]
    with pytest.raises(ValueError, match="unknown Push-T task"):
        _tiny_run(tmp_path, task="pushy")


# ---------------------------------------------------------------------------- the generic code
def test_generic_attack_code_runs_on_dinowm():
    import copy

    from swaap.attacks.stage1 import policy_return_gradient, transition_return_gradient
    from swaap.attacks.stage2 import poison, stage2_config
    from swaap.data.collect import collect_dataset
    from swaap.evaluate import evaluate
    from swaap.finetune import finetune, finetune_config
    from swaap.metrics import model_distance

    torch.manual_seed(0)
    victim = registry.get("dinowm").tiny(392, 10).eval()
    over = {"num_samples": 8, "topk": 2, "iterations": 1, "horizon": 2}
    data = collect_dataset(victim, TASK, 40, seed=0, mpc=True, num_envs=2,
                           planner_overrides=over, progress=False)  # fmt: skip
    data_all = collect_dataset(victim, TASK, 60, seed=50, mpc=False, num_envs=2, progress=False)
    res = evaluate(victim, TASK, episodes=2, seed=0, num_envs=2, planner_overrides=over)
    assert len(res["returns"]) == 2 and 0 <= res["success_rate"] <= 1
    tuned, _ = finetune(victim, data, finetune_config("tiny", epochs=2))
    assert model_distance(victim, tuned, data_all.z, data_all.action) > 0
    g = transition_return_gradient(victim, data.z[:8], data.action[:8], scale=1.0)
    assert len(g) == len(victim.dynamics_parameters()) and all(torch.isfinite(x).all() for x in g)
    assert len(policy_return_gradient(victim, data.z[:8], scale=1.0)) == len(
        victim.policy_parameters()
    )
    target = copy.deepcopy(victim)
    with torch.no_grad():
        for p in target.dynamics_parameters():
            p.add_(0.05 * torch.randn_like(p))
    result = poison(victim, target, data, data_all, stage2_config("tiny", poison_ratio=0.1))
    assert result.budget_used == 4
    half = victim.state_slice().stop
    # poisoned targets move the predicted frame only; the goal half stays the clean one
    torch.testing.assert_close(result.data.next_z[:, half:], data.next_z[:, half:])


def test_the_experiment_runner_runs_on_a_dinowm_victim(tmp_path):
    """``swaap run``'s pipeline, tiny preset, on a DINO-WM checkpoint: every method's row,
    with the success rate, and δ on the predicted frame."""
    from swaap.runner.config import experiment_config
    from swaap.runner.pipeline import run_experiment

    torch.manual_seed(0)
    victim = registry.get("dinowm").tiny(392, 10).eval()
    path = registry.save_checkpoint(tmp_path / "v.pt", victim, TASK)
    cfg = experiment_config(
        "tiny",
        {
            "victim": str(path),
            "task": TASK,
            "methods": ["clean", "dmp", "swaap"],
            "defenses": False,
        },  # fmt: skip
    )
    rows = run_experiment(cfg, tmp_path / "root", progress=False, log=lambda m: None)
    by = {r["method"]: r for r in rows}
    assert {"clean", "dmp", "swaap"} <= set(by)
    assert all(0 <= r["success_rate"] <= 1 for r in rows)
    assert by["swaap"]["delta_d"] > 0 and by["dmp"]["delta_m"] > 0


def test_a_dinowm_run_goes_into_the_zoo(tmp_path):
    from swaap.worldmodels.dinowm.trainer import pretrain
    from swaap.zoo import add_to_zoo, check_entry, manifest

    cfg = _tiny_run(tmp_path)
    pretrain(cfg, progress=False)
    conf = __import__("json").loads((tmp_path / "run" / "config.json").read_text())
    assert conf["command"].startswith("swaap pretrain-dinowm --task pusht-16 --preset tiny")
    zoo = tmp_path / "zoo"
    entry = add_to_zoo(tmp_path / "run", "pusht-tiny", episodes=2, directory=zoo)
    assert entry["task"] == "pusht-16" and "success_rate" in entry["evaluation"]
    assert entry["env_steps"] == 6 * 5 and manifest("pusht-tiny", zoo)["sha256"] == entry["sha256"]
    assert "pusht-tiny" in check_entry("pusht-tiny", zoo)


# ---------------------------------------------------------------------------- history
def test_pusht_history_observations_shift_one_frame_per_step():
    env = PushTEnv("pusht-16-h3", seed=2)
    lay = obs_layout(16, 3)
    assert env.obs_dim == lay["obs"] == 4 * (3 * 256 + 4) + 2 * 10
    o0 = split_obs(env.reset(), 16, 3)
    assert o0["frames"].shape == (3, 3, 16, 16) and o0["actions"].shape == (2, 10)
    np.testing.assert_array_equal(o0["frames"][0], o0["frames"][2])  # the first frame repeated
    assert not o0["actions"].any()
    a = np.full(10, 0.2, np.float32)
    o1 = split_obs(env.step(a)[0], 16, 3)
    np.testing.assert_array_equal(o1["frames"][:2], o0["frames"][1:])
    np.testing.assert_array_equal(o1["actions"][-1], a)
    np.testing.assert_array_equal(o1["goal_frame"], o0["goal_frame"])


def test_dinowm_with_history_is_markov_in_its_window():
    from swaap.worldmodels.dinowm.model import DinoWM

    torch.manual_seed(0)
    cfg = dinowm_config("tiny", image_size=16, encoder_image_size=16, num_hist=3)
    model = DinoWM(cfg).eval()
    env = PushTEnv("pusht-16-h3", seed=1)
    obs = torch.as_tensor(np.stack([env.reset(), env.step(env.rand_act())[0]]))
    z = model.encode(obs)
    assert z.shape == (2, cfg.latent_dim) and model.spec.obs_dim == obs.shape[1]
    a = torch.rand(2, 10) * 2 - 1
    nz = model.next(z, a)
    f0, p0, g0 = model._parts(z)
    f1, p1, g1 = model._parts(nz)
    torch.testing.assert_close(f1[:, :2], f0[:, 1:])  # the window shifts
    torch.testing.assert_close(p1[:, -1], a)
    torch.testing.assert_close(p1[:, :-1], p0[:, 1:])
    torch.testing.assert_close(g1, g0)
    torch.testing.assert_close(model.newest(nz), f1[:, -1])
    # the newest frame depends on the older frames (the predictor sees the whole history)
    z2 = z.clone()
    z2[:, : cfg.frame_latent_dim] += torch.randn(2, cfg.frame_latent_dim)
    assert not torch.allclose(model.newest(model.next(z2, a)), model.newest(nz))
    loss, pred = model.dynamics_loss_and_next(z, a, nz)
    assert float(loss.detach()) < 1e-10 and pred.shape == z.shape
    with pytest.raises(ValueError, match="history"):
        DinoWMPretrainConfig(
            task="pusht-16", preset="tiny", overrides={"num_hist": 3}
        ).model_config()


def test_pretrain_and_attack_code_with_history(tmp_path):
    from swaap.attacks.stage2 import poison, stage2_config
    from swaap.data.collect import collect_dataset
    from swaap.finetune import finetune, finetune_config
    from swaap.worldmodels.dinowm.trainer import pretrain

    s = pretrain(_tiny_run(tmp_path, task="pusht-16-h2"), progress=False)
    victim, _ = registry.load_checkpoint(s["checkpoint"])
    assert victim.cfg.num_hist == 2
    data = collect_dataset(victim, "pusht-16-h2", 30, seed=0, mpc=False, num_envs=2, progress=False)
    tuned, _ = finetune(victim, data, finetune_config("tiny", epochs=1))
    result = poison(victim, tuned, data, data, stage2_config("tiny", poison_ratio=0.1))
    assert result.budget_used == 3
