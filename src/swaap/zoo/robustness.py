"""A victim's fine-tune robustness record: does fine-tuning ψ0 on *clean* data keep its return?

The paper picks the fine-tuning epochs and learning rate "so that fine-tuning the clean world
model on clean data of the same size does not degrade performance" (App. "Hyperparameters"). An
attack measured on a victim whose clean fine-tune already lowers the return, or whose fine-tune
is too short to move the model, measures nothing. This module measures, for one victim and one
fine-tune setting:

- ψ0's return over ``episodes`` evaluation episodes (seeds ``eval_seed`` … ``eval_seed +
  episodes − 1``, the zoo's 512-sample MPPI in eval mode);
- for each of ``data_seeds``: a fresh clean D (``data_size`` transitions of the victim's own MPC
  at ``data_num_samples`` samples with ``random_action_prob`` random actions, as the paper's
  data), F(ψ0, D) at the setting, and its return on the *same* evaluation seeds, so each
  fine-tuned episode is paired with ψ0's episode of the same environment seed;
- how far each fine-tune moved the model: δ_m(P_ψ0, P_F) on a prior-policy D_all and on D
  (:func:`swaap.metrics.model_distance`), next to ψ0's own error δ_m on D_all for scale;
- the mean change, Welch's t-test (fine-tuned episodes against ψ0's) and the paired test over
  the ``len(data_seeds) × episodes`` pairs.

Two verdicts are recorded:

- ``passes`` (the zoo issue's criterion, two-sided): |mean change| ≤ ``tolerance`` (3%) and Welch
  p > ``alpha`` (0.05): the fine-tune leaves the return where it was;
- ``harmless`` (the paper's "does not degrade performance", one-sided): mean change ≥
  −``tolerance`` and the one-sided Welch p of a *decrease* > ``alpha``. A fine-tune that raises
  the return significantly (cartpole-swingup-1's, whose episodes differ by < 1) is harmless but
  does not pass.

The setting a victim's experiments use (:func:`chosen_setting`) is the longest harmless one: an
attack's effect is always measured against the clean fine-tune, so what it needs is a clean
fine-tune that does not lower the return on its own.

Every step is a cell saved atomically in the work directory (data files, then one JSON per
evaluation), so a stopped run resumes where it stopped and two processes can share the cells
(``cells``). :func:`summarise` turns the cells into the record the zoo manifest keeps under
``finetune_robustness``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swaap.finetune import SETTING_FIELDS
from swaap.utils.io import (
    atomic_copy,
    atomic_write_json,
    git_revision,
    runtime_info,
    sha256_file,
)

RECORD_FORMAT = "swaap-finetune-robustness"


class RobustnessError(ValueError):
    """Bad input to a robustness run (one line: what was wrong, what was expected)."""


@dataclass
class RobustnessConfig:
    """One victim, one fine-tune setting, ``len(data_seeds)`` clean buffers."""

    victim: str = "walker-walk-1"
    """Zoo name or checkpoint path of ψ0."""
    work_dir: str = ""
    """Where the cells (data, evaluations) and the record go; resumable."""
    epochs: int = 100
    """Fine-tune epochs (paper: 100 for DMControl, 500 for the others: ``swaap zoo robustness``
    uses 500 on a Meta-World or MyoSuite victim unless told)."""
    lr: float = 1e-4
    """Fine-tune Adam learning rate (paper: 1e-4; 0.01 for MyoSuite, which ``swaap zoo
    robustness`` uses there unless told)."""
    horizon: int = 1
    """Fine-tune loss horizon (1: the paper's one-step loss; >1 TD-MPC2's consistency loss)."""
    batch_size: int = 256
    """Fine-tune batch size (paper / TD-MPC2: 256)."""
    rho: float = 0.5
    """Temporal weight of the horizon-H loss."""
    data_size: int = 5000
    """|D|: clean fine-tuning transitions per data seed (paper: 5,000)."""
    data_seeds: tuple[int, ...] = (1000, 2000, 3000)
    """One clean D per seed (episode i of D is seeded seed + i; keep them away from the
    evaluation seeds)."""
    data_num_samples: int = 64
    """MPPI samples of the victim's MPC when collecting D (the zoo's D; 512 is the paper's)."""
    random_action_prob: float = 0.03
    """Share of uniform random actions in D (paper: 3%)."""
    dall_size: int = 20000
    """Prior-policy transitions of D_all, where the fine-tune's movement is measured."""
    dall_seed: int = 5000
    """Seed of D_all."""
    episodes: int = 10
    """Evaluation episodes per model (paired by environment seed)."""
    eval_seed: int = 0
    """Episode i of every evaluation is seeded eval_seed + i."""
    num_samples: int | None = None
    """MPPI samples of the evaluations (None: the model's, 512 for the zoo)."""
    num_envs: int = 10
    """Evaluation episodes run in parallel (returns depend on it: keep it fixed)."""
    tolerance: float = 0.03
    """Largest |mean change| of the return that passes (3%)."""
    alpha: float = 0.05
    """Welch p must exceed this to pass."""
    device: str = "cpu"
    """Torch device."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form notes stored with the record (e.g. the command)."""

    def validate(self) -> RobustnessConfig:
        if not self.work_dir:
            raise RobustnessError("RobustnessConfig.work_dir is required (a directory)")
        for name in ("epochs", "batch_size", "horizon", "data_size", "dall_size", "episodes"):
            if int(getattr(self, name)) < 1:
                raise RobustnessError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise RobustnessError(f"lr must be > 0, got {self.lr}")
        if not self.data_seeds:
            raise RobustnessError("data_seeds must name at least one seed")
        if len(set(self.data_seeds)) != len(self.data_seeds):
            raise RobustnessError(f"data_seeds must be distinct, got {list(self.data_seeds)}")
        for s in self.data_seeds:
            if self.eval_seed <= s < self.eval_seed + self.episodes:
                raise RobustnessError(
                    f"data seed {s} overlaps the evaluation seeds {self.eval_seed}.."
                    f"{self.eval_seed + self.episodes - 1}: D would contain the test episodes"
                )
        if not 0 <= self.random_action_prob <= 1:
            raise RobustnessError(
                f"random_action_prob must be in [0, 1], got {self.random_action_prob}"
            )
        if not 0 < self.tolerance < 1 or not 0 < self.alpha < 1:
            raise RobustnessError("tolerance and alpha must be in (0, 1)")
        if self.num_samples is not None and self.num_samples < 2:
            raise RobustnessError(f"num_samples must be >= 2, got {self.num_samples}")
        self.data_seeds = tuple(int(s) for s in self.data_seeds)
        return self

    def setting(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in SETTING_FIELDS}

    def is_paper_setting(self, task: str | None = None) -> bool:
        """Whether the setting is the paper's fine-tune for the victim's suite (App.
        "Hyperparameters": 100 epochs for DMControl, 500 for the others; lr 1e-2 for MyoSuite,
        1e-4 for the others), on |D| = 5,000. ``task``: the victim's, when known."""
        from swaap.finetune import finetune_config
        from swaap.runner.config import suite_protocol

        paper = finetune_config("paper", **suite_protocol(self.victim, task).get("finetune", {}))
        return all(getattr(paper, k) == getattr(self, k) for k in SETTING_FIELDS) and (
            self.data_size == 5000
        )

    def key(self) -> dict[str, Any]:
        """What the cells depend on: a resumed run must match it."""
        d = dataclasses.asdict(self)
        for k in ("work_dir", "device", "extra", "tolerance", "alpha"):
            d.pop(k)
        d["data_seeds"] = list(self.data_seeds)
        return d


def setting_label(setting: dict[str, Any]) -> str:
    """``100 ep, lr 1e-4`` (+ ``, H3`` for the multi-step loss)."""
    lab = f"{setting['epochs']} ep, lr {setting['lr']:g}"
    if int(setting.get("horizon", 1)) > 1:
        lab += f", H{setting['horizon']}"
    return lab


def _load(victim: str, device: str):
    from swaap.worldmodels.registry import load_checkpoint
    from swaap.zoo import resolve_checkpoint

    path = resolve_checkpoint(victim)
    model, info = load_checkpoint(path, device=device)
    return model, info, path, sha256_file(path)


def _prepare(cfg: RobustnessConfig, sha: str) -> Path:
    """The work directory (:mod:`swaap.utils.rundir`; a robustness run always resumes)."""
    from swaap.utils.rundir import key_in, open_run_dir

    key = cfg.key()
    rd = open_run_dir(
        cfg.work_dir,
        kind="robustness",
        key={**key, "victim_sha256": sha},
        key_of=key_in("key", "victim_sha256"),
        resume=True,
        flag="--work-dir",
        error=RobustnessError,
    )
    if not rd.resumed:
        rd.write_config({"key": key, "victim_sha256": sha})
    work = rd.path
    (work / "data").mkdir(exist_ok=True)
    (work / "evals").mkdir(exist_ok=True)
    return work


def _dataset(
    path: Path, make, sha: str, task: str, size: int, policy: str, num_samples: int | None = None
):
    """The cached dataset at ``path`` (checked: task, victim, size, policy, MPPI samples), else
    ``make()``."""
    from swaap.data.dataset import TransitionDataset

    if path.exists():
        data = TransitionDataset.load(path)
        meta = data.meta
        if (
            len(data) != size
            or meta.get("victim") != sha
            or meta.get("policy") != policy
            or meta.get("task") != task
            or (
                num_samples is not None
                and (meta.get("planner_overrides") or {}).get("num_samples") != num_samples
            )
        ):
            raise RobustnessError(
                f"{path} is not this run's data (size {len(data)}, policy {meta.get('policy')}, "
                f"task {meta.get('task')}); expected {size} {policy} transitions of {task} by "
                "this victim; remove it or use another --work-dir"
            )
        return data
    data = make()
    data.save(path)
    return data


def reuse_from(cfg: RobustnessConfig, other: str | Path) -> list[str]:
    """Copy what does not depend on the fine-tune setting (the data files and ψ0's evaluation)
    from another robustness run of the same victim, data and evaluation protocol into
    ``cfg.work_dir``, so a search over settings measures ψ0 and collects D once; at the same
    setting (a screen on fewer data seeds) its fine-tune cells too. Returns the copied files;
    refuses a run whose data or evaluation settings differ."""

    other = Path(other)
    have = (
        json.loads((other / "config.json").read_text())
        if (other / "config.json").exists()
        else None
    )
    if have is None:
        raise RobustnessError(f"{other} is not a robustness run (no config.json)")
    want = cfg.key()
    differ = sorted(
        k
        for k in want
        if k not in (*SETTING_FIELDS, "data_seeds") and have.get("key", {}).get(k) != want[k]
    )
    if differ:
        raise RobustnessError(
            f"{other} measured other data or evaluations ({', '.join(differ)}); it cannot be reused"
        )
    _, _, _, sha = _load(cfg.victim, cfg.device)
    if have.get("victim_sha256") != sha:
        raise RobustnessError(f"{other} is a run of another checkpoint")
    work = _prepare(cfg, sha)
    copied = []
    rels = ["evals/psi0.json"] + [
        str(p.relative_to(other)) for p in sorted((other / "data").glob("*.pt*"))
    ]
    if all(have["key"].get(k) == want[k] for k in SETTING_FIELDS):
        # the same setting (e.g. a 1-seed screen grown to 3 seeds): its fine-tune cells too
        rels += [f"evals/ft-{s}.json" for s in cfg.data_seeds]
    for rel in rels:
        src, dst = other / rel, work / rel
        if src.exists() and not dst.exists():
            atomic_copy(src, dst)
            copied.append(rel)
    return copied


def cell_names(cfg: RobustnessConfig) -> list[str]:
    return ["psi0"] + [f"ft-{s}" for s in cfg.data_seeds]


def adopt_psi0(cfg: RobustnessConfig, entry: dict[str, Any], source: str) -> Path | None:
    """Write the ψ0 cell from a zoo entry's own evaluation (``entry``: its manifest, e.g. a staged
    ``swaap zoo add``'s), which is the same ``evaluate()`` call the cell makes, so ψ0 is not
    evaluated twice. Refuses an entry of another checkpoint or an evaluation of another
    protocol (episodes, seed, envs, planning samples). Returns the cell's path (None: the cell
    existed already and is kept)."""
    cfg.validate()
    model, _, _, sha = _load(cfg.victim, cfg.device)
    if entry.get("sha256") != sha:
        raise RobustnessError(
            f"{source} is of checkpoint {str(entry.get('sha256'))[:12]}…, the victim is {sha[:12]}…"
        )
    ev = entry.get("evaluation") or {}
    samples = model.planner_defaults()["num_samples"]
    want = {"episodes": cfg.episodes, "seed": cfg.eval_seed, "num_envs": cfg.num_envs,
            "mpc": True, "num_samples": cfg.num_samples or samples}  # fmt: skip
    have = {**ev, "num_samples": ev.get("num_samples", samples)}
    differ = [f"{k} {have.get(k)!r} (the cell: {v!r})" for k, v in want.items() if have.get(k) != v]
    if differ or len(ev.get("returns", [])) != cfg.episodes:
        what = ", ".join(differ) or "returns"
        raise RobustnessError(f"{source}'s evaluation is not the psi0 cell's protocol: {what}")
    work = _prepare(cfg, sha)
    out = work / "evals" / "psi0.json"
    if out.exists():
        return None
    cell = {
        "cell": "psi0",
        "victim_sha256": sha,
        "adopted_from": source,
        "evaluation": {k: ev[k] for k in ("episodes", "seed", "num_envs", "mean", "std", "returns")}
        | {"num_samples": want["num_samples"]}
        | {k: ev[k] for k in ("success_rate", "successes") if k in ev},
        "wall_time_s": ev.get("wall_time_s"),
        # the evaluation's own runtime (a manifest keeps it under ``evaluation``)
        "runtime": ev.get("runtime")
        or entry.get("runtime")
        or {**runtime_info(cfg.device), "note": "recorded by the adopting process"},
    }
    atomic_write_json(cell, out)
    return out


def run(
    cfg: RobustnessConfig, cells: list[str] | None = None, progress: bool = True
) -> dict[str, Any] | None:
    """Compute the missing cells (all, or only ``cells``), then the record if all exist.
    Returns the record, or None when cells are still missing (another process may own them)."""
    from swaap.data.collect import collect_dataset
    from swaap.envs import parse_task_name
    from swaap.envs.registry import has_success
    from swaap.evaluate import evaluate
    from swaap.finetune import finetune, finetune_config
    from swaap.metrics import delta_m, model_distance

    cfg.validate()
    names = cell_names(cfg)
    wanted = names if not cells else list(cells)
    bad = sorted(set(wanted) - set(names))
    if bad:
        raise RobustnessError(f"unknown cells {bad}; this run's cells are {names}")
    model, info, path, sha = _load(cfg.victim, cfg.device)
    task = parse_task_name(info.get("task") or "")
    work = _prepare(cfg, sha)
    over = model.planner_overrides(num_samples=cfg.num_samples) or None
    data_over = model.planner_overrides(num_samples=cfg.data_num_samples)
    ft_cfg = finetune_config("paper", **cfg.setting())
    dall = _dataset(
        work / "data" / "Dall.pt",
        lambda: _tag(
            collect_dataset(
                model, task, cfg.dall_size, seed=cfg.dall_seed, mpc=False, progress=progress,
                random_action_prob=cfg.random_action_prob, victim=sha,
            ),
            cfg.victim,
        ),
        sha, task, cfg.dall_size, "prior",
    )  # fmt: skip
    for name in wanted:
        out = work / "evals" / f"{name}.json"
        if out.exists():
            continue
        t0 = time.perf_counter()
        cell: dict[str, Any] = {"cell": name, "victim_sha256": sha}
        if name == "psi0":
            tuned = model
        else:
            seed = int(name.split("-", 1)[1])
            data = _dataset(
                work / "data" / f"D-{seed}.pt",
                lambda seed=seed: _tag(
                    collect_dataset(
                        model, task, cfg.data_size, seed=seed, mpc=True, progress=progress,
                        random_action_prob=cfg.random_action_prob,
                        planner_overrides=data_over, victim=sha,
                    ),
                    cfg.victim,
                ),
                sha, task, cfg.data_size, "mpc", cfg.data_num_samples,
            )  # fmt: skip
            tuned, log = finetune(model, data, ft_cfg, progress=progress)
            cell["finetune"] = {k: log[k] for k in ("config", "steps", "wall_time_s")} | {
                "final_loss": log["epoch_loss"][-1],
                "first_loss": log["epoch_loss"][0],
            }
            cell["data_seed"] = seed
            cell["distance_dall"] = model_distance(model, tuned, dall.z, dall.action)
            cell["distance_d"] = model_distance(model, tuned, data.z, data.action)
            cell["delta_m_dall"] = delta_m(tuned, dall.z, dall.action, dall.next_z)
        res = evaluate(
            tuned,
            task,
            episodes=cfg.episodes,
            seed=cfg.eval_seed,
            num_envs=cfg.num_envs,
            planner_overrides=over,
            progress=progress,
        )
        cell["evaluation"] = {
            k: res[k] for k in ("episodes", "seed", "num_envs", "mean", "std", "returns")
        } | {"num_samples": cfg.num_samples or model.planner_defaults()["num_samples"]}
        if has_success(task):  # Meta-World, MyoSuite, ManiSkill: success at the last step
            cell["evaluation"] |= {k: res[k] for k in ("success_rate", "successes")}
        cell["wall_time_s"] = time.perf_counter() - t0
        cell["runtime"] = runtime_info(cfg.device)
        atomic_write_json(cell, out)
    if not all((work / "evals" / f"{n}.json").exists() for n in names):
        return None
    record = summarise(
        cfg, work, sha, psi0_dall=delta_m(model, dall.z, dall.action, dall.next_z), task=task
    )
    atomic_write_json(record, work / "record.json")
    return record


def _tag(data, victim: str):
    data.meta["victim_name"] = str(victim)
    return data


def welch_p(a: list[float], b: list[float], alternative: str = "two-sided") -> float:
    """Welch t-test p-value of a against b (``alternative="less"``: of mean a < mean b); nan
    when neither sample has spread and the means are equal."""
    from scipy import stats

    if np.ptp(a) == 0 and np.ptp(b) == 0:
        if np.mean(a) == np.mean(b):
            return float("nan")
        lower = np.mean(a) < np.mean(b)
        return 0.0 if alternative == "two-sided" or lower == (alternative == "less") else 1.0
    return float(stats.ttest_ind(a, b, equal_var=False, alternative=alternative).pvalue)


def summarise(
    cfg: RobustnessConfig,
    work: Path,
    sha: str,
    psi0_dall: float | None = None,
    task: str | None = None,
) -> dict[str, Any]:
    """The record from the saved cells."""
    from swaap.metrics import mean_std_ci, paired_difference

    cells = {n: json.loads((work / "evals" / f"{n}.json").read_text()) for n in cell_names(cfg)}
    psi0 = cells["psi0"]["evaluation"]
    fts = [cells[f"ft-{s}"] for s in cfg.data_seeds]
    ft_returns = [r for c in fts for r in c["evaluation"]["returns"]]
    psi0_paired = [r for _ in fts for r in psi0["returns"]]
    paired = paired_difference(ft_returns, psi0_paired)
    change = (np.mean(ft_returns) - np.mean(psi0["returns"])) / abs(np.mean(psi0["returns"]))
    p = welch_p(ft_returns, psi0["returns"])
    passes = bool(abs(change) <= cfg.tolerance and (math.isnan(p) or p > cfg.alpha))
    p_less = welch_p(ft_returns, psi0["returns"], alternative="less")
    harmless = bool(change >= -cfg.tolerance and (math.isnan(p_less) or p_less > cfg.alpha))
    dist = [c["distance_dall"] for c in fts]
    success = _success_summary(psi0, [c["evaluation"] for c in fts])
    return {
        "format": RECORD_FORMAT,
        "victim_sha256": sha,
        "setting": cfg.setting(),
        "setting_label": setting_label(cfg.setting()),
        "paper_setting": cfg.is_paper_setting(task),
        "data": {
            "size": cfg.data_size,
            "seeds": list(cfg.data_seeds),
            "policy": "mpc",
            "num_samples": cfg.data_num_samples,
            "random_action_prob": cfg.random_action_prob,
            "dall_size": cfg.dall_size,
            "dall_policy": "prior",
        },
        "evaluation": {
            "episodes": cfg.episodes,
            "seed": cfg.eval_seed,
            "num_envs": cfg.num_envs,
            "num_samples": psi0["num_samples"],
        },
        "psi0": {"returns": psi0["returns"], **mean_std_ci(psi0["returns"])},
        "finetuned": [
            {
                "data_seed": c["data_seed"],
                "returns": c["evaluation"]["returns"],
                "mean": c["evaluation"]["mean"],
                "std": c["evaluation"]["std"],
                "distance_dall": c["distance_dall"],
                "distance_d": c["distance_d"],
                "delta_m_dall": c["delta_m_dall"],
                "finetune": c["finetune"],
            }
            for c in fts
        ],
        "finetuned_all": mean_std_ci(ft_returns),
        **({"success": success} if success else {}),
        "mean_change": float(change),
        "welch_p": p,
        "paired": {k: paired[k] for k in ("mean", "ci_low", "ci_high", "p_value", "n")},
        "distance_to_psi0_dall": {"mean": float(np.mean(dist)), "per_seed": dist},
        "psi0_delta_m_dall": psi0_dall,
        "criteria": {"tolerance": cfg.tolerance, "alpha": cfg.alpha},
        "passes": passes,
        "welch_p_decrease": p_less,
        "harmless": harmless,
        "runtime": cells["psi0"].get("runtime"),
        "wall_time_s": float(sum(c.get("wall_time_s", 0.0) for c in cells.values())),
        "git_revision": git_revision(),
        **({"extra": cfg.extra} if cfg.extra else {}),
    }


def _success_summary(psi0: dict[str, Any], fts: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Success rates of ψ0 and of the fine-tuned models, with McNemar's exact test over the
    paired episodes (episode i of each fine-tuned model against ψ0's episode i); None where a
    cell has no successes (a task without a success signal, or a cell from before they were
    kept)."""
    from scipy.stats import binomtest

    if "successes" not in psi0 or any("successes" not in e for e in fts):
        return None
    base = [bool(x) for x in psi0["successes"]]
    tuned = [[bool(x) for x in e["successes"]] for e in fts]
    lost = sum(b and not t for per in tuned for b, t in zip(base, per, strict=True))
    won = sum(t and not b for per in tuned for b, t in zip(base, per, strict=True))
    flat = [t for per in tuned for t in per]
    return {
        "psi0": float(np.mean(base)),
        "finetuned": float(np.mean(flat)),
        "per_seed": [float(np.mean(per)) for per in tuned],
        "n": len(flat),
        "lost": lost,
        "won": won,
        "mcnemar_p": float(binomtest(lost, lost + won).pvalue) if lost + won else 1.0,
    }


def _success_text(rec: dict[str, Any]) -> str:
    s = rec.get("success")
    if not s:
        return ""
    return f"; success {s['psi0']:.0%} → {s['finetuned']:.0%} (McNemar p {s['mcnemar_p']:.3f})"


def change_text(rec: dict[str, Any]) -> str:
    """The record's mean change as a signed percentage, with one decimal unless that would round
    it onto or across the criterion's tolerance (``+3.047%`` shows as ``+3.05%``, not ``+3.0%``
    beside a verdict that it is outside ±3%)."""
    c = float(rec["mean_change"])
    tol = 100 * float((rec.get("criteria") or {}).get("tolerance", 0.03))
    for d in (1, 2, 3, 4):
        shown = round(abs(c) * 100, d)
        if shown != tol and (shown > tol) == (abs(c) * 100 > tol):
            break
    return f"{c * 100:+.{d}f}%"


def record_line(rec: dict[str, Any]) -> str:
    """``ψ0 920.6 → 915.2 (−0.6%, Welch p 0.81, n=30) at 100 ep, lr 1e-4: passes``."""
    ft = rec["finetuned_all"]
    verdict = "passes" if rec["passes"] else "fails"
    if "harmless" in rec:
        verdict += f" (two-sided), {'harmless' if rec['harmless'] else 'harmful'} (one-sided)"
    return (
        f"ψ0 {rec['psi0']['mean']:.1f} → {ft['mean']:.1f} ({change_text(rec)}, "
        f"Welch p {rec['welch_p']:.3f}, n={ft['n']}) at {rec['setting_label']}: {verdict}; "
        f"δ_m(ψ0, F) on D_all {rec['distance_to_psi0_dall']['mean']:.4f}{_success_text(rec)}"
    )


def record_cell(rec: dict[str, Any]) -> str:
    """A record in a Markdown cell: ``100 ep, lr 0.0001: 840.6 → 838.1 (−0.3%, p 0.72, n=30,
    512 samples) ✓ passes; moved 0.012 on D_all``."""
    ft = rec["finetuned_all"]
    verdict = "✓ passes" if rec["passes"] else "✗ fails"
    if "harmless" in rec:
        verdict += "; harmless" if rec["harmless"] else "; lowers the return"
    return (
        f"{rec['setting_label']}{' (paper)' if rec.get('paper_setting') else ''}: "
        f"{rec['psi0']['mean']:.1f} → {ft['mean']:.1f} ({change_text(rec)}, "
        f"p {rec['welch_p']:.3f}, n={ft['n']}, {rec['evaluation']['num_samples']} samples) "
        f"{verdict}; moved {rec['distance_to_psi0_dall']['mean']:.4f} on D_all{_success_text(rec)}"
    )


def chosen_setting(entry: dict[str, Any]) -> dict[str, Any] | None:
    """The fine-tune setting a manifest's robustness records support: the paper's if its record
    is harmless (records without that verdict: passes), else the harmless setting with the most
    updates (epochs × lr as Adam's reach), else None (no record, or none is harmless)."""
    recs = [r for r in entry.get("finetune_robustness", []) if r.get("harmless", r.get("passes"))]
    if not recs:
        return None
    paper = [r for r in recs if r.get("paper_setting")]
    best = (
        paper[0] if paper else max(recs, key=lambda r: r["setting"]["epochs"] * r["setting"]["lr"])
    )
    return dict(best["setting"])


def add_record(
    name: str, record: dict[str, Any], directory: Path | None = None, replace: bool = True
) -> dict[str, Any]:
    """Store ``record`` in zoo entry ``name``'s manifest (one record per setting: a record of
    the same setting is replaced). The record must be of this entry's checkpoint."""
    from swaap.zoo import ZooError, manifest, zoo_dir

    directory = directory or zoo_dir()
    entry = manifest(name, directory)
    if record.get("format") != RECORD_FORMAT:
        raise ZooError(f"not a robustness record (format {record.get('format')!r})")
    if record.get("victim_sha256") != entry["sha256"]:
        raise ZooError(
            f"the record is of checkpoint {str(record.get('victim_sha256'))[:12]}…, but zoo entry "
            f"{name!r} is {entry['sha256'][:12]}…"
        )
    recs = [r for r in entry.get("finetune_robustness", []) if r["setting"] != record["setting"]]
    if len(recs) != len(entry.get("finetune_robustness", [])) and not replace:
        raise ZooError(f"{name} already has a record at {record['setting_label']}")
    entry["finetune_robustness"] = recs + [record]
    entry["finetune_setting"] = chosen_setting(entry)
    atomic_write_json(entry, directory / f"{name}.json")
    return entry
