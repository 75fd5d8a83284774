"""The published learning curves the zoo is compared with (``arb4wm/data/``): DreamerV3's on
DeepMind Control from pixels, DreamerV2's on MetaWorld, and what the zoo reads off them (the
published score at a victim's training frames, each task's plateau and convergence floor).
Data only: no environment, no results store."""
from __future__ import annotations

import numpy as np
import pandas as pd


def dreamerv3_reference(tasks=None) -> pd.DataFrame:
    """DreamerV3's published DMC-vision learning curves (``arb4wm/data/dreamerv3_dmc_vision.csv``,
    its README names the source): task, frames, mean_score, std_score, seeds; ``tasks`` keeps
    those tasks (MetaWorld has none)."""
    return _reference_csv("dreamerv3_dmc_vision.csv", tasks)


def _reference_csv(name: str, tasks=None) -> pd.DataFrame:
    """A shipped reference curve file of ``arb4wm/data/``, kept to ``tasks`` (None: all)."""
    from pathlib import Path

    ref = pd.read_csv(Path(__file__).parent / "data" / name)
    return ref if tasks is None else ref[ref.task.isin(list(tasks))].reset_index(drop=True)


def dreamerv2_metaworld_reference(tasks=None) -> pd.DataFrame:
    """DreamerV2's published MetaWorld success rates from 64x64 pixels
    (``arb4wm/data/dreamerv2_metaworld_pixels.csv``, from Seo et al.'s Masked World Models
    repository; its README names the source): task, frames, mean_score (success rate),
    std_score, seeds. DreamerV3 published no MetaWorld curves from pixels."""
    return _reference_csv("dreamerv2_metaworld_pixels.csv", tasks)


REFERENCE_AGENTS = {"dmc": "DreamerV3", "metaworld": "DreamerV2"}  # whose curves, per benchmark


def published_reference(tasks=None) -> pd.DataFrame:
    """The published Dreamer curve of each task, with an ``agent`` column: DreamerV3's on DMC
    (:func:`dreamerv3_reference`), DreamerV2's on MetaWorld
    (:func:`dreamerv2_metaworld_reference`), both at action repeat 2 from 64x64 pixels."""
    return pd.concat([dreamerv3_reference(tasks).assign(agent=REFERENCE_AGENTS["dmc"]),
                      dreamerv2_metaworld_reference(tasks).assign(
                          agent=REFERENCE_AGENTS["metaworld"])], ignore_index=True)


def published_at(task: str, frames: float) -> tuple[str, float, float] | None:
    """(agent, mean, std) of the task's published curve at ``frames``: the first point at or
    after them (DreamerV3: the 20k-frame bin holding them; DreamerV2: its evaluation every 20k
    frames), the first for fewer frames, the last for more; None without a curve."""
    ref = published_reference([task]).sort_values("frames")
    if ref.empty:
        return None
    i = min(int(np.searchsorted(ref.frames.to_numpy(), frames)), len(ref) - 1)
    return str(ref.agent.iloc[i]), float(ref.mean_score.iloc[i]), float(ref.std_score.iloc[i])


FLOOR_FRACTION = 0.6  # a victim is converged enough at >= this share of its task's plateau
PLATEAU_POINTS = 5  # the plateau: the mean of the published curve's last points


def published_plateau(task: str, points: int = PLATEAU_POINTS) -> float | None:
    """The plateau of the task's published curve (:func:`published_reference`): the mean of its
    last ``points`` points (DreamerV3 DMC vision: 920k-1M frames; DreamerV2 MetaWorld:
    410k-490k); None without a curve. The published curves score policy samples; the zoo
    scores the policy mean."""
    ref = published_reference([task]).sort_values("frames")
    return None if ref.empty else float(ref.mean_score.iloc[-points:].mean())


def convergence_floor(task: str) -> tuple[float, float] | None:
    """(plateau, floor) of a task: a victim is *converged enough* when its clean score on the
    gate block is >= floor = :data:`FLOOR_FRACTION` x the published plateau."""
    plateau = published_plateau(task)
    return None if plateau is None else (plateau, FLOOR_FRACTION * plateau)


def dreamerv3_at(task: str, frames: float) -> tuple[float, float] | None:
    """DreamerV3's (mean, std) score in the 20k-frame bin holding ``frames`` (the first bin for
    fewer frames, the last for more); None for a task it has no curve for."""
    ref = published_at(task, frames)
    return None if ref is None or ref[0] != REFERENCE_AGENTS["dmc"] else ref[1:]
