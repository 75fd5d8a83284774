"""Pieces several test modules share (pytest puts this folder on sys.path)."""
from __future__ import annotations

import dataclasses

from arb4wm.agents import get_preset, make_agent
from arb4wm.train import save_checkpoint

# the tiny architecture, narrower still: these tests need gradients and files, not competence
NARROW = dataclasses.replace(get_preset("tiny"), deter=64, hidden=32, units=32, cnn_depth=4)


def save_untrained(root, agents, task: str, preset=NARROW):
    """One untrained checkpoint per agent, ``root/<agent>-<task slug>.pt`` (seeded by its
    place in ``agents``); returns the grid's checkpoint template for them."""
    slug = task.replace("/", "-")
    for i, agent in enumerate(agents):
        v = make_agent(agent, preset, task, device="cpu", seed=i)
        cfg = dict(agent=agent, preset="custom", preset_values=preset.to_dict(), task=task,
                   action_dim=v.action_dim, seed=i, steps=0)
        save_checkpoint(root / f"{agent}-{slug}.pt", v, cfg, [])
    return str(root / "{agent}-{task_slug}.pt")
