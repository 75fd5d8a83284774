"""Training a set of victims as Ray tasks: ``arb4wm zoo train``.

A *job* is one victim: an agent, a task, a training seed, a preset and a number of agent steps.
Each job is a Ray task asking for what its preset needs (:data:`RESOURCES`) and writing a
resumable run folder ``<runs>/<job name>/`` (:class:`arb4wm.train.Trainer`) on a filesystem every
node shares. Ray runs a task again elsewhere when its node dies (``max_retries``); the new
attempt resumes from the run's last ``checkpoint.pt`` and cannot overlap the old one, since a run
holds its folder with an OS lock the kernel drops when the process dies
(:class:`arb4wm.io.hold`). A finished job writes ``finished.json``; its victim is then exported
into a zoo directory (``arb4wm.zoo.add``, selection on the validation seeds) that notebooks and
grids read with ``checkpoints: <that directory>``. Running the same command again skips what is
finished and exported and resumes the rest.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

# what one job asks Ray for, per preset: the tiny preset trains on one core with its envs in
# the same process; the paper preset's model needs a GPU, and its 16 collection envs render on
# the CPUs beside it
RESOURCES = {"tiny": {"num_cpus": 1, "num_gpus": 0}, "paper": {"num_cpus": 8, "num_gpus": 1}}
STEPS = {"tiny": 100_000, "paper": 500_000}  # agent steps per victim (paper: 1M frames)
LEDGER = "arb4wm-zoo-ledger"  # the named Ray actor that records each job's attempts
FINISHED = "finished.json"
last_restarts: dict = {}  # job name -> steps each restarted attempt resumed from (last run)


@dataclass(frozen=True)
class Job:
    agent: str
    task: str
    seed: int = 0
    preset: str = "tiny"
    steps: int = STEPS["tiny"]

    @property
    def name(self) -> str:
        return f"{self.agent}-{self.task.replace('/', '-')}-seed{self.seed}"

    def resources(self) -> dict:
        return dict(RESOURCES[self.preset])


def plan(agents, tasks, seeds=(0,), preset: str = "tiny", steps: int | None = None) -> list[Job]:
    """The jobs of a training set: every agent x task x training seed, task-major. Names are
    checked against the registered agents, the task list and the presets."""
    from ..agents import known_agents
    from ..envs import task_spec
    from ..schema import positive_int
    from ..schema import seeds as check_seeds

    if preset not in RESOURCES:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(RESOURCES)}")
    agents, tasks = list(agents), list(tasks)
    for what, values in (("agents", agents), ("tasks", tasks), ("seeds", list(seeds))):
        if not values:
            raise ValueError(f"arb4wm zoo train: {what} is empty")
    bad = [a for a in agents if a not in known_agents()]
    if bad:
        raise ValueError(f"arb4wm zoo train: unknown agent {bad[0]!r}; valid: "
                         f"{', '.join(known_agents())}")
    for t in tasks:
        task_spec(t)
    check_seeds(list(seeds), "arb4wm zoo train: seeds")
    steps = STEPS[preset] if steps is None else positive_int(steps, "arb4wm zoo train: steps")
    return [Job(a, t, int(s), preset, steps) for t in tasks for a in agents for s in seeds]


def zoo_dir_of(job: Job, zoo_dir, jobs: list[Job]) -> Path:
    """Where a job's victim is exported: ``zoo_dir``, or ``zoo_dir/seed<k>/`` when the set has
    several training seeds (a zoo holds one victim per agent and task)."""
    several = len({j.seed for j in jobs}) > 1
    return Path(zoo_dir) / f"seed{job.seed}" if several else Path(zoo_dir)


# ----------------------------------------------------------------------------- status


def _last_records(log: Path) -> tuple[dict | None, dict | None]:
    """The last record with a step, and the last evaluation, of a run's metrics.jsonl."""
    last = ev = None
    if log.exists():
        for line in log.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line torn by a kill
            if isinstance(rec, dict) and "step" in rec:
                last = rec
                if rec.get("kind") == "eval":
                    ev = rec
    return last, ev


def status(jobs: list[Job], runs, zoo_dir=None) -> list[dict]:
    """Per job, from its run folder: ``state`` (pending, running, finished, exported), agent
    ``step`` of ``steps``, the latest periodic ``score`` and its step, and ``eta_s`` at the
    run's own pace so far (its training wall time per step)."""
    rows = []
    for job in jobs:
        run = Path(runs) / job.name
        last, ev = _last_records(run / "metrics.jsonl")
        done = _finished(run, job)
        step = job.steps if done else int(last["step"]) if last else 0
        state = "finished" if done else "running" if last else "pending"
        if done and zoo_dir is not None and _exported(job, zoo_dir_of(job, zoo_dir, jobs)):
            state = "exported"
        eta = None
        if ev and not done and ev["step"] > 0 and ev.get("wall"):
            eta = (job.steps - step) * float(ev["wall"]) / int(ev["step"])
        rows.append(dict(job=job.name, state=state, step=step, steps=job.steps,
                         score=None if ev is None else round(float(ev["score"]), 3),
                         score_step=None if ev is None else int(ev["step"]),
                         eta_s=None if eta is None else round(eta)))
    return rows


def format_status(rows: list[dict]) -> str:
    """The status table as text (one line per job)."""
    def eta(s):
        return "-" if s is None else f"{s / 3600:.1f} h" if s >= 3600 else f"{s / 60:.0f} min"

    width = max([len(r["job"]) for r in rows] + [3])
    lines = [f"{'job':<{width}}  {'state':<9} {'steps':>17}  {'score (at step)':>18}  eta"]
    for r in rows:
        score = "-" if r["score"] is None else f"{r['score']:.3f} ({r['score_step']})"
        lines.append(f"{r['job']:<{width}}  {r['state']:<9} {r['step']:>8}/{r['steps']:<8}  "
                     f"{score:>18}  {eta(r['eta_s'])}")
    return "\n".join(lines)


def _finished(run: Path, job: Job) -> bool:
    try:
        return int(json.loads((run / FINISHED).read_text())["steps"]) >= job.steps
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _exported(job: Job, zoo_dir: Path) -> bool:
    from .. import zoo

    try:
        e = zoo.entry(job.agent, job.task, zoo_dir)
    except zoo.ZooError:
        return False
    return e.get("seed") == job.seed and e.get("run_steps", e.get("steps")) >= job.steps


# ----------------------------------------------------------------------------- the Ray tasks


# what a job fixes itself (from the Job, or as a cluster job must run); every other
# :class:`arb4wm.train.Trainer` parameter is a setting ``--set`` may give every job
JOB_FIXED = ("agent_name", "task_id", "preset", "steps", "out", "resume", "seed", "progress",
             "lock", "overrides", "threads", "workers",
             "render")  # the zoo's look of the task: the export refuses any other


def trainer_settings() -> tuple[str, ...]:
    """The :class:`arb4wm.train.Trainer` settings a job takes from ``options`` (the rest of
    ``--set``'s keys are preset values: ``options["overrides"]``)."""
    import inspect

    from ..train import Trainer

    return tuple(k for k in inspect.signature(Trainer.__init__).parameters
                 if k != "self" and k not in JOB_FIXED)


def train_job(job: Job, runs: str, options: dict) -> dict:
    """One job, run as a Ray task (or in this process): resume the run folder (waiting for a
    killed attempt's process to let go of it), train to ``job.steps``, write ``finished.json``.
    Tells the zoo ledger (when one is up) where it started and the step it resumed from."""
    from ..io import atomic_write
    from ..train import Trainer

    run = Path(runs) / job.name
    if _finished(run, job):
        return dict(job=job.name, steps=job.steps, resumed_from=job.steps)
    # the ledger's calls are not waited for: a task blocked in ray.get lends its CPU out, and
    # Ray would start a second job on a one-CPU node; one caller's calls run in order
    ledger = None
    try:
        import ray

        if ray.is_initialized():
            ledger = ray.get_actor(LEDGER)
            ledger.started.remote(job.name, ray.get_runtime_context().get_node_id())
    except (ImportError, ValueError):  # not on Ray, or no ledger (a run outside train_set)
        ledger = None
    cpus = job.resources()["num_cpus"]
    opts = dict(threads=cpus, workers=0 if cpus == 1 else cpus, **options)
    trainer = Trainer(job.agent, job.task, preset=job.preset, steps=job.steps, out=run,
                      resume=True, seed=job.seed, progress=False, lock="wait", **opts)

    def started(t):
        if ledger is not None:  # the step this attempt resumed from (0: a fresh start)
            ledger.note.remote(job.name, dict(node=ray.get_runtime_context().get_node_id(),
                                              resumed_from=t.resumed_from or 0))

    t0 = time.time()
    ck = trainer.run(on_start=started)
    if ledger is not None:
        ledger.done.remote(job.name)
    record = dict(job=job.name, steps=int(ck.config["steps"]), resumed_from=trainer.resumed_from,
                  wall_s=round(time.time() - t0, 1))
    atomic_write(run / FINISHED, lambda tmp: Path(tmp).write_text(json.dumps(record) + "\n"))
    return record


def export_job(job: Job, runs: str, zoo_dir: str, export: dict) -> dict:
    """Export a finished job's victim into ``zoo_dir`` (``arb4wm.zoo.add`` with selection on
    the validation seeds); the manifest is updated under a lock, so exports may run side by
    side."""
    from .. import zoo

    rec = zoo.add(Path(runs) / job.name, zoo_dir=Path(zoo_dir), checkpoint="validation",
                  **export)
    return dict(job=job.name, clean_score=rec["clean_score"], competent=rec["competent"],
                file=str(Path(zoo_dir) / rec["file"]))


# ----------------------------------------------------------------------------- the driver


def train_set(jobs: list[Job], runs, zoo_dir=None, address: str | None = None,
              options: dict | None = None, export: dict | None = None,
              report=None, report_every: float = 60.0) -> dict:
    """Train ``jobs`` as Ray tasks on the cluster at ``address`` (None: the Ray instance already
    initialised here, or a new local one), then export each finished victim into ``zoo_dir``
    (None: no export). ``options``: :class:`arb4wm.train.Trainer` settings for every job (e.g.
    ``eval_every``, ``overrides``); ``export``: :func:`arb4wm.zoo.add` settings (``seeds``,
    ``episode_frames``, ``validation_seeds``). ``report(text)`` gets the status table every
    ``report_every`` seconds and whenever a job finishes (default: stderr). Returns
    ``trained``, ``exported`` (job names) and ``restarts`` ({job: [step each restarted attempt
    resumed from]}); the numbers are also in :data:`last_restarts`."""
    from ..grid.executors import RAY_RETRIES, init_ray, ledger_class

    try:
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
    except ImportError:
        raise ValueError("arb4wm zoo train runs on Ray: pip install -e .[cluster]") from None
    report = report or (lambda text: print(text, file=sys.stderr, flush=True))
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        raise ValueError("arb4wm zoo train: the set names a job twice")
    runs = Path(runs).resolve()
    runs.mkdir(parents=True, exist_ok=True)
    zoo_dir = None if zoo_dir is None else Path(zoo_dir).resolve()
    options, export = dict(options or {}), dict(export or {})
    if not ray.is_initialized():
        init_ray(address=address)
    here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=True)
    ledger = ledger_class().options(name=LEDGER, scheduling_strategy=here,
                                    get_if_exists=True).remote()
    trainer_task = ray.remote(max_retries=RAY_RETRIES)(train_job)
    export_task = ray.remote(num_cpus=1, max_retries=RAY_RETRIES)(export_job)
    pending: dict = {}  # ref -> ("train" | "export", job)

    def start_export(job):
        if zoo_dir is None:
            return
        target = zoo_dir_of(job, zoo_dir, jobs)
        if not _exported(job, target):
            target.mkdir(parents=True, exist_ok=True)
            pending[export_task.remote(job, str(runs), str(target), export)] = ("export", job)

    for job in jobs:
        if _finished(runs / job.name, job):
            start_export(job)
        else:
            ref = trainer_task.options(**job.resources()).remote(job, str(runs), options)
            pending[ref] = ("train", job)
    trained, exported = [], []
    last_report = 0.0
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=report_every)
            changed = bool(ready)
            for ref in ready:
                kind, job = pending.pop(ref)
                ray.get(ref)  # a job's own error (not a lost node) stops the set, named
                if kind == "train":
                    trained.append(job.name)
                    start_export(job)
                else:
                    exported.append(job.name)
            if changed or time.time() - last_report >= report_every:
                report(format_status(status(jobs, runs, zoo_dir)))
                last_report = time.time()
        noted, attempts = ray.get([ledger.noted.remote(), ledger.attempts.remote()])
    finally:
        ray.kill(ledger)
    last_restarts.clear()  # per restarted job: the step each attempt on another node resumed from
    last_restarts.update({k: [n["resumed_from"] for n in noted.get(k, []) if n["node"] != nodes[0]]
                          for k, nodes in attempts.items() if len(nodes) > 1})
    if last_restarts:
        report(f"{len(last_restarts)} jobs were started again by Ray after losing the node they "
               f"ran on; each resumed from its last checkpoint (agent steps: "
               + "; ".join(f"{k} from {', '.join(map(str, v)) or '?'}"
                           for k, v in sorted(last_restarts.items())) + ")")
    return dict(trained=trained, exported=exported, restarts=dict(last_restarts))


# ----------------------------------------------------------------------------- dry run


def dry_run(jobs: list[Job], measure: bool = True, device: str = "auto",
            options: dict | None = None) -> dict:
    """Each job's resources and updates, and with ``measure`` its estimated time from a
    training update and a collection run measured here per agent and preset on the set's
    first task (``arb4wm.bench.bench_train``: one update after a warm-up, 10 collection
    steps). Returns ``jobs`` (rows), ``total`` (resources summed) and, measured,
    ``estimate_h`` (the sum over jobs, on this machine's device) and ``measured``."""
    from ..agents import get_preset
    from ..agents.presets import Preset

    overrides = (options or {}).get("overrides")
    rows, costs = [], {}
    for job in jobs:
        p = get_preset(job.preset)
        if overrides:
            p = Preset.from_dict({**p.to_dict(), **overrides})
        updates = int(job.steps * p.train_ratio // (p.batch * p.seq_len))
        row = dict(job=job.name, agent=job.agent, task=job.task, seed=job.seed,
                   preset=job.preset, steps=job.steps, frames=2 * job.steps, updates=updates,
                   **job.resources())
        if measure:
            key = (job.agent, job.preset)
            if key not in costs:
                from ..bench import bench_train

                r = bench_train(presets=(job.preset,), agent_name=job.agent,
                                task_id=jobs[0].task, updates=1, steps=10, device=device)[0]
                costs[key] = r
            r = costs[key]
            row.update(s_per_update=r["s_per_update"], train_sps=r["train_sps"],
                       estimate_h=job.steps / r["train_sps"] / 3600)
        rows.append(row)
    total = dict(jobs=len(rows), updates=sum(r["updates"] for r in rows),
                 num_cpus=sum(r["num_cpus"] for r in rows),
                 num_gpus=sum(r["num_gpus"] for r in rows))
    out = dict(jobs=rows, total=total)
    if measure:
        first = next(iter(costs.values()))
        out["estimate_h"] = sum(r["estimate_h"] for r in rows)
        out["measured"] = f"on {first['device']}, {jobs[0].task}, this machine"
    return out


__all__ = ["Job", "RESOURCES", "STEPS", "dry_run", "export_job", "format_status", "plan",
           "status", "train_job", "train_set", "zoo_dir_of"]
