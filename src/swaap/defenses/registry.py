"""The defenses as registries, split the way ART splits them: data filters (detect poisoned
transitions or trajectories before fine-tuning), robust trainers (change how the victim
fine-tunes) and runtime monitors (watch the deployed model).

The arena (:func:`swaap.defenses.arena.run_arena`) fits every registered data filter on the
clean calibration data and scores every poisoned buffer with it (the "every data filter" table of
its report, next to the paper's own residual-filter, CUSUM, TRIM and monitor sections). Adding a
data filter is a :class:`~swaap.defenses.base.Detector` subclass plus one
:func:`register_defense` call; ``tests/test_registry.py`` adds a toy one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

KINDS = ("data_filter", "robust_trainer", "runtime_monitor")


@dataclass(frozen=True)
class Defense:
    """One defense and how the arena builds and fits it."""

    name: str
    """Registry name (the report's key)."""
    title: str
    """Heading in tables."""
    kind: str
    """``data_filter``, ``robust_trainer`` or ``runtime_monitor``."""
    make: Callable[[Any, Any], Any]
    """``make(victim, arena_config) -> defense`` (unfitted)."""
    fit: Callable[[Any, Any, Any], Any] | None = None
    """``fit(defense, calibration, clean) -> defense`` for data filters (default:
    ``defense.fit(calibration)``)."""
    default: bool = True
    """Whether the arena runs it unasked; an opt-in one (an expensive robust trainer) runs when
    named in ``ArenaConfig.extra_defenses``."""


DEFENSES: dict[str, Defense] = {}


def register_defense(defense: Defense) -> Defense:
    """Add ``defense`` (a taken name, or an unknown kind, is refused)."""
    if defense.kind not in KINDS:
        raise ValueError(f"defense kind must be one of {KINDS}, got {defense.kind!r}")
    if defense.name in DEFENSES:
        raise ValueError(f"a defense named {defense.name!r} is already registered")
    DEFENSES[defense.name] = defense
    return defense


def unregister_defense(name: str) -> None:
    DEFENSES.pop(name, None)


def defenses(kind: str) -> list[Defense]:
    """The registered defenses of one kind, in registration order."""
    if kind not in KINDS:
        raise ValueError(f"defense kind must be one of {KINDS}, got {kind!r}")
    return [d for d in DEFENSES.values() if d.kind == kind]


def fitted_filter(defense: Defense, victim: Any, cfg: Any, calibration: Any, clean: Any) -> Any:
    """A data filter built for ``victim`` and fitted on the clean calibration data."""
    det = defense.make(victim, cfg)
    return defense.fit(det, calibration, clean) if defense.fit else det.fit(calibration)


def _builtin() -> None:
    from swaap.defenses.alignment import GradientAlignmentFilter
    from swaap.defenses.cusum import CUSUMDetector
    from swaap.defenses.monitor import TestTimeMonitor
    from swaap.defenses.residual import ResidualFilter
    from swaap.defenses.robust_finetune import PerSampleClip, TrustRegion
    from swaap.defenses.spectral import SpectralSignatureFilter
    from swaap.defenses.trim import TRIM

    register_defense(
        Defense(
            "residual_filter", "Residual filter", "data_filter",
            lambda victim, cfg: ResidualFilter(victim, target_fpr=cfg.target_fpr),
        )
    )  # fmt: skip
    register_defense(
        Defense(
            "cusum", "CUSUM", "data_filter",
            lambda victim, cfg: CUSUMDetector(
                victim, target_fpr=cfg.target_fpr, c_kappa=cfg.c_kappa
            ),
            fit=lambda det, calibration, clean: det.fit(calibration, heldout=clean),
        )
    )  # fmt: skip
    register_defense(
        Defense(
            "spectral", "Spectral signature (dynamics gradients)", "data_filter",
            lambda victim, cfg: SpectralSignatureFilter(victim, target_fpr=cfg.target_fpr),
        )
    )  # fmt: skip
    register_defense(
        Defense(
            "alignment", "Gradient alignment (∇_ψ J)", "data_filter",
            lambda victim, cfg: GradientAlignmentFilter(victim, target_fpr=cfg.target_fpr),
        )
    )  # fmt: skip
    register_defense(
        Defense("trim", "TRIM", "robust_trainer", lambda victim, cfg: TRIM(cfg.trim_beta))
    )
    register_defense(
        Defense(
            "trust_region", "Trust region (ψ0)", "robust_trainer",
            lambda victim, cfg: TrustRegion(victim, weight=cfg.trust_weight),
        )
    )  # fmt: skip
    register_defense(
        Defense(
            "per_sample_clip", "Per-sample clip", "robust_trainer",
            lambda victim, cfg: PerSampleClip(
                clip_quantile=cfg.clip_quantile, noise_multiplier=cfg.noise_multiplier
            ),
            default=False,  # per-sample gradients: ~25x a plain fine-tune's time
        )
    )  # fmt: skip
    register_defense(
        Defense(
            "test_time_monitor", "Test-time δ_m monitor", "runtime_monitor",
            lambda victim, cfg: TestTimeMonitor(
                victim, window=cfg.monitor_window, target_false_alarm=cfg.target_fpr
            ),
        )
    )  # fmt: skip


_builtin()
