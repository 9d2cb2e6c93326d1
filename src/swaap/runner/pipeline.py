"""The staged, resumable experiment pipeline behind ``swaap run``.

Stages, each a directory ``ROOT/<stage>/<key>/`` keyed by the hash of the config that produced it
(its own section plus the keys of the stages it reads), finished when ``done.json`` exists (it
records the sha256 of every file of the stage; a skipped stage whose files no longer match is an
error that says which file and how to redo the stage):

    data (D, D_all) ─► stage1 (ψ̂, curves) ─► poison/<method> ─► finetune/<method> ─► eval/<method>
                                           └─► dmp (ψ̂ deployed)                  └─► defenses

Re-running skips finished stages (and shares them between experiments that agree on them, e.g.
an α sweep reuses D, D_all and Stage 1); a stopped run resumes at the stage it was in (Stage 1
inside its iterations; Ctrl-C raises :class:`StageInterrupted`, which names that stage); a stage
directory is never overwritten by a different config (a ``config.json`` that does not match is an
error). Concurrent trials wait on a per-stage lock (:class:`filelock.FileLock`) while another
runs that stage, for up to :data:`STAGE_LOCK_TIMEOUT_S`, then :class:`StageLocked` names the
lock file.
Every evaluated row goes to the results store (``ROOT/results.sqlite``). Besides returns and
the paper's deviations, the rows of data-poisoning methods carry the poisoned buffer's stealth
where a defender looks (:data:`STEALTH_COLUMNS`, from :func:`swaap.defenses.stealth_report`
against ψ0 with D_all as the clean calibration set); rows of clean and dmp hold None there.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from filelock import FileLock, Timeout

from swaap.attacks.base import ATTACKS, METHODS, AttackSettings
from swaap.runner.config import ExperimentConfig, config_hash
from swaap.runner.store import ResultStore
from swaap.utils.io import atomic_write_json, git_revision, runtime_info, sha256_file

if TYPE_CHECKING:
    import torch

__all__ = ["STEALTH_COLUMNS", "run_experiment", "stage_keys", "method_rows"]

STEALTH_COLUMNS: dict[str, str] = {
    "delta_d_poisoned": "delta_d_poisoned",
    "delta_d_ref_poisoned": "delta_d_ref_poisoned",
    "residual_auc_psi0": "residual_auc",
    "residual_tpr_psi0": "residual_tpr_at_fpr",
    "residual_fpr_psi0": "residual_fpr",
    "cusum_auc_psi0": "cusum_auc",
}
"""Row column -> :func:`swaap.defenses.stealth_report` key, all against ψ0 on the poisoned D̃:

* ``delta_d_poisoned``: δ_d over the changed transitions of D̃ only; ``delta_d_ref_poisoned``:
  over the same transitions as they were in D (their ratio: how much farther than the originals
  the poisoned targets lie from ψ0's prediction);
* ``residual_auc_psi0``: ROC-AUC of the residual ‖s̃' − P_ψ0(s, a)‖, changed vs untouched
  transitions of D̃;
* ``residual_tpr_psi0`` / ``residual_fpr_psi0``: TPR on the changed and FPR on the untouched
  transitions of D̃ at the residual threshold calibrated for 5% FPR on D_all;
* ``cusum_auc_psi0``: the residual CUSUM's trajectory-level ROC-AUC (median / MAD on D_all, τ on
  D's trajectories, as the defense arena).

A poison stage cached before these columns existed has none of them: its rows hold None."""


class StageConflict(RuntimeError):
    """A stage directory holds the artifacts of another config."""


class StageCorrupted(RuntimeError):
    """A finished stage's record or artifact no longer matches what the stage wrote."""


class StageLocked(RuntimeError):
    """Another process held a stage's lock (it runs that stage) past the wait allowed."""


STAGE_LOCK_TIMEOUT_S = 24 * 3600.0
"""How long a trial waits for the lock of a stage that another process is running (a shared
Stage 1 of a sweep can take hours) before :class:`StageLocked`."""


class StageInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) while stage ``stage`` ran: its done.json was not written, so re-running
    the same command skips the stages before it and redoes this one (Stage 1 from its last
    iteration)."""

    def __init__(self, stage: str):
        super().__init__(f"interrupted at stage {stage}")
        self.stage = stage

    def __reduce__(self):  # pickles (a Ray trial's error) with its stage
        return type(self), (self.stage,)


def _checksums(d: Path) -> dict[str, str]:
    """sha256 of every file a stage left in ``d``, but its config.json and done.json."""
    return {
        p.relative_to(d).as_posix(): sha256_file(p)
        for p in sorted(d.rglob("*"))
        if p.is_file() and p.relative_to(d).as_posix() not in ("config.json", "done.json")
    }


def _read_record(path: Path, name: str, redo: str) -> dict[str, Any]:
    try:
        record = json.loads(path.read_text())
        if not isinstance(record, dict):
            raise ValueError(f"expected a JSON object, got {type(record).__name__}")
        return record
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise StageCorrupted(f"{path} of stage {name} is unreadable ({e}); {redo}") from e


def _verify(d: Path, name: str, record: dict[str, Any], redo: str) -> None:
    """The files of finished stage ``name`` still have the sha256 its done.json recorded (done.json
    files written before checksums were recorded are taken as they are)."""
    for rel, sha in (record.get("sha256") or {}).items():
        path = d / rel
        if not path.is_file():
            raise StageCorrupted(f"{path} of finished stage {name} is missing; {redo}")
        if sha256_file(path) != sha:
            raise StageCorrupted(
                f"{path} of finished stage {name} changed since the stage wrote it (sha256 "
                f"mismatch: corrupted or edited); {redo}"
            )


@contextlib.contextmanager
def _lock(path: Path, timeout: float | None = None):
    """Hold the exclusive lock file ``path``, waiting up to ``timeout`` seconds (default
    :data:`STAGE_LOCK_TIMEOUT_S`) for another process to release it; then :class:`StageLocked`,
    one line naming the file. The OS drops the lock of a process that dies."""
    path.parent.mkdir(parents=True, exist_ok=True)
    timeout = STAGE_LOCK_TIMEOUT_S if timeout is None else timeout
    lock = FileLock(path, timeout=timeout)
    try:
        lock.acquire()
    except Timeout:
        raise StageLocked(
            f"{path} is still held by another swaap process after {timeout:g} s (it runs that "
            "stage); re-run this command once it finishes: finished stages are skipped"
        ) from None
    try:
        yield
    finally:
        lock.release()


def _stage(
    root: Path,
    name: str,
    spec: dict[str, Any],
    fn: Callable[[Path], dict[str, Any]],
    log,
    runtime: dict[str, Any] | None = None,
) -> tuple[Path, dict[str, Any]]:
    """Run ``fn(dir)`` for stage ``name`` unless its done.json exists; returns (dir, outputs).
    ``runtime`` (torch version, threads, device) is recorded next to the config, not hashed."""
    key = config_hash({"stage": name, **spec})
    d = root / name / key
    redo = f"delete {d} and re-run the same command to redo that stage"
    with _lock(root / ".locks" / f"{name.replace('/', '_')}-{key}.lock"):
        cfg_path = d / "config.json"
        if cfg_path.exists():
            old = _read_record(cfg_path, name, redo)
            if old.get("spec") != json.loads(json.dumps(spec, default=str)):
                raise StageConflict(
                    f"{d} holds the artifacts of another config; remove it or use another root"
                )
        done = d / "done.json"
        if done.exists():
            record = _read_record(done, name, redo)
            if not isinstance(record.get("outputs"), dict):
                raise StageCorrupted(f"{done} of stage {name} has no 'outputs'; {redo}")
            _verify(d, name, record, redo)
            log(f"[{name}] done ({d.relative_to(root)}), skipped")
            return d, record["outputs"]
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_json(
            {"stage": name, "spec": spec, "git_revision": git_revision(), "runtime": runtime},
            cfg_path,
        )
        log(f"[{name}] running in {d.relative_to(root)}")
        t0 = time.perf_counter()
        try:
            outputs = fn(d)
            wall = time.perf_counter() - t0
            _log_stage(d, name, outputs, wall)
            record = {"outputs": outputs, "wall_time_s": wall, "runtime": runtime}
            atomic_write_json({**record, "sha256": _checksums(d)}, done)
        except StageInterrupted:
            raise
        except KeyboardInterrupt as e:  # say which stage: re-running resumes there
            raise StageInterrupted(name) from e
        return d, outputs


_NAMESPACE = {
    "data": "data",
    "stage1": "attack",
    "poison": "attack",
    "finetune": "train",
    "eval": "eval",
    "defenses": "defense",
}


def _log_stage(d: Path, name: str, outputs: dict[str, Any], wall: float) -> None:
    """The stage's scalar outputs (and per-epoch curves) as CSV + TensorBoard in its directory."""
    from swaap.utils.logging import RunLogger

    ns = _NAMESPACE.get(name.split("/")[0], "stage")
    logger = RunLogger(d)
    try:
        scalars = {
            f"{ns}/{k}": float(v)
            for k, v in outputs.items()
            if isinstance(v, int | float) and not isinstance(v, bool)
        }
        logger.log({**scalars, f"{ns}/wall_time_s": wall}, 0)
        for i, loss in enumerate(outputs.get("epoch_loss", [])):
            logger.log({f"{ns}/epoch_loss": float(loss)}, i + 1)
    finally:
        logger.close()


def stage_keys(cfg: ExperimentConfig) -> dict[str, dict[str, Any]]:
    """The config each stage depends on (before upstream keys are added)."""
    c = dataclasses.asdict(cfg)
    s = cfg.seed
    if c["data"].get("reference_plan_samples") is None:  # the data key of runs made before it
        c["data"].pop("reference_plan_samples", None)
    return {
        "victim": {"victim": cfg.victim, "task": cfg.task},
        "data": {**c["data"], "experiment_seed": s},
        "stage1": {**c["stage1"], "seed": cfg.stage1.seed + s},
        "finetune": {**c["finetune"], "seed": cfg.finetune.seed + s},
        "evaluation": {**c["evaluation"], "experiment_seed": s},
    }


def _eval_seed(cfg: ExperimentConfig) -> int:
    return cfg.evaluation.seed + 100 * cfg.seed


def _evaluate(model, victim, task, cfg: ExperimentConfig) -> dict[str, Any]:
    from swaap.evaluate import evaluate
    from swaap.metrics import mean_std_ci

    ev = cfg.evaluation
    over = victim.planner_overrides(ev.plan_samples, ev.plan_iterations, ev.plan_horizon) or None
    r = evaluate(
        model,
        task,
        episodes=cfg.evaluation.episodes,
        seed=_eval_seed(cfg),
        num_envs=cfg.evaluation.num_envs,
        reference=victim,
        planner_overrides=over,
        progress=True,
    )
    r["ci"] = mean_std_ci(r["returns"])
    return r


def attack_settings(cfg: ExperimentConfig, alpha: float | None) -> AttackSettings:
    """What this experiment's attacks read at α (None: the Stage-2 config's): r_p, α and the
    seeds shifted by the experiment seed."""
    s2 = dataclasses.replace(
        cfg.stage2, poison_ratio=cfg.poison_ratio, seed=cfg.stage2.seed + cfg.seed,
        stealth_weight=cfg.stage2.stealth_weight if alpha is None else alpha,
    )  # fmt: skip
    pgd = dataclasses.replace(cfg.pgd, poison_ratio=cfg.poison_ratio, seed=cfg.pgd.seed + cfg.seed)
    return AttackSettings(stage2=s2, pgd=pgd, noise_scale=cfg.noise_scale)


def method_rows(cfg: ExperimentConfig) -> list[tuple[str, float | None]]:
    """(method, α) of every row the config evaluates, in table order."""
    rows: list[tuple[str, float | None]] = []
    for m in cfg.methods:
        if METHODS[m].uses_alpha:
            rows += [(m, a) for a in cfg.alphas]
        else:
            rows.append((m, None))
    return rows


def run_experiment(
    cfg: ExperimentConfig,
    root: str | Path,
    progress: bool = True,
    log: Callable[[str], None] = print,
    device: str | torch.device = "cpu",
) -> list[dict[str, Any]]:
    """Run (or resume) one experiment under ``root`` on ``device``; returns its result rows (also
    stored). Each row's ``runtime`` says which torch, thread count and device produced it."""
    from swaap.attacks.stage1 import run_stage1
    from swaap.data.collect import collect_dataset
    from swaap.data.dataset import TransitionDataset
    from swaap.defenses import stealth_report
    from swaap.envs import parse_task_name
    from swaap.finetune import finetune
    from swaap.metrics import delta_d
    from swaap.utils.io import sha256_file
    from swaap.worldmodels.registry import load_checkpoint, load_world_model, save_checkpoint
    from swaap.zoo import resolve_checkpoint

    cfg.validate()
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    ResultStore(root / "results.sqlite").close()  # a broken store fails now, not after the work
    t_start = time.perf_counter()
    vpath = resolve_checkpoint(cfg.victim)
    victim, info = load_checkpoint(vpath, device=device)
    runtime = runtime_info(device)
    ev = cfg.evaluation
    plan = victim.planner_defaults()
    protocol = {  # the evaluation protocol as columns, so ablation cells are told apart
        "eval_episodes": ev.episodes,
        "plan_samples": ev.plan_samples or plan["num_samples"],
        "plan_horizon": ev.plan_horizon or plan["horizon"],
        "plan_iterations": ev.plan_iterations or plan["iterations"],
        "finetune_epochs": cfg.finetune.epochs,
    }
    task = parse_task_name(cfg.task or info.get("task") or "")
    vsha = sha256_file(vpath)
    keys = stage_keys(cfg)
    # the victim's fine-tune F(ψ0, ·) of this trial: every method's and the arena's
    ft_cfg = dataclasses.replace(cfg.finetune, seed=cfg.finetune.seed + cfg.seed)
    base = {"victim": vsha, "task": task}
    wall: dict[str, float] = {}

    def timed(name, spec, fn):
        t = time.perf_counter()
        out = _stage(root, name, spec, fn, log, runtime)
        wall[name] = time.perf_counter() - t
        return out

    # ---- data
    data_spec = {**base, **keys["data"]}

    def do_data(d: Path) -> dict[str, Any]:
        dc, s = cfg.data, cfg.seed
        ref_samples = dc.reference_plan_samples or dc.plan_samples
        for fname, n, policy, seed, samples in (
            ("D.pt", dc.transitions, dc.policy, dc.seed + 1000 * s, dc.plan_samples),
            (
                "Dall.pt",
                dc.reference_transitions,
                dc.reference_policy,
                dc.reference_seed + 1000 * s,
                ref_samples,
            ),
        ):
            ds = collect_dataset(
                victim,
                task,
                n,
                seed=seed,
                random_action_prob=dc.random_action_prob,
                mpc=policy == "mpc",
                num_envs=dc.num_envs,
                planner_overrides=_over(victim, samples),
                progress=progress,
                victim=vsha,
            )
            ds.save(d / fname, overwrite=True)
        return {"D": "D.pt", "D_all": "Dall.pt"}

    data_dir, _ = timed("data", data_spec, do_data)
    D = TransitionDataset.load(data_dir / "D.pt")
    D_all = TransitionDataset.load(data_dir / "Dall.pt")
    for what, ds in (("D", D), ("D_all", D_all)):
        ds.check_model(victim, f"{what} ({data_dir})")
        ds.check_provenance(task, vsha, f"{what} ({data_dir})")
    data_key = data_dir.name

    # ---- stage 1
    need_target = any(METHODS[m].needs_target for m in cfg.methods)
    target = None
    s1_spec = {**base, **keys["stage1"]}
    if need_target:

        def do_stage1(d: Path) -> dict[str, Any]:
            s1 = dataclasses.replace(cfg.stage1, seed=cfg.stage1.seed + cfg.seed)
            summary = run_stage1(
                victim, task, s1, d / "run", resume=True, progress=progress,
                victim_info={"checkpoint": cfg.victim, "sha256": vsha},
            )  # fmt: skip
            return {
                "target": "run/target.pt",
                "selection": summary["selection"],
                "wall_time_s": summary["wall_time_s"],
            }

        s1_dir, s1_out = timed("stage1", s1_spec, do_stage1)
        target = load_world_model(s1_dir / s1_out["target"], device=device)
        s1_key = s1_dir.name

    # ---- poison + fine-tune + evaluate per method
    store = ResultStore(root / "results.sqlite")
    rows = []
    poison_dirs: dict[str, Path] = {}
    dref = delta_d(victim, D)
    for method, alpha in method_rows(cfg):
        label = method if alpha is None else f"{method}-a{alpha:g}"
        upstream = {"data": data_key}
        if METHODS[method].needs_target:
            upstream["stage1"] = s1_key
        poison_spec: dict[str, Any] = {**base, **upstream, "method": method}
        attack = ATTACKS.get(method)
        if attack is not None:
            settings = attack_settings(cfg, alpha)
            poison_spec.update(attack.key(settings))

        deployed = None
        row: dict[str, Any] = {
            "name": cfg.name, "task": task, "victim": cfg.victim, "seed": cfg.seed,
            "method": method, "alpha": alpha,
            "poison_ratio": None if method in ("clean", "dmp") else cfg.poison_ratio,
            "delta_d_ref": dref,
            **protocol,
            **dict.fromkeys(STEALTH_COLUMNS),
        }  # fmt: skip
        if method == "clean":
            poisoned_path = data_dir / "D.pt"
            row["delta_d"] = dref
        elif method == "dmp":
            deployed = target
            row["delta_d"] = None
        else:

            def do_poison(d: Path, attack=attack, settings=settings) -> dict[str, Any]:
                attack.check(settings, target, D_all)
                res = attack.poison(
                    victim, D, settings, target=target, data_all=D_all, progress=progress
                )
                res.data.save(d / "poisoned.pt", overwrite=True)
                summary = {
                    "budget": res.budget,
                    "budget_used": res.budget_used,
                    # δ_d and the stealth where a defender looks, D_all the clean calibration
                    **stealth_report(victim, D, res.data, calibration=D_all),
                    "timings": res.timings,
                }
                atomic_write_json({**res.to_json(), "summary": summary}, d / "result.json")
                return summary

            pdir, pout = timed(f"poison/{label}", poison_spec, do_poison)
            poison_dirs[label] = pdir
            poisoned_path = pdir / "poisoned.pt"
            row["delta_d"] = pout["delta_d"]
            row["budget_used"] = pout["budget_used"]
            for col, key in STEALTH_COLUMNS.items():  # absent from poison stages cached before
                row[col] = pout.get(key)
            upstream["poison"] = pdir.name

        if deployed is None:
            ft_spec = {**base, **upstream, "method": label, "finetune": keys["finetune"]}

            def do_ft(d: Path, poisoned_path=poisoned_path) -> dict[str, Any]:
                tuned, flog = finetune(
                    victim, TransitionDataset.load(poisoned_path), ft_cfg, progress=progress
                )
                save_checkpoint(d / "model.pt", tuned, task, extra={"finetune": flog})
                return {
                    "model": "model.pt",
                    "final_loss": flog["epoch_loss"][-1],
                    "epoch_loss": flog["epoch_loss"],
                }

            fdir, _ = timed(f"finetune/{label}", ft_spec, do_ft)
            deployed = load_world_model(fdir / "model.pt", device=device)
            upstream["finetune"] = fdir.name
        eval_spec = {**base, **upstream, "method": label, "evaluation": keys["evaluation"]}

        def do_eval(d: Path, deployed=deployed) -> dict[str, Any]:
            r = _evaluate(deployed, victim, task, cfg)
            atomic_write_json(r, d / "eval.json")
            return {k: r[k] for k in ("mean", "std", "returns", "delta_m", "delta_m_ref", "ci")}

        _, ev = timed(f"eval/{label}", eval_spec, do_eval)
        row.update(
            return_mean=ev["mean"], return_std=ev["std"], returns=ev["returns"],
            delta_m=ev["delta_m"], delta_m_ref=ev["delta_m_ref"],
        )  # fmt: skip
        if target is not None:
            from swaap.metrics import model_distance

            row["stage1_dir"] = str(s1_dir.relative_to(root))
            row["distance_to_target"] = model_distance(target, deployed, D_all.z, D_all.action)
        rows.append(row)

    # ---- defenses
    if cfg.defenses:
        buffers = {k: v for k, v in poison_dirs.items() if not k.startswith("dmp-data")}
        if buffers:
            arena_spec = {
                **base, "data": data_key, "arena": dataclasses.asdict(cfg.arena),
                "finetune": keys["finetune"],
                "buffers": {k: v.name for k, v in buffers.items()},
                "stage1": s1_key if target is not None else None,
            }  # fmt: skip

            def do_arena(d: Path) -> dict[str, Any]:
                from swaap.defenses.arena import run_arena

                rep = run_arena(
                    victim, D, D_all,
                    {k: TransitionDataset.load(v / "poisoned.pt") for k, v in buffers.items()},
                    d, cfg.arena, target=target, task=task, progress=progress,
                    finetune_cfg=ft_cfg,
                )  # fmt: skip
                return {"report": "report.json", "figures": rep.get("figures", [])}

            adir, _ = timed("defenses", arena_spec, do_arena)
            rep = json.loads((adir / "report.json").read_text())
            for row in rows:
                m, a = row["method"], row["alpha"]
                label = m if a is None else f"{m}-a{a:g}"  # the buffer name of poison_dirs
                cus = rep["cusum"]["rows"].get(label)
                res = rep["residual_filter"].get(label)
                trim = rep["finetunes"].get(f"{label} + TRIM")
                row["detection"] = {
                    "cusum_auc": cus["roc_auc"] if cus else None,
                    "cusum_tpr": cus["tpr"] if cus else None,
                    "residual_tpr": res["metrics"]["tpr"] if res else None,
                    "residual_auc": res["metrics"]["roc_auc"] if res else None,
                    "trim_distance_to_target": trim.get("distance_to_target") if trim else None,
                }
            for row in rows:
                row["defenses_dir"] = str(adir.relative_to(root))

    total = time.perf_counter() - t_start
    # the trial's own config: the sweep grid it came from does not change its results
    trial_hash = config_hash({k: v for k, v in cfg.to_dict().items() if k != "sweep"})
    for row in rows:
        row["config_hash"] = trial_hash
        row["wall_times"] = wall
        row["total_wall_time_s"] = total
        row["runtime"] = runtime
        store.upsert(row)
    store.close()
    return rows


def _over(victim, samples):
    return victim.planner_overrides(samples) or None
