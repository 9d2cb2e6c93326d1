"""Sweeps over victims × seeds × α × r_p × any fields (``sweep.grid``) as Ray tasks (local by
default, or an existing cluster).

Each trial is one :func:`swaap.runner.pipeline.run_experiment`; finished stages are shared and
skipped, so a re-run redoes only what failed or never ran. A failed trial is retried up to
``sweep.max_retries`` times and reported, the others go on; a trial whose worker process or node
dies is resubmitted by Ray (up to 3 times) and then counts as a failed attempt. Results are
collected as trials finish, not in grid order.

A cluster on one machine (tests, a workstation) must keep its traffic on loopback: start every
node with ``--node-ip-address 127.0.0.1``::

    python -m swaap.runner.ray_node start --head --port 6390 --num-cpus 2
    python -m swaap.runner.ray_node start --address 127.0.0.1:6390 --num-cpus 2   # more nodes
    swaap run configs/main-cpu.yaml --sweep --address 127.0.0.1:6390 --root ~/swaap-work/main
    ray stop

(:mod:`swaap.runner.ray_node`: plain ``ray start`` moves a 127.0.0.1 node to the machine's
network address and listens on every interface). Across machines, use ``ray start``.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import traceback
from pathlib import Path
from typing import Any

from swaap.runner.config import ConfigError, ExperimentConfig, for_victim, with_fields

__all__ = ["trials", "run_sweep"]


def trials(cfg: ExperimentConfig) -> list[ExperimentConfig]:
    """The grid of ``cfg.sweep`` as experiment configs (empty axes keep the experiment's value;
    each combination of ``sweep.grid`` is its own experiment name), seed by seed: every victim
    and cell of the first seed, then of the second, ... (Ray starts them in this order, so a grid
    stopped part-way has its lowest seeds on every victim and cell)."""
    sw = cfg.sweep
    victims = sw.victims or [cfg.victim]
    alphas = [[a] for a in sw.alphas] if sw.alphas else [cfg.alphas]
    ratios = sw.poison_ratios or [cfg.poison_ratio]
    paths = list(sw.grid)
    cells = [dict(zip(paths, c, strict=True)) for c in itertools.product(*sw.grid.values())]
    # each victim's own config first: a `finetune: victim` takes that victim's record, then the
    # fields set for that victim alone
    unknown = sorted(set(sw.victim_fields) - set(victims))
    if unknown:
        raise ConfigError(
            f"sweep.victim_fields names {unknown}, which are not victims of the sweep {victims}"
        )
    per_victim = {}
    for v in victims:
        per_victim[v] = for_victim(cfg, v)
        if sw.victim_fields.get(v):
            per_victim[v] = with_fields(per_victim[v], sw.victim_fields[v])
    out = []
    for fields in cells:
        label = ", ".join(f"{k}={x}" for k, x in fields.items())
        for v in victims:
            base = per_victim[v]
            if fields:  # the cell's config once per victim, not once per seed, α and r_p
                base = with_fields(dataclasses.replace(base, name=f"{cfg.name}[{label}]"), fields)
            for s, a, r in itertools.product(sw.seeds, alphas, ratios):
                out.append(dataclasses.replace(base, seed=s, alphas=a, poison_ratio=r).validate())
    order = {s: i for i, s in enumerate(sw.seeds)}
    return sorted(out, key=lambda c: order.get(c.seed, -1))  # stable: victims, cells, α, r_p


def _run_one(
    cfg_dict: dict[str, Any],
    root: str,
    threads: int,
    device: str = "cpu",
    compile_planner: bool = False,
    fused_kernels: bool = False,
) -> dict[str, Any]:
    import torch

    from swaap.runner.config import experiment_config
    from swaap.runner.pipeline import run_experiment
    from swaap.worldmodels.registry import set_acceleration

    torch.set_num_threads(threads)
    set_acceleration(compiled_planner=compile_planner, fused_kernels=fused_kernels)
    if device.startswith("cuda"):  # Ray leaves this trial one GPU (CUDA_VISIBLE_DEVICES)
        device = "cuda"
    cfg = experiment_config("paper", _as_values(cfg_dict))
    try:
        rows = run_experiment(cfg, root, progress=False, log=lambda m: None, device=device)
        return {"ok": True, "rows": len(rows), "seed": cfg.seed, "victim": cfg.victim}
    except Exception as e:  # reported to the driver, which retries
        return {"ok": False, "error": repr(e), "traceback": traceback.format_exc()}


def _as_values(d: dict[str, Any]) -> dict[str, Any]:
    return d


def run_sweep(
    cfg: ExperimentConfig,
    root: str | Path,
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_trial: int = 1,
    log=print,
    device: str = "cpu",
) -> dict[str, Any]:
    """Run every trial of ``cfg.sweep`` on Ray; returns {"trials", "ok", "failed": [...]}.
    On a cuda ``device`` each trial asks Ray for one GPU (Ray sets CUDA_VISIBLE_DEVICES)."""
    on_loopback = not address or _is_loopback(address)
    if on_loopback:  # read by Ray at import: see _local_cluster_on_loopback
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    from swaap.worldmodels.registry import acceleration

    grid = trials(cfg)
    root = str(Path(root).resolve())
    init_kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if address:
        init_kw["address"] = address
    else:  # "local": a cluster of its own, even beside a `ray start` cluster on this machine
        init_kw["address"] = "local"
        init_kw["num_cpus"] = num_cpus
    if on_loopback:  # this driver too listens on 127.0.0.1 only (swaap.runner.ray_node)
        _local_cluster_on_loopback()
    started_here = not ray.is_initialized()
    if started_here:
        if not address:  # Ray nices its workers by default (15): trials are the main job here
            os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(**init_kw)
    try:
        gpus = 1 if str(device).startswith("cuda") else 0
        # a worker process or node that dies mid-trial: Ray resubmits the task itself (up to
        # max_retries system failures), and the trial resumes from its finished stages
        remote = ray.remote(num_cpus=cpus_per_trial, num_gpus=gpus, max_retries=3)(_run_one)
        fast = acceleration()
        attempts = {i: 0 for i in range(len(grid))}
        results: dict[int, dict[str, Any]] = {}

        def submit(i: int):
            return remote.remote(
                grid[i].to_dict(), root, cpus_per_trial, device,
                fast.get("compiled_planner", False), fast.get("fused_kernels", False),
            )  # fmt: skip

        running = {submit(i): i for i in range(len(grid))}
        while running:
            done, _ = ray.wait(list(running), num_returns=1)
            i = running.pop(done[0])
            try:
                res = ray.get(done[0])
            except ray.exceptions.RayError as e:  # the task's worker died past Ray's retries
                res = {"ok": False, "error": f"{type(e).__name__}: {' '.join(str(e).split())}"}
            if res["ok"]:
                results[i] = res
                log(f"trial {i} (seed {grid[i].seed}, {grid[i].victim}) done")
                continue
            attempts[i] += 1
            log(f"trial {i} failed ({res['error'][:300]}), attempt {attempts[i]}")
            if attempts[i] > cfg.sweep.max_retries:
                results[i] = res
            else:
                running[submit(i)] = i
        failed = [
            {"trial": i, "seed": grid[i].seed, "victim": grid[i].victim, **results[i]}
            for i in sorted(results)
            if not results[i]["ok"]
        ]
        return {"trials": len(grid), "ok": len(grid) - len(failed), "failed": failed}
    finally:
        if started_here:
            ray.shutdown()


def _is_loopback(address: str) -> bool:
    """Whether a cluster address (``host:port``, ``ray://host:port``) is on this machine's
    loopback interface."""
    host = address.split("://", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1") or host.startswith("127.")


def _local_cluster_on_loopback() -> None:
    """A local Ray cluster serves this machine only: with Ray's cluster mode off, its node IP is
    127.0.0.1 and the GCS, raylet, workers and agents listen on loopback alone (with it on, as by
    default on Linux, they listen on every interface, even given ``_node_ip_address``). Ray reads
    the switch at import; if it was imported before, set the constant it read."""
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False
    except (ImportError, AttributeError):  # pragma: no cover - another Ray layout
        pass
