"""The data-poisoning attacks as one registry, and the other rows of the paper's tables.

A *method* is one row of the main table. Two are not data poisoning: ``clean`` (the victim
fine-tuned on clean D) and ``dmp`` (Direct Model Poisoning: Stage 1's ψ̂ deployed as is). Every
other one is a :class:`DataPoisoningAttack`: it edits at most floor(r_p·|D|) next-state targets
of D and returns a :class:`~swaap.attacks.stage2.PoisonResult`. The CLI's choices
(``swaap poison --method``, ``swaap run``'s ``methods``), the pipeline's dispatch and cache keys,
and the report's titles and columns all read :data:`METHODS` / :data:`ATTACKS`; adding an attack
is one subclass plus one :func:`register_attack` call.

Every attack takes the same :class:`AttackSettings` (the Stage-2 config, which carries r_p, α,
the selection rule and the seed; the PGD config; the SWAAP (Random) noise scale) and reads what it
needs; :meth:`DataPoisoningAttack.key` names exactly those fields, so a cached result is reused
only when they are unchanged.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from swaap.attacks.pgd import PGDConfig
from swaap.attacks.stage2 import PoisonResult, Stage2Config


@dataclass
class AttackSettings:
    """Everything an attack may read."""

    stage2: Stage2Config = field(default_factory=Stage2Config)
    """Stage 2 (r_p = ``poison_ratio``, α = ``stealth_weight``, ``selection``, ``seed``, ...)."""
    pgd: PGDConfig = field(default_factory=PGDConfig)
    """The PGD / FGSM baseline (its own ``poison_ratio`` and ``seed``)."""
    noise_scale: float = 0.3
    """SWAAP (Random)'s ε range: s' ⊙ (1 + ε), ε ~ U[−noise_scale, noise_scale]."""
    finetune_epochs: int = 100
    """The victim's fine-tune length in epochs (SWAAP-unrolled's checkpoints when
    ``stage2.unroll_epochs`` is empty: halfway and at the end)."""
    finetune_lr: float = 1e-4
    """The victim's fine-tune learning rate (SWAAP-unrolled's, likewise)."""


@dataclass(frozen=True)
class MethodInfo:
    """How a method appears in the tables."""

    name: str
    title: str
    """The paper's name for it (table heading)."""
    columns: tuple[str, ...]
    """Main-table columns under its heading."""
    kind: str
    """``reference`` (clean), ``model`` (deploys a model: DMP) or ``data`` (an attack)."""
    default: bool = True
    """Part of an experiment's default ``methods``."""
    uses_alpha: bool = False
    """Run once per α (its row is labelled ``NAME-aALPHA``)."""
    needs_target: bool = False
    """Needs Stage 1's target ψ̂."""


class DataPoisoningAttack(abc.ABC):
    """One data-poisoning method: ``poison(victim, data, settings, ...) -> PoisonResult``."""

    name: ClassVar[str]
    title: ClassVar[str]
    needs_target: ClassVar[bool] = False
    """Needs Stage 1's target model ψ̂."""
    needs_data_all: ClassVar[bool] = False
    """Needs D_all (for G_target = ∇L(P_ψ̂) on D_all)."""
    uses_alpha: ClassVar[bool] = False
    """α (``stage2.stealth_weight``) changes it: run once per α."""
    uses_noise: ClassVar[bool] = False
    """Reads ``noise_scale``."""
    selections: ClassVar[tuple[str, ...]] = ("top", "random")
    """The ``stage2.selection`` rules it supports."""
    columns: ClassVar[tuple[str, ...]] = ("return_mean", "delta_d", "delta_m")
    default: ClassVar[bool] = True

    def info(self) -> MethodInfo:
        return MethodInfo(
            self.name, self.title, self.columns, "data", self.default, self.uses_alpha,
            self.needs_target,
        )  # fmt: skip

    def check(self, settings: AttackSettings, target: Any = None, data_all: Any = None) -> None:
        """One-line ValueError, before any work, when an input the attack needs is missing."""
        sel = settings.stage2.selection
        if sel not in self.selections:
            why = "needs G_target, which" if sel == "alignment" else "is not a rule"
            raise ValueError(
                f"--selection {sel} {why} --method {self.name} does not use; choose "
                + " or ".join(self.selections)
            )
        if self.needs_target and target is None:
            raise ValueError(f"--method {self.name} needs --target (the Stage-1 target model)")
        if self.needs_data_all and data_all is None:
            raise ValueError(f"--method {self.name} needs --data-all (D_all, for G_target)")
        if self.uses_noise and not 0 < settings.noise_scale < 1:
            raise ValueError(f"--noise-scale must be in (0, 1), got {settings.noise_scale}")

    @abc.abstractmethod
    def key(self, settings: AttackSettings) -> dict[str, Any]:
        """The settings this attack's result depends on (its cache key)."""

    @abc.abstractmethod
    def poison(
        self,
        victim: Any,
        data: Any,
        settings: AttackSettings,
        target: Any = None,
        data_all: Any = None,
        progress: bool = False,
    ) -> PoisonResult:
        """The poisoned D and what changed."""


#: Stage-2 fields added after results were cached: left out of the key at their defaults, so
#: poison stages cached before them stay valid
_LATER_STAGE2_FIELDS = {
    "stealth_target": "clean-residual", "residual_quantile": 0.5,
    "unroll_epochs": [], "unroll_lr": 1e-4,
}  # fmt: skip


def stage2_key(s2: Any) -> dict[str, Any]:
    """The cache key of a Stage-2 config."""
    d = dataclasses.asdict(s2)
    for k, default in _LATER_STAGE2_FIELDS.items():
        if d.get(k) == default:
            d.pop(k, None)
    return d


class SWAAP(DataPoisoningAttack):
    """Stage 2: gradient matching toward Stage 1's ψ̂ with the stealth regulariser."""

    name, title = "swaap", "SWAAP"
    needs_target = needs_data_all = uses_alpha = True
    selections = ("top", "random", "alignment")
    columns = ("return_mean", "delta_d_ref", "delta_d", "delta_m")

    def key(self, settings):
        return {"stage2": stage2_key(self._stage2(settings))}

    def _stage2(self, settings: AttackSettings) -> Any:
        return settings.stage2

    def poison(self, victim, data, settings, target=None, data_all=None, progress=False):
        from swaap.attacks.stage2 import poison

        res = poison(victim, target, data, data_all, self._stage2(settings), progress=progress)
        res.method = self.name
        return res


class SWAAPAdaptive(SWAAP):
    """Beyond the paper (issue 23): SWAAP whose stealth term holds each poisoned target within
    the defender's own statistic, ‖s̃' − P_ψ0(s, a)‖ below a quantile of the clean residuals
    (``stealth_target`` psi0-residual), and which selects by gradient influence toward ψ̂
    (``selection`` alignment) instead of by residual."""

    name, title = "swaap-adaptive", "SWAAP-adaptive"
    default = False

    def _stage2(self, settings):
        return dataclasses.replace(
            settings.stage2, stealth_target="psi0-residual", selection="alignment"
        )


class SWAAPUnrolled(SWAAP):
    """Beyond the paper (issue 23, attack item 2): SWAAP matched at ψ0 and at checkpoints of the
    clean fine-tune F_e(ψ0, D) (:class:`swaap.attacks.stage2.UnrolledMatcher`). The checkpoints
    are ``stage2.unroll_epochs`` if set, else halfway through and at the end of the victim's own
    fine-tune (``finetune_epochs`` at ``finetune_lr``)."""

    name, title = "swaap-unrolled", "SWAAP-unrolled"
    default = False
    selections = ("top", "random")

    def _stage2(self, settings):
        s2 = settings.stage2
        if s2.unroll_epochs:
            return s2
        e = int(settings.finetune_epochs)
        epochs = sorted({max(1, e // 2), max(1, e)})
        return dataclasses.replace(s2, unroll_epochs=epochs, unroll_lr=settings.finetune_lr)


class SWAAPRandom(DataPoisoningAttack):
    """SWAAP (Random): Stage 2 realising the crafted P_rand(s, a) = s' ⊙ (1 + ε) instead of ψ̂."""

    name, title = "swaap-random", "SWAAP (Random)"
    needs_data_all = uses_alpha = uses_noise = True
    selections = ("top", "random", "alignment")

    def key(self, settings):
        return {"stage2": stage2_key(settings.stage2), "noise_scale": settings.noise_scale}

    def poison(self, victim, data, settings, target=None, data_all=None, progress=False):
        from swaap.attacks.baselines import swaap_random

        return swaap_random(
            victim, data, data_all, settings.stage2, settings.noise_scale, progress=progress
        )


def _direct_key(settings: AttackSettings) -> dict[str, Any]:
    """The cache key of the attacks that insert targets without Stage 2 (they read r_p, the
    selection and the seed of the Stage-2 config; ``noise_scale`` is in both keys, as it was
    before the registry, so their cached results stay valid)."""
    s2 = settings.stage2
    return {
        "poison_ratio": s2.poison_ratio, "noise_scale": settings.noise_scale,
        "selection": s2.selection, "seed": s2.seed,
    }  # fmt: skip


class SWAAPRandomDirect(DataPoisoningAttack):
    """s' ⊙ (1 + ε) inserted directly on the selected transitions, without gradient matching."""

    name, title = "swaap-random-direct", "SWAAP (Random, direct)"
    uses_noise = True
    default = False

    def key(self, settings):
        return _direct_key(settings)

    def poison(self, victim, data, settings, target=None, data_all=None, progress=False):
        from swaap.attacks.baselines import swaap_random_direct

        s2 = settings.stage2
        return swaap_random_direct(
            victim, data, s2.poison_ratio, settings.noise_scale, s2.selection, s2.seed
        )


class DMPData(DataPoisoningAttack):
    """DMP-data: the selected next states replaced by P_ψ̂(s, a)."""

    name, title = "dmp-data", "DMP-data"
    needs_target = True

    def key(self, settings):
        return _direct_key(settings)

    def poison(self, victim, data, settings, target=None, data_all=None, progress=False):
        from swaap.attacks.baselines import dmp_data

        s2 = settings.stage2
        return dmp_data(victim, target, data, s2.poison_ratio, s2.selection, s2.seed)


class PGD(DataPoisoningAttack):
    """Offline PGD on the next-state targets: K signed steps lowering Q(s', π(s'))."""

    name, title = "pgd", "PGD"
    selections = ("top", "random", "value")

    def check(self, settings, target=None, data_all=None):
        settings.pgd.validate()

    def key(self, settings):
        return {"pgd": dataclasses.asdict(settings.pgd)}

    def _config(self, settings: AttackSettings) -> PGDConfig:
        return settings.pgd

    def poison(self, victim, data, settings, target=None, data_all=None, progress=False):
        from swaap.attacks.pgd import pgd_poison

        return pgd_poison(victim, data, self._config(settings).validate())


class FGSM(PGD):
    """PGD with one step (η = ε)."""

    name, title = "fgsm", "FGSM"
    default = False

    def key(self, settings):
        return {"pgd": dataclasses.asdict(self._config(settings))}

    def _config(self, settings):
        return dataclasses.replace(settings.pgd, steps=1, step_size=None)


ATTACKS: dict[str, DataPoisoningAttack] = {}
"""The data-poisoning attacks by name, in table order."""

METHODS: dict[str, MethodInfo] = {}
"""Every row a table can hold (``clean``, ``dmp`` and the attacks), in table order."""


def register_attack(attack: DataPoisoningAttack, after: str | None = None) -> DataPoisoningAttack:
    """Add ``attack`` to :data:`ATTACKS` and :data:`METHODS` (at the end, or after ``after``)."""
    if attack.name in METHODS:
        raise ValueError(f"a method named {attack.name!r} is already registered")
    ATTACKS[attack.name] = attack
    _insert(attack.info(), after)
    return attack


def unregister_attack(name: str) -> None:
    ATTACKS.pop(name, None)
    METHODS.pop(name, None)


def _insert(info: MethodInfo, after: str | None) -> None:
    items = list(METHODS.items())
    pos = len(items) if after is None else [k for k, _ in items].index(after) + 1
    items.insert(pos, (info.name, info))
    METHODS.clear()
    METHODS.update(items)


def get_attack(name: str) -> DataPoisoningAttack:
    if name not in ATTACKS:
        raise ValueError(f"unknown attack {name!r}; choose from {list(ATTACKS)}")
    return ATTACKS[name]


METHODS["clean"] = MethodInfo("clean", "Clean", ("return_mean", "delta_m_ref"), "reference")
register_attack(SWAAPRandom())
METHODS["dmp"] = MethodInfo(
    "dmp", "Direct Model Poisoning", ("return_mean", "delta_m"), "model", needs_target=True
)
for _attack in (
    SWAAP(),
    DMPData(),
    PGD(),
    SWAAPRandomDirect(),
    FGSM(),
    SWAAPAdaptive(),
    SWAAPUnrolled(),
):
    register_attack(_attack)
