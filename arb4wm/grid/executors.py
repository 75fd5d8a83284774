"""Executors: compute a grid's missing cells in this process, in local worker processes, or
as Ray tasks; the dry run's cost estimate; the ``arb4wm evaluate`` command."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from ..protocol import BadOutput, NotApplicable, require
from .spec import Cell, Experiment, checkpoint_path
from .store import (
    Claims,
    check_store,
    read_error,
    write_error,
    load,
    pending,
    read_na,
    read_replay,
    read_shard,
    replay_path,
    store_dir,
    write_na,
    write_replay,
    write_shard,
)

_VICTIMS: dict = {}


_POOLS: dict = {}  # open env pools of this process, reused across cells (start-up ~2 s each)


_CPUS: int | None = None  # cores a cell may use in this process (None: all of the machine's)


def limit_cpus(cpus: int | None) -> None:
    """Keep this process's cells to ``cpus`` cores: torch threads and env-pool workers (1: the
    envs step in this process). Executors with several cells at once call it in each worker:
    left at the machine's core count, N processes each with a thread and an env worker per core
    oversubscribe the cores (4.4x slower than one process on 2 cores, measured). The attacks
    themselves always run on one torch thread (``evaluator.one_cpu_thread``)."""
    global _CPUS
    if cpus is None or cpus == _CPUS:
        return
    import torch

    torch.set_num_threads(cpus)  # loading victims and anything else outside evaluate()
    _CPUS = cpus
    while _POOLS:  # pools sized for another core count
        _POOLS.popitem()[1].close()


def _pool(task: str, n: int, episode_frames, render: str = "default"):
    from ..envs import EnvPool

    key = (task, n, episode_frames, render)
    if key not in _POOLS:
        if len(_POOLS) >= 2:  # keep at most two tasks' workers alive
            _POOLS.pop(next(iter(_POOLS))).close()
        # one core: the envs step in this process; EnvPool caps workers at the episodes
        _POOLS[key] = EnvPool(task, range(n), episode_frames=episode_frames, render=render,
                              workers=None if _CPUS is None else (0 if _CPUS == 1 else _CPUS))
    return _POOLS[key]


def cached_victim(path: str, device: str):
    """The victim of a checkpoint file, loaded once per process while the file's content stays
    the same (keyed by its digest, as the cell keys are): a file replaced under the same name
    (a retrained victim, a long-lived testing interface), whatever its size and time stamps, is
    loaded again, never served from the cache."""
    from ..io import file_digest, load_victim

    now = file_digest(path)
    key = (str(path), device)
    if key not in _VICTIMS or _VICTIMS[key][0] != now:
        _VICTIMS[key] = (now, load_victim(path, device=device))
    return _VICTIMS[key][1]


def _check_whose(config: dict, path, role: str, name: str, task: str,
                 agent: str | None = None) -> None:
    """A checkpoint's config is of the agent type (``agent``, default ``name``: a victim
    named by its type) of ``role`` ``name`` and of the task a cell needs."""
    if config["agent"] != (agent or name):
        if agent and agent != name:
            raise ValueError(f"checkpoint {path} holds a {config['agent']} agent, and {role} "
                             f"{name} is a {agent} agent (its spec entry's agent)")
        raise ValueError(f"checkpoint {path} holds a {config['agent']} agent, and the cell "
                         f"needs {role} {name}: its results would be stored under the wrong "
                         f"name (check the spec's checkpoints template)")
    if config["task"] != task:
        raise ValueError(f"checkpoint {path} is for task {config['task']}, the cell needs "
                         f"{task}")


def check_checkpoints(exp: Experiment, cells) -> None:
    """Every existing checkpoint ``cells`` load holds the agent and task its cells need, as
    each cell checks when it runs (the dry run checks them all up front; a missing file is said
    when the run needs it)."""
    seen = set()
    for cell in cells:
        for role, name in (("victim", cell.victim), ("transfer source", cell.source)):
            if name is None or (name, cell.task) in seen:
                continue
            seen.add((name, cell.task))
            path = checkpoint_path(exp, name, cell.task)
            if path.exists():
                _check_whose(cached_victim(str(path), "cpu").config, path, role, name,
                             cell.task, exp.agent_of(name))


def _check_loaded(cell: Cell, victim_path: str, source_path: str | None, victim, source):
    """The victim and transfer source loaded for a cell are the agents and files it names."""
    for role, name, agent, path, v in (
            ("victim", cell.victim, cell.victim_agent, victim_path, victim),
            ("transfer source", cell.source, cell.source_agent, source_path, source)):
        if v is not None:
            _check_whose(v.config, path, role, name, cell.task, agent)
    from ..io import file_digest

    for path, want in ((victim_path, cell.victim_sha), (source_path, cell.source_sha)):
        if path and want is not None and file_digest(path) != want:
            raise ValueError(f"checkpoint {path} is not the file the cell was planned for (its "
                             f"digest {file_digest(path)}, the cell's {want}): it changed since, "
                             f"or another file was given; plan the cells again")


def _not_applicable(cell: Cell, victim, source):
    """The NotApplicable of a cell whose objective this agent cannot be attacked with, or None."""
    if cell.eps > 0:
        try:
            require(source if source is not None else victim, cell.objective)
        except NotApplicable as err:
            return err
    return None


def run_cell(cell: Cell, victim_path: str, source_path: str | None, device: str = "auto",
             cpus: int | None = None, record: int = 0, callback=None, seeds=None):
    """Evaluate one cell (in whatever process the executor chose) on at most ``cpus`` cores
    (None: all); returns the EvalResult. ``record`` and ``callback`` go to
    :func:`arb4wm.evaluate`; ``seeds``: a subset of the cell's episodes (the replay)."""
    from ..evaluator import evaluate

    limit_cpus(cpus)
    victim = cached_victim(victim_path, device)
    source = cached_victim(source_path, device) if source_path else None
    na = _not_applicable(cell, victim, source)  # recorded, not computed
    if na is not None:
        return na
    _check_loaded(cell, victim_path, source_path, victim, source)
    attack = cell_attack(cell)
    seeds = list(cell.seeds if seeds is None else seeds)
    pool = _pool(cell.task, len(seeds), cell.episode_frames, victim.render)
    try:
        return evaluate(victim, cell.task, seeds=seeds, attack=attack, source=source,
                        episode_frames=cell.episode_frames, seed=cell.seed, progress=False,
                        pool=pool, record=record, callback=callback)
    except BadOutput as err:  # marked by the driver, never stored as a result
        return err


BATCH_ROWS = 48  # the most episodes a batch of cells runs in lockstep (evaluate_many)


def _batch_key(cell: Cell, victim_path: str, source_path: str | None) -> tuple:
    """What the cells of one batch share: one victim file and source on one task, the same
    episodes and cell seed, and the defense (:func:`arb4wm.evaluator.batch_key`; the attacked
    cells' temporal mode, the other thing it asks for, :func:`batch_jobs` adds)."""
    return (victim_path, source_path, cell.task, cell.seeds, cell.episode_frames, cell.seed,
            cell.defense)


def batch_jobs(jobs, rows: int = BATCH_ROWS) -> list[list[tuple]]:
    """``jobs`` ((cell, victim_path, source_path) triples) in batches that
    :func:`arb4wm.evaluator.evaluate_many` runs in one lockstep loop, each of at most ``rows``
    episodes (a cell with more runs alone; ``rows`` <= 1: every cell alone). The cells of a
    batch differ only in their attack's objective, optimizer, budget and iterations; a clean
    cell joins a batch of its victim, task and defense whatever that batch's mode (it is never
    attacked). A batch's results are those of its cells run one at a time (tested), so how
    cells are batched changes the cost, never a number. Batches come task by task (MetaWorld's
    first, its steps cost the most) so that a worker's env pools serve the batches after."""
    groups: dict = {}
    for job in jobs:
        cell = job[0]
        if cell.eps > 0:
            groups.setdefault(_batch_key(*job) + ((cell.mode, cell.n),), []).append(job)
    for job in jobs:
        cell = job[0]
        if cell.eps == 0:
            key = _batch_key(*job)
            home = next((k for k in groups if k[:-1] == key), key + (None,))
            groups.setdefault(home, []).append(job)
    per = max(1, int(rows))
    out = []
    for members in groups.values():
        size = max(1, per // len(members[0][0].seeds))
        out += [members[i:i + size] for i in range(0, len(members), size)]
    tasks = list(dict.fromkeys(b[0][0].task for b in out))
    order = sorted(tasks, key=lambda t: (not t.startswith("metaworld/"), tasks.index(t)))
    return sorted(out, key=lambda b: order.index(b[0][0].task))


def run_batch(batch, device: str = "auto", cpus: int | None = None) -> list:
    """Evaluate a batch of :func:`batch_jobs` in one lockstep loop on at most ``cpus`` cores;
    returns each cell's EvalResult (or its NotApplicable), in the batch's order."""
    from ..evaluator import evaluate_many

    if len(batch) == 1:
        return [run_cell(*batch[0], device, cpus)]
    limit_cpus(cpus)
    cell, victim_path, source_path = batch[0]
    victim = cached_victim(victim_path, device)
    source = cached_victim(source_path, device) if source_path else None
    results: list = [None] * len(batch)
    run = []
    for i, (c, _, _) in enumerate(batch):  # as run_cell: not applicable first, then the files
        results[i] = _not_applicable(c, victim, source)
        if results[i] is None:
            _check_loaded(c, victim_path, source_path, victim, source)
            run.append(i)
    if run:
        seeds = list(cell.seeds)
        pool = _pool(cell.task, len(seeds) * len(run), cell.episode_frames, victim.render)
        got = evaluate_many(victim, cell.task, [cell_attack(batch[i][0]) for i in run],
                            seeds=seeds, source=source, episode_frames=cell.episode_frames,
                            seed=cell.seed, progress=False, pool=pool, on_bad_output="return")
        for i, r in zip(run, got):
            results[i] = r
    return results


def cell_attack(cell: Cell):
    """The :class:`~arb4wm.evaluator.AttackSpec` a cell runs (eps = 0: the clean, possibly
    defended, run)."""
    from ..evaluator import AttackSpec

    if cell.eps == 0:
        return AttackSpec(objective="random", optimizer="fgsm", eps=0.0, defense=cell.defense)
    return AttackSpec(objective=cell.objective,
                      optimizer="fgsm" if cell.optimizer == "none" else cell.optimizer,
                      eps=cell.eps, mode=cell.mode, n=cell.n, defense=cell.defense,
                      adaptive=cell.adaptive, steps=cell.iterations, alpha=cell.alpha)


def _paths(exp: Experiment, cell: Cell) -> tuple[str, str | None]:
    v = checkpoint_path(exp, cell.victim, cell.task)
    s = checkpoint_path(exp, cell.source, cell.task) if cell.source else None
    for p in (v, s):
        if p is not None and not Path(p).exists():
            raise FileNotFoundError(f"checkpoint {p} does not exist (spec checkpoints="
                                    f"{exp.checkpoints!r})")
    return str(v), (str(s) if s else None)


def run(exp: Experiment | str | Path, executor: str = "local", workers: int = 0,
        address: str | None = None, store=None, progress: bool = True,
        batch_rows: int = BATCH_ROWS) -> int:
    """Compute every missing cell of ``exp``; returns the number of cells computed (public API).

    ``executor``: ``local`` (``workers=0`` in this process, N > 0 in N processes) or ``ray``
    (``address`` joins a cluster; each cell a Ray task with declared CPU/GPU needs). The driver
    writes each shard as its result arrives. Locally, cells that differ only in their attack
    run together in batches of at most ``batch_rows`` episodes (:func:`batch_jobs`; 0: one
    cell at a time); the numbers are the same either way.
    """
    from tqdm.auto import tqdm

    if not isinstance(exp, Experiment):
        exp = Experiment.from_yaml(exp)
    else:
        exp.validate(exp.name)
    if executor not in ("local", "ray"):
        raise ValueError(f"unknown executor {executor!r}; valid: local, ray")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers={workers!r}: expected an integer >= 0 (0: in this process)")
    check_store(store)
    total = len(exp.every_cell())
    claims = Claims(store)
    bar = None
    done, na = 0, []
    try:
        mine, theirs = claim_cells(pending(exp, store), claims, store)
        bar = tqdm(total=total, initial=total - len(mine) - len(theirs), desc=exp.name,
                   unit="cell", disable=not progress)
        rounds = [mine]
        if theirs:
            print(f"{exp.name}: {len(theirs)} cells are being computed by another runner on "
                  f"this store; computing the other {len(mine)}, then waiting for those",
                  file=sys.stderr)
        while rounds:
            cells = rounds.pop()
            jobs = [(cell, *_paths(exp, cell)) for cell in cells]
            for cell, result in _execute(jobs, executor, workers, address, exp.device,
                                         batch_rows):
                if store_result(cell, result, store):
                    done += 1
                else:
                    na.append(cell)
                claims.release(cell.key)
                bar.update(1)
            if theirs:  # the other runner's cells: wait for each; a dead runner's are ours
                later = [c for c in theirs if claims.claim(c.key, wait=True)]
                left = pending(later, store, report=lambda m: None)
                for c in later:
                    if c not in left:
                        claims.release(c.key)
                        bar.update(1)
                theirs = []
                if left:
                    rounds.append(left)
    finally:
        claims.release_all()
        if bar is not None:
            bar.close()
    na = [c for c in na if read_na(c, store) is not None]
    if na:
        print(f"{exp.name}: {len(na)} cells not applicable (recorded, not computed): "
              + "; ".join(sorted({read_na(c, store) for c in na})), file=sys.stderr)
    failed = [(c, read_error(c, store)) for c in exp.every_cell()
              if read_error(c, store) is not None]
    if failed:
        raise CellsFailed(
            f"{exp.name}: computed {done} cells; {len(failed)} cells were not stored because "
            f"their victim misbehaved (marked {failed[0][0].key}.error.json and skipped; delete "
            f"a marker to compute its cell again):\n"
            + "\n".join(f"  {c.victim} on {c.task} {c.objective} eps={c.eps:g}: {why}"
                        for c, why in failed[:10])
            + (f"\n  ... and {len(failed) - 10} more" if len(failed) > 10 else ""),
            done, [c for c, _ in failed])
    return done


class CellsFailed(ValueError):
    """A grid run that stored every cell it could and skipped those whose victim misbehaved;
    ``computed``: the cells it did compute, ``cells``: the failed ones."""

    def __init__(self, message: str, computed: int = 0, cells=()):
        super().__init__(message)
        self.computed, self.cells = computed, list(cells)


def claim_cells(cells, claims: Claims, store=None) -> tuple[list[Cell], list[Cell]]:
    """Split pending ``cells`` into those this runner now holds the claim of (and that are
    still pending once claimed: another runner may have written one in between) and those
    another runner holds."""
    mine, theirs = [], []
    for cell in cells:
        if not claims.claim(cell.key):
            theirs.append(cell)
        elif pending([cell], store, report=lambda m: None):
            mine.append(cell)
        else:
            claims.release(cell.key)
    return mine, theirs


def store_result(cell: Cell, result, store=None) -> bool:
    """Write what :func:`run_cell` returned: its shard (and its replay, where it recorded
    one), the marker of a cell whose objective does not apply, or that of a cell whose victim
    misbehaved (:class:`~arb4wm.protocol.BadOutput`); True for a shard."""
    if isinstance(result, NotApplicable):
        write_na(cell, str(result), store)
        return False
    if isinstance(result, BadOutput):
        write_error(cell, str(result), store)
        return False
    if result.frames is not None:
        write_replay(cell, result.frames, result.episodes[0]["score"], store)
    else:  # a shard written again (a damaged one recomputed) takes no older replay along
        replay_path(cell, store).unlink(missing_ok=True)
    write_shard(cell, result, store)  # the shard last: it marks the cell done
    return True


def run_cells(jobs, device: str = "auto", store=None, replay=(), callback=None) -> int:
    """Compute, in this process, those of ``jobs`` (``(cell, victim_path, source_path)``
    triples) that have no shard in ``store`` yet, the way :func:`run` does: the same cells,
    keys and shards, so a cell computed here is a cell of every grid that has it, and the other
    way round. For the cells in ``replay`` the first episode's frames are kept as well
    (:func:`replay`). ``callback(cell, done, total, t, horizon)`` reports progress through the
    computed cells. Returns the number of cells computed (public API)."""
    check_store(store)
    jobs = list(dict((c.key, (c, v, s)) for c, v, s in jobs).values())  # each cell once
    keys = {c.key for c in pending([c for c, _, _ in jobs], store)}
    todo = [j for j in jobs if j[0].key in keys]
    want = {c.key for c in replay}
    claims, computed = Claims(store), 0
    try:
        for i, (cell, v, s) in enumerate(todo):
            def cb(t, horizon, i=i, cell=cell):
                if callback is not None:
                    callback(cell, i, len(todo), t, horizon)

            # another runner's cell: wait for it, then compute it only if it is still missing
            claims.claim(cell.key, wait=True)
            if pending([cell], store, report=lambda m: None):
                store_result(cell, run_cell(cell, v, s, device, record=int(cell.key in want),
                                            callback=cb), store)
                computed += 1
            claims.release(cell.key)
    finally:
        claims.release_all()
    return computed


def replay(cell: Cell, victim_path: str, source_path: str | None = None, device: str = "auto",
           store=None, callback=None) -> dict:
    """The recorded first episode of a finished cell (``obs`` uint8 (1, T, 3, 64, 64), the
    ``delta`` added to it, its ``score``): from the store, or else that one episode evaluated
    again with recording and stored. An episode does not depend on the others in its batch
    (``PROTOCOL_VERSION`` 5), so the replay is the cell's own first episode: a replay whose
    score differs from the shard's is an error, not a picture of something else.
    ``callback(t, horizon)``: progress of that episode, when it is evaluated again."""
    df = read_shard(cell, store)
    if df is None:
        raise ValueError(f"cell {cell.key} has no results yet: compute it before its replay")
    seed = int(cell.seeds[0])
    want = float(df.loc[df.episode_seed == seed, "score"].iloc[0])
    got = read_replay(cell, store)
    if got is not None and np.isclose(got["score"], want, rtol=0, atol=1e-9):
        return got
    # none yet, or one left from an earlier shard: the episode is evaluated again
    result = run_cell(cell, victim_path, source_path, device, record=1, seeds=[seed],
                      callback=callback)
    score = float(result.episodes[0]["score"])
    if not np.isclose(score, want, rtol=0, atol=1e-9):
        raise ValueError(f"cell {cell.key}: its first episode (seed {seed}) evaluated again here "
                         f"scores {score}, the stored shard {want}: the shard was computed on "
                         f"another device (CPU and CUDA draw different random numbers) or under "
                         f"other code, so this machine cannot replay it")
    write_replay(cell, result.frames, score, store)
    return read_replay(cell, store)


def _execute(jobs, executor, workers, address, device, batch_rows=BATCH_ROWS):
    if not jobs:
        return
    if executor == "ray":  # one task per cell: a cluster's cores run them side by side
        yield from _execute_ray(jobs, address, device)
        return
    batches = batch_jobs(jobs, batch_rows)
    if workers and workers > 0:
        import concurrent.futures as cf
        import multiprocessing as mp

        cpus = max(1, (os.cpu_count() or 1) // workers)  # the cores shared out, not each
        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(run_batch, b, device, cpus): b for b in batches}
            for fut in cf.as_completed(futures):
                yield from zip((c for c, _, _ in futures[fut]), fut.result())
    else:
        for b in batches:
            yield from zip((c for c, _, _ in b), run_batch(b, device))


def init_ray(attempts: int = 3, **kwargs) -> None:
    """``ray.init`` that survives a busy machine: Ray gives its raylet a fixed 30 s to register,
    which a loaded 2-core machine can miss ("The current node timed out during startup"); each
    failed start is shut down and tried again, and the GCS port gets 120 s."""
    import os

    import ray

    os.environ.setdefault("RAY_gcs_server_port_wait_time_s", "120")
    kwargs = dict(dict(include_dashboard=False, log_to_driver=False), **kwargs)
    for attempt in range(attempts):
        try:
            ray.init(**kwargs)
            return
        except Exception as err:  # noqa: BLE001 (Ray raises plain Exception on a start timeout)
            ray.shutdown()
            if attempt == attempts - 1 or "timed out" not in str(err).lower():
                raise


LEDGER = "arb4wm-grid-ledger"  # the named Ray actor that counts each cell's starts


def ledger_class():
    """The Ray actor class that keeps, per job key (a grid cell, a zoo training job), the
    nodes its attempts started on, what each attempt noted (a training job: the step it resumed
    from) and whether one finished: how the driver tells which jobs Ray ran again after
    losing a node, and from where."""
    import ray

    @ray.remote(num_cpus=0)
    class Ledger:
        def __init__(self):
            self.starts, self.finished, self.notes = {}, set(), {}

        def started(self, key, node):
            self.starts.setdefault(key, []).append(node)

        def note(self, key, info):
            self.notes.setdefault(key, []).append(info)

        def noted(self):
            return dict(self.notes)

        def done(self, key):
            self.finished.add(key)

        def running(self):
            """{key: node} of the attempts started and not finished."""
            return {k: v[-1] for k, v in self.starts.items() if k not in self.finished}

        def restarts(self):
            return {k: len(v) - 1 for k, v in self.starts.items() if len(v) > 1}

        def attempts(self):
            """{key: [node of each attempt's start]}"""
            return dict(self.starts)

    return Ledger


def ray_cell(cell: Cell, victim_path: str, source_path: str | None, device: str, cpus: int):
    """:func:`run_cell` as a Ray task: it tells the grid's ledger when it starts (on which node)
    and when it is done, so the driver can say which cells Ray ran again after a lost node."""
    import ray

    # not waited for: a task blocked in ray.get lends its CPU out and Ray would start another
    # cell on a one-CPU node; one caller's calls to an actor run in the order made
    ledger = ray.get_actor(LEDGER)
    ledger.started.remote(cell.key, ray.get_runtime_context().get_node_id())
    result = run_cell(cell, victim_path, source_path, device, cpus)
    ledger.done.remote(cell.key)
    return result


RAY_RETRIES = 3  # times Ray runs a cell again whose node died (its own default, made explicit)
last_restarts: dict = {}  # cell key -> times the last Ray run started it again


def _execute_ray(jobs, address, device):
    try:
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
    except ImportError:
        raise ValueError("--executor ray needs Ray: pip install -e .[cluster]") from None
    if not ray.is_initialized():
        init_ray(address=address)
    gpus = 1 if device in ("cuda", "auto") and ray.cluster_resources().get("GPU", 0) > 0 else 0
    # the ledger lives beside the driver, whose node the run cannot survive losing anyway
    here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=True)
    ledger = ledger_class().options(name=LEDGER, scheduling_strategy=here).remote()
    remote = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=RAY_RETRIES)(ray_cell)
    refs = {remote.remote(c, v, s, "cuda" if gpus else "cpu", 1): c for c, v, s in jobs}
    try:
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                yield refs.pop(ref), ray.get(ref)
        last_restarts.clear()
        last_restarts.update(ray.get(ledger.restarts.remote()))
        if last_restarts:
            print(f"{len(last_restarts)} cells were started again by Ray after losing the node "
                  f"they ran on ({sum(last_restarts.values())} restarts); each was stored once",
                  file=sys.stderr)
    finally:
        ray.kill(ledger)


def cell_work(cell: Cell) -> tuple[int, int, int]:
    """What one cell costs, in the units the dry run measures: (lockstep steps, attacked lockstep
    steps, batched gradient passes). Each lockstep step is one env-pool step of the cell's E
    episodes and the victim's forward pass on E frames; an attacked step also runs the
    attacker's clean (shadow) forward pass, and each gradient pass is one forward/backward on E
    frames (times the EOT and latent samples averaged per iteration). ``timed`` steps are
    counted as attacked: the lockstep batch crafts whenever any of its episodes is attacked."""
    from ..attacks.temporal import schedule
    from ..evaluator import gradient_passes

    attack = cell_attack(cell)
    steps = cell.steps
    if cell.eps == 0 or attack.objective == "random":
        return steps, 0, 0
    attacked = steps if cell.mode in ("full", "timed") else int(schedule(cell.mode, steps,
                                                                         cell.n).sum())
    k = attack.eot_samples if attack.adaptive and attack.defense is not None else 1
    passes = gradient_passes(attack.optimizer, cell.iterations) * k * int(attack.latent_samples)
    return steps, attacked, attacked * passes


def dry_run(exp: Experiment, store=None, measure: bool = True, skip=frozenset(),
            workers: int | None = None) -> dict:
    """Cells, episodes, attacked gradient passes and a cost estimate from measured per-step
    costs (:func:`measure_costs`: per task an env-pool step of E episodes, per victim a forward
    pass and a forward/backward on E frames, each on one core as a local worker runs them, with
    ``workers`` - 1 other processes measuring the same alongside, as a run's other workers would
    compute). ``skip``: cell keys counted elsewhere (an earlier notebook of the same run computes
    them). ``estimate_s`` is the work on one worker; ``keys`` the cells to compute."""
    cells = exp.every_cell()
    todo = [c for c in pending(exp, store, report=lambda m: None) if c.key not in skip]
    check_checkpoints(exp, todo)  # what the run would refuse, refused here
    episodes = sum(len(c.seeds) for c in cells)
    steps = sum(len(c.seeds) * c.steps for c in todo)
    work = [cell_work(c) for c in todo]
    iters = sum(w[2] for w in work)  # batched gradient passes
    info = dict(cells=len(cells), pending=len(todo), episodes=episodes, agent_steps=steps,
                gradient_passes=iters, keys=frozenset(c.key for c in todo))
    if measure and todo:
        alongside = max(0, (workers or 1) - 1)
        costs = measure_costs(exp, todo, alongside=alongside)
        info["estimate_s"] = estimate_seconds(exp, todo, costs)
        first = costs[cost_key(exp, todo[0])]
        info["env_step_s"], info["grad_pass_s"] = first["env_s"], first["grad_s"]
        info["measured_alongside"] = costs.alongside
        e = sorted({len(c.seeds) for c in todo})
        info["estimate_note"] = (f"at E={'/'.join(map(str, e))}, {len(costs)} task-victim "
                                 f"settings measured on this machine, one core each"
                                 + (f", {alongside} more process(es) measuring alongside"
                                    if alongside else ""))
    return info


def cost_key(exp: Experiment, cell: Cell) -> tuple:
    """What a cell's per-step costs depend on: (task, victim checkpoint, transfer source, E)."""
    victim_path, source_path = _paths(exp, cell)
    return cell.task, victim_path, source_path if cell.eps > 0 else None, len(cell.seeds)


def batch_work(batch) -> dict:
    """What one batch of :func:`batch_jobs` costs, in the units the dry run measures: its
    lockstep ``steps`` over ``rows`` episodes (``cells`` x E), and per optimizer loop
    (``classes``: the attacked cells whose loops agree, crafted together) its rows, attacked
    steps and batched gradient passes (:func:`cell_work` of one of its cells)."""
    from ..evaluator import loop_settings

    cells = [c for c, _, _ in batch]
    classes: dict = {}
    for c in cells:
        attack = cell_attack(c)
        if c.eps > 0 and attack.objective != "random":
            classes.setdefault(loop_settings(attack), []).append(c)
    loops = []
    for members in classes.values():
        _, attacked, passes = max(cell_work(c) for c in members)
        loops.append(dict(rows=sum(len(c.seeds) for c in members), attacked=attacked,
                          passes=passes, cell=members[0]))
    return dict(steps=cells[0].steps, cells=len(cells),
                rows=sum(len(c.seeds) for c in cells), classes=loops)


def _at(costs: dict, name: str, rows: int) -> float:
    """A measured pass's cost at ``rows`` rows: linear between the two row counts measured
    (``name`` at E rows, ``name``-by-rows where a batch needs more), constant without them."""
    table = costs.get(name + "_rows")
    if not table or len(table) < 2:
        return costs[name + "_s"]
    (r0, c0), (r1, c1) = sorted(table.items())[0], sorted(table.items())[-1]
    return c0 + (rows - r0) * (c1 - c0) / (r1 - r0)


def estimate_seconds(exp: Experiment, cells: list[Cell], costs: dict,
                     batch_rows: int = BATCH_ROWS) -> float:
    """Seconds on one worker for ``cells``, from ``costs`` (:func:`measure_costs`), batch by
    batch as :func:`run` computes them (:func:`batch_jobs`): steps x (the env steps of its
    cells + the victim's forward pass on its rows) + per optimizer loop, attacked steps x the
    attacker's forward + gradient passes x forward/backward, on that loop's rows. A batch of
    one cell is the cell's own work at E rows."""
    total = 0.0
    for batch in batch_jobs([(c, *_paths(exp, c)) for c in cells], batch_rows):
        w = batch_work(batch)
        k = costs[cost_key(exp, batch[0][0])]
        total += w["steps"] * (w["cells"] * k["env_s"] + _at(k, "fwd", w["rows"]))
        for loop in w["classes"]:
            kc = costs[cost_key(exp, loop["cell"])]
            total += (loop["attacked"] * _at(kc, "src_fwd", loop["rows"])
                      + loop["passes"] * _at(kc, "grad", loop["rows"]))
    return total


_COSTS: dict = {}  # measured costs of this process, by (what, task or checkpoint, render, E)
_MEASURED: set = set()  # the cost keys (:func:`cost_key`) this process has measured


class Costs(dict):
    """:func:`measure_costs`'s answer: a dict by :func:`cost_key`, with ``alongside``, how many
    other processes were measuring the same from before it started until it ended (0: alone,
    or every setting was measured earlier in this process)."""

    alongside = 0


def _measure_alongside(exp, cells, repeats, ready, stop):
    """A process measuring the same costs over and over until ``stop``: the load that a
    run's other local workers put on the machine (shared caches, memory bandwidth, clocks)."""
    while not stop.is_set():
        _COSTS.clear()
        _measure_here(exp, cells, repeats)
        ready.set()


def measure_costs(exp: Experiment, cells: list[Cell], repeats: int = 3,
                  alongside: int = 0) -> Costs:
    """Per setting of ``cells`` (task, victim, transfer source, E), measured here on one core
    (one torch thread, the env pool stepping in this process, as each local worker runs a
    cell): ``env_s``, one env-pool step of E episodes with the victim's render look; ``fwd_s``,
    the victim's forward pass on E frames; ``src_fwd_s`` and ``grad_s``, the attacker's (the
    source for a transfer cell, else the victim) forward pass and forward/backward pass. Each
    is the mean of ``repeats`` after one warm-up; measured once per process. ``alongside``:
    that many other processes measure the same at the same time (started first, each past its
    first round before this one starts), as a run's other workers load the machine: measured
    alone, one worker of two ran the quick profile's cells 1.25x slower than estimated."""
    if alongside > 0 and any(cost_key(exp, c) not in _MEASURED for c in cells):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        ready = [ctx.Event() for _ in range(alongside)]
        stop = ctx.Event()
        procs = [ctx.Process(target=_measure_alongside, args=(exp, cells, repeats, r, stop),
                             daemon=True) for r in ready]
        for proc in procs:
            proc.start()
        try:
            for r, proc in zip(ready, procs):
                while not r.wait(1.0):
                    if not proc.is_alive():
                        raise RuntimeError(f"a cost-measuring process alongside exited with "
                                           f"code {proc.exitcode} before measuring")
            out = _measure_here(exp, cells, repeats)
            out.alongside = sum(proc.is_alive() for proc in procs)  # still at it: throughout
        finally:
            stop.set()
            for proc in procs:
                proc.join(120)
                if proc.is_alive():
                    proc.terminate()
        return out
    return _measure_here(exp, cells, repeats)


def _measure_here(exp: Experiment, cells: list[Cell], repeats: int) -> Costs:
    import torch

    from ..envs import EnvPool

    def timed(fn):
        fn()
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        return (time.perf_counter() - t0) / repeats

    def passes(path, e, frames):
        if ("fwd", path, e) not in _COSTS:
            v = cached_victim(path, exp.device)
            x = torch.as_tensor(frames[:e], device=v.device).float() / 255
            state, first = v.initial_state(e), torch.zeros(e, dtype=torch.bool, device=v.device)

            def forward():
                with torch.no_grad():
                    v.observe(x, state, first)

            def backward():
                xa = x.clone().requires_grad_(True)
                out, _ = v.observe(xa, state, first)
                torch.autograd.grad(out.mean.sum(), xa)

            _COSTS["fwd", path, e] = timed(forward)
            _COSTS["grad", path, e] = timed(backward)
        return _COSTS["fwd", path, e], _COSTS["grad", path, e]

    # the most rows a batch of these cells runs (batch_jobs): its passes are measured there too
    most: dict = {}
    for batch in batch_jobs([(c, *_paths(exp, c)) for c in cells]):
        rows = sum(len(c.seeds) for c, _, _ in batch)
        for c, _, _ in batch:
            key = cost_key(exp, c)
            most[key] = max(most.get(key, 0), rows)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = Costs()
        for c in cells:
            key = cost_key(exp, c)
            if key in out:
                continue
            task, victim_path, source_path, e = key
            render = cached_victim(victim_path, exp.device).render
            if ("env", task, render, e) not in _COSTS:
                with EnvPool(task, range(e), episode_frames=(repeats + 2) * 2, render=render,
                             workers=0) as pool:
                    pool.reset()
                    zeros = np.zeros((e, pool.action_dim))
                    _COSTS["env", task, render, e] = timed(lambda: pool.step(zeros))
                    _COSTS["frames", task, render, e] = pool.reset()
            frames = _COSTS["frames", task, render, e]
            fwd, grad = passes(victim_path, e, frames)
            src_fwd, src_grad = passes(source_path, e, frames) if source_path else (fwd, grad)
            out[key] = dict(env_s=_COSTS["env", task, render, e], fwd_s=fwd, src_fwd_s=src_fwd,
                            grad_s=src_grad)
            r = most.get(key, e)
            if r > e:  # the frames repeated up to the batch's rows
                tiled = np.concatenate([frames] * -(-r // e))[:r]
                fwd_r, grad_r = passes(victim_path, r, tiled)
                src_r = passes(source_path, r, tiled) if source_path else (fwd_r, grad_r)
                out[key].update(fwd_rows={e: fwd, r: fwd_r}, src_fwd_rows={e: src_fwd, r: src_r[0]},
                                grad_rows={e: src_grad, r: src_r[1]})
            _MEASURED.add(key)
        return out
    finally:
        torch.set_num_threads(threads)


SUMMARY_ROWS = 60  # rows per table arb4wm evaluate prints; grid.load has them all


def results_summary(exp: Experiment, store=None, limit: int = SUMMARY_ROWS) -> str:
    """What ``arb4wm evaluate`` prints after a run: a line with the cells, the episodes and
    where the store is; a row per stored cell (episodes, mean score); and the nAUC of each
    undefended curve over the eps grid (Eq. 14 of the mean curve, the clean-relative nAUC
    beside it), each table cut at ``limit`` rows."""
    df = load(exp, store, missing="skip")
    head = f"{exp.name}: {df.cell_key.nunique() if len(df) else 0} cells, {len(df)} episodes; "
    head += f"results in {store_dir(store)}"
    if df.empty:
        return head

    def cut(table):
        text = table.head(limit).to_string(index=False)
        more = len(table) - limit
        return text + (f"\n... {more} more rows (arb4wm.grid.load has them all)"
                       if more > 0 else "")

    def modes(t):  # sparse and timed with their n
        return [m if n is None or n != n else f"{m}:{int(n)}" for m, n in zip(t["mode"], t.n)]

    d = df.assign(
        mode=modes(df),
        defense=[("none" if f is None or f != f else f) + ("/adaptive" if a else "")
                 for f, a in zip(df.defense, df.adaptive)])
    keys = ["victim", "task", "objective", "optimizer", "mode", "defense", "eps"]
    if d.source.notna().any():  # a transfer attack's source victim
        keys.insert(4, "source")
        d["source"] = d.source.astype(object).where(d.source.notna(), "-")
    cells = d.groupby(keys, sort=False).agg(
        episodes=("score", "size"), mean_score=("score", "mean")).reset_index()
    cells["eps"] = cells.eps.map("{:g}".format)
    cells["mean_score"] = cells.mean_score.map("{:.3f}".format)
    out = [head, cut(cells)]
    curves = _summary_curves(df)
    if isinstance(curves, str):  # no clean cell to start a curve at
        return "\n".join(out + [f"no nAUC: {curves}"])
    if len(curves):
        curves["mode"] = modes(curves)
        cols = ["victim", "task", "objective", "optimizer", "mode"]
        if curves.source.notna().any():
            cols.insert(4, "source")
            curves["source"] = curves.source.astype(object).where(curves.source.notna(), "-")
        table = curves[cols].assign(
            eps_max=curves.eps_max.map("{:g}".format), nAUC=curves.nauc.map("{:.3f}".format),
            **{"nAUC/R0": curves.nauc_rel.map("{:.3f}".format)})
        out += ["nAUC per curve (undefended, over each curve's eps grid):", cut(table)]
    return "\n".join(out)


def _summary_curves(df):
    """Per undefended attacked curve (victim, task, objective, optimizer, mode, n, source): the
    nAUC of its mean curve over the eps grid, from the victim's undefended clean cell at eps 0,
    on the seeds every point has (:func:`arb4wm.metrics.nauc`; the tables' intervals are
    :func:`arb4wm.analysis.nauc_cells`'). A string says why there is none."""
    import pandas as pd

    from .. import metrics

    d = df[df.defense.isna()]
    clean = d[(d.eps == 0) & d.source.isna()]
    keys = ["victim", "task", "objective", "optimizer", "mode", "n", "source"]
    rows = []
    for key, g in d[d.eps > 0].groupby(keys, sort=False, dropna=False):
        info = dict(zip(keys, key))
        c = clean[(clean.victim == info["victim"]) & (clean.task == info["task"])]
        if c.empty:
            return f"no clean cell for {info['victim']} on {info['task']}: nAUC needs eps = 0"
        m = pd.concat([c, g]).pivot_table(index="episode_seed", columns="eps",
                                          values="score").dropna()
        if m.empty:
            continue
        eps, curve = m.columns.to_numpy(dtype=float), m.to_numpy().mean(axis=0)
        rows.append(dict(info, eps_max=float(eps[-1]), nauc=float(metrics.nauc(eps, curve)),
                         nauc_rel=float(metrics.clean_relative_nauc(eps, curve))))
    return pd.DataFrame(rows, columns=keys + ["eps_max", "nauc", "nauc_rel"])


def main_evaluate(args) -> int:
    """``arb4wm evaluate <spec.yaml>``."""
    import re

    from ..agents import plugin_hint

    try:
        exp = Experiment.from_yaml(args.spec)
    except ValueError as err:  # an agent of the user's own, without the module registering it
        if not re.search(r": unknown (victim|transfer source) '", str(err)):
            raise
        raise type(err)(f"{err}{plugin_hint()}") from None
    exp.report_left_out(lambda m: print(m, file=sys.stderr))
    if args.dry_run:
        info = dry_run(exp, args.store, workers=args.workers if args.executor == "local" else None)
        print(f"{exp.name}: {info['cells']} cells ({info['pending']} to compute), "
              f"{info['episodes']} episodes, {info['agent_steps']} agent steps and "
              f"{info['gradient_passes']} batched gradient passes to run")
        if "estimate_s" in info:
            print(f"measured: env step {info['env_step_s'] * 1000:.0f} ms, gradient pass "
                  f"{info['grad_pass_s'] * 1000:.0f} ms ({info['estimate_note']}); estimated "
                  f"{info['estimate_s'] / 3600:.2f} h on one worker")
        return 0
    rows = BATCH_ROWS if args.batch_rows is None else args.batch_rows
    if rows < 0:
        raise ValueError(f"--batch-rows {rows}: expected an integer >= 0 (0: one cell at a time)")
    n = run(exp, executor=args.executor, workers=args.workers, address=args.address,
            store=args.store, batch_rows=rows)
    print(f"{exp.name}: computed {n} cells; results in {store_dir(args.store)}", file=sys.stderr)
    print(results_summary(exp, args.store))
    return 0
