"""Seed blocks: every use of an episode seed belongs to one named block, and the blocks are
disjoint, so a seed that reports a number never took part in training, choosing or gating what
it reports.

An episode seed fixes an episode's initial state (and, inside a cell, its random draws:
:class:`arb4wm.evaluator.Seeds`). The blocks, in the order a victim meets them:

================  ===============  ==================================================================
block             seeds            what they do
================  ===============  ==================================================================
``legacy``        20-39            the zoo's first clean scores and competence gates (several victims
                                   were also chosen on 20-23; gates were retried on them): they
                                   gate, choose and report nothing any more
``validation``    40-49            choose among a training run's candidates (``zoo add --select
                                   validation``)
``periodic``      50-59            the trainer's periodic evaluation (50-53 by default)
``probes``        60-99            screening of candidates and diagnostics (``lab/``-style probes):
                                   they took part in choosing some victims
``gate``          100-119          the competence gate (20 full-length episodes; one-sided 95% lower
                                   bound against the bar) and the blind baselines it compares with
``pilot``         120-149          the standard profile's pilot (it fixes n; never reported)
``smoke``         150-159          the smoke profile (CI): reports nothing
``quick``         200-299          the quick profile's reporting seeds (its first 3 today)
``standard``      300-499          the standard profile's reporting seeds (its first n)
``paper``         500-599          the paper profile's reporting seeds (the paper's 20 episodes)
``training``      1000-2**32-1     training episodes (env i's k-th episode: 1000 + k * envs + i)
================  ===============  ==================================================================

Seeds are bounded to ``[0, 2**32 - 1]``: the simulators take no other (numpy's ``SeedSequence``
does, but :class:`arb4wm.evaluator.Seeds` reduces them mod 2**32, so 2**32 + 5 would replay seed
5). The blocks below 1000 cannot meet the training seeds of any run; a test checks that every
shipped victim's gate and reporting seeds are apart from the seeds that trained and chose it.
"""
from __future__ import annotations

from dataclasses import dataclass

SEED_MAX = 2**32 - 1  # the largest episode seed the simulators take


@dataclass(frozen=True)
class Block:
    """A named, half-open range of episode seeds ``[start, stop)``."""

    name: str
    start: int
    stop: int
    purpose: str

    def take(self, n: int | None = None) -> list[int]:
        """The block's first ``n`` seeds (None: all of them; an error if it has fewer)."""
        size = self.stop - self.start
        if n is None:
            n = size
        if isinstance(n, bool) or not isinstance(n, int) or not 0 < n <= size:
            raise ValueError(f"seed block {self.name!r} ({self.start}-{self.stop - 1}) holds "
                             f"{size} seeds; asked for {n!r}")
        return list(range(self.start, self.start + n))

    def __contains__(self, seed) -> bool:
        return self.start <= int(seed) < self.stop

    def __str__(self) -> str:
        return f"{self.name} ({self.start}-{self.stop - 1})"


BLOCKS = (
    Block("legacy", 20, 40, "the zoo's first clean scores and gates; retired"),
    Block("validation", 40, 50, "choose a run's checkpoint among its candidates"),
    Block("periodic", 50, 60, "the trainer's periodic evaluation"),
    Block("probes", 60, 100, "screening candidates and diagnostics"),
    Block("gate", 100, 120, "the competence gate and its blind baselines"),
    Block("pilot", 120, 150, "the standard profile's pilot (fixes n; never reported)"),
    Block("smoke", 150, 160, "the smoke profile (CI)"),
    Block("quick", 200, 300, "the quick profile's reporting seeds"),
    Block("standard", 300, 500, "the standard profile's reporting seeds"),
    Block("paper", 500, 600, "the paper profile's reporting seeds"),
    Block("training", 1000, SEED_MAX + 1, "training episodes"),
)
_BY_NAME = {b.name: b for b in BLOCKS}
LEGACY, VALIDATION, PERIODIC, PROBES, GATE, PILOT, SMOKE, QUICK, STANDARD, PAPER, TRAINING = BLOCKS

GATE_SEEDS = tuple(GATE.take(20))  # the competence gate: 20 full-length episodes
# blocks whose seeds take part in training, choosing or gating a victim: no reporting block meets
# them (the legacy block did all three)
CHOOSING = ("legacy", "validation", "periodic", "probes", "gate", "pilot", "training")
REPORTING = ("smoke", "quick", "standard", "paper")


def block(name: str) -> Block:
    """The block called ``name`` (an error names the valid ones)."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ValueError(f"unknown seed block {name!r}; valid: {', '.join(_BY_NAME)}") from None


def block_of(seed: int) -> Block | None:
    """The block holding ``seed`` (None: a seed in no block, e.g. 0-19)."""
    return next((b for b in BLOCKS if seed in b), None)


def choosing_seeds_in(seeds) -> list[int]:
    """Those of ``seeds`` that lie in a block which trains, chooses or gates victims."""
    return sorted(int(s) for s in seeds
                  if (b := block_of(int(s))) is not None and b.name in CHOOSING)


def reporting_seeds_in(seeds) -> list[int]:
    """Those of ``seeds`` that lie in a block whose seeds report a profile's numbers."""
    return sorted(int(s) for s in seeds
                  if (b := block_of(int(s))) is not None and b.name in REPORTING)


__all__ = ["BLOCKS", "Block", "CHOOSING", "GATE", "GATE_SEEDS", "LEGACY", "PAPER", "PERIODIC",
           "PILOT", "PROBES", "QUICK", "REPORTING", "SEED_MAX", "SMOKE", "STANDARD", "TRAINING",
           "VALIDATION", "block", "block_of", "choosing_seeds_in", "reporting_seeds_in"]
