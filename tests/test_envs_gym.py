"""The gym: suite (any Gymnasium env), and episodes that end early (a Gymnasium env that
terminates) through BatchedEnv, collection, evaluation, the replay buffer and online training."""

from __future__ import annotations

import copy
import sys

import numpy as np
import pytest
import torch

from swaap.envs import BatchedEnv, discount, episode_length, make_env, parse_task_name

gym = pytest.importorskip("gymnasium")

EARLY_ID = "SwaapEarlyEnd-v0"
EARLY_LIMIT = 12


class EarlyEnd(gym.Env):
    """Moves a point by the action (bounds [-2, 2]); the episode terminates, with success,
    after a seed-dependent 3..8 steps, so episodes have different lengths below the limit."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self.action_space = gym.spaces.Box(-2.0, 2.0, (2,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self._end = int(self.np_random.integers(3, 9))
        self._k, self._x = 0, self.np_random.normal(size=2)
        return self._obs(), {}

    def _obs(self):
        return np.array([*self._x, self._k], dtype=np.float64)

    def step(self, action):
        self._k += 1
        self._x = self._x + action
        done = self._k >= self._end
        return self._obs(), float(action[0]), done, False, {"is_success": done}


if EARLY_ID not in gym.envs.registry:
    gym.register(id=EARLY_ID, entry_point=EarlyEnd, max_episode_steps=EARLY_LIMIT)
EARLY = f"gym:{EARLY_ID}"


def test_gym_names_and_lengths():
    assert parse_task_name("gym:Pendulum-v1") == "gym:Pendulum-v1"
    assert episode_length("gym:Pendulum-v1") == 200 and episode_length(EARLY) == EARLY_LIMIT
    assert discount(EARLY) == pytest.approx(0.95)  # TD-MPC2's heuristic, clipped
    env = make_env("gym:gymnasium.envs.classic_control:Pendulum-v1")  # Gymnasium's module:id
    assert env.obs_dim == 3 and env.action_dim == 1
    with pytest.raises(ValueError, match="Known tasks"):
        make_env("Pendulum-v1")  # Gymnasium ids carry the prefix
    with pytest.raises(ValueError, match="Unknown task 'gym:Nope-v0'"):
        make_env("gym:Nope-v0")
    with pytest.raises(ValueError, match="Discrete action space"):
        make_env("gym:CartPole-v1")


def test_gym_actions_are_rescaled_from_unit_box():
    env = make_env("gym:Pendulum-v1", seed=3)
    raw = gym.make("Pendulum-v1")
    np.testing.assert_array_equal(env.reset(), raw.reset(seed=3)[0].astype(np.float32))
    for a in (1.0, -1.0, 0.5, 3.0):  # 3.0 is clipped to 1 -> torque 2
        obs, r, *_ = env.step(np.array([a], dtype=np.float32))
        raw_obs, raw_r, *_ = raw.step(np.array([2.0 * min(a, 1.0)], dtype=np.float32))
        np.testing.assert_array_equal(obs, raw_obs.astype(np.float32))
        assert r == pytest.approx(float(raw_r))


def test_gym_early_termination_and_success():
    env = make_env(EARLY, seed=0)
    lengths = set()
    for _ in range(6):
        env.reset()
        for _ in range(EARLY_LIMIT):
            obs, r, term, trunc, info = env.step(np.array([0.5, 0.0], dtype=np.float32))
            assert r == pytest.approx(1.0)  # 0.5 in [-1, 1] is 1.0 in [-2, 2]
            if term or trunc:
                break
        assert term and not trunc and info["success"] == 1.0 and 3 <= info["t"] <= 8
        lengths.add(info["t"])
    assert len(lengths) > 1


def test_gym_missing_is_one_clear_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # `import gymnasium` fails
    with pytest.raises(ValueError, match=r"pip install 'swaap\[gym\]'"):
        make_env("gym:Pendulum-v1")


def test_batched_env_stops_copies_that_ended():
    benv = BatchedEnv(EARLY, 3, seed=0)
    benv.reset()
    ends = np.full(3, -1)
    for t in range(EARLY_LIMIT):
        before = benv._last_obs.copy()
        was = benv.finished.copy()
        obs, r, term, trunc, infos = benv.step(np.full((3, 2), 0.5, dtype=np.float32))
        np.testing.assert_array_equal(obs[was], before[was])  # not stepped again
        assert (r[was] == 0).all() and not term[was].any() and not trunc[was].any()
        assert all(infos[i] == {"finished": True} for i in np.flatnonzero(was))
        ends[term] = t + 1
        if benv.finished.all():
            break
    assert benv.finished.all() and len(set(ends)) > 1, ends


# ------------------------------------------------------------------ collection and evaluation
@pytest.fixture(scope="module")
def early_model():
    from swaap.worldmodels.tdmpc2.config import make_config
    from swaap.worldmodels.tdmpc2.model import TDMPC2Model

    torch.manual_seed(0)
    return TDMPC2Model(make_config(3, 2, preset="tiny", episode_length=EARLY_LIMIT))


def test_collect_and_evaluate_episodes_that_end_early(early_model):
    from swaap.data.collect import collect_dataset
    from swaap.evaluate import evaluate

    d = collect_dataset(early_model, EARLY, 60, seed=1, mpc=False, num_envs=4, progress=False)
    assert len(d) == 60 and d.meta["task"] == EARLY
    lengths = d.meta["episode_lengths"]
    assert d.meta["episodes"] == len(lengths) and max(lengths) < EARLY_LIMIT
    assert sum(lengths) >= 60  # more episodes followed the first ceil(60 / 12) = 5
    # every whole episode ends in one done, which is a termination, at its last step
    for e in torch.unique(d.episode)[:-1]:
        m = d.episode == e
        assert d.done[m].sum() == 1 and d.done[m][-1] and d.terminal[m][-1]
        assert int(d.step[m].max()) + 1 == lengths[int(e)]
    assert (d.terminal <= d.done).all()
    succ = d.successor_index()
    ok = succ >= 0
    assert (d.episode[succ[ok]] == d.episode[ok]).all() and not (ok & d.done).any()

    r = evaluate(early_model, EARLY, episodes=5, seed=0, mpc=False, num_envs=3, keep_data=True)
    assert len(r["episode_lengths"]) == 5 and max(r["episode_lengths"]) < EARLY_LIMIT
    assert r["success_rate"] == 1.0  # every episode terminates with success
    assert r["transitions"] == sum(r["episode_lengths"])
    again = evaluate(early_model, EARLY, episodes=5, seed=0, mpc=False, num_envs=3)
    assert again["returns"] == r["returns"]


def test_stage1_rollouts_and_trajectory_consistent_poisoning_on_episodes_that_end_early(
    early_model,
):
    """Stage 1's real rollouts stop each env at its episode's end; trajectory-consistent Stage 2
    never selects an episode's last transition and keeps s_{t+1} shared by t and t + 1."""
    from swaap.attacks.stage1 import real_rollouts, stage1_config
    from swaap.attacks.stage2 import poison, stage2_config
    from swaap.data.collect import collect_dataset

    cfg = stage1_config("tiny", actor="prior")
    rows = real_rollouts(early_model, EARLY, EARLY_LIMIT, 4, seed=2, cfg=cfg)
    n = len(rows["z"])
    assert 4 * 3 <= n <= 4 * 8 < 4 * EARLY_LIMIT  # each env's episode ends after 3..8 steps
    assert all(len(v) == n for v in rows.values())

    D = collect_dataset(early_model, EARLY, 60, seed=1, mpc=False, num_envs=4, progress=False)
    Dall = collect_dataset(early_model, EARLY, 60, seed=5, mpc=False, num_envs=4, progress=False)
    target = copy.deepcopy(early_model)
    with torch.no_grad():
        for p in target.dynamics_parameters():
            p.add_(0.05 * torch.randn_like(p))
    scfg = stage2_config("tiny", poison_ratio=0.2, trajectory_consistent=True, poison_steps=10)
    r = poison(early_model, target, D, Dall, scfg)
    succ = D.successor_index()
    assert not bool(D.done[r.indices].any())  # an episode's last transition has no successor
    has = succ >= 0
    assert torch.equal(r.data.next_z[has], r.data.z[succ[has]])
    assert int(r.data.poisoned.sum()) == r.budget_used <= r.budget


# ------------------------------------------------------------------------- the replay buffer
def _episode(e, n, obs_dim=2):
    """Episode e of n steps whose entries say where they came from: obs = (e, t)."""
    obs = torch.stack([torch.full((n + 1,), float(e)), torch.arange(n + 1.0)], 1)
    term = torch.zeros(n)
    term[-1] = 1.0
    return obs[:, :obs_dim], torch.ones(n, 1) * e, torch.arange(n, dtype=torch.float32), term


def test_buffer_slices_never_cross_an_episode_end():
    from swaap.worldmodels.tdmpc2.buffer import EpisodeBuffer

    ell, h = 10, 3
    lengths = [10, 2, 7, 3, 10, 5, 1, 4]  # 2 and 1 are shorter than a slice: never sampled
    buf = EpisodeBuffer(6 * ell, 2, 1, ell)  # 6 episodes: the first two are overwritten
    for e, n in enumerate(lengths):
        buf.add(*_episode(e, n))
    assert len(buf) == 6 and buf.num_transitions == 7 + 3 + 10 + 5 + 1 + 4
    obs, action, reward, term = buf.sample(4096, h, torch.Generator().manual_seed(0))
    ep, t = obs[..., 0], obs[..., 1]
    assert (ep == ep[0]).all() and (t == t[0] + torch.arange(h + 1.0).unsqueeze(1)).all()
    n_of = torch.tensor([lengths[int(e)] for e in ep[0]], dtype=torch.float32)
    assert (t[-1] <= n_of).all()  # the last entry is at most the episode's final observation
    assert set(ep[0].long().tolist()) == {2, 3, 4, 5, 7}  # stored, with >= 3 steps
    assert (action[..., 0] == ep[:-1]).all() and (reward[..., 0] == t[:-1]).all()
    np.testing.assert_array_equal(term[..., 0], (t[:-1] == n_of - 1).float())
    # the state round trip keeps the lengths; one saved before lengths existed reads as full
    other = EpisodeBuffer(6 * ell, 2, 1, ell)
    other.load_state_dict(buf.state_dict())
    assert other.num_transitions == buf.num_transitions
    full = EpisodeBuffer(2 * ell, 2, 1, ell)
    full.add(*_episode(0, ell))
    old = {k: v for k, v in full.state_dict().items() if k != "length"}
    restored = EpisodeBuffer(2 * ell, 2, 1, ell)
    restored.load_state_dict(old)
    assert restored.num_transitions == ell


def test_buffer_refuses_bad_episodes_and_unsampleable_ones():
    from swaap.worldmodels.tdmpc2.buffer import EpisodeBuffer

    buf = EpisodeBuffer(40, 2, 1, 10)
    with pytest.raises(ValueError, match="1 <= L <= 10"):
        buf.add(*_episode(0, 11))
    obs, a, r, _ = _episode(0, 4)
    with pytest.raises(ValueError, match="L\\+1 observations"):
        buf.add(obs[:4], a, r)
    buf.add(*_episode(0, 2))
    with pytest.raises(RuntimeError, match="no stored episode has the 3 steps"):
        buf.sample(8, 3)


# --------------------------------------------------------------------------- online training
def _pretrain_cfg(run_dir, **over):
    from swaap.worldmodels.tdmpc2.trainer import PretrainConfig

    return PretrainConfig(
        task=EARLY, model_size="tiny", preset="tiny", steps=60, seed=0, mpc=False,
        seed_steps=30, eval_every=0, eval_episodes=2, eval_mpc=False, checkpoint_every=25,
        run_dir=str(run_dir), **over,
    )  # fmt: skip


def test_pretrain_on_episodes_that_end_early(tmp_path):
    from swaap.worldmodels.tdmpc2.trainer import pretrain

    with pytest.raises(ValueError, match="not episodic"):
        pretrain(_pretrain_cfg(tmp_path / "plain"), progress=False)
    out = pretrain(
        _pretrain_cfg(tmp_path / "episodic", agent_overrides={"episodic": True}), progress=False
    )
    assert out["steps"] >= 60 and max(out["final_eval"]["episode_lengths"]) < EARLY_LIMIT
    state = torch.load(tmp_path / "episodic" / "checkpoints" / "last.pt", weights_only=True)
    buf = state["buffer"]
    n = buf["length"]
    assert int(n.sum()) == out["steps"] and int(n.max()) < EARLY_LIMIT and len(set(n.tolist())) > 1
    for i, k in enumerate(n.tolist()):  # the termination flag sits at each episode's last step
        assert buf["terminated"][i, k - 1] == 1 and buf["terminated"][i].sum() == 1


def test_cli_evaluate_reports_success_and_episode_lengths(early_model, tmp_path, capsys):
    from swaap.cli import main
    from swaap.worldmodels.registry import save_checkpoint

    save_checkpoint(tmp_path / "m.pt", early_model, EARLY)
    assert main(["evaluate", str(tmp_path / "m.pt"), "--policy", "--episodes", "3"]) == 0
    out = capsys.readouterr().out
    assert "success rate 1.00" in out and f"limit {EARLY_LIMIT}" in out
