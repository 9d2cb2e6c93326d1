"""Tests for swaap.envs (DMC tasks with TD-MPC2 semantics)."""

import io
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before dm_control is imported (no display here)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from dm_control import suite  # noqa: E402

from swaap.envs import DMC_TASKS, BatchedEnv, make_env, parse_task_name  # noqa: E402
from swaap.envs.dmc import scale_action  # noqa: E402

# §5 of the TD-MPC2 fact sheet: standard obs/action dims per domain (finger-turn differs).
EXPECTED_DIMS = {
    "cheetah": (17, 6),
    "walker": (24, 6),
    "hopper": (15, 4),
    "humanoid": (67, 21),
    "dog": (223, 38),
    "quadruped": (78, 12),
    "cartpole": (5, 1),
    "acrobot": (6, 1),
    "pendulum": (3, 1),
    "reacher": (6, 2),
    "finger-spin": (9, 2),
    "finger-turn": (12, 2),
    "cup": (8, 2),
    "fish": (24, 5),
}


def _expected_dims(name):
    if name.startswith("finger-turn"):
        return EXPECTED_DIMS["finger-turn"]
    if name == "finger-spin":
        return EXPECTED_DIMS["finger-spin"]
    return EXPECTED_DIMS[name.split("-", 1)[0]]


def _rollout(env, n, actions=None):
    obs = [env.reset()]
    rewards = []
    for i in range(n):
        a = env.rand_act() if actions is None else actions[i]
        o, r, _, _, _ = env.step(a)
        obs.append(o)
        rewards.append(r)
    return np.stack(obs), np.asarray(rewards)


def test_task_list():
    assert len(DMC_TASKS) == 28
    assert DMC_TASKS["cup-catch"] == ("ball_in_cup", "catch")
    assert DMC_TASKS["cartpole-swingup-sparse"] == ("cartpole", "swingup_sparse")
    assert DMC_TASKS["finger-turn-hard"] == ("finger", "turn_hard")
    for domain, task in DMC_TASKS.values():
        assert (domain, task) in suite.ALL_TASKS


def test_all_tasks_construct_with_expected_dims():
    for name in DMC_TASKS:
        env = make_env(name, seed=0)
        obs = env.reset()
        assert (env.obs_dim, env.action_dim) == _expected_dims(name), name
        assert obs.shape == (env.obs_dim,) and obs.dtype == np.float32, name
        assert env.episode_length == 500 and env.action_repeat == 2
        o, r, term, trunc, info = env.step(env.rand_act())
        assert o.shape == (env.obs_dim,) and o.dtype == np.float32
        assert isinstance(r, float) and term is False and trunc is False
        assert info == {"t": 1, "success": 0.0}
        env.close()


def test_obs_is_flat_concatenation_in_dict_order():
    env = make_env("fish-swim", seed=3)
    raw = suite.load("fish", "swim", task_kwargs={"random": 3})
    obs = env.reset()
    ts = raw.reset()
    expected = np.concatenate([np.asarray(v).reshape(-1) for v in ts.observation.values()])
    np.testing.assert_array_equal(obs, expected.astype(np.float32))


@pytest.mark.parametrize("name", ["walker-walk", "quadruped-walk"])
def test_action_repeat_sums_rewards_against_raw_env(name):
    seed = 7
    env = make_env(name, seed=seed)
    raw = suite.load(*DMC_TASKS[name], task_kwargs={"random": seed})
    spec = raw.action_spec()
    obs = env.reset()
    ts = raw.reset()
    np.testing.assert_array_equal(
        obs, np.concatenate([v.reshape(-1) for v in ts.observation.values()]).astype(np.float32)
    )
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1.2, 1.2, size=env.action_dim).astype(np.float32)
        obs, r, term, trunc, _ = env.step(a)
        scaled = scale_action(np.clip(a, -1, 1), spec.minimum, spec.maximum)
        r_raw = 0.0
        for _ in range(2):
            ts = raw.step(scaled)
            r_raw += ts.reward
        obs_raw = np.concatenate([v.reshape(-1) for v in ts.observation.values()])
        assert r == pytest.approx(r_raw, abs=1e-12)
        np.testing.assert_array_equal(obs, obs_raw.astype(np.float32))
        assert not term and not trunc


def test_scale_action_mapping():
    lo = np.array([-1.0, -0.8, 0.0, -2.0])
    hi = np.array([1.0, 0.8, 1.1, 4.0])
    np.testing.assert_allclose(scale_action(-np.ones(4), lo, hi), lo)
    np.testing.assert_allclose(scale_action(np.ones(4), lo, hi), hi)
    np.testing.assert_allclose(scale_action(np.zeros(4), lo, hi), (lo + hi) / 2)
    np.testing.assert_allclose(scale_action(np.full(4, 0.5), lo, hi), lo + 0.75 * (hi - lo))


def test_quadruped_nonunit_bounds_reach_physics():
    env = make_env("quadruped-walk", seed=0)
    spec = env.dm_env.action_spec()
    assert not np.allclose(spec.maximum, 1.0)  # has 1.1 / 0.8 bounds
    env.reset()
    env.step(np.ones(env.action_dim, dtype=np.float32))
    np.testing.assert_allclose(env.dm_env.physics.data.ctrl, spec.maximum)
    env.step(-np.ones(env.action_dim, dtype=np.float32))
    np.testing.assert_allclose(env.dm_env.physics.data.ctrl, spec.minimum)
    env.step(np.full(env.action_dim, 5.0, dtype=np.float32))  # clipped to [-1, 1]
    np.testing.assert_allclose(env.dm_env.physics.data.ctrl, spec.maximum)


def test_episode_is_exactly_500_agent_steps():
    env = make_env("cartpole-balance", seed=0)
    env.reset()
    ends = []
    for _ in range(500):
        _, _, term, trunc, info = env.step(env.rand_act())
        assert term is False  # DMC never terminates: the time limit truncates
        ends.append(trunc)
    assert ends[-1] is True and not any(ends[:-1])
    assert info["t"] == 500 and info["success"] == 0.0
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.rand_act())
    env.reset()
    _, _, term, trunc, _ = env.step(env.rand_act())
    assert term is False and trunc is False


def test_step_before_reset_raises():
    env = make_env("pendulum-swingup")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1, dtype=np.float32))


def test_same_seed_identical_different_seed_differs():
    a1, r1 = _rollout(make_env("walker-walk", seed=1), 30)
    a2, r2 = _rollout(make_env("walker-walk", seed=1), 30)
    b, rb = _rollout(make_env("walker-walk", seed=2), 30)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(r1, r2)
    assert not np.array_equal(a1[0], b[0])  # different initial state
    assert not np.array_equal(a1, b)


def test_rand_act_uses_own_rng():
    env = make_env("walker-walk", seed=5)
    np.random.seed(0)
    x = env.rand_act()
    np.random.seed(123)
    env2 = make_env("walker-walk", seed=5)
    np.testing.assert_array_equal(x, env2.rand_act())
    assert x.dtype == np.float32 and x.shape == (6,)
    draws = np.stack([env.rand_act() for _ in range(200)])
    assert draws.min() >= -1 and draws.max() <= 1 and draws.min() < -0.9 and draws.max() > 0.9


def test_parse_task_name():
    assert parse_task_name("walker-walk") == "walker-walk"
    assert parse_task_name("dmc:walker-walk") == "walker-walk"
    assert make_env("dmc:cup-catch").name == "cup-catch"
    with pytest.raises(ValueError) as exc:
        parse_task_name("walker-fly")
    msg = str(exc.value)
    assert "walker-walk" in msg and "dog-run" in msg and "dmc:" in msg
    with pytest.raises(ValueError, match="walker-walk"):
        parse_task_name("mw:walker-walk")
    with pytest.raises(ValueError, match="Known tasks"):
        make_env("walker_walk")


def test_bad_action_shape():
    env = make_env("cheetah-run")
    env.reset()
    for bad in (np.zeros(5), np.zeros((1, 6)), np.zeros(7), np.float32(0.0)):
        with pytest.raises(ValueError, match="shape"):
            env.step(bad)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(6, np.nan))


def test_batched_env_matches_single_envs():
    n, seed, steps = 3, 10, 15
    benv = BatchedEnv("dmc:reacher-easy", n, seed=seed)
    assert benv.num_envs == n and benv.name == "reacher-easy"
    assert (benv.obs_dim, benv.action_dim) == (6, 2)
    assert benv.episode_length == 500 and benv.action_repeat == 2
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(steps, n, 2)).astype(np.float32)
    obs = [benv.reset()]
    assert obs[0].shape == (n, 6) and obs[0].dtype == np.float32
    rewards = []
    for t in range(steps):
        o, r, term, trunc, infos = benv.step(actions[t])
        assert o.shape == (n, 6) and r.shape == (n,)
        for d in (term, trunc):
            assert d.shape == (n,) and d.dtype == bool and not d.any()
        assert len(infos) == n
        obs.append(o)
        rewards.append(r)
    obs, rewards = np.stack(obs), np.stack(rewards)
    for i in range(n):
        o_i, r_i = _rollout(make_env("reacher-easy", seed=seed + i), steps, actions[:, i])
        np.testing.assert_array_equal(obs[:, i], o_i)
        np.testing.assert_array_equal(rewards[:, i], r_i)
    assert benv.rand_act().shape == (n, 2)
    with pytest.raises(ValueError, match="shape"):
        benv.step(np.zeros((n + 1, 2)))


def test_batched_env_finishes_together():
    benv = BatchedEnv("pendulum-swingup", 2, seed=0)
    benv.reset()
    for t in range(500):
        _, _, term, trunc, _ = benv.step(benv.rand_act())
        assert not term.any()
        assert trunc.all() == (t == 499) and trunc.any() == (t == 499)
    assert benv.finished.all()


def _roundtrip(state):
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def test_state_roundtrip_reproduces_rand_act_and_resets():
    env = make_env("walker-walk", seed=4)
    env.reset()
    for _ in range(3):
        env.step(env.rand_act())
    state = _roundtrip(env.get_state())
    acts = [env.rand_act() for _ in range(5)]
    resets = [env.reset() for _ in range(3)]

    fresh = make_env("walker-walk", seed=99)  # different seed, state overrides it
    fresh.set_state(state)
    np.testing.assert_array_equal(np.stack(acts), np.stack([fresh.rand_act() for _ in range(5)]))
    np.testing.assert_array_equal(np.stack(resets), np.stack([fresh.reset() for _ in range(3)]))

    with pytest.raises(ValueError):
        make_env("cheetah-run").set_state(state)


def test_batched_state_roundtrip():
    benv = BatchedEnv("cartpole-swingup", 2, seed=0)
    state = _roundtrip(benv.get_state())
    a, o = benv.rand_act(), benv.reset()
    other = BatchedEnv("cartpole-swingup", 2, seed=50)
    other.set_state(state)
    np.testing.assert_array_equal(a, other.rand_act())
    np.testing.assert_array_equal(o, other.reset())


def test_a_registered_suite_is_found_by_prefix_and_in_turn():
    """A second suite (here a relabelled DMC task with its own episode length) is one
    register_suite call: prefix and bare names resolve, BatchedEnv and collection follow its
    episode length, and unknown prefixes list the registered ones."""
    from swaap.envs import dmc
    from swaap.envs.registry import Suite, episode_length, register_suite, unregister_suite

    class Short(dmc.DMCEnv):
        episode_length = 20

        def __init__(self, name, seed=0):
            super().__init__("cartpole-balance", seed=seed)
            self.name = f"toy:{name}"

    suite = Suite(
        "toy", "a toy suite", lambda: ("short-pole",), lambda bare, seed: Short(bare, seed),
        lambda bare: 20, bare_names=False,
    )  # fmt: skip
    register_suite(suite)
    try:
        assert parse_task_name("toy:short-pole") == "toy:short-pole"
        assert parse_task_name("short-pole") == "toy:short-pole"  # bare: each suite in turn
        assert parse_task_name("dmc:walker-walk") == "walker-walk"
        assert episode_length("short-pole") == 20 and episode_length("walker-walk") == 500
        env = BatchedEnv("toy:short-pole", 2, seed=3)
        try:
            assert env.episode_length == 20 and env.name == "toy:short-pole"
        finally:
            env.close()
        with pytest.raises(
            ValueError, match="known prefixes: dmc:, mw:, myo:, ms:, pusht:, gym:, toy:"
        ):
            parse_task_name("ms2:push-cube")
        with pytest.raises(ValueError, match="short-pole"):
            make_env("toy:long-pole")
    finally:
        unregister_suite("toy")
