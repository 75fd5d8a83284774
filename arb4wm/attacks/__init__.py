"""Attacks: objectives (Eq. 4-8), optimizers (FGSM, PGD, MI-FGSM, APGD) and the named attack
settings, temporal modes, defenses."""
from __future__ import annotations

from .defenses import DEFAULTS as DEFENSE_DEFAULTS
from .defenses import Defense, make_defense
from .objectives import (ABBREVIATIONS, OBJECTIVES, ZERO_GRADIENT_AT_ORIGIN, Reference,
                         dynamics_consistency, gaussian_kl, get_objective, latent_drift,
                         policy_divergence, policy_entropy, value_suppression)
from .optimizers import (OPTIMIZERS, SETTINGS, apgd, attack_loop, check_setting, fgsm, mifgsm,
                         pgd, pgd_madry, uniform_noise)
from .temporal import MODES, schedule

__all__ = ["ABBREVIATIONS", "DEFENSE_DEFAULTS", "Defense", "MODES", "OBJECTIVES", "OPTIMIZERS",
           "Reference", "SETTINGS", "ZERO_GRADIENT_AT_ORIGIN", "apgd", "attack_loop",
           "check_setting", "dynamics_consistency",
           "fgsm", "gaussian_kl", "get_objective", "latent_drift", "make_defense", "mifgsm",
           "pgd", "pgd_madry", "policy_divergence", "policy_entropy", "schedule", "uniform_noise",
           "value_suppression"]
