"""`swaap pretrain-wm`: continue a trained agent on a large clean buffer of its own experience.

The paper's victims start from "a world model ψ0 pretrained on 10^6 clean transitions". The zoo v1
agents saw 15k-40k. This collects ``transitions`` transitions with the agent itself (its stochastic
policy prior with ``random_action_prob`` uniform random actions, and a ``mpc_share`` of chunks
acting with MPPI at ``mpc_samples`` samples), then continues training on that buffer with
TD-MPC2's own losses:

- ``train="agent"``: TD-MPC2's full update (consistency over the horizon, reward, value, and the
  policy prior), so Q and π co-adapt with the broader model;
- ``train="dynamics"``: only P_ψ, with the consistency loss on latents of the frozen encoder
  (what the fine-tune itself trains); with ``dynamics="gaussian"`` the victim is first converted
  to Gaussian dynamics (:mod:`.gaussian`) and P_ψ's loss is its NLL: the stochastic victim.

Resumable at every stage: the buffer is written in chunks of ``chunk_episodes`` episodes (each a
checksummed file), and training saves agent, optimisers, RunningScale and RNG states every
``checkpoint_every`` updates. The result is a pretrain-style run directory (config.json,
summary.json, models/final.pt) that ``swaap zoo add`` turns into a zoo entry.

It collects ceil(transitions / episode_length) episodes; in a task whose episodes can end early
(a termination) the buffer then holds fewer than ``transitions`` transitions (the summary's
``buffer_transitions`` says how many).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from swaap.utils.io import (
    atomic_copy,
    atomic_torch_save,
    atomic_write_json,
    git_revision,
    runtime_info,
)

STATE_FORMAT = "swaap-pretrain-wm-state"
CHUNK_FORMAT = "swaap-pretrain-wm-chunk"
TRAIN_MODES = ("agent", "dynamics")
DYNAMICS = ("keep", "gaussian")
SCALE_INITS = ("estimate", "one")
#: what a buffer depends on (with the victim): a run may copy another's chunks where these match
COLLECT_FIELDS = (
    "transitions", "random_action_prob", "mpc_share", "mpc_samples", "chunk_episodes", "num_envs",
    "seed",
)  # fmt: skip


class PretrainWMError(ValueError):
    """Bad input to `swaap pretrain-wm` (one line)."""


@dataclass
class PretrainWMConfig:
    """A `swaap pretrain-wm` run."""

    victim: str = "walker-walk-1"
    """Zoo name or checkpoint of the trained agent to continue."""
    run_dir: str = ""
    """Output folder (buffer chunks, checkpoints, final model); resumable."""
    transitions: int = 1_000_000
    """Clean transitions to collect (the paper's ψ0: 10^6)."""
    random_action_prob: float = 0.03
    """Share of uniform random actions (paper's data: 3%)."""
    mpc_share: float = 0.0
    """Share of buffer chunks collected with MPPI instead of the stochastic prior."""
    mpc_samples: int = 64
    """MPPI samples of the MPC chunks."""
    chunk_episodes: int = 100
    """Episodes per buffer chunk (the unit of resumption while collecting)."""
    num_envs: int = 10
    """Environments stepped together while collecting."""
    seed: int = 100_000
    """Chunk k's episode i is seeded seed + k * chunk_episodes + i (away from evaluation seeds)."""
    train: str = "agent"
    """What learns: ``agent`` (TD-MPC2's full update) or ``dynamics`` (P_ψ only)."""
    dynamics: str = "keep"
    """The dynamics that learn: ``keep`` (the victim's own) or ``gaussian``: first convert a
    deterministic victim into the stochastic one (:mod:`.gaussian`; mean head = its P_ψ0, σ =
    ``std_init``), then train both heads by the NLL of the next latent (needs
    ``train=dynamics``)."""
    std_init: float = 0.02
    """σ of the converted Gaussian dynamics at the start (``dynamics=gaussian``)."""
    updates: int = 10_000
    """Gradient updates on the buffer."""
    batch_size: int | None = None
    """Sub-trajectories per update (default: the agent's, 256)."""
    lr: float | None = None
    """Learning rate (default: the agent's, 3e-4)."""
    scale_init: str = "estimate"
    """TD-MPC2's RunningScale of Q at the start (``train=agent``): ``estimate`` sets it to the
    5–95 percentile range of Q(z, π(z)) on a first batch of the buffer (the zoo's checkpoints do
    not carry the scale of their own training); ``one`` restarts it at 1, as a fresh agent does
    (runs made before this field)."""
    buffer_from: str = ""
    """Another ``pretrain-wm`` run directory to copy buffer chunks from instead of collecting
    them. Its victim (sha256) and collection settings (:data:`COLLECT_FIELDS`) must equal this
    run's; the buffer does not depend on the training settings, so training variants can share
    one collection. Not part of the run's key (the copied chunks are the ones it would collect)."""
    checkpoint_every: int = 500
    """Save a resume checkpoint every this many updates."""
    device: str = "cpu"
    """Torch device."""

    def validate(self) -> PretrainWMConfig:
        if not self.run_dir:
            raise PretrainWMError("--run-dir is required (a folder outside the work tree)")
        for name in ("transitions", "chunk_episodes", "num_envs", "updates", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise PretrainWMError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.random_action_prob <= 1:
            raise PretrainWMError(
                f"random_action_prob must be in [0, 1], got {self.random_action_prob}"
            )
        if not 0 <= self.mpc_share <= 1:
            raise PretrainWMError(f"mpc_share must be in [0, 1], got {self.mpc_share}")
        if self.train not in TRAIN_MODES:
            raise PretrainWMError(f"train must be one of {list(TRAIN_MODES)}, got {self.train!r}")
        if self.dynamics not in DYNAMICS:
            raise PretrainWMError(
                f"dynamics must be one of {list(DYNAMICS)}, got {self.dynamics!r}"
            )
        if self.dynamics == "gaussian" and self.train != "dynamics":
            raise PretrainWMError(
                "dynamics=gaussian trains the Gaussian head by its NLL: it needs train=dynamics, "
                f"got train={self.train!r}"
            )
        if self.scale_init not in SCALE_INITS:
            raise PretrainWMError(
                f"scale_init must be one of {list(SCALE_INITS)}, got {self.scale_init!r}"
            )
        if self.batch_size is not None and self.batch_size < 1:
            raise PretrainWMError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.lr is not None and not self.lr > 0:
            raise PretrainWMError(f"lr must be > 0, got {self.lr}")
        torch.device(self.device)
        return self


def _initial_scale(run_dir: Path) -> float | None:
    p = run_dir / "initial_scale.json"
    return json.loads(p.read_text()).get("initial_scale") if p.exists() else None


def chunk_is_mpc(k: int, share: float) -> bool:
    """Chunk k acts with MPPI: spreads round(share · n) MPC chunks evenly over any n chunks."""
    return math.floor((k + 1) * share) > math.floor(k * share)


def _episodes(transitions: dict[str, np.ndarray], ell: int) -> dict[str, torch.Tensor]:
    """Episode-major recorded transitions -> obs (E, ell+1, O), action (E, ell, A), reward,
    terminated (E, ell) and length (E,): an episode of L < ell steps is zero-padded after L."""
    ids, starts, counts = np.unique(transitions["episode"], return_index=True, return_counts=True)
    e, obs_dim = ids.size, transitions["obs"].shape[1]
    out = {
        "obs": np.zeros((e, ell + 1, obs_dim), dtype=np.float32),
        "action": np.zeros((e, ell, transitions["action"].shape[1]), dtype=np.float32),
        "reward": np.zeros((e, ell), dtype=np.float32),
        "terminated": np.zeros((e, ell), dtype=np.float32),
    }
    for i, (s, n) in enumerate(zip(starts, counts, strict=True)):
        if n > ell or not transitions["done"][s + n - 1]:
            raise RuntimeError(f"episode {ids[i]} has {n} transitions, not a whole episode")
        out["obs"][i, :n] = transitions["obs"][s : s + n]
        out["obs"][i, n] = transitions["next_obs"][s + n - 1]
        out["action"][i, :n] = transitions["action"][s : s + n]
        out["reward"][i, :n] = transitions["reward"][s : s + n]
        out["terminated"][i, :n] = transitions["terminal"][s : s + n]
    return {
        **{k: torch.as_tensor(v) for k, v in out.items()},
        "length": torch.as_tensor(counts, dtype=torch.long),
    }


def _check_buffer_source(cfg: PretrainWMConfig, vsha: str) -> Path:
    """``cfg.buffer_from`` as a path, after checking that its chunks are this run's."""
    src = Path(cfg.buffer_from)
    meta_path = src / "config.json"
    if not meta_path.is_file():
        raise PretrainWMError(f"--buffer-from {src}: not a pretrain-wm run (no config.json)")
    meta = json.loads(meta_path.read_text())
    theirs = meta.get("pretrain_wm_config") or {}
    if meta.get("victim_sha256") != vsha:
        raise PretrainWMError(
            f"--buffer-from {src}: its victim is {str(meta.get('victim_sha256'))[:12]}…, "
            f"this run's is {vsha[:12]}…"
        )
    ours = dataclasses.asdict(cfg)
    differ = [f"{k} {theirs.get(k)!r} (here {ours[k]!r})" for k in COLLECT_FIELDS
              if theirs.get(k) != ours[k]]  # fmt: skip
    if differ:
        raise PretrainWMError(
            f"--buffer-from {src}: its buffer was collected with other settings: "
            + ", ".join(differ)
        )
    return src / "buffer"


def _collect(
    cfg: PretrainWMConfig,
    model,
    task: str,
    run_dir: Path,
    progress: bool,
    source: Path | None = None,
):
    """The buffer: each chunk loaded from ``run_dir/buffer`` when a stopped run wrote it, else
    copied from ``source`` (another run's buffer, checked by :func:`_check_buffer_source`) where
    it has the chunk, else collected and written, and its episodes added as they come (each
    chunk is read or made once). Returns (buffer, stats)."""
    from swaap.data.collect import rollout
    from swaap.envs import episode_length
    from swaap.worldmodels.tdmpc2.buffer import EpisodeBuffer
    from swaap.worldmodels.tdmpc2.planner import sample_overrides

    ell = episode_length(task)
    episodes = -(-cfg.transitions // ell)
    n_chunks = -(-episodes // cfg.chunk_episodes)
    chunk_dir = run_dir / "buffer"
    chunk_dir.mkdir(parents=True, exist_ok=True)
    buffer = EpisodeBuffer(
        episodes * ell, model.cfg.obs_dim, model.cfg.action_dim, episode_length=ell,
        device=cfg.device,
    )  # fmt: skip
    over = sample_overrides(model.cfg, num_samples=cfg.mpc_samples)
    stats = {
        "chunks": n_chunks, "episodes": episodes, "mpc_chunks": 0, "returns": [],
        "collect_wall_time_s": 0.0,
    }  # fmt: skip
    for k in tqdm(range(n_chunks), desc="collect", disable=not progress, unit="chunk"):
        path = chunk_dir / f"chunk-{k:04d}.pt"
        n_ep = min(cfg.chunk_episodes, episodes - k * cfg.chunk_episodes)
        mpc = chunk_is_mpc(k, cfg.mpc_share)
        stats["mpc_chunks"] += int(mpc)
        copied = False
        if not path.exists() and source is not None and (source / path.name).is_file():
            atomic_copy(source / path.name, path)
            stats["copied_chunks"] = stats.get("copied_chunks", 0) + 1
            copied = True
        if path.exists():
            chunk = torch.load(path, weights_only=True, map_location="cpu")
            if chunk.get("format") != CHUNK_FORMAT or int(chunk["episodes"]) != n_ep:
                raise PretrainWMError(f"{path} is not chunk {k} of this run; use another run dir")
            # an earlier process of this run collected it (a copied chunk is another run's time)
            if not copied and "wall_time_s" in chunk:
                stats["collect_wall_time_s"] += float(chunk["wall_time_s"])
            elif not copied:  # a chunk written before chunks kept their time
                n = stats.get("collect_wall_time_unknown_chunks", 0)
                stats["collect_wall_time_unknown_chunks"] = n + 1
        else:
            t_chunk = time.perf_counter()
            res = rollout(
                model,
                task,
                n_ep,
                seed=cfg.seed + k * cfg.chunk_episodes,
                num_envs=min(cfg.num_envs, n_ep),
                mpc=mpc,
                eval_mode=False,  # the stochastic prior (or MPPI's action noise): exploration
                random_action_prob=cfg.random_action_prob,
                record=True,
                planner_overrides=over if mpc else None,
            )
            chunk = {
                "format": CHUNK_FORMAT,
                "chunk": k,
                "episodes": n_ep,
                "policy": "mpc" if mpc else "prior",
                "returns": [float(r) for r in res["returns"]],
                "random_actions": int(res["random_actions"]),
                **_episodes(res["transitions"], ell),
            }
            chunk["wall_time_s"] = time.perf_counter() - t_chunk
            stats["collect_wall_time_s"] += chunk["wall_time_s"]
            atomic_torch_save(chunk, path)
        stats["returns"].extend(chunk["returns"])
        # chunks written before episodes could end early hold whole ell-step episodes only
        lengths = chunk.get("length", torch.full((n_ep,), ell))
        for i in range(n_ep):
            n = int(lengths[i])
            term = chunk["terminated"][i, :n] if "terminated" in chunk else None
            buffer.add(
                chunk["obs"][i, : n + 1], chunk["action"][i, :n], chunk["reward"][i, :n], term
            )
    return buffer, stats


def _dynamics_update(model, opt, params, obs, action, rho: float, clip: float) -> dict:
    """One update of P_ψ alone: TD-MPC2's consistency loss on frozen-encoder latents (a
    stochastic model: its NLL per latent dim at each step, rolling on with the mean)."""
    with torch.no_grad():
        zs = model.encode(obs)
    z = zs[0]
    loss = zs.new_zeros(())
    horizon = action.shape[0]
    for t in range(horizon):
        step_loss, z = model.dynamics_loss_and_next(z, action[t], zs[t + 1])
        loss = loss + step_loss * rho**t
    loss = loss / horizon
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(params, clip)
    opt.step()
    name = "nll" if model.spec.stochastic else "consistency_loss"  # the Gaussian head: its NLL
    return {name: float(loss.detach()), "grad_norm": float(norm)}


def pretrain_wm(cfg: PretrainWMConfig, resume: bool = False, progress: bool = True) -> dict:
    """Collect the buffer, continue training, write models/final.pt; returns the summary."""
    from swaap.envs import parse_task_name
    from swaap.utils.io import check_writable, sha256_file
    from swaap.utils.logging import RunLogger
    from swaap.utils.rundir import key_in, open_run_dir
    from swaap.worldmodels.registry import load_checkpoint, save_checkpoint
    from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent
    from swaap.zoo import manifest, resolve_checkpoint

    cfg.validate()
    run_dir = Path(cfg.run_dir)
    check_writable(run_dir, "--run-dir", directory=True)
    vpath = resolve_checkpoint(cfg.victim)
    vsha = sha256_file(vpath)
    model, info = load_checkpoint(vpath, device=cfg.device)
    task = parse_task_name(info.get("task") or "")
    key = {
        k: v
        for k, v in dataclasses.asdict(cfg).items()
        if k not in ("run_dir", "device", "buffer_from")
    }
    source = _check_buffer_source(cfg, vsha) if cfg.buffer_from else None
    if cfg.scale_init == "one":  # runs started before the scale's estimate resume unchanged
        key.pop("scale_init")
    if cfg.dynamics == "keep":  # runs started before the Gaussian option resume unchanged
        key.pop("dynamics")
        key.pop("std_init")
    meta_path = run_dir / "config.json"
    open_run_dir(  # the rules of swaap.utils.rundir; the victim's sha256 is part of the key
        run_dir,
        kind="pretrain-wm",
        key={**key, "victim_sha256": vsha},
        key_of=key_in("pretrain_wm_config", "victim_sha256"),
        resume=resume,
        error=PretrainWMError,
    )
    base: dict[str, Any] = {}
    try:
        base = manifest(str(cfg.victim))
    except Exception:  # a checkpoint path, not a zoo entry
        base = {}
    argv = sys.argv[1:]
    command = (
        "swaap " + " ".join(argv[argv.index("pretrain-wm") :]) if "pretrain-wm" in argv else ""
    )
    meta = {
        "pretrain_wm_config": key,
        "victim_sha256": vsha,
        "task": task,
        "seed": int(base.get("seed", 0)),
        "git_revision": git_revision(),
        "command": command or f"swaap pretrain-wm {cfg.victim} (library call)",
        "runtime": runtime_info(cfg.device),
    }
    run_dir.mkdir(parents=True, exist_ok=True)
    if not meta_path.exists():
        atomic_write_json(meta, meta_path)
    t0 = time.perf_counter()
    state_path = run_dir / "checkpoints" / "last.pt"
    st = torch.load(state_path, weights_only=True) if state_path.exists() else None
    if st is not None and st.get("format") != STATE_FORMAT:
        raise PretrainWMError(f"{state_path} is not a pretrain-wm checkpoint")
    wall_before = 0.0 if st is None else float(st["wall_time_s"])
    # training time over every process (states written before it was kept: None, and the
    # run's wall time is then this process's plus the stopped ones' as they measured it)
    train_before = 0.0 if st is None else st.get("train_wall_time_s")

    buffer, stats = _collect(cfg, model, task, run_dir, progress, source)
    # the chunks' own collection times, summed over every process of this run (a resumed run
    # loads the chunks an earlier process collected: timing only this process would lose them)
    collect_wall = stats["collect_wall_time_s"]

    if cfg.dynamics == "gaussian":
        from swaap.worldmodels.tdmpc2.gaussian import GaussianDynamicsConfig, from_deterministic

        if model.spec.stochastic:
            raise PretrainWMError(f"{cfg.victim} is already stochastic: use dynamics=keep")
        try:
            gcfg = GaussianDynamicsConfig(std_init=cfg.std_init).validate()
        except ValueError as e:
            raise PretrainWMError(f"std_init: {e}") from e
        model = from_deterministic(model, gcfg).eval()
    agent_cfg = model.cfg
    if cfg.lr is not None:
        agent_cfg = dataclasses.replace(agent_cfg, lr=cfg.lr)
    agent = TDMPC2Agent(agent_cfg, device=cfg.device, model=model)
    batch = cfg.batch_size or agent_cfg.batch_size
    dyn_params = list(model.dynamics_parameters())
    dyn_opt = torch.optim.Adam(dyn_params, lr=agent_cfg.lr)
    step = 0
    if st is not None:
        agent.load_state_dict(st["agent"])
        dyn_opt.load_state_dict(st["dyn_opt"])
        torch.set_rng_state(st["torch_rng"])
        step = int(st["step"])
        del st
    if step == 0:
        torch.manual_seed(cfg.seed)
    logger = RunLogger(run_dir, resume_step=step if step else None)
    t_train = time.perf_counter()

    def train_wall() -> float | None:
        return None if train_before is None else float(train_before) + time.perf_counter() - t_train

    def save(at: int) -> None:
        atomic_torch_save(
            {
                "format": STATE_FORMAT,
                "step": at,
                "agent": agent.state_dict(),
                "dyn_opt": dyn_opt.state_dict(),
                "torch_rng": torch.get_rng_state(),
                "wall_time_s": wall_before + time.perf_counter() - t0,
                **({} if (tw := train_wall()) is None else {"train_wall_time_s": tw}),
            },
            state_path,
        )

    if step == 0:
        if cfg.train == "agent" and cfg.scale_init == "estimate":
            obs, *_ = buffer.sample(batch, agent_cfg.horizon)
            initial_scale = agent.warm_start_scale(obs)
        else:
            initial_scale = float(agent.scale.value)
        atomic_write_json({"initial_scale": initial_scale}, run_dir / "initial_scale.json")
    else:  # a resumed run's scale came back with the agent's state
        initial_scale = _initial_scale(run_dir)
    bar = tqdm(total=cfg.updates, initial=step, desc=f"train ({cfg.train})", disable=not progress)
    rows: list[dict[str, float]] = []
    while step < cfg.updates:
        obs, action, reward, *_ = buffer.sample(batch, agent_cfg.horizon)
        if cfg.train == "agent":
            rows.append(agent.update(obs, action, reward))
        else:
            model.train()
            rows.append(
                _dynamics_update(
                    model,
                    dyn_opt,
                    dyn_params,
                    obs,
                    action,
                    agent_cfg.rho,
                    agent_cfg.grad_clip_norm,
                )  # fmt: skip
            )
            model.eval()
        step += 1
        bar.update(1)
        if step % 100 == 0 or step == cfg.updates:
            logger.log({f"train/{k}": float(np.mean([r[k] for r in rows])) for k in rows[0]}, step)
            rows = []
        if step % cfg.checkpoint_every == 0 or step == cfg.updates:
            save(step)
    bar.close()
    logger.close()
    model.eval()
    tw = train_wall()
    # collection (each chunk's own time) plus training, over every process of the run
    wall = wall_before + time.perf_counter() - t0 if tw is None else collect_wall + tw
    summary = {
        "run_dir": str(run_dir),
        "model": str(run_dir / "models" / "final.pt"),
        "steps": int(base.get("env_steps", 0)) + buffer.num_transitions,
        "wall_time_s": float(base.get("train_wall_time_s", 0.0)) + wall,
        "pretrain_wm": {
            "base": str(cfg.victim),
            "base_sha256": vsha,
            "base_env_steps": int(base.get("env_steps", 0)),
            "buffer_transitions": buffer.num_transitions,
            "buffer_episodes": stats["episodes"],
            "mpc_chunks": stats["mpc_chunks"],
            **(
                {"buffer_from": cfg.buffer_from, "copied_chunks": stats.get("copied_chunks", 0)}
                if cfg.buffer_from
                else {}
            ),  # fmt: skip
            "chunks": stats["chunks"],
            "random_action_prob": cfg.random_action_prob,
            "buffer_return_mean": float(np.mean(stats["returns"])),
            "buffer_return_std": float(np.std(stats["returns"])),
            "train": cfg.train,
            "dynamics": cfg.dynamics,
            "updates": cfg.updates,
            "batch_size": batch,
            "lr": agent_cfg.lr,
            **(
                {"scale_init": cfg.scale_init, "initial_scale": initial_scale}
                if cfg.train == "agent"
                else {}
            ),  # fmt: skip
            "wall_time_s": wall,
            "collect_wall_time_s": collect_wall,
            **(
                {"collect_wall_time_unknown_chunks": stats["collect_wall_time_unknown_chunks"]}
                if "collect_wall_time_unknown_chunks" in stats
                else {}
            ),  # fmt: skip
        },
    }
    save_checkpoint(
        run_dir / "models" / "final.pt", model, task, extra={"pretrain_wm": summary["pretrain_wm"]}
    )
    atomic_write_json(summary, run_dir / "summary.json")
    return summary
