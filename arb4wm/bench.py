"""Benchmarks printed by ``arb4wm bench ...``: each reports a ratio measured in one run."""
from __future__ import annotations

import os
import time

import numpy as np

from .envs import EnvPool, make_env, task_spec


def _cpu_times() -> tuple[int, int] | None:
    try:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields[:8]), idle


def cpu_busy(seconds: float = 1.0) -> float | None:
    """How many cores other processes kept busy over the next `seconds` (this one sleeps
    meanwhile), from /proc/stat; None where that is not readable (not Linux)."""
    a = _cpu_times()
    time.sleep(seconds)
    b = _cpu_times()
    if a is None or b is None or b[0] <= a[0]:
        return None
    total, idle = b[0] - a[0], b[1] - a[1]
    return (total - idle) / total * (os.cpu_count() or 1)


BUSY_CORES = 0.5  # other processes' load from which timings (and all-core runs) suffer


def busy_cores(seconds: float = 1.0) -> float | None:
    """The cores other processes kept busy over ``seconds``, when at least :data:`BUSY_CORES`
    (else, or where /proc/stat cannot be read, None)."""
    busy = cpu_busy(seconds)
    return busy if busy is not None and busy >= BUSY_CORES else None


def busy_warning(seconds: float = 1.0) -> str | None:
    """A warning line when other processes hold at least half a core: timings taken beside them
    measure the contention, not the code (a 2-thread tiny update took 13.4 s beside a 1-thread
    training run on 2 cores, 0.78 s with that run paused)."""
    busy = busy_cores(seconds)
    if busy is None:
        return None
    return (f"# WARNING: other processes kept {busy:.1f} of {os.cpu_count()} cores busy while this "
            f"benchmark started; its timings measure that contention (stop or pause them for "
            f"numbers worth quoting)")


def _time_single(task_id: str, steps: int, render: str) -> tuple[float, float, np.ndarray]:
    env = make_env(task_id, 0, episode_frames=2 * (steps + 1), render=render)
    rng = np.random.default_rng(0)
    frames = [env.reset()]
    frames.append(env.step(rng.uniform(-1, 1, env.action_dim))[0])  # warm-up: buffers allocated
    t0 = time.perf_counter()
    for _ in range(steps):
        frames.append(env.step(rng.uniform(-1, 1, env.action_dim))[0])
    step_time = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        env._obs()
    render_time = time.perf_counter() - t0
    naive = env._backend.render_uncached  # DMC: a new camera every frame; MetaWorld: gymnasium's
    if not np.array_equal(naive(), env._backend.render()):
        raise AssertionError(f"{task_id}: our camera renders other pixels than the library's")
    t0 = time.perf_counter()
    for _ in range(steps):
        naive()
    naive_ms = 1000 * (time.perf_counter() - t0) / steps
    env.close()
    return steps / step_time, 1000 * render_time / steps, np.stack(frames), naive_ms


def _time_setup(task_id: str, envs: int, render: str) -> tuple[float, float]:
    """Seconds to build ``envs`` envs of one task and render each one's first frame, each env
    with render contexts of its own (the libraries' way, ``render_uncached``) and through the
    shared one (ours, built once for the E envs), each after a warm-up build of one env; checks
    that the frames agree."""
    def build(first_frame, n=envs):
        t0 = time.perf_counter()
        made = [make_env(task_id, 20 + i, episode_frames=4, render=render) for i in range(n)]
        frames = []
        for env in made:
            env._backend.reset(env.seed)
            frames.append(first_frame(env._backend))
        took = time.perf_counter() - t0
        for env in made:
            env.close()
        return took, np.stack(frames)

    own_frame, shared_frame = (lambda b: b.render_uncached()), (lambda b: b.render())
    build(own_frame, 1), build(shared_frame, 1)  # warm-up: imports, caches, llvmpipe's code
    own, want = build(own_frame)
    shared, got = build(shared_frame)
    if not np.array_equal(got, want):
        raise AssertionError(f"{task_id}: the shared render context renders other pixels")
    return own, shared


def _time_pool(task_id: str, steps: int, envs: int, workers: int | None, render: str):
    rng = np.random.default_rng(0)
    with EnvPool(task_id, range(envs), episode_frames=2 * (steps + 1), workers=workers,
                 render=render) as pool:
        pool.reset()
        pool.step(rng.uniform(-1, 1, (envs, pool.action_dim)))
        t0 = time.perf_counter()
        for _ in range(steps):
            pool.step(rng.uniform(-1, 1, (envs, pool.action_dim)))
        return envs * steps / (time.perf_counter() - t0), pool.num_workers


def bench_envs(task_ids, steps: int = 50, envs: int = 8, workers: int | None = None,
               looks=("default",), pool: bool = True) -> list[dict]:
    """Agent steps (= rendered 64x64 frames) per second: one env vs the lockstep pool, for each
    render look of ``looks`` (``zoo``: the zoo's look for the task; each task's looks are
    deduplicated). Where a look is not ``default``, the row compares it with the default in this
    same run: ``speedup`` (default render ms / this look's) and the pixels it changes
    (``changed``: share of pixel channels of the same episode, seed 0 with the same random
    actions, that differ; ``max_change`` the largest difference in 0-255). ``camera_ratio``
    the libraries' render time per frame over ours (DMC: ``physics.render``, a new camera per
    frame; MetaWorld: gymnasium's viewer), after checking both give the same pixels.
    ``setup_ratio``: the seconds to build ``envs`` envs and render their first frames, each with
    GL and render contexts of its own (``setup_own_s``), over ours, one render context shared by
    every env of the task in the process (``setup_shared_s``), same frames checked."""
    from .envs import check_render
    from .zoo import render_look

    rows = []
    for task_id in task_ids:
        todo = []
        for look in looks:
            look = render_look(task_id) if look == "zoo" else check_render(look)
            if look not in todo:
                todo.append(look)
        if any(look != "default" for look in todo) and "default" not in todo:
            todo.insert(0, "default")
        ref = None
        for look in todo:
            single, render_ms, frames, naive_ms = _time_single(task_id, steps, look)
            pooled, nworkers = _time_pool(task_id, steps, envs, workers, look) if pool else (
                float("nan"), 0)
            own_s, shared_s = _time_setup(task_id, envs, look)
            row = dict(task=task_id, family=task_spec(task_id).suite, render=look,
                       render_ms=render_ms, single_fps=single, pool_fps=pooled, pool_envs=envs,
                       workers=nworkers, ratio=pooled / single, speedup=1.0, changed=0.0,
                       max_change=0, naive_render_ms=naive_ms, camera_ratio=naive_ms / render_ms,
                       setup_own_s=own_s, setup_shared_s=shared_s, setup_ratio=own_s / shared_s)
            if look == "default":
                ref = (render_ms, frames)
            else:
                diff = np.abs(frames.astype(np.int16) - ref[1].astype(np.int16))
                row.update(speedup=ref[0] / render_ms, changed=float((diff > 0).mean()),
                           max_change=int(diff.max()))
            rows.append(row)
    return rows


def format_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """A Markdown table of ``rows`` with ``(key, header, format)`` columns."""
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(format(r[k], f) for k, _, f in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def random_batch(b: int, t: int, action_dim: int, seed: int = 0):
    """A synthetic replay batch of the trainer's layout (benchmarks and tests)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    batch = dict(
        obs=torch.randint(0, 256, (b, t, 3, 64, 64), dtype=torch.uint8, generator=g),
        action=torch.rand(b, t, action_dim, generator=g) * 2 - 1,
        reward=torch.rand(b, t, generator=g),
        is_first=torch.zeros(b, t, dtype=torch.bool),
        is_terminal=torch.zeros(b, t, dtype=torch.bool),
    )
    batch["is_first"][:, 0] = True
    return batch


def bench_train(presets=("tiny", "paper"), agent_name: str = "r2dreamer",
                task_id: str = "dmc/reacher-easy", updates: int = 3, steps: int = 30,
                device: str = "auto", compile: bool = False) -> list[dict]:
    """Per preset: seconds per update, updates/s, and collection env steps/s (agent acting in
    the pool) against the floor of the same pool stepping with no agent. With ``compile``, the
    same agent and batch are then timed again after :meth:`Victim.compile` (eager vs compiled
    in one run: ``compiled_s_per_update``, ``compile_speedup``, and the one-off ``compile_s``)."""
    import torch

    from .agents import get_preset, make_agent
    from .agents.optim import LaProp

    rows = []
    for name in presets:
        p = get_preset(name)
        agent = make_agent(agent_name, name, task_id, device=device)
        dev = agent.device
        opt = LaProp(agent.trainable_parameters(), lr=p.lr, warmup=p.warmup)
        batch = {k: v.to(dev) for k, v in random_batch(p.batch, p.seq_len, agent.action_dim).items()}

        def update():
            loss, _ = agent.loss(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
            agent.after_update()

        def sync():
            if dev.type == "cuda":
                torch.cuda.synchronize()

        def seconds_per_update():
            t0 = time.perf_counter()
            for _ in range(updates):
                update()
            sync()
            return (time.perf_counter() - t0) / updates

        update()  # warm-up
        sync()
        per_update = seconds_per_update()
        # collection: the agent acts in a pool of the preset's collection envs
        rng = np.random.default_rng(0)
        with EnvPool(task_id, range(p.envs), episode_frames=2 * (steps + 2)) as pool:
            obs = pool.reset()
            t0 = time.perf_counter()
            for _ in range(steps):
                pool.step(rng.uniform(-1, 1, (p.envs, pool.action_dim)))
            floor = p.envs * steps / (time.perf_counter() - t0)
            obs = pool.reset()
            state = agent.initial_state(p.envs)
            first = torch.ones(p.envs, dtype=torch.bool, device=dev)
            t0 = time.perf_counter()
            with torch.no_grad():
                for _ in range(steps):
                    image = torch.as_tensor(obs, device=dev).float() / 255.0
                    out, state = agent.observe(image, state, first, explore=True)
                    obs, *_ = pool.step(out.action.cpu().numpy())
                    first = torch.zeros_like(first)
            collect = p.envs * steps / (time.perf_counter() - t0)
        extra = {}
        if compile:  # after the collection timing, which stays eager
            agent.compile()
            t0 = time.perf_counter()
            update()  # compiles (forward and backward) at this batch's shapes
            update()  # and any recompile a second call triggers
            sync()
            extra["compile_s"] = time.perf_counter() - t0
            extra["compiled_s_per_update"] = seconds_per_update()
            extra["compile_speedup"] = per_update / extra["compiled_s_per_update"]
        params = sum(x.numel() for x in agent.trainable_parameters())
        replayed = p.batch * p.seq_len
        # wall-clock env steps per second of training at the preset's train ratio
        train_sps = 1.0 / (1.0 / collect + per_update * p.train_ratio / replayed)
        rows.append(dict(preset=name, agent=agent_name, device=str(dev), params=params / 1e6,
                         batch=f"{p.batch}x{p.seq_len}", s_per_update=per_update,
                         updates_per_s=1 / per_update, collect_sps=collect, floor_sps=floor,
                         collect_ratio=collect / floor, train_ratio=p.train_ratio,
                         train_sps=train_sps, **extra))
    return rows


def bench_attack(episodes: int = 20, episode_frames: int = 40, task_id: str = "dmc/reacher-easy",
                 agent_name: str = "r2dreamer", preset: str = "tiny", objective: str =
                 "policy_divergence", eps: float = 0.03, device: str = "auto") -> dict:
    """PGD-10 attacked agent steps per second: lockstep E = episodes; the same without the row
    padding that makes an episode's numbers independent of the batch size (``padding_cost``:
    unpadded / padded speed); APGD at equal iterations (10, one start); E = 1, the naive way (the same episodes one at a time); and the floor (rendering + 10 forward/backward passes,
    each measured alone)."""
    import torch

    from .agents import make_agent
    from .evaluator import evaluate, one_cpu_thread

    victim = make_agent(agent_name, preset, task_id, device=device).eval()
    seeds = list(range(20, 20 + episodes))
    kw = dict(objective=objective, optimizer="pgd", eps=eps, episode_frames=episode_frames,
              progress=False)
    steps = episode_frames // 2

    # Pools are built once (their start-up is paid once per grid, not per cell) and warmed up.
    with EnvPool(task_id, seeds, episode_frames=episode_frames) as pool, \
            EnvPool(task_id, seeds[:1], episode_frames=episode_frames, workers=0) as one:
        evaluate(victim, task_id, seeds=seeds, pool=pool, **kw)
        t0 = time.perf_counter()
        evaluate(victim, task_id, seeds=seeds, pool=pool, **kw)
        lockstep = episodes * steps / (time.perf_counter() - t0)
        # the same cell without the dense layers' row padding (nets.ROW_BLOCK = 1: each call
        # as many rows as it has, whose rounding then depends on the batch size)
        from .agents import nets

        block, nets.ROW_BLOCK = nets.ROW_BLOCK, 1
        try:
            t0 = time.perf_counter()
            evaluate(victim, task_id, seeds=seeds, pool=pool, **kw)
            unpadded = episodes * steps / (time.perf_counter() - t0)
        finally:
            nets.ROW_BLOCK = block
        # APGD at equal iterations (10 per start, one start; it also evaluates the start)
        apgd_kw = dict(kw, optimizer="apgd", restarts=1)
        t0 = time.perf_counter()
        evaluate(victim, task_id, seeds=seeds, pool=pool, **apgd_kw)
        apgd_sps = episodes * steps / (time.perf_counter() - t0)
        # the naive way: the same episodes one at a time, one env in this process
        t0 = time.perf_counter()
        for s in seeds:
            evaluate(victim, task_id, seeds=[s], pool=one, **kw)
        naive = episodes * steps / (time.perf_counter() - t0)

    # floor at E = episodes: the pool's step (physics + rendering), then 10 fwd/bwd, alone
    rng = np.random.default_rng(0)
    with EnvPool(task_id, seeds, episode_frames=episode_frames) as pool:
        obs = pool.reset()
        t0 = time.perf_counter()
        while pool.alive.any():
            obs, *_ = pool.step(rng.uniform(-1, 1, (episodes, pool.action_dim)))
        env_step = (time.perf_counter() - t0) / steps
    x = torch.as_tensor(obs, device=victim.device).float() / 255.0
    state = victim.initial_state(episodes)
    first = torch.zeros(episodes, dtype=torch.bool, device=victim.device)

    def fwd_bwd():
        xa = x.clone().requires_grad_(True)
        out, _ = victim.observe(xa, state, first)
        torch.autograd.grad(out.mean.sum() + out.std.sum(), xa)

    with one_cpu_thread(victim.device):  # as the evaluator runs them
        fwd_bwd()
        t0 = time.perf_counter()
        for _ in range(10):
            fwd_bwd()
        grad_time = time.perf_counter() - t0  # 10 passes
    floor = episodes / (env_step + grad_time)
    return dict(episodes=episodes, steps=steps, lockstep_sps=lockstep,
                unpadded_sps=unpadded, padding_cost=unpadded / lockstep, apgd_sps=apgd_sps,
                apgd_ratio=apgd_sps / lockstep, naive_sps=naive, speedup=lockstep / naive, floor_sps=floor,
                overhead=floor / lockstep, env_ms=1000 * env_step,
                grad_ms=1000 * grad_time / 10, device=str(victim.device))


def bench_grid(workers: int = 2, agent_name: str = "dreamerpro",
               task_id: str = "dmc/cartpole-balance", seeds=range(20, 25), episode_frames: int = 100,
               objectives=("policy_divergence", "value_suppression"), optimizers=("fgsm", "pgd"),
               eps=(0.0, 0.08)) -> dict:
    """Wall time of one small grid of a zoo victim (clean + objectives x optimizers cells),
    computed from scratch in a fresh store in this process and then with ``workers`` local
    worker processes (start-up included); checks the two give identical episodes."""
    import tempfile

    from . import grid

    spec = dict(name="bench-grid", victims=[agent_name], tasks=[task_id], checkpoints="zoo",
                objectives=list(objectives), optimizers=list(optimizers), eps=list(eps),
                seeds=list(seeds), episode_frames=episode_frames)
    exp = grid.Experiment.from_dict(spec)
    times, frames = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for w in (0, workers):
            store = f"{tmp}/w{w}"
            t0 = time.perf_counter()
            grid.run(exp, workers=w, store=store, progress=False)
            times[w] = time.perf_counter() - t0
            frames[w] = grid.load(exp, store=store).sort_values(["cell_key", "episode_seed"])
    same = all(np.array_equal(frames[0][c].to_numpy(), frames[workers][c].to_numpy())
               for c in ("score", "mean_policy_kl", "mean_value"))
    return dict(cells=len(exp.cells()), episodes=len(frames[0]), episode_frames=episode_frames,
                workers=workers,
                in_process_s=times[0], workers_s=times[workers],
                speedup=times[0] / times[workers], identical=same)


def bench_cells(agent_name: str = "dreamerpro", task_id: str = "dmc/reacher-easy",
                seeds=range(20, 23), episode_frames: int = 100, objectives=None,
                optimizers=("pgd",), eps=(0.0, 0.08), rows: int | None = None) -> dict:
    """One zoo victim-task's cells of notebook 02's quick profile (clean, five objectives and
    random noise under PGD at eps 0.08, three seeds), computed from scratch in fresh stores on
    one core, as a local worker runs them: one cell at a time (``batch_rows=0``, the way the grid
    ran them before) and in batches (:func:`arb4wm.grid.batch_jobs`); checks the two give
    identical episodes."""
    import tempfile

    import torch

    from . import grid
    from .grid import executors

    from .attacks.objectives import OBJECTIVES

    objectives = tuple(OBJECTIVES) if objectives is None else objectives  # the five + random
    rows = executors.BATCH_ROWS if rows is None else rows
    spec = dict(name="bench-cells", victims=[agent_name], tasks=[task_id], checkpoints="zoo",
                objectives=list(objectives), optimizers=list(optimizers), eps=list(eps),
                seeds=list(seeds), episode_frames=episode_frames)
    exp = grid.Experiment.from_dict(spec)
    threads = torch.get_num_threads()
    executors.limit_cpus(1)  # one core: the envs step in this process, one torch thread
    times, frames = {}, {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for r in (0, rows):
                store = f"{tmp}/rows{r}"
                t0 = time.perf_counter()
                grid.run(exp, workers=0, store=store, progress=False, batch_rows=r)
                times[r] = time.perf_counter() - t0
                frames[r] = grid.load(exp, store=store).sort_values(["cell_key", "episode_seed"])
    finally:
        executors.limit_cpus(threads)
    same = all(np.array_equal(frames[0][c].to_numpy(), frames[rows][c].to_numpy())
               for c in ("score", "mean_policy_kl", "mean_value"))
    return dict(agent=agent_name, task=task_id, cells=len(exp.cells()), episodes=len(frames[0]),
                episode_frames=episode_frames, batches=len(executors.batch_jobs(
                    [(c, None, None) for c in exp.cells()], rows)),
                one_at_a_time_s=times[0], batched_s=times[rows],
                speedup=times[0] / times[rows], identical=same)
