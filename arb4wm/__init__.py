"""ARB4WM: adversarial robustness benchmark for Dreamer-family world models.

Public API (see ``docs/design/architecture.md``)::

    arb4wm.tasks()                               # the 20 task ids, in the paper's order
    arb4wm.make_env(task_id, seed, episode_frames=None)
    arb4wm.EnvPool(task_id, seeds, ...)          # lockstep episodes in worker processes
    arb4wm.make_agent(agent_name, preset, task_id) / arb4wm.load_victim(path)
    arb4wm.attacks.fgsm / pgd / mifgsm           # optimizers on a per-sample loss function
    arb4wm.evaluate(victim, task_id, seeds, objective=..., optimizer=..., eps=...)
    arb4wm.evaluate_many(victim, task_id, [AttackSpec(...), ...], seeds)  # cells in one batch
    arb4wm.check_victim(obj)                     # any agent: what it provides (arb4wm.protocol), one grid step

torch-dependent names load on first use, so env-pool worker processes stay light.
"""
from __future__ import annotations

__version__ = "0.1.0"

from . import _runtime  # noqa: E402,F401  (must run before MuJoCo is imported anywhere)
from .envs import (EnvPool, EnvWorkerError, make_env, normalised_score,  # noqa: E402
                   score_scale, tasks)

_LAZY = {
    "attacks": ("arb4wm.attacks", None),
    "agents": ("arb4wm.agents", None),
    "make_agent": ("arb4wm.agents", "make_agent"),
    "load_victim": ("arb4wm.io", "load_victim"),
    "io": ("arb4wm.io", None),
    "evaluate": ("arb4wm.evaluator", "evaluate"),
    "evaluate_many": ("arb4wm.evaluator", "evaluate_many"),
    "AttackSpec": ("arb4wm.evaluator", "AttackSpec"),
    "train": ("arb4wm.train", None),
    "grid": ("arb4wm.grid", None),
    "metrics": ("arb4wm.metrics", None),
    "zoo": ("arb4wm.zoo", None),
    "check_victim": ("arb4wm.evaluator", "check_victim"),
    "protocol": ("arb4wm.protocol", None),
    "schema": ("arb4wm.schema", None),
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        mod = importlib.import_module(module)
        value = mod if attr is None else getattr(mod, attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'arb4wm' has no attribute {name!r}")


__all__ = ["AttackSpec", "EnvPool", "EnvWorkerError", "__version__", "agents", "attacks",
           "check_victim", "io", "protocol",
           "evaluate", "evaluate_many", "grid", "load_victim", "metrics", "make_agent", "make_env", "normalised_score",
           "schema", "score_scale", "tasks", "train", "zoo"]
