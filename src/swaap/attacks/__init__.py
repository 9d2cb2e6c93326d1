"""Attacks on world-model fine-tuning data: SWAAP Stage 2 and its baselines."""

from swaap.attacks.baselines import (
    dmp_data,
    perturbed_target,
    swaap_random,
    swaap_random_direct,
    value_descent_target,
)
from swaap.attacks.stage2 import PoisonResult, Stage2Config, poison, stage2_config

__all__ = [
    "PoisonResult",
    "Stage2Config",
    "dmp_data",
    "perturbed_target",
    "poison",
    "stage2_config",
    "swaap_random",
    "swaap_random_direct",
    "value_descent_target",
]

# Offline PGD / FGSM transition perturbation and the online state-perturbation variant.
from swaap.attacks.pgd import PGDConfig, fgsm_poison, perturb_latent, pgd_poison  # noqa: E402

__all__ += ["PGDConfig", "fgsm_poison", "perturb_latent", "pgd_poison"]
