"""Temporal attack modes (paper §4.6): which agent steps of an episode are perturbed."""
from __future__ import annotations

import numpy as np

MODES = ("full", "first_half", "second_half", "sparse")


def check_mode(mode: str, n: int | None = None) -> None:
    if mode not in MODES:
        raise ValueError(f"unknown temporal mode {mode!r}; valid modes: {', '.join(MODES)}")
    if mode == "sparse" and (n is None or int(n) != n or n < 1):
        raise ValueError(f"sparse mode needs an integer n >= 1 (attack when t mod n = 0), got n={n!r}")


def schedule(mode: str, steps: int, n: int | None = None) -> np.ndarray:
    """Boolean mask (steps,) of attacked agent steps t = 0 .. steps-1.

    full: every step; first_half: t < steps/2; second_half: t >= steps/2; sparse: t mod n = 0.
    """
    check_mode(mode, n)
    t = np.arange(steps)
    if mode == "full":
        return np.ones(steps, bool)
    if mode == "first_half":
        return t < steps / 2
    if mode == "second_half":
        return t >= steps / 2
    return t % int(n) == 0
