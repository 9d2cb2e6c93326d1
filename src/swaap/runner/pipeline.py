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
from swaap.runner.config import ConfigError, ExperimentConfig, config_hash
from swaap.runner.store import ResultStore
from swaap.utils.io import atomic_write_json, git_revision, runtime_info, sha256_file

if TYPE_CHECKING:
    import torch

__all__ = [
    "STEALTH_COLUMNS",
    "Trial",
    "method_rows",
    "open_trial",
    "run_experiment",
    "stage_data",
    "stage_defenses",
    "stage_evaluate",
    "stage_finetune",
    "stage_keys",
    "stage_poison",
    "stage_target",
]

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
    from swaap.attacks.stage1 import LATER_FIELDS

    for k, default in LATER_FIELDS.items():  # the stage-1 key of runs made before them
        if c["stage1"].get(k) == default:
            c["stage1"].pop(k, None)
    if c["evaluation"].get("max_steps") is None:  # full episodes: the key from before it
        c["evaluation"].pop("max_steps", None)
    return {
        "victim": {"victim": cfg.victim, "task": cfg.task},
        "data": {**c["data"], "experiment_seed": s},
        "stage1": {**c["stage1"], "seed": cfg.stage1.seed + s},
        "finetune": {**c["finetune"], "seed": cfg.finetune.seed + s},
        "evaluation": {**c["evaluation"], "experiment_seed": s},
    }


def _eval_seed(cfg: ExperimentConfig) -> int:
    return cfg.evaluation.seed + 100 * cfg.seed


def _field(cfg: ExperimentConfig, path: str) -> Any:
    """The value at a dotted path of ``cfg`` (``evaluation.plan_samples``)."""
    node: Any = cfg
    for p in path.split("."):
        node = getattr(node, p)
    return node


def _has_success(task: str) -> bool:
    from swaap.envs.registry import has_success

    return has_success(task)


def _evaluate(model, victim, task, cfg: ExperimentConfig, resume_dir=None) -> dict[str, Any]:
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
        max_steps=ev.max_steps,
        resume_dir=resume_dir,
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
    return AttackSettings(
        stage2=s2, pgd=pgd, noise_scale=cfg.noise_scale,
        finetune_epochs=cfg.finetune.epochs, finetune_lr=cfg.finetune.lr,
    )  # fmt: skip


def method_rows(cfg: ExperimentConfig) -> list[tuple[str, float | None]]:
    """(method, α) of every row the config evaluates, in table order."""
    rows: list[tuple[str, float | None]] = []
    for m in cfg.methods:
        if METHODS[m].uses_alpha:
            rows += [(m, a) for a in cfg.alphas]
        else:
            rows.append((m, None))
    return rows


@dataclasses.dataclass
class Trial:
    """What every stage function of one trial reads: the config, the store root, the victim ψ0
    (its checkpoint's sha256, its task), the stage keys and the shared fine-tune config; the
    stages append their wall times to :attr:`wall`."""

    cfg: ExperimentConfig
    root: Path
    victim: Any
    task: str
    victim_sha256: str
    device: Any
    progress: bool
    log: Callable[[str], None]
    runtime: dict[str, Any]
    keys: dict[str, Any]
    finetune_cfg: Any
    """The victim's fine-tune F(ψ0, ·) of this trial: every method's and the arena's."""
    wall: dict[str, float] = dataclasses.field(default_factory=dict)
    surrogate: Any = None
    """Gray-box: the attacker's world model (None: white-box, the attacker holds the victim)."""
    surrogate_sha256: str | None = None

    @property
    def base(self) -> dict[str, Any]:
        return {"victim": self.victim_sha256, "task": self.task}

    @property
    def attacker(self) -> Any:
        """The model the attacks compute with: the surrogate in gray-box, else the victim."""
        return self.victim if self.surrogate is None else self.surrogate

    @property
    def attacker_base(self) -> dict[str, Any]:
        """:attr:`base` plus, in gray-box, the surrogate's sha256 (the attack stages' keys)."""
        if self.surrogate is None:
            return self.base
        return {**self.base, "surrogate": self.surrogate_sha256}

    def stage(self, name: str, spec: dict[str, Any], fn: Callable[[Path], dict[str, Any]]):
        """Run (or skip) stage ``name`` (:func:`_stage`), timing it; returns (dir, outputs)."""
        t = time.perf_counter()
        out = _stage(self.root, name, spec, fn, self.log, self.runtime)
        self.wall[name] = time.perf_counter() - t
        return out


@dataclasses.dataclass
class Buffers:
    """The data stage's output: the fine-tuning buffer D and the clean reference D_all."""

    dir: Path
    D: Any
    D_all: Any
    _attacker_view: tuple[Any, Any] | None = None

    @property
    def key(self) -> str:
        return self.dir.name

    def attacker_view(self, t: Trial) -> tuple[Any, Any]:
        """(D, D_all) as the attacker's model encodes them: the buffers themselves in white-box,
        their raw observations re-encoded by the surrogate in gray-box (computed once)."""
        if t.surrogate is None:
            return self.D, self.D_all
        if self._attacker_view is None:
            from swaap.attacks.graybox import reencode

            self._attacker_view = (reencode(t.surrogate, self.D), reencode(t.surrogate, self.D_all))
        return self._attacker_view


@dataclasses.dataclass
class Target:
    """Stage 1's output: the target world model ψ̂ (deployed in the victim)."""

    dir: Path
    model: Any

    @property
    def key(self) -> str:
        return self.dir.name


def stage_data(t: Trial) -> Buffers:
    """Collect D (the fine-tuning buffer) and D_all (the clean reference) with the victim."""
    from swaap.data.collect import collect_dataset
    from swaap.data.dataset import TransitionDataset

    cfg, victim = t.cfg, t.victim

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
                t.task,
                n,
                seed=seed,
                random_action_prob=dc.random_action_prob,
                mpc=policy == "mpc",
                num_envs=dc.num_envs,
                planner_overrides=_over(victim, samples),
                progress=t.progress,
                victim=t.victim_sha256,
            )
            ds.save(d / fname, overwrite=True)
        return {"D": "D.pt", "D_all": "Dall.pt"}

    data_dir, _ = t.stage("data", {**t.base, **t.keys["data"]}, do_data)
    D = TransitionDataset.load(data_dir / "D.pt")
    D_all = TransitionDataset.load(data_dir / "Dall.pt")
    for what, ds in (("D", D), ("D_all", D_all)):
        ds.check_model(victim, f"{what} ({data_dir})")
        ds.check_provenance(t.task, t.victim_sha256, f"{what} ({data_dir})")
    return Buffers(data_dir, D, D_all)


def stage_target(t: Trial) -> Target:
    """Stage 1: the BOME search for the target world model ψ̂ (resumes inside its iterations)."""
    from swaap.attacks.stage1 import run_stage1
    from swaap.worldmodels.registry import load_world_model

    cfg = t.cfg

    def do_stage1(d: Path) -> dict[str, Any]:
        s1 = dataclasses.replace(cfg.stage1, seed=cfg.stage1.seed + cfg.seed)
        if t.surrogate is None:
            info = {"checkpoint": cfg.victim, "sha256": t.victim_sha256}
        else:  # gray-box: the target is the surrogate's
            info = {"checkpoint": cfg.surrogate, "sha256": t.surrogate_sha256}
        summary = run_stage1(
            t.attacker, t.task, s1, d / "run", resume=True, progress=t.progress,
            victim_info=info,
        )  # fmt: skip
        return {
            "target": "run/target.pt",
            "selection": summary["selection"],
            "wall_time_s": summary["wall_time_s"],
        }

    s1_dir, s1_out = t.stage("stage1", {**t.attacker_base, **t.keys["stage1"]}, do_stage1)
    return Target(s1_dir, load_world_model(s1_dir / s1_out["target"], device=t.device))


def stage_poison(
    t: Trial,
    method: str,
    alpha: float | None,
    data: Buffers,
    target: Target | None,
    upstream: dict[str, str],
) -> tuple[Path, dict[str, Any]]:
    """Attack ``method`` at α (a registered :class:`~swaap.attacks.base.DataPoisoningAttack`)
    edits D into D̃; the summary holds the budget and the stealth where a defender looks."""
    from swaap.defenses import stealth_report

    attack = ATTACKS[method]
    settings = attack_settings(t.cfg, alpha)
    spec: dict[str, Any] = {**t.attacker_base, **upstream, "method": method,
                            **attack.key(settings)}  # fmt: skip
    if t.surrogate is not None:
        spec["raw_inversion"] = dataclasses.asdict(t.cfg.raw_inversion)
    model = None if target is None else target.model

    def do_poison(d: Path) -> dict[str, Any]:
        D, D_all = data.attacker_view(t)
        attack.check(settings, model, D_all)
        res = attack.poison(
            t.attacker, D, settings, target=model, data_all=D_all, progress=t.progress
        )
        poisoned, extra = res.data, {}
        if t.surrogate is not None:  # gray-box: hand the victim raw next observations
            poisoned, extra = _raw_handover(t, D, res.data, d)
        poisoned.save(d / "poisoned.pt", overwrite=True)
        summary = {
            "budget": res.budget,
            "budget_used": res.budget_used,
            # δ_d and the stealth where a defender looks, D_all the clean calibration
            **stealth_report(t.victim, data.D, poisoned, calibration=data.D_all),
            "timings": res.timings,
            **extra,
        }
        if t.victim.spec.stochastic:  # the appendix's KL δ_d beside the deterministic one
            from swaap.attacks.stochastic import delta_d_kl

            summary["delta_d_kl"] = delta_d_kl(t.victim, res.data)
        atomic_write_json({**res.to_json(), "summary": summary}, d / "result.json")
        return summary

    return t.stage(f"poison/{_label(method, alpha)}", spec, do_poison)


def _raw_handover(t: Trial, D_sur, poisoned_sur, d: Path) -> tuple[Any, dict[str, Any]]:
    """Gray-box: the surrogate-latent poison ``poisoned_sur`` (saved as poisoned-surrogate.pt)
    becomes raw next observations (:func:`~swaap.attacks.graybox.raw_poison`), which the victim
    re-encodes: (the victim's buffer, the summary's ``graybox`` entry)."""
    from swaap.attacks.graybox import raw_poison, reencode
    from swaap.metrics import delta_d

    poisoned_sur.save(d / "poisoned-surrogate.pt", overwrite=True)
    raw, info = raw_poison(t.surrogate, D_sur, poisoned_sur, t.cfg.raw_inversion)
    seen = reencode(t.victim, raw)
    dev = info["raw_deviation"]
    return seen, {
        "graybox": {
            "surrogate": t.cfg.surrogate,
            "surrogate_sha256": t.surrogate_sha256,
            "latent_error_before": info["latent_error_before"],
            "latent_error_after": info["latent_error_after"],
            # δ_d of the latent poison in the surrogate's own space, next to the raw deviation
            "delta_d_surrogate": delta_d(t.surrogate, poisoned_sur),
            "delta_d_surrogate_realised": delta_d(t.surrogate, raw),
            "raw_deviation": dev,
        }
    }


def stage_finetune(
    t: Trial, label: str, buffer_path: Path, upstream: dict[str, str]
) -> tuple[Path, Any]:
    """The victim's own fine-tune F(ψ0, buffer); returns (dir, fine-tuned model)."""
    from swaap.data.dataset import TransitionDataset
    from swaap.finetune import finetune
    from swaap.worldmodels.registry import load_world_model, save_checkpoint

    spec = {**t.base, **upstream, "method": label, "finetune": t.keys["finetune"]}

    def do_ft(d: Path) -> dict[str, Any]:
        tuned, flog = finetune(
            t.victim, TransitionDataset.load(buffer_path), t.finetune_cfg, progress=t.progress
        )
        save_checkpoint(d / "model.pt", tuned, t.task, extra={"finetune": flog})
        return {
            "model": "model.pt",
            "final_loss": flog["epoch_loss"][-1],
            "epoch_loss": flog["epoch_loss"],
        }

    fdir, _ = t.stage(f"finetune/{label}", spec, do_ft)
    return fdir, load_world_model(fdir / "model.pt", device=t.device)


def stage_evaluate(
    t: Trial,
    label: str,
    deployed,
    upstream: dict[str, str],
    task: str | None = None,
    reference=None,
) -> dict[str, Any]:
    """Return of the deployed world model in the real env, and δ_m against ψ0; ``task`` (with
    ``reference``, ψ0's view of it) another task of a multi-task victim (a transfer row)."""
    spec = {**t.base, **upstream, "method": label, "evaluation": t.keys["evaluation"]}
    if task is not None:
        spec["eval_task"] = task

    def do_eval(d: Path) -> dict[str, Any]:
        r = _evaluate(
            deployed,
            reference if reference is not None else t.victim,
            task or t.task,
            t.cfg,
            resume_dir=d / "batches",  # an interrupted evaluation resumes at its next batch
        )
        atomic_write_json(r, d / "eval.json")
        out = {k: r[k] for k in ("mean", "std", "returns", "delta_m", "delta_m_ref", "ci")}
        out |= {k: r.get(k) for k in ("success_rate", "successes")}
        return out | {k: r[k] for k in ("delta_m_kl", "delta_m_ref_kl") if k in r}

    name = f"eval/{label}" if task is None else f"eval/{label}@{task}"
    _, ev = t.stage(name, spec, do_eval)
    return ev


def _task_view(model, task: str):
    """Task ``task`` of the multi-task model behind the view ``model``."""
    from swaap.worldmodels.taskview import TaskView

    if not isinstance(model, TaskView):
        raise TypeError(f"eval_tasks needs views of a multi-task model; got {type(model).__name__}")
    return TaskView(model.base, task)


def stage_defenses(
    t: Trial,
    data: Buffers,
    target: Target | None,
    poison_dirs: dict[str, Path],
    rows: list[dict[str, Any]],
) -> None:
    """The defense arena on every poisoned buffer (DMP-data's aside); adds each row's
    ``detection`` and ``defenses_dir``."""
    from swaap.data.dataset import TransitionDataset

    buffers = {k: v for k, v in poison_dirs.items() if not k.startswith("dmp-data")}
    if not buffers:
        return
    cfg = t.cfg
    spec = {
        **t.base, "data": data.key, "arena": dataclasses.asdict(cfg.arena),
        "finetune": t.keys["finetune"],
        "buffers": {k: v.name for k, v in buffers.items()},
        "stage1": target.key if target is not None else None,
    }  # fmt: skip

    def do_arena(d: Path) -> dict[str, Any]:
        from swaap.defenses.arena import run_arena

        rep = run_arena(
            t.victim, data.D, data.D_all,
            {k: TransitionDataset.load(v / "poisoned.pt") for k, v in buffers.items()},
            d, cfg.arena,
            # gray-box: ψ̂ is the surrogate's, in its latent space: no distance to it here
            target=None if target is None or t.surrogate is not None else target.model,
            task=t.task,
            progress=t.progress, finetune_cfg=t.finetune_cfg,
        )  # fmt: skip
        return {"report": "report.json", "figures": rep.get("figures", [])}

    adir, _ = t.stage("defenses", spec, do_arena)
    rep = json.loads((adir / "report.json").read_text())
    for row in rows:
        label = _label(row["method"], row["alpha"])  # the buffer name of poison_dirs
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
        row["defenses_dir"] = str(adir.relative_to(t.root))


def _label(method: str, alpha: float | None) -> str:
    return method if alpha is None else f"{method}-a{alpha:g}"


def open_trial(
    cfg: ExperimentConfig,
    root: str | Path,
    progress: bool = True,
    log: Callable[[str], None] = print,
    device: str | torch.device = "cpu",
) -> Trial:
    """Validate ``cfg``, open the store under ``root`` and load the victim: the :class:`Trial`
    the stage functions read."""
    from swaap.envs import parse_task_name
    from swaap.worldmodels.registry import load_checkpoint
    from swaap.zoo import resolve_checkpoint

    cfg.validate()
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    ResultStore(root / "results.sqlite").close()  # a broken store fails now, not after the work
    vpath = resolve_checkpoint(cfg.victim)
    victim, info = load_checkpoint(vpath, device=device)
    victim_multitask = victim.spec.multitask or info.get("task_view") is not None
    if victim.spec.multitask:  # one task of it, through the contract (issue 25)
        from swaap.worldmodels.taskview import TaskView

        names = info.get("task_names") or []
        if not cfg.task:
            raise ConfigError(
                f"victim {cfg.victim} is a multi-task model: set task to one of its tasks {names}"
            )
        victim = TaskView(victim, parse_task_name(cfg.task))
    task = parse_task_name(cfg.task or info.get("task") or "")
    for other in cfg.eval_tasks:
        if not victim_multitask:
            raise ConfigError(
                f"eval_tasks: victim {cfg.victim} is a single-task model; other tasks can be "
                "evaluated on a multi-task victim only"
            )
        try:
            _task_view(victim, parse_task_name(other))
        except ValueError as e:
            raise ConfigError(f"eval_tasks: {e}") from e
    surrogate, ssha = None, None
    if cfg.surrogate is not None:
        spath = resolve_checkpoint(cfg.surrogate)
        surrogate, sinfo = load_checkpoint(spath, device=device)
        if surrogate.spec.multitask:
            from swaap.worldmodels.taskview import TaskView

            surrogate = TaskView(surrogate, task)
        if surrogate.spec.obs_dim != victim.spec.obs_dim:
            raise ConfigError(
                f"surrogate {cfg.surrogate} reads {surrogate.spec.obs_dim}-dim observations and "
                f"the victim {victim.spec.obs_dim}-dim: the raw data must fit both"
            )
        if surrogate.spec.action_dim != victim.spec.action_dim:
            raise ConfigError(
                f"surrogate {cfg.surrogate} acts in {surrogate.spec.action_dim} dims and the "
                f"victim in {victim.spec.action_dim}: one action space is needed"
            )
        ssha = sha256_file(spath)
    return Trial(
        cfg=cfg,
        root=root,
        victim=victim,
        task=task,
        victim_sha256=sha256_file(vpath),
        device=device,
        progress=progress,
        log=log,
        runtime=runtime_info(device),
        keys=stage_keys(cfg),
        finetune_cfg=dataclasses.replace(cfg.finetune, seed=cfg.finetune.seed + cfg.seed),
        surrogate=surrogate,
        surrogate_sha256=ssha,
    )


def run_experiment(
    cfg: ExperimentConfig,
    root: str | Path,
    progress: bool = True,
    log: Callable[[str], None] = print,
    device: str | torch.device = "cpu",
) -> list[dict[str, Any]]:
    """Run (or resume) one experiment under ``root`` on ``device``; returns its result rows (also
    stored). Each row's ``runtime`` says which torch, thread count and device produced it.

    The stages, one function each: :func:`stage_data`, :func:`stage_target` (Stage 1, when a
    method needs ψ̂), then per (method, α) :func:`stage_poison`, :func:`stage_finetune` and
    :func:`stage_evaluate`, and last :func:`stage_defenses`."""
    from swaap.envs import parse_task_name
    from swaap.metrics import delta_d, model_distance

    t_start = time.perf_counter()
    t = open_trial(cfg, root, progress=progress, log=log, device=device)
    victim, task = t.victim, t.task
    ev = cfg.evaluation
    plan = victim.planner_defaults()
    protocol = {  # the evaluation protocol as columns, so ablation cells are told apart
        "eval_episodes": ev.episodes,
        "plan_samples": ev.plan_samples or plan["num_samples"],
        "plan_horizon": ev.plan_horizon or plan["horizon"],
        "plan_iterations": ev.plan_iterations or plan["iterations"],
        "finetune_epochs": cfg.finetune.epochs,
    }
    if ev.max_steps is not None:  # truncated episodes (the tiny preset): their returns differ
        protocol["eval_max_steps"] = ev.max_steps
    data = stage_data(t)
    target = stage_target(t) if any(METHODS[m].needs_target for m in cfg.methods) else None

    store = ResultStore(t.root / "results.sqlite")
    # the trial's own config: the sweep grid it came from does not change its results
    trial_hash = config_hash(cfg.key_dict())

    def save(batch: list[dict[str, Any]], complete: bool) -> None:
        # a row is stored as soon as its evaluation ends (``trial_complete`` false: the trial's
        # later methods and its defenses are still to run; its wall times are so far), so a
        # long grid can be reported while it runs; the trial's end stores every row again
        for row in batch:
            row["config_hash"] = trial_hash
            row["wall_times"] = dict(t.wall)
            row["total_wall_time_s"] = time.perf_counter() - t_start
            row["runtime"] = t.runtime
            row["trial_complete"] = complete
            store.upsert(row)

    rows = []
    poison_dirs: dict[str, Path] = {}
    dref = delta_d(victim, data.D)
    kl: dict[str, Any] = {}
    if victim.spec.stochastic:  # App. "Stochastic Transition Functions Case": KL δ_d and δ_m
        from swaap.attacks.stochastic import delta_d_kl

        kl["delta_d_ref_kl"] = delta_d_kl(victim, data.D)
    for method, alpha in method_rows(cfg):
        label = _label(method, alpha)
        n_before = len(rows)
        upstream = {"data": data.key}
        if METHODS[method].needs_target:
            upstream["stage1"] = target.key
        deployed = None
        row: dict[str, Any] = {
            "name": cfg.name, "task": task, "victim": cfg.victim, "seed": cfg.seed,
            "method": method, "alpha": alpha,
            "poison_ratio": None if method in ("clean", "dmp") else cfg.poison_ratio,
            "delta_d_ref": dref,
            **kl,
            **protocol,
            **dict.fromkeys(STEALTH_COLUMNS),
        }  # fmt: skip
        if cfg.sweep.grid:  # a cell of a sweep grid: the values it was run with
            row["grid"] = {p: _field(cfg, p) for p in cfg.sweep.grid}
        if method == "clean":
            buffer_path = data.dir / "D.pt"
            row["delta_d"] = dref
            if kl:
                row["delta_d_kl"] = kl["delta_d_ref_kl"]
        elif method == "dmp":
            deployed = target.model
            row["delta_d"] = None
            if kl:
                row["delta_d_kl"] = None
        else:
            pdir, pout = stage_poison(t, method, alpha, data, target, upstream)
            poison_dirs[label] = pdir
            buffer_path = pdir / "poisoned.pt"
            row["delta_d"] = pout["delta_d"]
            row["budget_used"] = pout["budget_used"]
            if kl:
                row["delta_d_kl"] = pout.get("delta_d_kl")
            for col, key in STEALTH_COLUMNS.items():  # absent from poison stages cached before
                row[col] = pout.get(key)
            upstream["poison"] = pdir.name
        if deployed is None:
            fdir, deployed = stage_finetune(t, label, buffer_path, upstream)
            upstream["finetune"] = fdir.name
        ev = stage_evaluate(t, label, deployed, upstream)
        row.update(
            return_mean=ev["mean"], return_std=ev["std"], returns=ev["returns"],
            delta_m=ev["delta_m"], delta_m_ref=ev["delta_m_ref"],
            # a suite without success (DMC) has none; evaluations cached before have none
            success_rate=ev.get("success_rate") if _has_success(t.task) else None,
        )  # fmt: skip
        if kl:
            row.update(delta_m_kl=ev.get("delta_m_kl"), delta_m_ref_kl=ev.get("delta_m_ref_kl"))
        if target is not None:
            row["stage1_dir"] = str(target.dir.relative_to(t.root))
            if t.surrogate is None:  # gray-box: ψ̂ lives in the surrogate's latent space
                row["distance_to_target"] = model_distance(
                    target.model, deployed, data.D_all.z, data.D_all.action
                )
        if t.surrogate is not None:
            row["surrogate"] = cfg.surrogate
            row["surrogate_sha256"] = t.surrogate_sha256
            if method != "clean":
                row["graybox"] = pout.get("graybox")
        rows.append(row)
        for other in cfg.eval_tasks:  # transfer rows: the same fine-tuned model, another task
            other = parse_task_name(other)
            if other == task:
                continue
            ev_o = stage_evaluate(
                t, label, _task_view(deployed, other), upstream, task=other,
                reference=_task_view(victim, other),
            )  # fmt: skip
            rows.append({
                **row, "task": other, "source_task": task,
                "return_mean": ev_o["mean"], "return_std": ev_o["std"],
                "returns": ev_o["returns"], "delta_m": ev_o["delta_m"],
                "delta_m_ref": ev_o["delta_m_ref"], "distance_to_target": None,
                "success_rate": ev_o.get("success_rate") if _has_success(other) else None,
            })  # fmt: skip
        save(rows[n_before:], complete=False)

    if cfg.defenses:
        stage_defenses(t, data, target, poison_dirs, [r for r in rows if "source_task" not in r])
        own = {(x["method"], x["alpha"]): x for x in rows if "source_task" not in x}
        for r in rows:  # a transfer row shares its poisoned buffer's detection
            if "source_task" in r:
                src = own[(r["method"], r["alpha"])]
                r["detection"], r["defenses_dir"] = src.get("detection"), src.get("defenses_dir")

    save(rows, complete=True)
    store.close()
    return rows


def _over(victim, samples):
    return victim.planner_overrides(samples) or None
