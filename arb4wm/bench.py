"""Benchmarks printed by ``arb4wm bench ...``: each reports a ratio measured in one run."""
from __future__ import annotations

import time

import numpy as np

from .envs import EnvPool, make_env, task_spec


def _time_single(task_id: str, steps: int, fast_render: bool) -> tuple[float, float]:
    env = make_env(task_id, 0, episode_frames=2 * (steps + 1), fast_render=fast_render)
    rng = np.random.default_rng(0)
    env.reset()
    env.step(rng.uniform(-1, 1, env.action_dim))  # warm-up: first render allocates buffers
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, env.action_dim))
    step_time = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        env._obs()
    render_time = time.perf_counter() - t0
    env.close()
    return steps / step_time, 1000 * render_time / steps


def _time_pool(task_id: str, steps: int, envs: int, workers: int | None, fast_render: bool):
    rng = np.random.default_rng(0)
    with EnvPool(task_id, range(envs), episode_frames=2 * (steps + 1), workers=workers,
                 fast_render=fast_render) as pool:
        pool.reset()
        pool.step(rng.uniform(-1, 1, (envs, pool.action_dim)))
        t0 = time.perf_counter()
        for _ in range(steps):
            pool.step(rng.uniform(-1, 1, (envs, pool.action_dim)))
        return envs * steps / (time.perf_counter() - t0), pool.num_workers


def bench_envs(task_ids, steps: int = 50, envs: int = 8, workers: int | None = None,
               fast_render: bool = False) -> list[dict]:
    """Agent steps (= rendered 64x64 frames) per second: one env vs the lockstep pool."""
    rows = []
    for task_id in task_ids:
        single, render_ms = _time_single(task_id, steps, fast_render)
        pooled, nworkers = _time_pool(task_id, steps, envs, workers, fast_render)
        rows.append(dict(task=task_id, family=task_spec(task_id).suite, render_ms=render_ms,
                         single_fps=single, pool_fps=pooled, pool_envs=envs,
                         workers=nworkers, ratio=pooled / single))
    return rows


def format_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """A Markdown table of ``rows`` with ``(key, header, format)`` columns."""
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(format(r[k], f) for k, _, f in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])
