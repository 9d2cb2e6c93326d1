"""``swaap pretrain-dinowm``: a DINO-WM victim trained here on Push-T, in resumable phases (the
config: :class:`~swaap.worldmodels.dinowm.config.DinoWMPretrainConfig`).

1. **collect**: trajectories of the env's scripted pusher with Gaussian action noise
   (:meth:`swaap.envs.pusht.PushTEnv.scripted_act`), ``episode_steps`` agent steps each, run past
   successes (DINO-WM's dataset are noisy expert replays of 100-300 env steps; it cannot be
   downloaded here);
2. **encoder** (``patchcnn`` only): the patch CNN trained as an autoencoder on the collected
   frames (pixel MSE through :class:`~swaap.worldmodels.dinowm.layers.PatchDecoder`), then
   frozen; it is not DINOv2;
3. **predictor**: DINO-WM's teacher-forced loss, MSE between the predictor's output and the
   detached encodings of the next frames (visual and proprio dims), AdamW at ``lr`` on the
   predictor and the action and proprio encoders, batches of ``batch_size`` windows of
   ``num_hist`` frames;
4. **agent**: the goal-conditioned surrogate of Stage 1 (TD learning with the model's goal
   reward on real transitions whose goals are frames 1-5 agent steps later in the same
   trajectory, hindsight-style; the policy maximises Q, TD-MPC2-style);
5. **eval**: the CEM victim's success rate on the goal-conditioned task, next to a random
   policy's on the same episodes.

Each phase writes its artifact in the run directory (atomically) and is skipped on ``--resume``
when done; the predictor and agent phases checkpoint every ``checkpoint_every`` updates.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from swaap.utils.io import (
    atomic_torch_save,
    atomic_write_json,
    git_revision,
    runtime_info,
    sha256_file,
)
from swaap.worldmodels.dinowm.checkpoint import save_checkpoint
from swaap.worldmodels.dinowm.config import DinoWMPretrainConfig
from swaap.worldmodels.dinowm.layers import PatchDecoder
from swaap.worldmodels.dinowm.model import DinoWM


# ---------------------------------------------------------------------------- 1. data
def collect(cfg: DinoWMPretrainConfig, progress: bool = True) -> dict[str, torch.Tensor]:
    """Scripted-pusher trajectories: frames uint8 (N, T+1, 3, S, S), proprio (N, T+1, 4),
    actions (N, T, 10) and states (N, T+1, 5)."""
    from swaap.envs.pusht import PushTEnv, split_obs

    env = PushTEnv(
        cfg.task, seed=cfg.seed, episode_length=cfg.episode_steps, terminate_on_success=False
    )
    S, T = env.size, cfg.episode_steps
    frames = np.zeros((cfg.episodes, T + 1, 3, S, S), np.uint8)
    prop = np.zeros((cfg.episodes, T + 1, 4), np.float32)
    acts = np.zeros((cfg.episodes, T, env.action_dim), np.float32)
    states = np.zeros((cfg.episodes, T + 1, 5), np.float64)

    def put(i, t, obs):
        o = split_obs(obs, S)
        f, p = o["frames"][-1], o["proprio"][-1]
        frames[i, t] = np.round((f + 1.0) * 127.5).clip(0, 255).astype(np.uint8)
        prop[i, t] = p
        states[i, t] = env.state()

    for i in tqdm(range(cfg.episodes), desc="collect", disable=not progress, mininterval=2.0):
        put(i, 0, env.reset())
        for t in range(T):
            a = env.scripted_act(cfg.action_noise)
            obs, *_ = env.step(a)
            acts[i, t] = a
            put(i, t + 1, obs)
    env.close()
    return {
        "frames": torch.from_numpy(frames),
        "proprio": torch.from_numpy(prop),
        "actions": torch.from_numpy(acts),
        "states": torch.from_numpy(states),
    }


def _float_frames(u8: torch.Tensor, device) -> torch.Tensor:
    return u8.to(device).float() / 127.5 - 1.0


# ---------------------------------------------------------------------------- 2. encoder
def train_encoder(model: DinoWM, data, steps: int, seed: int, device, progress=True) -> list:
    """The patch CNN as an autoencoder on the collected frames; frozen afterwards."""
    c = model.cfg
    dec = PatchDecoder(c.encoder_image_size, c.patch_size, c.emb_dim).to(device)
    enc = model.encoder.requires_grad_(True)
    opt = torch.optim.AdamW(list(enc.parameters()) + list(dec.parameters()), lr=1e-3)
    frames = data["frames"].reshape(-1, *data["frames"].shape[2:])
    g = torch.Generator().manual_seed(seed)
    log = []
    for step in tqdm(range(steps), desc="encoder", disable=not progress, mininterval=2.0):
        x = _float_frames(frames[torch.randint(len(frames), (64,), generator=g)], device)
        target = (
            F.interpolate(x, size=c.encoder_image_size, mode="bilinear", align_corners=False)
            if x.shape[-1] != c.encoder_image_size
            else x
        )
        loss = F.mse_loss(dec(enc(x)), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 100 == 0 or step == steps - 1:
            log.append({"step": step, "recon_mse": float(loss.detach())})
    enc.requires_grad_(False)
    return log


# ---------------------------------------------------------------------------- 3. predictor
@torch.no_grad()
def cache_visual(model: DinoWM, data, device, chunk: int = 512) -> None:
    """The frozen encoder's tokens of every collected frame, once (``data["visual"]``)."""
    frames = data["frames"]
    flat = frames.reshape(-1, *frames.shape[2:])
    out = [
        model.encoder(_float_frames(flat[i : i + chunk], device)).cpu()
        for i in range(0, len(flat), chunk)
    ]
    data["visual"] = torch.cat(out).reshape(*frames.shape[:2], *out[0].shape[1:])


def _visual(model: DinoWM, data, ep, t, device) -> torch.Tensor:
    if "visual" in data:
        return data["visual"][ep, t].to(device)
    with torch.no_grad():
        frames = _float_frames(data["frames"][ep, t], device)
        lead = frames.shape[:-3]
        return model.encoder(frames.reshape(-1, *frames.shape[-3:])).reshape(
            *lead, -1, model.cfg.emb_dim
        )


def _windows(data, h: int) -> torch.Tensor:
    """(episode, start) of every window of h + 1 frames."""
    n, t1 = data["frames"].shape[:2]
    starts = torch.arange(t1 - h)
    return torch.stack(torch.meshgrid(torch.arange(n), starts, indexing="ij"), -1).reshape(-1, 2)


def predictor_loss(model: DinoWM, data, idx: torch.Tensor, device) -> torch.Tensor:
    """DINO-WM's teacher-forced loss on windows ``idx`` (B, 2) of num_hist + 1 frames."""
    h = model.cfg.num_hist
    ep, st = idx[:, 0:1], idx[:, 1:2] + torch.arange(h + 1)
    prop = data["proprio"][ep, st].to(device)
    acts = data["actions"][ep, st[:, :h]].to(device)  # (B, h, A)
    # the proprio encoder is trained here, frozen afterwards
    tok = model.frame_tokens(_visual(model, data, ep, st, device), prop)
    pred = model.predict_frames(tok[:, :h], acts)
    return F.mse_loss(pred, tok[:, 1:].detach())


# ---------------------------------------------------------------------------- 4. agent
def _goal_batch(model: DinoWM, data, g: torch.Generator, batch: int, device):
    """(z, a, z') with goals 1-5 agent steps later in the same trajectory."""
    n, t1 = data["frames"].shape[:2]
    ep = torch.randint(n, (batch,), generator=g)
    t = torch.randint(t1 - 1, (batch,), generator=g)
    gt = (t + torch.randint(1, 6, (batch,), generator=g)).clamp(max=t1 - 1)
    with torch.no_grad():

        def frame(tt):
            e = ep if tt.dim() == 1 else ep.unsqueeze(-1)
            prop = data["proprio"][e, tt].to(device)
            return model.frame_tokens(_visual(model, data, e, tt, device), prop).flatten(-2)

        def window(tt):
            """The latent of the history window ending at frame tt (before a trajectory's
            start: its first frame repeated, zero actions, as the env pads)."""
            h = model.cfg.num_hist
            idx = tt.unsqueeze(-1) - torch.arange(h - 1, -1, -1)  # (B, h), oldest first
            frames = frame(idx.clamp(min=0))
            acts = data["actions"][ep.unsqueeze(-1), idx[:, :-1].clamp(min=0)].to(device)
            acts = acts * (idx[:, :-1] >= 0).unsqueeze(-1).to(acts.device)
            return frames, acts

        (f0, p0), (f1, p1), goal = window(t), window(t + 1), frame(gt)
    a = data["actions"][ep, t].to(device)
    return model._join(f0, p0, goal), a, model._join(f1, p1, goal)


def train_agent(
    model: DinoWM,
    data,
    steps: int,
    seed: int,
    device,
    progress=True,
    start=0,
    state=None,
    on_checkpoint=None,
    every=2000,
) -> list:
    """The surrogate goal-conditioned agent: TD(0) on real transitions with the model's goal
    reward, the policy maximising Q / S (Stage 1 reuses exactly these losses)."""
    c = model.cfg
    q_opt = torch.optim.Adam(model.value_parameters(), lr=c.agent_lr)
    pi_opt = torch.optim.Adam(model.policy_parameters(), lr=c.agent_lr)
    g = torch.Generator().manual_seed(seed + 1)
    if state is not None:
        q_opt.load_state_dict(state["q_opt"])
        pi_opt.load_state_dict(state["pi_opt"])
        g.set_state(state["gen"])
        torch.set_rng_state(state["torch_rng"])
    log = []
    for step in tqdm(
        range(start, steps),
        desc="agent",
        disable=not progress,
        initial=start,
        total=steps,
        mininterval=2.0,
    ):
        z, a, z1 = _goal_batch(model, data, g, 256, device)
        with torch.no_grad():
            r = model.reward(z, a)
            a1, _ = model.pi(z1)
            target = r + c.discount * model.Q(z1, a1, return_type="min", target=True)
        td = model.td_loss(z, a, target)
        q_opt.zero_grad(set_to_none=True)
        td.backward()
        torch.nn.utils.clip_grad_norm_(model.value_parameters(), c.grad_clip_norm)
        q_opt.step()
        scale = model.value_scale(target)
        obj = model.policy_objective(z, scale)
        pi_opt.zero_grad(set_to_none=True)
        (-obj).backward()
        torch.nn.utils.clip_grad_norm_(model.policy_parameters(), c.grad_clip_norm)
        pi_opt.step()
        model.update_targets()
        if step % 100 == 0 or step == steps - 1:
            log.append(
                {
                    "step": step,
                    "td_loss": float(td.detach()),
                    "policy_objective": float(obj.detach()),
                    "reward": float(r.mean()),
                }
            )
        if on_checkpoint is not None and (step + 1) % every == 0 and step + 1 < steps:
            on_checkpoint(
                step + 1,
                {
                    "q_opt": q_opt.state_dict(),
                    "pi_opt": pi_opt.state_dict(),
                    "gen": g.get_state(),
                    "torch_rng": torch.get_rng_state(),
                },
                log,
            )
    return log


# ---------------------------------------------------------------------------- the run
def _run_dir(cfg: DinoWMPretrainConfig) -> Path:
    if cfg.run_dir:
        return Path(cfg.run_dir)
    return Path("runs/pretrain-dinowm") / f"{cfg.task}__{cfg.preset}__seed{cfg.seed}"


def train_command(cfg: DinoWMPretrainConfig) -> str:
    """The ``swaap pretrain-dinowm`` command line of ``cfg``."""
    parts = ["swaap pretrain-dinowm"]
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.name in ("run_dir", "device", "overrides") or v == f.default:
            continue
        parts.append(f"--{f.name.replace('_', '-')} {v}")
    parts += [f"--set {k}={v}" for k, v in sorted(cfg.overrides.items())]
    return " ".join(parts)


def _config_dict(cfg: DinoWMPretrainConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d.pop("run_dir")
    d.pop("device")
    d.pop("checkpoint_every")
    return d


def pretrain(cfg: DinoWMPretrainConfig, resume: bool = False, progress: bool = True) -> dict:
    """Run (or resume) every phase; returns the summary written to ``summary.json``."""
    out = _run_dir(cfg)
    conf_path = out / "config.json"
    if conf_path.exists() and not resume:
        raise FileExistsError(f"{out} already holds a run: pass --resume or another --run-dir")
    if resume and conf_path.exists():
        old = json.loads(conf_path.read_text())
        old = old.get("pretrain_config", old)  # (early runs stored the dict alone)
        new = _config_dict(cfg)
        if old != new:
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise ValueError(f"{out}: --resume with a different config (fields {diff})")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(
        {
            "backbone": "dinowm",
            "task": cfg.task,
            "seed": cfg.seed,
            "git_revision": git_revision(),
            "command": train_command(cfg),
            "pretrain_config": _config_dict(cfg),
        },
        conf_path,
    )
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    timings: dict[str, float] = {}
    summary_path = out / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}

    # 1. data
    data_path = out / "data.pt"
    if not data_path.exists():
        t = time.time()
        atomic_torch_save(collect(cfg, progress), data_path)
        timings["collect_s"] = time.time() - t
    data = torch.load(data_path, weights_only=True)

    # 2-3. model: encoder, then predictor (resumable)
    mcfg = cfg.model_config()
    model = DinoWM(mcfg).to(device)
    enc_path = out / "encoder.pt"
    if mcfg.encoder == "patchcnn":
        if not enc_path.exists():
            t = time.time()
            log = train_encoder(model, data, cfg.encoder_steps, cfg.seed, device, progress)
            atomic_torch_save({"encoder": model.encoder.state_dict(), "log": log}, enc_path)
            timings["encoder_s"] = time.time() - t
        model.encoder.load_state_dict(torch.load(enc_path, weights_only=True)["encoder"])
    model.encoder.requires_grad_(False)
    cache_visual(model, data, device)

    pred_ck = out / "predictor-resume.pt"
    pred_done = out / "predictor.pt"
    params = model.dynamics_parameters() + list(model.proprio_enc.parameters())
    if not pred_done.exists():
        model.proprio_enc.requires_grad_(True)
        opt = torch.optim.AdamW(params, lr=mcfg.lr)
        g = torch.Generator().manual_seed(cfg.seed + 2)
        torch.manual_seed(cfg.seed + 2)  # dropout: one stream whether resumed or not
        start, log = 0, []
        if pred_ck.exists():
            st = torch.load(pred_ck, weights_only=True)
            model.load_state_dict(st["model"])
            opt.load_state_dict(st["opt"])
            g.set_state(st["gen"])
            torch.set_rng_state(st["torch_rng"])
            start, log = st["step"], st["log"]
        wins = _windows(data, mcfg.num_hist)
        t = time.time()
        model.train()
        for step in tqdm(
            range(start, cfg.predictor_steps),
            desc="predictor",
            initial=start,
            total=cfg.predictor_steps,
            disable=not progress,
            mininterval=2.0,
        ):
            idx = wins[torch.randint(len(wins), (mcfg.batch_size,), generator=g)]
            loss = predictor_loss(model, data, idx, device)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step % 100 == 0 or step == cfg.predictor_steps - 1:
                log.append({"step": step, "loss": float(loss.detach())})
            if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.predictor_steps:
                atomic_torch_save(
                    {
                        "model": model.state_dict(),
                        "opt": opt.state_dict(),
                        "gen": g.get_state(),
                        "torch_rng": torch.get_rng_state(),
                        "step": step + 1,
                        "log": log,
                    },
                    pred_ck,
                )
        model.eval()
        model.proprio_enc.requires_grad_(False)
        atomic_torch_save({"model": model.state_dict(), "log": log}, pred_done)
        timings["predictor_s"] = time.time() - t
        pred_ck.unlink(missing_ok=True)
    model.load_state_dict(torch.load(pred_done, weights_only=True)["model"])
    model.proprio_enc.requires_grad_(False)

    # 4. the surrogate agent (resumable)
    agent_done, agent_ck = out / "agent.pt", out / "agent-resume.pt"
    if not agent_done.exists():
        torch.manual_seed(cfg.seed + 3)  # the policy's samples: one stream, resumed or not
        start, state, prev = 0, None, []
        if agent_ck.exists():
            st = torch.load(agent_ck, weights_only=True)
            model.load_state_dict(st["model"])
            start, state, prev = st["step"], st["state"], st["log"]

        def save_ck(step, opt_state, log):
            atomic_torch_save(
                {"model": model.state_dict(), "step": step, "state": opt_state, "log": prev + log},
                agent_ck,
            )

        t = time.time()
        log = train_agent(
            model,
            data,
            cfg.agent_steps,
            cfg.seed,
            device,
            progress,
            start,
            state,
            save_ck,
            cfg.checkpoint_every,
        )
        atomic_torch_save({"model": model.state_dict(), "log": prev + log}, agent_done)
        timings["agent_s"] = time.time() - t
        agent_ck.unlink(missing_ok=True)
    model.load_state_dict(torch.load(agent_done, weights_only=True)["model"])
    model.eval()
    (out / "models").mkdir(exist_ok=True)
    ck = save_checkpoint(out / "models" / "final.pt", model, cfg.task, extra={"seed": cfg.seed})

    # 5. evaluation: CEM victim and a random policy on the same goal-conditioned episodes
    if "evaluation" not in summary:
        t = time.time()
        summary["evaluation"] = evaluate_success(
            model, cfg.task, cfg.eval_episodes, cfg.eval_seed, progress=progress
        )
        summary["random_policy"] = random_success(cfg.task, cfg.eval_episodes, cfg.eval_seed)
        timings["eval_s"] = time.time() - t
    summary.update(
        task=cfg.task,
        checkpoint=str(ck),
        sha256=sha256_file(ck),
        data={
            "episodes": cfg.episodes,
            "episode_steps": cfg.episode_steps,
            "transitions": cfg.episodes * cfg.episode_steps,
            "policy": "scripted pusher",
            "action_noise": cfg.action_noise,
        },
        runtime=runtime_info(device),
        timings={**summary.get("timings", {}), **timings},
    )
    # what `swaap zoo add` reads: agent steps of data and the wall time of every phase
    summary["steps"] = cfg.episodes * cfg.episode_steps
    summary["wall_time_s"] = float(sum(summary["timings"].values()))
    atomic_write_json(summary, summary_path)
    write_logs(out)
    return summary


def write_logs(run_dir: str | Path) -> list[Path]:
    """Each finished phase's loss log as CSV (``encoder.csv``, ``predictor.csv``,
    ``agent.csv``), from the phase files of a run directory."""
    import csv
    import io

    from swaap.utils.io import atomic_write_text

    run_dir, written = Path(run_dir), []
    for phase in ("encoder", "predictor", "agent"):
        path = run_dir / f"{phase}.pt"
        if not path.exists():
            continue
        log = torch.load(path, map_location="cpu", weights_only=True).get("log") or []
        if not log:
            continue
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(log[0]))
        w.writeheader()
        w.writerows(log)
        written.append(atomic_write_text(buf.getvalue(), run_dir / f"{phase}.csv"))
    return written


def evaluate_success(
    model: DinoWM,
    task: str,
    episodes: int,
    seed: int,
    progress=False,
    planner_overrides: dict | None = None,
    num_envs: int = 10,
) -> dict:
    """The CEM victim on ``episodes`` goal-conditioned episodes (swaap's generic evaluate)."""
    from swaap.evaluate import evaluate

    res = evaluate(
        model,
        task,
        episodes=episodes,
        seed=seed,
        num_envs=num_envs,
        planner_overrides=planner_overrides,
        progress=progress,
    )
    return {
        "episodes": episodes,
        "seed": seed,
        "success_rate": res["success_rate"],
        "returns": res["returns"],
    }


def random_success(task: str, episodes: int, seed: int) -> dict:
    """Uniform random actions on the same episodes (episode i seeded seed + i)."""
    from swaap.envs import make_env

    wins = []
    for i in range(episodes):
        env = make_env(task, seed=seed + i)
        env.reset()
        info: dict = {"success": 0.0}
        for _ in range(env.episode_length):
            _, _, term, trunc, info = env.step(env.rand_act())
            if term or trunc:
                break
        wins.append(info["success"])
        env.close()
    return {"episodes": episodes, "seed": seed, "success_rate": float(np.mean(wins))}
