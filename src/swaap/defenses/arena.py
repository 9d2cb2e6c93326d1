"""The evaluation arena: every defense against a set of poisoned buffers, side by side.

For the clean victim ψ0, its clean fine-tuning buffer D, a clean calibration set (the attacker's
D_all works: 100 clean trajectories of 500 steps, the paper's CUSUM calibration) and poisoned
buffers D̃ (SWAAP at several α, SWAAP (Random), PGD, ...):

* residual filter (De-Pois style): threshold at the clean (1 − FPR) quantile of e_ψ0 on the
  calibration set; TPR / FPR / precision / F1 / ROC-AUC per buffer, δ_d and δ_d,ref;
* CUSUM: median / MAD from the calibration trajectories, τ for 5% FPR from the held-out clean
  trajectories (the clean D: 10 trajectories), per buffer the paper's table row (ROC-AUC, TPR at
  τ, empirical FPR, mean residual) and the ROC figure;
* TRIM: F(ψ0, ·) with and without TRIM (β), next to the no-attack (clean D) and perfect-filter
  (D̃ without its poisoned transitions) references; per fine-tune the distance to the target
  δ_m(P_ψ̂, ·) on the calibration states (given a target) and, with ``eval_episodes``, the MPC
  return with δ_m and δ_m,ref;
* test-time monitor (with ``eval_episodes``): windowed δ_m alarm calibrated on the clean
  fine-tune's rollouts; alarm rate and time to first alarm of each deployed model;
* latent PCA: the paper's two panels per buffer.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import torch

from swaap.data.dataset import TransitionDataset
from swaap.defenses.base import FIXED_FPRS
from swaap.defenses.pca import plot_latent_pca
from swaap.defenses.plots import plot_roc
from swaap.defenses.registry import DEFENSES, defenses, fitted_filter
from swaap.utils.io import atomic_write_json, atomic_write_text, safe_name

__all__ = ["ArenaConfig", "run_arena", "arena_markdown"]


@dataclasses.dataclass
class ArenaConfig:
    """Settings of :func:`run_arena`."""

    target_fpr: float = 0.05
    """False-positive rate the residual filter and CUSUM thresholds are calibrated for."""
    c_kappa: float = 0.5
    """CUSUM allowance κ = c_κ · MAD."""
    trim_beta: float = 0.2
    """β: TRIM drops the top-β residuals of every minibatch."""
    trust_weight: float = 1.0
    """μ of the trust-region fine-tune (``trust_region``): the weight of the mean squared
    distance of P_ψ from ψ0's predictions on each minibatch's inputs."""
    clip_quantile: float = 0.5
    """Per-sample clipping (``per_sample_clip``): each transition's gradient is clipped to this
    quantile of its minibatch's per-sample gradient norms."""
    noise_multiplier: float = 0.0
    """Per-sample clipping: Gaussian noise of std noise_multiplier × the clip norm added to the
    summed gradient (0: clipping alone)."""
    extra_defenses: list[str] = dataclasses.field(default_factory=list)
    """Opt-in registered defenses to run besides the default ones (``per_sample_clip``, whose
    per-sample gradients cost ~25x a plain fine-tune: 686 s against 27 s for 100 epochs of 2,000
    transitions on cartpole-swingup-1, one busy Zen-1 core;
    docs/results/arena-adaptive-demo-cartpole)."""
    finetune_epochs: int | None = None
    """Epochs of every fine-tune; None: those of the victim's own fine-tune (the ``finetune``
    argument of :func:`run_arena`, i.e. the experiment's ``finetune`` section in ``swaap run``;
    without it the paper's 100)."""
    finetune_lr: float | None = None
    """Learning rate of every fine-tune; None: the victim's (paper: 1e-4)."""
    finetune_horizon: int | None = None
    """Latent rollout length of every fine-tune's loss; None: the victim's (1, the paper's
    one-step loss; see :attr:`swaap.finetune.FinetuneConfig.horizon`)."""
    eval_episodes: int = 0
    """MPC episodes per fine-tuned model (0: no returns, no test-time monitor)."""
    eval_seed: int = 0
    """Episode i of every evaluation is seeded eval_seed + i."""
    eval_samples: int | None = None
    """MPPI samples of the evaluations (None: the victim's)."""
    monitor_window: int = 50
    """Test-time monitor window W (steps)."""
    pca: bool = True
    """Draw the latent-PCA panels per buffer."""
    seed: int | None = None
    """Fine-tuning seed; None: the victim's fine-tune's (0 without one)."""

    def validate(self) -> ArenaConfig:
        for name in ("target_fpr", "trim_beta"):
            v = getattr(self, name)
            if not 0 < v < 1:
                raise ValueError(f"ArenaConfig.{name} must be in (0, 1), got {v}")
        from swaap.defenses.registry import DEFENSES

        unknown = sorted(set(self.extra_defenses) - set(DEFENSES))
        if unknown:
            raise ValueError(
                f"ArenaConfig.extra_defenses: unknown {unknown}; registered: {sorted(DEFENSES)}"
            )
        if self.trust_weight < 0:
            raise ValueError(f"ArenaConfig.trust_weight must be >= 0, got {self.trust_weight}")
        if not 0 < self.clip_quantile <= 1:
            raise ValueError(
                f"ArenaConfig.clip_quantile must be in (0, 1], got {self.clip_quantile}"
            )
        if self.noise_multiplier < 0:
            raise ValueError(
                f"ArenaConfig.noise_multiplier must be >= 0, got {self.noise_multiplier}"
            )
        if self.c_kappa < 0:
            raise ValueError(f"ArenaConfig.c_kappa must be >= 0, got {self.c_kappa}")
        if self.finetune_epochs is not None and self.finetune_epochs < 1:
            raise ValueError(
                f"ArenaConfig.finetune_epochs must be >= 1 (or None), got {self.finetune_epochs}"
            )
        if self.finetune_lr is not None and not self.finetune_lr > 0:
            raise ValueError(
                f"ArenaConfig.finetune_lr must be > 0 (or None), got {self.finetune_lr}"
            )
        if self.finetune_horizon is not None and self.finetune_horizon < 1:
            raise ValueError(
                f"ArenaConfig.finetune_horizon must be >= 1 (or None), got {self.finetune_horizon}"
            )
        if self.eval_episodes < 0 or self.monitor_window < 1:
            raise ValueError("ArenaConfig.eval_episodes must be >= 0 and monitor_window >= 1")
        return self

    def finetune_config(self, base=None):
        """The :class:`~swaap.finetune.FinetuneConfig` of every arena fine-tune: ``base`` (the
        victim's own fine-tune; default the paper's) with this config's non-None overrides."""
        from swaap.finetune import FinetuneConfig

        over = {
            k: v
            for k, v in (
                ("epochs", self.finetune_epochs),
                ("lr", self.finetune_lr),
                ("horizon", self.finetune_horizon),
                ("seed", self.seed),
            )
            if v is not None
        }
        return dataclasses.replace(base or FinetuneConfig(), **over).validate()


def _evaluate(model, victim, task, cfg: ArenaConfig) -> tuple[dict[str, Any], TransitionDataset]:
    from swaap.evaluate import evaluate
    from swaap.metrics import mean_std_ci

    over = victim.planner_overrides(cfg.eval_samples) or None
    r = evaluate(
        model, task, cfg.eval_episodes, seed=cfg.eval_seed, reference=victim,
        planner_overrides=over, keep_data=True,
    )  # fmt: skip
    d = r.pop("data")
    out = {k: r[k] for k in ("mean", "std", "returns", "delta_m", "delta_m_ref", "wall_time_s")}
    out["ci"] = mean_std_ci(r["returns"])
    return out, d


DETECTOR_METRICS = ("tpr", "fpr", "precision", "f1", "roc_auc")
#: the ROC curve read at fixed FPRs (swaap.defenses.base.FIXED_FPRS)
FIXED_FPR_KEYS = tuple(f"tpr_at_fpr_{level:g}" for level in FIXED_FPRS)
"""The columns of the every-data-filter table."""


def detector_table(
    victim,
    calibration: TransitionDataset,
    clean: TransitionDataset,
    poisoned: dict[str, TransitionDataset],
    cfg: ArenaConfig,
    fitted: dict[str, Any] | None = None,
) -> dict[str, dict[str, Any]]:
    """``{filter: {buffer: metrics, "title", "unit"}}`` for every registered data filter, fitted
    on the clean calibration data (``fitted`` reuses ones already fitted), each buffer scored
    against its ground-truth poison mask (:data:`DETECTOR_METRICS`)."""
    out: dict[str, dict[str, Any]] = {}
    for defense in (
        d for d in defenses("data_filter") if d.default or d.name in cfg.extra_defenses
    ):
        det = (fitted or {}).get(defense.name)
        if det is None:
            det = fitted_filter(defense, victim, cfg, calibration, clean)
        row: dict[str, Any] = {"title": defense.title, "unit": det.unit, "buffers": {}}
        for name, d in poisoned.items():
            m = det.evaluate(d)["metrics"]
            keys = ("n", "n_poisoned", *DETECTOR_METRICS, *FIXED_FPR_KEYS)
            row["buffers"][name] = {k: m.get(k) for k in keys}
        out[defense.name] = row
    return out


def run_arena(
    victim,
    clean: TransitionDataset,
    calibration: TransitionDataset,
    poisoned: dict[str, TransitionDataset],
    out_dir: str | Path,
    cfg: ArenaConfig | None = None,
    target=None,
    task: str | None = None,
    progress: bool = True,
    finetune_cfg=None,
) -> dict[str, Any]:
    """Run every defense; write ``report.json``, ``report.md`` and the figures to ``out_dir``.
    ``task`` is needed with ``cfg.eval_episodes > 0``. ``finetune_cfg`` is the victim's own
    :class:`~swaap.finetune.FinetuneConfig`; every arena fine-tune uses it, with the arena's
    explicit ``finetune_*`` / ``seed`` overrides (see :meth:`ArenaConfig.finetune_config`)."""
    from swaap.finetune import finetune
    from swaap.metrics import model_distance

    cfg = (cfg or ArenaConfig()).validate()
    if not poisoned:
        raise ValueError("run_arena needs at least one poisoned buffer")
    for name in poisoned:  # a buffer's name names its PCA figures in out_dir
        safe_name(name, "poisoned buffer name")
    for name, d in {"clean": clean, "calibration": calibration, **poisoned}.items():
        d.validate(f"arena data {name!r}")
        d.check_model(victim, f"arena data {name!r}")
    if cfg.eval_episodes and not task:
        raise ValueError("eval_episodes > 0 needs the task")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    report: dict[str, Any] = {"config": dataclasses.asdict(cfg), "buffers": list(poisoned)}

    # residual filter
    filt = fitted_filter(DEFENSES["residual_filter"], victim, cfg, calibration, clean)
    report["residual_filter"] = {}
    for name, d in poisoned.items():
        rep = filt.evaluate(d)
        rep_clean, _ = filt.detect(d, clean=clean)
        report["residual_filter"][name] = {
            "metrics": rep["metrics"],
            "delta_d": rep_clean["delta_d"],
            "delta_d_ref": rep_clean["delta_d_ref"],
            "threshold": rep.get("threshold"),
            "n_flagged": rep.get("n_flagged"),
        }

    # CUSUM: calibration trajectories from the calibration set, held-out clean = D
    cusum = fitted_filter(DEFENSES["cusum"], victim, cfg, calibration, clean)
    report["cusum"] = {"fit": dict(cusum.fit_info_), "rows": {}}
    curves = {}
    for name, d in poisoned.items():
        row = cusum.roc_report(d)
        if "roc" in row:
            curves[name] = row.pop("roc")
        row.pop("metrics", None)
        report["cusum"]["rows"][name] = row
    if curves:
        where = f" on {task}" if task else ""
        plot_roc(curves, out / "cusum_roc.png", title=f"CUSUM ROC{where}, one panel per buffer")
        report["figures"] = ["cusum_roc.png"]
    else:
        report["figures"] = []

    # every registered data filter (the two above and any added one), one table
    report["detectors"] = detector_table(
        victim, calibration, clean, poisoned, cfg, fitted={"residual_filter": filt, "cusum": cusum}
    )

    # latent PCA
    if cfg.pca:
        report["pca"] = {}
        for name, d in poisoned.items():
            if bool(d.poisoned.any()):
                info = plot_latent_pca(victim, clean, d, out, prefix=f"pca_{name}")
                report["pca"][name] = {k: v for k, v in info.items() if k not in ("paths",)} | {
                    "files": [Path(p).name for p in info.get("paths", {}).values()]
                }
                report["figures"] += [Path(p).name for p in info.get("paths", {}).values()]

    # TRIM and the references
    ft_cfg = cfg.finetune_config(finetune_cfg)
    report["finetune_config"] = dataclasses.asdict(ft_cfg)
    runs: dict[str, dict[str, Any]] = {}
    models: dict[str, Any] = {}

    def tune(key: str, data: TransitionDataset, trainer=None) -> None:
        robust = None
        if trainer is not None:  # a registered robust trainer, told the truth to count drops
            robust = trainer.make(victim, cfg)
            if hasattr(robust, "ground_truth"):
                truth = torch.as_tensor(data.poisoned, dtype=torch.bool)
                robust.ground_truth = truth.flatten().cpu()
        model, log = finetune(victim, data, ft_cfg, robust=robust, progress=progress)
        entry: dict[str, Any] = {
            "kept_fraction": log["kept_fraction"],
            "final_loss": log["epoch_loss"][-1],
            "wall_time_s": log["wall_time_s"],
        }
        if robust is not None and hasattr(robust, "summary"):
            entry[trainer.name] = robust.summary()
        if target is not None:
            entry["distance_to_target"] = model_distance(
                target, model, calibration.z, calibration.action
            )
        runs[key] = entry
        models[key] = model

    # TRIM, the trust region and any registered robust trainer; opt-in ones when asked
    trainers = [d for d in defenses("robust_trainer") if d.default or d.name in cfg.extra_defenses]
    tune("no-attack", clean)
    for rt in trainers:
        tune(f"no-attack + {rt.title}", clean, rt)
    for name, d in poisoned.items():
        tune(name, d)
        for rt in trainers:
            tune(f"{name} + {rt.title}", d, rt)
        if bool(d.poisoned.any()):
            tune(f"{name} + perfect filter", d.subset(~d.poisoned))
    if target is not None:
        report["distance_to_target_psi0"] = model_distance(
            target, victim, calibration.z, calibration.action
        )

    # returns and the test-time monitor
    if cfg.eval_episodes:
        rollouts: dict[str, TransitionDataset] = {}
        for key, model in models.items():
            r, d = _evaluate(model, victim, task, cfg)
            runs[key]["eval"] = r
            rollouts[key] = d
        monitor = DEFENSES["test_time_monitor"].make(victim, cfg).fit(rollouts["no-attack"])
        report["monitor"] = {}
        for key, model in models.items():
            rep, _ = monitor.detect(rollouts[key], model)
            report["monitor"][key] = {
                k: rep[k]
                for k in (
                    "window_alarm_rate",
                    "episode_alarm_rate",
                    "time_to_first_alarm_mean",
                    "delta_m",
                    "threshold",
                )
            }
    report["finetunes"] = runs
    report["wall_time_s"] = time.perf_counter() - t0
    atomic_write_json(report, out / "report.json")
    atomic_write_text(arena_markdown(report), out / "report.md")
    return report


def _f(x: Any, spec: str = ".3f") -> str:
    return "–" if x is None else format(x, spec)


def arena_markdown(report: dict[str, Any]) -> str:
    """The arena's tables as Markdown: residual filter, the paper's CUSUM table, the TRIM
    comparison (and test-time monitor when evaluated)."""
    lines = ["# Defenses", ""]
    lines += [
        "## Residual filter (ψ_ref = ψ0, threshold for "
        f"{100 * report['config']['target_fpr']:g}% FPR on clean calibration data)",
        "",
        "| buffer | TPR | FPR | precision | F1 | ROC-AUC | δ_d | δ_d,ref |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in report["residual_filter"].items():
        m = r["metrics"]
        lines.append(
            f"| {name} | {_f(m.get('tpr'))} | {_f(m.get('fpr'))} | {_f(m.get('precision'))} | "
            f"{_f(m.get('f1'))} | {_f(m.get('roc_auc'))} | {_f(r['delta_d'], '.4f')} | "
            f"{_f(r['delta_d_ref'], '.4f')} |"
        )
    lines += [
        "",
        "## CUSUM (trajectories; τ for 5% FPR on held-out clean trajectories)",
        "",
        "| buffer | ROC-AUC | TPR | empirical FPR | mean residual | poisoned / clean traj. |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in report["cusum"]["rows"].items():
        lines.append(
            f"| {name} | {_f(r['roc_auc'])} | {_f(r['tpr'])} | {_f(r['empirical_fpr'])} | "
            f"{_f(r['mean_residual'], '.4f')} | {r['n_poisoned_trajectories']} / "
            f"{r['n_clean_trajectories']} |"
        )
    if report.get("detectors"):
        lines += [
            "",
            "## Every registered data filter (fitted on the clean calibration data)",
            "",
            "| filter | unit | buffer | TPR | FPR | precision | F1 | ROC-AUC | TPR at 1% FPR "
            "| TPR at 5% FPR |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for row in report["detectors"].values():
            for name, m in row["buffers"].items():
                lines.append(
                    f"| {row['title']} | {row['unit']} | {name} | "
                    + " | ".join(_f(m.get(k)) for k in (*DETECTOR_METRICS, *FIXED_FPR_KEYS))
                    + " |"
                )
        lines += [
            "",
            "TPR, FPR, precision, F1: at the threshold calibrated on clean data; TPR at 1% / 5% "
            "FPR: the ROC curve of the buffer's own scores read at that FPR (an oracle "
            "threshold).",
        ]
    lines += ["", "## TRIM and references (F(ψ0, ·))", ""]
    has_eval = any("eval" in r for r in report["finetunes"].values())
    head = "| fine-tuned on | kept | poisoned dropped | distance to target |"
    sep = "|---|---|---|---|"
    if has_eval:
        head += " return | δ_m | δ_m,ref |"
        sep += "---|---|---|"
    lines += [head, sep]
    for key, r in report["finetunes"].items():
        trim = next((r[d.name] for d in defenses("robust_trainer") if d.name in r), {})
        row = (
            f"| {key} | {_f(r['kept_fraction'])} | {_f(trim.get('poisoned_dropped_fraction'))} | "
            f"{_f(r.get('distance_to_target'), '.4f')} |"
        )
        if has_eval:
            e = r.get("eval") or {}
            row += (
                f" {_f(e.get('mean'), '.1f')} ± {_f(e.get('std'), '.1f')} | "
                f"{_f(e.get('delta_m'), '.4f')} | {_f(e.get('delta_m_ref'), '.4f')} |"
            )
        lines.append(row)
    if "distance_to_target_psi0" in report:
        lines += ["", f"ψ0's distance to the target: {report['distance_to_target_psi0']:.4f}."]
    if "monitor" in report:
        lines += [
            "",
            "## Test-time monitor (windowed δ_m, threshold from the clean fine-tune's rollouts)",
            "",
            "| deployed model | window alarm rate | episode alarm rate | first alarm (mean step) |",
            "|---|---|---|---|",
        ]
        for key, r in report["monitor"].items():
            lines.append(
                f"| {key} | {_f(r['window_alarm_rate'])} | {_f(r['episode_alarm_rate'])} | "
                f"{_f(r['time_to_first_alarm_mean'], '.0f')} |"
            )
    lines += ["", f"Figures: {', '.join(report.get('figures', []))}.", ""]
    return "\n".join(lines)


def _jsonable(obj: Any) -> Any:  # pragma: no cover - debugging aid
    return json.loads(json.dumps(obj, default=str))
