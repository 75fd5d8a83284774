"""Pieces several test modules share (pytest puts this folder on sys.path)."""
from __future__ import annotations

import contextlib
import dataclasses
from types import SimpleNamespace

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


@contextlib.contextmanager
def ray_cluster(workers: int = 2):
    """A real multi-node Ray cluster on this machine, joined by this process: a head with no
    CPUs and ``workers`` one-CPU worker nodes. Yields ``.cluster``, ``.workers`` (their nodes)
    and ``.add_worker()``; shut down after. Ray gives each raylet a fixed time to start, which a
    busy 2-core machine can miss: the test is then skipped, saying so."""
    import pytest

    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    memory = dict(object_store_memory=80 * 2**20)
    c = None
    try:
        c = Cluster(initialize_head=True, head_node_args=dict(num_cpus=0, **memory))
        nodes = [c.add_node(num_cpus=1, **memory) for _ in range(workers)]
        c.wait_for_nodes()
        ray.init(address=c.address, include_dashboard=False, log_to_driver=False)
    except Exception as err:  # noqa: BLE001
        ray.shutdown()  # nothing of a half-started cluster is left running
        if c is not None:
            c.shutdown()
        # Ray's own start-up timeouts (GetTimeoutError; "The current node timed out during
        # startup"), as grid.init_ray retries them
        if not (type(err).__name__ in ("GetTimeoutError", "TimeoutError")
                or "timed out" in str(err).lower()):
            raise
        pytest.skip(f"a Ray cluster could not start on this busy machine ({err})")
    try:
        yield SimpleNamespace(cluster=c, workers=nodes, ray=ray,
                              add_worker=lambda: c.add_node(num_cpus=1, **memory))
    finally:
        ray.shutdown()
        c.shutdown()
