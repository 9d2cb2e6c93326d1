"""Evaluate a world model in the real environment, episodes run in parallel batches."""

from __future__ import annotations

import numpy as np
import torch

from swaap.data.collect import rollout, to_dataset
from swaap.worldmodels.base import WorldModel


@torch.no_grad()
def evaluate(
    model: WorldModel,
    task: str,
    episodes: int = 10,
    seed: int = 0,
    num_envs: int | None = None,
    mpc: bool = True,
    eval_mode: bool = True,
    progress: bool = False,
    deviation: bool = False,
    reference: WorldModel | None = None,
    planner_overrides: dict | None = None,
    keep_data: bool = False,
    workers: int = 1,
    max_steps: int | None = None,
    resume_dir=None,
) -> dict:
    """Mean, std and per-episode returns of ``model`` acting in ``task``.

    Episode i runs in an environment seeded ``seed + i``. Episodes run in batches of ``num_envs``;
    torch's RNG is forked (the caller's stream is left untouched) and re-seeded with
    ``seed + i0`` at the start of the batch whose first episode is i0, so the same seed and
    ``num_envs`` give identical returns, and any batch can be re-run on its own.
    ``mpc=False`` acts with the policy prior (its mean in eval mode). Each episode's length
    (``episode_lengths``: shorter than the task's where it terminated) and the share of episodes
    that ended in success (``success_rate``: ``info["success"]`` at their last step; always 0
    for DMC, which has no success signal) come with the returns.

    With ``deviation`` (or a ``reference``) the rollout transitions are kept and the result
    also has ``delta_m`` (the deployed model's δ_m on them) and, given the clean ``reference``
    model ψ0, ``delta_m_ref`` on the same transitions; latents use ``model``'s encoder (the
    victim's encoder is frozen during fine-tuning, so it is ψ0's). ``keep_data`` also returns
    those transitions as a :class:`TransitionDataset` under ``data``. ``workers`` and
    ``max_steps`` and ``resume_dir`` (resume an interrupted evaluation at its first
    unfinished batch): see :func:`swaap.data.collect.rollout`."""
    from swaap.metrics import delta_m

    record = deviation or reference is not None or keep_data
    res = rollout(
        model,
        task,
        episodes,
        seed=seed,
        num_envs=num_envs,
        mpc=mpc,
        eval_mode=eval_mode,
        record=record,
        planner_overrides=planner_overrides,
        progress=progress,
        desc=f"eval {task}",
        workers=workers,
        max_steps=max_steps,
        resume_dir=resume_dir,
    )
    arr = np.asarray(res["returns"])
    out = {
        "task": task,
        "episodes": episodes,
        "seed": seed,
        "num_envs": min(episodes, 10) if num_envs is None else num_envs,
        "mpc": mpc,
        "eval_mode": eval_mode,
        "mean": float(arr.mean()),
        "std": float(arr.std()),
        "returns": [float(r) for r in arr],
        "episode_lengths": [int(n) for n in res["lengths"]],
        "success_rate": float(np.mean(res["successes"])),
        "successes": [float(x) for x in res["successes"]],
        "wall_time_s": res["wall_time_s"],
    }
    for k in ("batch_wall_time_s", "resumed_batches"):
        if k in res:
            out[k] = res[k]
    if workers > 1:
        out["workers"] = res.get("workers", 1)
    if max_steps is not None:
        out["max_steps"] = max_steps
    if planner_overrides:
        out["planner_overrides"] = dict(planner_overrides)
    if record:
        d = to_dataset(model, res["transitions"], {})
        out["delta_m"] = delta_m(model, d.z, d.action, d.next_z)
        if reference is not None:
            out["delta_m_ref"] = delta_m(reference, d.z, d.action, d.next_z)
            if model.spec.stochastic and reference.spec.stochastic:  # the appendix's KL forms
                from swaap.attacks.stochastic import delta_m_kl

                out["delta_m_kl"] = delta_m_kl(model, d.z, d.action, d.next_z, reference)
                out["delta_m_ref_kl"] = delta_m_kl(reference, d.z, d.action, d.next_z, reference)
        out["transitions"] = len(d)
        if keep_data:
            out["data"] = d
    return out
