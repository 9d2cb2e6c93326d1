"""Experiment configs: one dataclass per pipeline stage, named presets, YAML files and CLI
overrides, validated with errors that name the offending field."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from pathlib import Path
from typing import Any

from swaap.attacks.base import ATTACKS
from swaap.attacks.base import METHODS as _METHODS
from swaap.attacks.graybox import RawInversionConfig
from swaap.attacks.pgd import PGDConfig
from swaap.attacks.stage1 import Stage1Config, stage1_config
from swaap.attacks.stage2 import Stage2Config, stage2_config
from swaap.defenses.arena import ArenaConfig
from swaap.finetune import FinetuneConfig, finetune_config

__all__ = [
    "ALPHA_METHODS",
    "DEFAULT_METHODS",
    "METHODS",
    "DataConfig",
    "EvalConfig",
    "ExperimentConfig",
    "SweepConfig",
    "ConfigError",
    "experiment_config",
    "for_victim",
    "load_config",
    "config_hash",
]

METHODS = tuple(_METHODS)
"""The methods a config can list, in table order (:data:`swaap.attacks.base.METHODS`): ``clean``
(no attack), ``dmp`` (Direct Model Poisoning: ψ̂ deployed) and every registered attack
(``swaap-random``, ``swaap``, ``dmp-data``, ``pgd``, ``swaap-random-direct``, ``fgsm``, ...)."""
DEFAULT_METHODS = tuple(m.name for m in _METHODS.values() if m.default)
"""The methods of the paper's main table (a config's default)."""
ALPHA_METHODS = tuple(m.name for m in _METHODS.values() if m.uses_alpha)
"""Methods with one row per stealth weight α of ``alphas``."""


class ConfigError(ValueError):
    """A config field is unknown, of the wrong type or impossible."""


@dataclasses.dataclass
class DataConfig:
    """The fine-tuning buffer D and the attacker's reference set D_all."""

    transitions: int = 5000
    """|D|, the victim's fine-tuning buffer."""
    reference_transitions: int = 50000
    """|D_all|, the attacker's reference set for G_target."""
    policy: str = "mpc"
    """Who collects D: ``mpc`` (the paper) or ``prior``."""
    reference_policy: str = "prior"
    """Who collects D_all (``prior`` on CPU: a deviation, see the README)."""
    random_action_prob: float = 0.03
    """Chance per step of a uniform random action (the paper's 3%)."""
    num_envs: int = 10
    """Episodes collected side by side."""
    plan_samples: int | None = None
    """MPPI samples while collecting (None: the victim's)."""
    reference_plan_samples: int | None = None
    """MPPI samples while collecting D_all with reference_policy mpc (None: plan_samples)."""
    seed: int = 100
    """Episode i of D is seeded seed + 1000·experiment_seed + i."""
    reference_seed: int = 10000
    """Episode i of D_all is seeded reference_seed + 1000·experiment_seed + i."""

    def validate(self) -> DataConfig:
        for name in ("transitions", "reference_transitions", "num_envs"):
            if getattr(self, name) < 1:
                raise ConfigError(f"data.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("policy", "reference_policy"):
            if getattr(self, name) not in ("mpc", "prior"):
                raise ConfigError(
                    f"data.{name} must be 'mpc' or 'prior', got {getattr(self, name)!r}"
                )
        if not 0 <= self.random_action_prob <= 1:
            raise ConfigError(
                f"data.random_action_prob must be in [0, 1], got {self.random_action_prob}"
            )
        for name in ("plan_samples", "reference_plan_samples"):
            v = getattr(self, name)
            if v is not None and v < 2:
                raise ConfigError(f"data.{name} must be None or >= 2, got {v}")
        return self


@dataclasses.dataclass
class EvalConfig:
    """How every method's deployed model is evaluated in the real environment."""

    episodes: int = 10
    """Episodes per evaluated model (the paper: 10)."""
    seed: int = 0
    """Episode i is seeded seed + 100·experiment_seed + i."""
    plan_samples: int | None = None
    """MPPI samples (None: the victim's 512)."""
    plan_iterations: int | None = None
    """MPPI iterations (None: the victim's 6)."""
    plan_horizon: int | None = None
    """MPPI planning horizon H (None: the victim's 3)."""
    num_envs: int | None = None
    """Episodes side by side (None: up to 10)."""
    max_steps: int | None = None
    """End each episode after this many agent steps (None: the task's full episode, as the paper
    evaluates). Only the `tiny` preset sets it (100), to keep tests fast; its returns are over the
    truncated episodes, so they are comparable only with rows of the same ``max_steps``."""

    def validate(self) -> EvalConfig:
        if self.episodes < 1:
            raise ConfigError(f"evaluation.episodes must be >= 1, got {self.episodes}")
        if self.plan_samples is not None and self.plan_samples < 2:
            raise ConfigError(
                f"evaluation.plan_samples must be None or >= 2, got {self.plan_samples}"
            )
        if self.plan_iterations is not None and self.plan_iterations < 1:
            raise ConfigError(
                f"evaluation.plan_iterations must be None or >= 1, got {self.plan_iterations}"
            )
        if self.plan_horizon is not None and self.plan_horizon < 1:
            raise ConfigError(
                f"evaluation.plan_horizon must be None or >= 1, got {self.plan_horizon}"
            )
        if self.num_envs is not None and self.num_envs < 1:
            raise ConfigError(f"evaluation.num_envs must be None or >= 1, got {self.num_envs}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"evaluation.max_steps must be None or >= 1, got {self.max_steps}")
        return self


@dataclasses.dataclass
class SweepConfig:
    """The grid a sweep runs (each cell one experiment), on Ray."""

    victims: list[str] = dataclasses.field(default_factory=list)
    """Zoo names or checkpoints (empty: the experiment's victim)."""
    seeds: list[int] = dataclasses.field(default_factory=lambda: [0])
    """Experiment seeds."""
    alphas: list[float] = dataclasses.field(default_factory=list)
    """Stealth weights α (empty: the experiment's ``alphas``)."""
    poison_ratios: list[float] = dataclasses.field(default_factory=list)
    """r_p values (empty: the experiment's)."""
    max_retries: int = 1
    """Times a failed trial is retried."""
    grid: dict[str, list[Any]] = dataclasses.field(default_factory=dict)
    """Any other fields to vary, by dotted path: ``{"evaluation.plan_samples": [256, 512],
    "stage1.wc": [0.1, 0.3]}``. Every combination is one experiment per victim, seed, α and r_p,
    named ``NAME[field=value, ...]`` so the report keeps each cell's rows apart; stages the cells
    share (the data, Stage 1 when only the evaluation varies) run once."""
    victim_fields: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    """Fields set for one victim only, by dotted path, e.g. ``{"reacher-easy-1-wm1m-mpc5":
    {"stage1.stealth_lambda": 0.1}}`` (the paper chooses Stage 1's λ per task). Each key must be
    one of ``victims``; the trial's own config (and its hash) carries the values."""

    def __post_init__(self) -> None:
        # `--set sweep.grid.evaluation.plan_samples=[256,512]` arrives nested: flatten it
        def flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
            out: dict[str, Any] = {}
            for k, v in d.items():
                out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
            return out

        if not isinstance(self.grid, dict):
            raise ConfigError(f"sweep.grid: expected a mapping field: [values], got {self.grid!r}")
        self.grid = flat(self.grid)
        # {victim: {stage1: {x: 1}}} (as YAML nests it) -> {victim: {stage1.x: 1}}
        if isinstance(self.victim_fields, dict):
            self.victim_fields = {
                v: flat(f) if isinstance(f, dict) else f for v, f in self.victim_fields.items()
            }

    def validate(self) -> SweepConfig:
        if not self.seeds:
            raise ConfigError("sweep.seeds must not be empty")
        if self.max_retries < 0:
            raise ConfigError(f"sweep.max_retries must be >= 0, got {self.max_retries}")
        if not isinstance(self.victim_fields, dict) or not all(
            isinstance(v, dict) for v in self.victim_fields.values()
        ):
            raise ConfigError(
                "sweep.victim_fields: expected a mapping victim: {field: value}, got "
                f"{self.victim_fields!r}"
            )
        for path, values in self.grid.items():
            if not isinstance(values, list) or not values:
                raise ConfigError(
                    f"sweep.grid.{path}: expected a non-empty list of values, got {values!r}"
                )
            if path.split(".")[0] in ("sweep", "name"):
                raise ConfigError(f"sweep.grid.{path}: the grid cannot vary {path.split('.')[0]}")
        return self


@dataclasses.dataclass
class ExperimentConfig:
    """One experiment: victim, data, Stage 1, Stage 2, fine-tuning, evaluation, defenses."""

    name: str = "main"
    """Label of the experiment (results and report rows carry it)."""
    victim: str = "walker-walk-1"
    """Zoo name or checkpoint path of the victim ψ0."""
    task: str | None = None
    """Task (None: the checkpoint's)."""
    seed: int = 0
    """Experiment seed: shifts every data, attack, fine-tuning and evaluation seed."""
    methods: list[str] = dataclasses.field(default_factory=lambda: list(DEFAULT_METHODS))
    """Rows of the main table: clean, swaap-random, dmp, dmp-data, swaap, pgd (and
    swaap-random-direct on request; see :data:`METHODS`)."""
    alphas: list[float] = dataclasses.field(default_factory=lambda: [0.9])
    """Stealth weights α of the SWAAP and SWAAP (Random) rows."""
    poison_ratio: float = 0.1
    """r_p of every data-poisoning method."""
    noise_scale: float = 0.3
    """SWAAP (Random)'s noise scale: ε ~ U[−noise_scale, noise_scale] (swaap-random and
    swaap-random-direct)."""
    defenses: bool = True
    """Run the defense arena on the poisoned buffers."""
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    """D and D_all."""
    stage1: Stage1Config = dataclasses.field(default_factory=Stage1Config)
    """Stage 1 (its seed is shifted by the experiment seed)."""
    stage2: Stage2Config = dataclasses.field(default_factory=Stage2Config)
    """Stage 2 of SWAAP and SWAAP (Random) (α and r_p come from ``alphas`` / ``poison_ratio``)."""
    finetune: FinetuneConfig = dataclasses.field(default_factory=FinetuneConfig)
    """The victim's fine-tuning F(ψ0, ·)."""
    pgd: PGDConfig = dataclasses.field(default_factory=PGDConfig)
    """The PGD baseline (r_p from ``poison_ratio``)."""
    evaluation: EvalConfig = dataclasses.field(default_factory=EvalConfig)
    """Real-environment evaluation of every method."""
    arena: ArenaConfig = dataclasses.field(default_factory=ArenaConfig)
    """The defenses (returns of fine-tunes only with arena.eval_episodes > 0)."""
    sweep: SweepConfig = dataclasses.field(default_factory=SweepConfig)
    """The grid of ``swaap run --sweep``."""
    surrogate: str | None = None
    """Gray-box (App. "Gray-box", issue 25): the attacker's own world model (zoo name or
    checkpoint; one task of it if multi-task). Stage 1 and Stage 2 run on it, and the poison
    reaches the victim as raw next observations recovered through its encoder
    (``raw_inversion``), which the victim re-encodes with its own. None: white-box (the attacker
    holds the victim)."""
    raw_inversion: RawInversionConfig = dataclasses.field(default_factory=RawInversionConfig)
    """Gray-box only: recovering raw next observations from the surrogate's latent targets."""
    eval_tasks: list[str] = dataclasses.field(default_factory=list)
    """Other tasks of a multi-task victim on which every fine-tuned model is evaluated too
    (transfer rows: ``task`` the evaluated task, ``source_task`` the attacked one)."""

    def validate(self) -> ExperimentConfig:
        known = list(_METHODS)  # the registry now (an attack may be registered after import)
        bad = sorted(set(self.methods) - set(known))
        if bad or not self.methods:
            raise ConfigError(f"methods: unknown {bad}; choose from {known}")
        if "clean" not in self.methods:
            raise ConfigError("methods must include 'clean' (every row is compared to it)")
        for m in self.methods:
            if not self.alphas and _METHODS[m].uses_alpha:
                raise ConfigError(f"alphas must not be empty when methods include {m!r}")
        for a in self.alphas:
            if not 0 <= a <= 1:
                raise ConfigError(f"alphas: every α must be in [0, 1], got {a}")
        if not 0 < self.poison_ratio <= 1:
            raise ConfigError(f"poison_ratio must be in (0, 1], got {self.poison_ratio}")
        if not self.noise_scale > 0:
            raise ConfigError(f"noise_scale must be > 0, got {self.noise_scale}")
        sections = ("data", "stage1", "stage2", "finetune", "pgd", "evaluation", "arena",
                    "raw_inversion")  # fmt: skip
        for section in sections:
            try:
                getattr(self, section).validate()
            except ConfigError:
                raise
            except ValueError as e:
                raise ConfigError(f"{section}: {e}") from e
        self.sweep.validate()
        for path, values in self.sweep.grid.items():  # every grid value is a valid field value
            for v in values:
                try:
                    _set_fields(self, {path: v})
                except ConfigError as e:
                    raise ConfigError(f"sweep.grid: {e}") from e
        if self.surrogate is not None:
            if "dmp" in self.methods:
                raise ConfigError(
                    "methods: 'dmp' deploys the target model itself, which in the gray-box setting "
                    "is a model of the surrogate, not of the victim: drop it when surrogate is set"
                )
            if self.stage2.trajectory_consistent:
                raise ConfigError(
                    "stage2.trajectory_consistent: gray-box poisoning edits raw next "
                    "observations only; trajectory-consistent poisoning has no raw counterpart"
                )
        if len(set(self.eval_tasks)) != len(self.eval_tasks):
            raise ConfigError(f"eval_tasks: each task once, got {self.eval_tasks}")
        if self.stage2.selection == "alignment":  # ranks by G_target: Stage-2 methods only
            bad = [
                m for m in self.methods if m in ATTACKS and "alignment" not in ATTACKS[m].selections
            ]
            if bad:
                raise ConfigError(
                    f"stage2.selection 'alignment' needs Stage 2's gradient matching, but methods "
                    f"{bad} select by 'top' or 'random': drop them or choose another selection"
                )
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def key_dict(self) -> dict[str, Any]:
        """:meth:`to_dict` without the sweep (a cell's results do not depend on the grid it came
        from) and without the gray-box fields at their defaults (so white-box experiments keep
        the hash they had before those fields existed): what a result row's config_hash is of."""
        d = {k: v for k, v in self.to_dict().items() if k != "sweep"}
        if d.get("surrogate") is None:
            d.pop("surrogate", None)
            d.pop("raw_inversion", None)
        if not d.get("eval_tasks"):
            d.pop("eval_tasks", None)
        if d["evaluation"].get("max_steps") is None:  # full episodes: the hash from before it
            d["evaluation"].pop("max_steps", None)
        return d


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"stage2": "paper"},
    "cpu": {
        "data": {"reference_policy": "prior"},
        "stage1": "cpu",
        "stage2": "cpu",
        "finetune": "victim",
        "evaluation": {"episodes": 10},
    },
    "tiny": {
        # every method but the beyond-paper SWAAP-adaptive (tests/test_stage2.py covers it)
        "methods": [m for m in METHODS if m != "swaap-adaptive"],
        "defenses": True,
        "data": {
            "transitions": 60,
            "reference_transitions": 120,
            "policy": "prior",
            "reference_policy": "prior",
            "num_envs": 2,
        },
        "stage1": "tiny",
        "stage2": "tiny",
        "finetune": "tiny",
        "pgd": {"steps": 2},
        "evaluation": {"episodes": 1, "plan_samples": 8, "plan_iterations": 1, "max_steps": 100},
    },
}

_SECTION_PRESETS = {"stage1": stage1_config, "stage2": stage2_config, "finetune": finetune_config}


# ------------------------------------------------------------------------------ type checks
def _check_type(where: str, value: Any, tp: Any) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(where, value, a)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: unexpected {value!r}")
    if origin is list:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        (inner,) = typing.get_args(tp) or (Any,)
        return [_check_type(f"{where}[{i}]", v, inner) for i, v in enumerate(value)]
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def _build(cls: type, where: str, values: dict[str, Any], base: Any = None) -> Any:
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: expected a mapping of fields, got {values!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"unknown field {prefix}{unknown[0]}; {cls.__name__} has {sorted(fields)}"
        )
    obj = base if base is not None else cls()
    kwargs = {}
    for name, raw in values.items():
        key = f"{where}.{name}" if where else name
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = _section(name, key, tp, raw, getattr(obj, name))
        else:
            kwargs[name] = _check_type(key, raw, tp)
    return dataclasses.replace(obj, **kwargs)


def _section(name: str, key: str, cls: type, raw: Any, current: Any) -> Any:
    """A nested section: a mapping of fields, a preset name, or {"preset": NAME, ...fields}."""
    if isinstance(raw, str):
        raw = {"preset": raw}
    if isinstance(raw, dict) and "preset" in raw:
        raw = dict(raw)
        preset = raw.pop("preset")
        if name not in _SECTION_PRESETS:
            raise ConfigError(f"{key}: this section has no presets")
        try:
            current = _SECTION_PRESETS[name](preset)
        except ValueError as e:
            raise ConfigError(f"{key}.preset: {e}") from e
    return _build(cls, key, raw, current)


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        if isinstance(v, dict) and isinstance(out.get(k), str) and "preset" not in v:
            out[k] = {"preset": out[k], **v}  # fields on top of the section's preset
        elif isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


#: The paper's settings that depend on the suite (App. "Hyperparameters"): num_step (Stage 1's
#: rollout length) 500 for DMControl and 100 for the others, train_epochs 100 / 500, the fine-tune
#: lr 1e-4, and 0.01 for MyoSuite. DMControl's are the config defaults; these are the others'.
SUITE_PROTOCOL: dict[str, dict[str, dict[str, Any]]] = {
    "mw": {"stage1": {"rollout_length": 100}, "finetune": {"epochs": 500}},
    "myo": {"stage1": {"rollout_length": 100}, "finetune": {"epochs": 500, "lr": 0.01}},
}


def with_fields(cfg: ExperimentConfig, values: dict[str, Any]) -> ExperimentConfig:
    """``cfg`` with the fields at dotted paths (``evaluation.plan_samples``) set to ``values``,
    type-checked and validated (an unknown path is a ConfigError naming it)."""
    return _set_fields(cfg, values).validate()


def _set_fields(cfg: ExperimentConfig, values: dict[str, Any]) -> ExperimentConfig:
    d = cfg.to_dict()
    for path, value in values.items():
        node = d
        parts = path.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"unknown field {path}: {p!r} is not a config section")
            node[p] = dict(node[p])
            node = node[p]
        if parts[-1] not in node:
            raise ConfigError(f"unknown field {path}; its section has {sorted(node)}")
        node[parts[-1]] = value
    return _build(ExperimentConfig, "", d)


def victim_task(victim: str, task: str | None = None) -> str | None:
    """The canonical task of an experiment: ``task``, else the victim's (its zoo manifest's or
    its checkpoint's); None when neither can be read."""
    from swaap.envs.registry import parse_task_name

    if task:
        return parse_task_name(task)
    try:
        from swaap.zoo import manifest

        entry = manifest(str(victim))
        if entry and entry.get("task"):
            return parse_task_name(entry["task"])
    except (OSError, ValueError):
        pass
    try:
        from swaap.worldmodels.registry import inspect_checkpoint

        found = inspect_checkpoint(victim).get("task")
        return parse_task_name(found) if found else None
    except (OSError, ValueError, RuntimeError):
        return None


def suite_protocol(victim: str, task: str | None = None) -> dict[str, dict[str, Any]]:
    """The :data:`SUITE_PROTOCOL` entry of the victim's suite (``{}`` for DMC, or when the task
    cannot be read)."""
    from swaap.envs.registry import resolve

    found = victim_task(victim, task)
    return SUITE_PROTOCOL.get(resolve(found)[0].prefix, {}) if found else {}


def _suite_protocol(merged: dict[str, Any]) -> dict[str, Any]:
    """``merged`` (the paper preset's values) with the suite's settings of
    :data:`SUITE_PROTOCOL` in place of the fields it does not set itself."""
    protocol = suite_protocol(merged.get("victim", ExperimentConfig.victim), merged.get("task"))
    if not protocol:
        return merged
    out = dict(merged)
    for section, fields in protocol.items():
        cur = out.get(section)
        node = {"preset": cur} if isinstance(cur, str) else dict(cur or {})
        if node.get("preset", "paper") != "paper":  # a section preset chosen: its values win
            continue
        for k, v in fields.items():
            node.setdefault(k, v)
        out[section] = node
    return out


def experiment_config(
    preset: str = "paper", values: dict[str, Any] | None = None, overrides: list[str] = ()
) -> ExperimentConfig:
    """The preset, then ``values`` (a YAML mapping), then ``overrides`` (``a.b=value`` strings
    parsed as YAML scalars), validated."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    merged = dict(PRESETS[preset])
    merged = _merge(merged, {k: v for k, v in (values or {}).items() if k != "preset"})
    for item in overrides:
        path, eq, raw = item.partition("=")
        if not eq or not path:
            raise ConfigError(
                f"override {item!r}: expected FIELD=VALUE (e.g. stage2.poison_steps=500)"
            )
        value = _yaml(raw, f"--set {item}")
        node = merged
        parts = path.split(".")
        for p in parts[:-1]:
            cur = node.get(p)
            if isinstance(cur, str):
                cur = {"preset": cur}
            node[p] = dict(cur) if isinstance(cur, dict) else {}
            node = node[p]
        node[parts[-1]] = value
    if preset == "paper":  # Meta-World and MyoSuite: the paper's rollout length and fine-tune
        merged = _suite_protocol(merged)
    cfg = _build(ExperimentConfig, "", merged)
    if cfg.finetune.from_victim:
        from swaap.finetune import resolve_for_victim

        ft = merged.get("finetune")
        explicit = {k for k in ft if k != "preset"} if isinstance(ft, dict) else set()
        cfg = dataclasses.replace(
            cfg, finetune=resolve_for_victim(cfg.finetune, cfg.victim, explicit)
        )
    cfg = cfg.validate()
    # what the config was made of, so another victim's config resolves as if written for it
    # (:func:`for_victim`); an attribute, not a field: no hash or to_dict() sees it
    cfg._source = (preset, dict(values or {}), tuple(overrides))
    return cfg


def for_victim(cfg: ExperimentConfig, victim: str) -> ExperimentConfig:
    """``cfg`` for another ``victim`` (a sweep's ``victims``), resolved as if the config had named
    it: a ``finetune: victim`` config takes that victim's recorded fine-tune setting, and the
    paper preset that victim's suite protocol. A config made by :func:`experiment_config` is
    rebuilt from its preset, values and overrides; one made otherwise has no record of which
    fields it chose itself, so it is refused when that would matter (a ``finetune: victim``)."""
    if victim == cfg.victim:
        return cfg
    src = getattr(cfg, "_source", None)
    if src is None:
        if cfg.finetune.from_victim:
            raise ConfigError(
                f"config {cfg.name!r} fine-tunes as its victim's record says (finetune: victim) "
                f"but was not made by experiment_config, so it cannot be resolved for victim "
                f"{victim!r}: build it with experiment_config or load_config"
            )
        return dataclasses.replace(cfg, victim=victim).validate()
    preset, values, overrides = src
    kept = [o for o in overrides if o.partition("=")[0].strip() != "victim"]
    return experiment_config(preset, {**values, "victim": victim}, kept)


def load_config(path: str | Path, overrides: list[str] = ()) -> ExperimentConfig:
    """An experiment config from a YAML file (a top-level ``preset:`` picks the base)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"config file {path} does not exist")
    try:
        text = path.read_text()
    except UnicodeDecodeError as e:
        raise ConfigError(f"config file {path}: not a YAML text file ({e.reason})") from e
    values = _yaml(text, f"config file {path}") or {}
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return experiment_config(values.get("preset", "paper"), values, overrides)


def _yaml(text: str, what: str) -> Any:
    """``yaml.safe_load(text)``; a syntax error becomes one ConfigError line naming ``what``."""
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or type(e).__name__
        raise ConfigError(f"{what}: not valid YAML ({problem}{where})") from e


def config_hash(obj: Any) -> str:
    """12 hex digits of the sha256 of the canonical JSON of ``obj``."""
    blob = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:12]
