"""ARB4WM: adversarial robustness benchmark for Dreamer-family world models.

Public API (see ``shared/design/architecture.md``)::

    arb4wm.tasks()                               # the 20 task ids, in the paper's order
    arb4wm.make_env(task_id, seed, episode_frames=None)
    arb4wm.EnvPool(task_id, seeds, ...)          # lockstep episodes in worker processes
"""
from __future__ import annotations

from . import _runtime  # noqa: F401  (must run before MuJoCo is imported anywhere)
from .envs import EnvPool, EnvWorkerError, make_env, normalised_score, score_scale, tasks

__version__ = "0.1.0"

__all__ = [
    "EnvPool",
    "EnvWorkerError",
    "make_env",
    "normalised_score",
    "score_scale",
    "tasks",
    "__version__",
]
