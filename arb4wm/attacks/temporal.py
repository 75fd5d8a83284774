"""Temporal attack modes (paper §4.6): which agent steps of an episode are perturbed.

``full``, ``first_half``, ``second_half`` and ``sparse`` (every n-th step) are fixed schedules
(:func:`schedule`). ``timed`` is the strategically-timed attack of Lin et al. (IJCAI 2017), which
the paper does not have: it perturbs as many steps as ``sparse`` with the same n,
K = ceil(T / n), but chooses them online, per episode, from the victim's own sensitivity
(:class:`Timing`).
"""
from __future__ import annotations

import math

import numpy as np

MODES = ("full", "first_half", "second_half", "sparse", "timed")
BUDGETED = ("sparse", "timed")  # the modes that take n


def check_mode(mode: str, n: int | None = None) -> None:
    if mode not in MODES:
        raise ValueError(f"unknown temporal mode {mode!r}; valid modes: {', '.join(MODES)}")
    if mode in BUDGETED and (n is None or isinstance(n, bool) or int(n) != n or n < 1):
        what = "attack when t mod n = 0" if mode == "sparse" else "attack ceil(T/n) of T steps"
        raise ValueError(f"{mode} mode needs an integer n >= 1 ({what}), got n={n!r}")


def budget(steps: int, n: int) -> int:
    """K = ceil(steps / n): the steps ``sparse`` attacks in an episode of ``steps``, and the
    budget ``timed`` spends."""
    return math.ceil(steps / int(n))


def schedule(mode: str, steps: int, n: int | None = None) -> np.ndarray:
    """Boolean mask (steps,) of attacked agent steps t = 0 .. steps-1.

    full: every step; first_half: t < steps/2; second_half: t >= steps/2; sparse: t mod n = 0;
    timed: decided online (:class:`Timing`), so every step is a candidate.
    """
    check_mode(mode, n)
    t = np.arange(steps)
    if mode in ("full", "timed"):
        return np.ones(steps, bool)
    if mode == "first_half":
        return t < steps / 2
    if mode == "second_half":
        return t >= steps / 2
    return t % int(n) == 0


class Timing:
    """Online choice of the attacked steps of E episodes of T steps under a budget of
    K = ceil(T / n) steps each (Lin et al. 2017, with a frame budget).

    At step t, episode i is attacked iff budget is left and either its sensitivity c_t is at
    least the (1 - K/T)-quantile of its own c_0 .. c_{t-1} (Lin et al.'s threshold, set from the
    episode's past so that it fires about K times: nothing after t is known), or the budget left
    equals the steps left (so every full-length episode spends exactly K, as ``sparse`` does).
    Step 0 has no past: it is attacked only when K = T.
    """

    def __init__(self, episodes: int, steps: int, n: int):
        check_mode("timed", n)
        self.steps, self.k = int(steps), budget(steps, n)
        self.left = np.full(int(episodes), self.k)
        self.history = np.full((int(episodes), self.steps), np.nan)
        self.q = 1.0 - self.k / self.steps

    def decide(self, t: int, sensitivity: np.ndarray, live: np.ndarray | None = None) -> np.ndarray:
        """(E,) bool: which episodes to attack at step t, given their sensitivity (E,) there.
        Episodes not ``live`` (finished) are never attacked and spend nothing."""
        c = np.asarray(sensitivity, float)
        live = np.ones(len(c), bool) if live is None else np.asarray(live, bool)
        if t == 0:
            above = np.zeros(len(c), bool)
        else:
            past = self.history[:, :t]
            above = c >= np.quantile(past, self.q, axis=1, method="higher")
        forced = self.left >= self.steps - t
        attack = live & (self.left > 0) & (above | forced)
        self.history[:, t] = c
        self.left -= attack
        return attack
