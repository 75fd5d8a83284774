"""Experiment specs -> cells -> results store, with local and Ray executors.

A spec (YAML under ``params/``) names victims, tasks and the attack grid; it is validated into an
:class:`Experiment` (unknown keys are errors) and expanded into :class:`Cell` s. Each cell's
episodes go into one parquet shard ``<store>/<key>.parquet`` (and its per-step diagnostics into
``<key>.steps.npz``), keyed by a hash of the cell and :data:`PROTOCOL_VERSION`, written to a
temporary name and renamed: a killed run loses no finished cell, a re-run computes only missing
cells, and a corrupt shard is reported and recomputed.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import atomic_write, file_digest  # noqa: F401 (file_digest: re-exported)
from .protocol import NotApplicable, require

PAIRS = ("all", "available")
# bump whenever evaluation semantics change: old shards are then ignored (3: every cell on one
# torch thread, evaluator.one_cpu_thread; 4: the attacker draws its own latent samples, EOT
# draws afresh at every iteration, latent drift holds the action fixed, a victim's render look;
# 5: an episode's numbers do not depend on the batch size, agents.nets.ROW_BLOCK)
PROTOCOL_VERSION = 5
DEFAULT_STORE = "results"
STORE_ENV = "ARB4WM_RESULTS"


# ----------------------------------------------------------------------------- spec


@dataclass
class Experiment:
    """A grid of cells. Every list expands; one cell per combination (canonicalised, deduped)."""

    name: str = "experiment"
    """label of the grid (used in progress bars and file names)"""
    victims: list[str] = field(default_factory=lambda: ["r2dreamer"])
    """agent names: dreamer | r2dreamer | infonce | dreamerpro"""
    tasks: list[str] = field(default_factory=lambda: ["dmc/reacher-easy"])
    """task ids (arb4wm tasks)"""
    checkpoints: str = "zoo"
    """'zoo' (shipped victims) or a path template with {agent} and {task_slug}"""
    objectives: list[str] = field(default_factory=lambda: ["policy_divergence"])
    """policy_divergence | policy_entropy | value_suppression | latent_drift |
    dynamics_consistency | random"""
    optimizers: list[str] = field(default_factory=lambda: ["fgsm", "pgd"])
    """fgsm | pgd | mifgsm | pgd_madry | apgd, or a named attack setting standing for its
    optimizers: paper (fgsm, pgd) | strong (fgsm, pgd_madry, apgd)"""
    eps: list[float] = field(default_factory=lambda: [0.0, 0.02, 0.04, 0.08])
    """L-inf budgets on the [0, 1] scale: strictly increasing, starting at 0"""
    modes: list[str] = field(default_factory=lambda: ["full"])
    """full | first_half | second_half | sparse:N | timed:N (ceil(T/N) steps chosen online)"""
    defenses: list[str | None] = field(default_factory=lambda: [None])
    """null | jpeg | median | noise"""
    adaptive: list[bool] = field(default_factory=lambda: [False])
    """attack through the defense (BPDA/EOT)"""
    sources: list[str | None] = field(default_factory=lambda: [None])
    """transfer source agents (null = white-box)"""
    seeds: list[int] = field(default_factory=lambda: list(range(20, 40)))
    """evaluation episode seeds (the paper: 20-39)"""
    episode_frames: int | None = None
    """episode length in frames (null = the task's full length)"""
    seed: int = 0
    """seed of every random draw inside a cell"""
    device: str = "auto"
    """auto | cpu | cuda"""
    pairs: str = "all"
    """all (every victim on every task; a missing checkpoint is an error) | available (leave out
    the victim-task pairs, and transfer sources, that have no checkpoint: a ragged zoo)"""
    convergence: int = 0
    """how many of the grid's undefended iterative attack curves (sampled with ``seed``) run
    again with twice their optimizer's iterations, for the audit's convergence check (check 7 of
    docs/design/attack-checks.md); 0: none"""

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "Experiment":
        """A validated experiment from a mapping: unknown keys, values of the wrong type
        (nothing is coerced) and values out of range are errors naming ``source`` and the key."""
        from .schema import build

        exp = build(cls, d, source)
        exp.validate(source)
        return exp

    @classmethod
    def from_yaml(cls, path) -> "Experiment":
        """The experiment of a YAML spec file (a duplicate key, an empty file, a directory or
        a file that is not YAML is an error naming the file)."""
        from .schema import read_yaml

        return cls.from_dict(read_yaml(path, "experiment spec"), source=str(path))

    def validate(self, source: str = "<spec>") -> None:
        from .agents import known_agents
        from .attacks import MODES, OBJECTIVES, OPTIMIZERS
        from .attacks.defenses import DEFAULTS
        from .envs import resolve_frames, task_spec

        from .schema import SchemaError, check_instance, positive_int, seeds

        check_instance(self, source)  # an Experiment built in Python is checked too

        def check(values, valid, what):
            for v in values:
                if v not in valid:
                    raise ValueError(f"{source}: unknown {what} {v!r}; valid: "
                                     f"{', '.join(map(str, valid))}")

        for key in ("victims", "tasks", "objectives", "optimizers", "eps", "modes", "defenses",
                    "adaptive", "sources"):
            if not getattr(self, key):
                raise SchemaError(f"{source}: key {key!r} is an empty list; every list of the "
                                  f"grid needs at least one value")
        seeds(self.seeds, f"{source}: key 'seeds'")
        if self.episode_frames is not None:
            positive_int(self.episode_frames, f"{source}: key 'episode_frames'", 2)
        positive_int(self.seed, f"{source}: key 'seed'", 0)
        positive_int(self.convergence, f"{source}: key 'convergence'", 0)
        if self.checkpoints != "zoo":
            try:
                self.checkpoints.format(agent="a", task="t", task_slug="t")
            except (KeyError, IndexError, ValueError) as err:
                raise SchemaError(f"{source}: key 'checkpoints': template {self.checkpoints!r} "
                                  f"has an unknown placeholder ({err}); valid: {{agent}}, "
                                  f"{{task}}, {{task_slug}}") from None

        agents = known_agents()  # ours and the registered ones (arb4wm.agents.register_agent)
        check(self.victims, agents, "victim")
        check([s for s in self.sources if s is not None], agents, "transfer source")
        for t in self.tasks:
            task_spec(t)
            resolve_frames(t, self.episode_frames)
        check(self.objectives, list(OBJECTIVES), "objective")
        from .attacks import SETTINGS

        check(self.optimizers, list(OPTIMIZERS) + list(SETTINGS), "optimizer or attack setting")
        # a named setting stands for its optimizers (attacks.SETTINGS), in order, once each
        self.optimizers = list(dict.fromkeys(
            o for name in self.optimizers for o in SETTINGS.get(name, (name,))))
        check([d for d in self.defenses if d is not None], list(DEFAULTS), "defense")
        for m in self.modes:
            parse_mode(m, source, MODES)
        e = np.asarray(self.eps, dtype=float)
        if len(e) == 0 or e[0] != 0.0:
            raise ValueError(f"{source}: eps {list(self.eps)} must start at 0 (the clean point "
                             f"of every curve)")
        if np.any(np.diff(e) <= 0):
            raise ValueError(f"{source}: eps {list(self.eps)} is not strictly increasing")
        if np.any(e > 1):
            raise ValueError(f"{source}: eps {list(self.eps)} outside [0, 1]")
        if self.pairs not in PAIRS:
            raise ValueError(f"{source}: unknown pairs {self.pairs!r}; valid: {', '.join(PAIRS)}")

    def _digest(self, agent: str, task: str) -> str | None:
        """A short digest of the checkpoint a cell loads (None if it does not exist yet): a
        retrained victim gets new cells instead of reusing the old victim's shards."""
        try:
            path = checkpoint_path(self, agent, task)
        except ValueError:
            return None
        return file_digest(path) if path.exists() else None

    def held(self, agent: str, task: str) -> bool:
        """Whether ``checkpoints`` has a victim for this pair: a zoo entry, or an existing file
        for a path template. A zoo entry whose file is missing or damaged counts as held (the
        run then fails on it, naming the file) rather than being quietly left out."""
        if self.checkpoints == "zoo":
            try:
                from . import zoo
            except ImportError:
                return False
            try:
                zoo.entry(agent, task)  # the manifest lookup only; file checks come at run time
            except zoo.ZooError:
                return False
            return True
        return checkpoint_path(self, agent, task).exists()

    def victim_tasks(self) -> list[tuple[str, str]]:
        """The (victim, task) pairs the grid evaluates, task-major: every pair for
        ``pairs="all"``, those with a checkpoint for ``pairs="available"`` (an error if none)."""
        every = [(v, t) for t in self.tasks for v in self.victims]
        if self.pairs == "all":
            return every
        kept = [(v, t) for v, t in every if self.held(v, t)]
        if not kept:
            raise ValueError(f"{self.name}: pairs='available' and none of the victims "
                             f"{list(self.victims)} has a checkpoint ({self.checkpoints}) on any "
                             f"of the tasks {list(self.tasks)}")
        return kept

    def left_out(self) -> list[tuple[str, str]]:
        """The (agent, task) pairs ``pairs="available"`` leaves out for want of a checkpoint:
        victims, then transfer sources that are not victims."""
        if self.pairs == "all":
            return []
        out = [(v, t) for t in self.tasks for v in self.victims if not self.held(v, t)]
        extra = [s for s in self.sources if s is not None and s not in self.victims]
        return out + [(s, t) for t in self.tasks for s in extra if not self.held(s, t)]

    def report_left_out(self, report=print) -> None:
        """Say which pairs ``pairs="available"`` leaves out (nothing if none)."""
        left = self.left_out()
        if left:
            report(f"{self.name}: pairs='available' leaves out (no checkpoint in "
                   f"{self.checkpoints}): " + ", ".join(f"{a} on {t}" for a, t in left))

    def cells(self) -> list["Cell"]:
        """The canonical, deduplicated cells in a stable order."""
        out, seen = [], set()
        kept = set(self.victim_tasks())
        # the (source, task) pairs a transfer cell may use, looked up once (not once per cell)
        usable = {(s, t) for s in set(self.sources) - {None} for t in self.tasks
                  if self.pairs == "all" or self.held(s, t)}
        for victim, task, source, objective, optimizer, eps, mode, defense, adaptive in (
                itertools.product(self.victims, self.tasks, self.sources, self.objectives,
                                  self.optimizers, self.eps, self.modes, self.defenses,
                                  self.adaptive)):
            if source == victim:
                continue  # the white-box diagonal is the source=None cell
            if (victim, task) not in kept or (source is not None and (source, task) not in usable):
                continue  # pairs="available": no checkpoint for this victim (or source) here
            mode_name, n = parse_mode(mode)
            cell = Cell(victim=victim, task=task, objective=objective, optimizer=optimizer,
                        eps=float(eps), mode=mode_name, n=n, defense=defense,
                        adaptive=bool(adaptive), source=source,
                        seeds=tuple(int(s) for s in self.seeds),
                        episode_frames=self.episode_frames, seed=self.seed,
                        victim_sha=self._digest(victim, task),
                        source_sha=self._digest(source, task) if source else None).canonical()
            if cell.key not in seen:
                seen.add(cell.key)
                out.append(cell)
        return out


    def convergence_cells(self) -> list["Cell"]:
        """The cells of the convergence check: ``convergence`` of the grid's undefended curves
        of an iterative optimizer (a curve: a cell but its eps), drawn without replacement by a
        generator seeded with ``seed`` from the curves in :meth:`cells` order, each at every
        eps > 0 with twice its optimizer's default iterations (``Cell.iterations``). They are
        computed and stored like the grid's cells; :func:`load` returns them apart
        (``convergence=True``), so no table mixes them in."""
        if not self.convergence:
            return []
        from .evaluator import DEFAULT_STEPS

        curves: dict = {}
        for c in self.cells():
            if c.eps > 0 and c.defense is None and DEFAULT_STEPS.get(c.optimizer, 1) > 1:
                curves.setdefault(dataclasses.replace(c, eps=0.0), []).append(c)
        keys = list(curves)
        rng = np.random.default_rng([self.seed, 7])
        picked = sorted(rng.choice(len(keys), size=min(self.convergence, len(keys)),
                                   replace=False)) if keys else []
        return [dataclasses.replace(c, iterations=2 * DEFAULT_STEPS[c.optimizer])
                for i in picked for c in curves[keys[i]]]

    def every_cell(self) -> list["Cell"]:
        """The grid's cells and its convergence cells: what :func:`run` computes."""
        return self.cells() + self.convergence_cells()


def parse_mode(mode: str, source: str = "<spec>", valid=None) -> tuple[str, int | None]:
    """'sparse:2' -> ('sparse', 2); 'timed:2' -> ('timed', 2); 'full' -> ('full', None)."""
    from .attacks import MODES
    from .attacks.temporal import BUDGETED

    name, _, n = str(mode).partition(":")
    if name not in MODES or (name in BUDGETED) != bool(n):
        raise ValueError(f"{source}: temporal mode {mode!r}; valid: full, first_half, "
                         f"second_half, sparse:N, timed:N (N >= 1)")
    if not n:
        return name, None
    if not n.isdigit() or int(n) < 1:
        raise ValueError(f"{source}: temporal mode {mode!r}: N must be an integer >= 1")
    return name, int(n)


@dataclass(frozen=True)
class Cell:
    """One evaluation: a victim on a task under one attack setting, over ``seeds``."""

    victim: str
    task: str
    objective: str
    optimizer: str
    eps: float
    mode: str
    n: int | None
    defense: str | None
    adaptive: bool
    source: str | None
    seeds: tuple
    episode_frames: int | None
    seed: int
    victim_sha: str | None = None  # digest of the victim checkpoint file (part of the key)
    source_sha: str | None = None  # digest of the transfer source's checkpoint file
    iterations: int | None = None  # optimizer iterations (None: its default; the convergence
    # check's cells set twice the default)

    def canonical(self) -> "Cell":
        """Collapse settings that cannot change the result, so equal runs share one shard:
        eps = 0 is the clean (possibly defended) run; random noise has no optimizer, no
        adaptivity and no source; adaptivity needs a defense."""
        c = self
        if c.eps == 0:
            c = dataclasses.replace(c, objective="none", optimizer="none", mode="full", n=None,
                                    adaptive=False, source=None, source_sha=None)
        elif c.objective == "random":
            c = dataclasses.replace(c, optimizer="none", adaptive=False, source=None,
                                    source_sha=None)
        if c.defense is None:
            c = dataclasses.replace(c, adaptive=False)
        return c

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["seeds"] = list(self.seeds)
        if d["iterations"] is None:  # the default: left out, so the keys of earlier cells stand
            del d["iterations"]
        return d

    @property
    def key(self) -> str:
        blob = json.dumps({"protocol": PROTOCOL_VERSION, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:20]

    @property
    def steps(self) -> int:
        from .envs import resolve_frames

        return resolve_frames(self.task, self.episode_frames) // 2


# ----------------------------------------------------------------------------- store


def store_dir(store: str | Path | None = None) -> Path:
    return Path(store or os.environ.get(STORE_ENV) or DEFAULT_STORE)


def check_store(store=None) -> Path:
    """The results folder, created if needed; one that cannot hold results (a file, a folder
    without write permission) is an error before any cell is computed."""
    import tempfile

    path = store_dir(store)
    if path.exists() and not path.is_dir():
        raise ValueError(f"results store {path} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as err:
        raise ValueError(f"results store {path} cannot be written: {err.strerror or err}") from None
    return path


def shard_path(cell: Cell, store=None) -> Path:
    return store_dir(store) / f"{cell.key}.parquet"


def read_shard(cell: Cell, store=None):
    """The cell's DataFrame, or None if missing; a corrupt shard raises ValueError."""
    import pandas as pd

    path = shard_path(cell, store)
    if not path.exists():
        return None
    try:
        df = pd.read_parquet(path)
    except Exception as err:
        raise ValueError(f"corrupt results shard {path}: {err}") from None
    if len(df) != len(cell.seeds) or "score" not in df:
        raise ValueError(f"corrupt results shard {path}: {len(df)} rows for {len(cell.seeds)} seeds")
    if "cell_key" not in df or set(df["cell_key"]) != {cell.key}:
        found = sorted(set(df["cell_key"])) if "cell_key" in df else "none"
        raise ValueError(f"results shard {path} holds another cell (its cell_key column: "
                         f"{found}; expected {cell.key}): copied or renamed by hand?")
    if sorted(df["episode_seed"]) != sorted(cell.seeds):
        raise ValueError(f"results shard {path} holds episode seeds "
                         f"{sorted(df['episode_seed'])}, the cell has {sorted(cell.seeds)}")
    _check_steps(cell, path.with_suffix(".steps.npz"))
    return df


STEP_KEYS = ("policy_kl", "value", "latent_drift", "post_prior_kl")


def _check_steps(cell: Cell, path: Path) -> None:
    """The per-step sidecar of a shard must be readable and hold one row per episode."""
    import zipfile

    if not path.exists():
        raise ValueError(f"results shard {path.with_suffix('').with_suffix('.parquet')} has no "
                         f"per-step sidecar {path.name}")
    try:
        with np.load(path) as d:
            arrays = {k: d[k] for k in d.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"corrupt per-step sidecar {path}: {err}") from None
    missing = [k for k in STEP_KEYS if k not in arrays]
    bad = [k for k, v in arrays.items() if v.ndim != 2 or v.shape[0] != len(cell.seeds)]
    if missing or bad:
        raise ValueError(f"corrupt per-step sidecar {path}: "
                         + (f"missing {missing}" if missing else
                            f"arrays {bad} do not have one row per episode "
                            f"({len(cell.seeds)})"))


def write_shard(cell: Cell, result, store=None) -> Path:
    """One row per episode with the full cell configuration; per-step arrays in a sidecar."""
    import pandas as pd

    rows = []
    for i, ep in enumerate(result.episodes):
        row = {k: v for k, v in cell.to_dict().items() if k != "seeds"}
        row.update(cell_key=cell.key, protocol=PROTOCOL_VERSION, episode_seed=ep["seed"],
                   ret=ep["ret"], score=ep["score"], success=ep["success"],
                   length=ep["length"], attacked_frames=ep["attacked_frames"],
                   max_linf=ep["max_linf"])
        for name in STEP_KEYS:
            v = result.steps[name][i]  # all NaN for an agent without that part (a latent)
            row[f"mean_{name}"] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
        rows.append(row)
    df = pd.DataFrame(rows)
    path = shard_path(cell, store)
    steps = {k: np.asarray(v, dtype=np.float32) for k, v in result.steps.items()}

    def write_steps(tmp):
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **steps)

    atomic_write(path.with_suffix(".steps.npz"), write_steps)
    atomic_write(path, lambda tmp: df.to_parquet(tmp, index=False))  # the shard last: it marks done
    return path


def na_path(cell: Cell, store=None) -> Path:
    """The marker of a cell whose objective does not apply to its victim (arb4wm.protocol)."""
    return store_dir(store) / f"{cell.key}.na.json"


def read_na(cell: Cell, store=None) -> str | None:
    """Why the cell is not applicable, or None (it is an ordinary cell)."""
    path = na_path(cell, store)
    if not path.exists():
        return None
    try:
        return str(json.loads(path.read_text())["reason"])
    except (OSError, ValueError, KeyError, TypeError):
        return None  # a damaged marker: the cell is computed (and found n/a) again


def write_na(cell: Cell, reason: str, store=None) -> Path:
    path = na_path(cell, store)
    text = json.dumps(dict(cell_key=cell.key, protocol=PROTOCOL_VERSION, reason=reason,
                           cell=cell.to_dict()), indent=1)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))
    return path


def load_steps(cell: Cell, store=None) -> dict[str, np.ndarray]:
    """Per-step diagnostics (E, T) of a finished cell."""
    with np.load(shard_path(cell, store).with_suffix(".steps.npz")) as d:
        return {k: d[k] for k in d.files}


# ----------------------------------------------------------------------------- executing a cell


def checkpoint_path(exp: Experiment, agent: str, task: str) -> Path:
    if exp.checkpoints == "zoo":
        try:
            from . import zoo
        except ImportError:
            raise ValueError("checkpoints='zoo': the victim zoo is not shipped yet; set "
                             "checkpoints to a path template such as "
                             "'runs/{agent}-{task_slug}/checkpoint.pt'") from None
        return zoo.path(agent, task)
    return Path(exp.checkpoints.format(agent=agent, task=task, task_slug=task.replace("/", "-")))


_VICTIMS: dict = {}
_POOLS: dict = {}  # open env pools of this process, reused across cells (start-up ~2 s each)
_CPUS: int | None = None  # cores a cell may use in this process (None: all of the machine's)


def _limit_cpus(cpus: int | None) -> None:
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
    from .envs import EnvPool

    key = (task, n, episode_frames, render)
    if key not in _POOLS:
        if len(_POOLS) >= 2:  # keep at most two tasks' workers alive
            _POOLS.pop(next(iter(_POOLS))).close()
        # one core: the envs step in this process; EnvPool caps workers at the episodes
        _POOLS[key] = EnvPool(task, range(n), episode_frames=episode_frames, render=render,
                              workers=None if _CPUS is None else (0 if _CPUS == 1 else _CPUS))
    return _POOLS[key]


def _victim(path: str, device: str):
    key = (path, device)
    if key not in _VICTIMS:
        from .io import load_victim

        _VICTIMS[key] = load_victim(path, device=device)
    return _VICTIMS[key]


def run_cell(cell: Cell, victim_path: str, source_path: str | None, device: str = "auto",
             cpus: int | None = None):
    """Evaluate one cell (in whatever process the executor chose) on at most ``cpus`` cores
    (None: all); returns the EvalResult."""
    from .evaluator import AttackSpec, evaluate

    _limit_cpus(cpus)
    victim = _victim(victim_path, device)
    source = _victim(source_path, device) if source_path else None
    if cell.eps > 0:  # an objective this agent cannot be attacked with: recorded, not computed
        try:
            require(source if source is not None else victim, cell.objective)
        except NotApplicable as err:
            return err
    for role, name, path, v in (("victim", cell.victim, victim_path, victim),
                                ("transfer source", cell.source, source_path, source)):
        if v is not None and v.config["agent"] != name:
            raise ValueError(f"checkpoint {path} holds a {v.config['agent']} agent, and the cell "
                             f"needs {role} {name}: its results would be stored under the wrong "
                             f"name (check the spec's checkpoints template)")
        if v is not None and v.config["task"] != cell.task:
            raise ValueError(f"checkpoint {path} is for task {v.config['task']}, the cell needs "
                             f"{cell.task}")
    if cell.eps == 0:
        attack = AttackSpec(objective="random", optimizer="fgsm", eps=0.0, defense=cell.defense)
    else:
        attack = AttackSpec(objective=cell.objective,
                            optimizer="fgsm" if cell.optimizer == "none" else cell.optimizer,
                            eps=cell.eps, mode=cell.mode, n=cell.n, defense=cell.defense,
                            adaptive=cell.adaptive, steps=cell.iterations)
    pool = _pool(cell.task, len(cell.seeds), cell.episode_frames, victim.render)
    return evaluate(victim, cell.task, seeds=list(cell.seeds), attack=attack, source=source,
                    episode_frames=cell.episode_frames, seed=cell.seed, progress=False,
                    pool=pool)


def _paths(exp: Experiment, cell: Cell) -> tuple[str, str | None]:
    v = checkpoint_path(exp, cell.victim, cell.task)
    s = checkpoint_path(exp, cell.source, cell.task) if cell.source else None
    for p in (v, s):
        if p is not None and not Path(p).exists():
            raise FileNotFoundError(f"checkpoint {p} does not exist (spec checkpoints="
                                    f"{exp.checkpoints!r})")
    return str(v), (str(s) if s else None)


def pending(exp: Experiment, store=None, report=print) -> list[Cell]:
    """Cells without a valid shard; corrupt shards are reported (and will be recomputed)."""
    out = []
    for cell in exp.every_cell():
        if read_na(cell, store) is not None:
            continue
        try:
            if read_shard(cell, store) is None:
                out.append(cell)
        except ValueError as err:
            report(f"arb4wm: {err}; recomputing")
            out.append(cell)
    return out


def run(exp: Experiment | str | Path, executor: str = "local", workers: int = 0,
        address: str | None = None, store=None, progress: bool = True) -> int:
    """Compute every missing cell of ``exp``; returns the number of cells computed (public API).

    ``executor``: ``local`` (``workers=0`` in this process, N > 0 in N processes) or ``ray``
    (``address`` joins a cluster; each cell a Ray task with declared CPU/GPU needs). The driver
    writes each shard as its result arrives.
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
    todo = pending(exp, store)
    total = len(exp.every_cell())
    jobs = [(cell, *_paths(exp, cell)) for cell in todo]
    bar = tqdm(total=total, initial=total - len(todo), desc=exp.name, unit="cell",
               disable=not progress)
    done, na = 0, []
    try:
        for cell, result in _execute(jobs, executor, workers, address, exp.device):
            if isinstance(result, NotApplicable):
                write_na(cell, str(result), store)
                na.append(cell)
            else:
                write_shard(cell, result, store)
                done += 1
            bar.update(1)
    finally:
        bar.close()
    if na:
        print(f"{exp.name}: {len(na)} cells not applicable (recorded, not computed): "
              + "; ".join(sorted({read_na(c, store) for c in na})), file=sys.stderr)
    return done


def _execute(jobs, executor, workers, address, device):
    if not jobs:
        return
    if executor == "ray":
        yield from _execute_ray(jobs, address, device)
    elif workers and workers > 0:
        import concurrent.futures as cf
        import multiprocessing as mp

        cpus = max(1, (os.cpu_count() or 1) // workers)  # the cores shared out, not each
        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(run_cell, c, v, s, device, cpus): c for c, v, s in jobs}
            for fut in cf.as_completed(futures):
                yield futures[fut], fut.result()
    else:
        for cell, v, s in jobs:
            yield cell, run_cell(cell, v, s, device)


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


def _execute_ray(jobs, address, device):
    try:
        import ray
    except ImportError:
        raise ValueError("--executor ray needs Ray: pip install -e .[cluster]") from None
    if not ray.is_initialized():
        init_ray(address=address)
    gpus = 1 if device in ("cuda", "auto") and ray.cluster_resources().get("GPU", 0) > 0 else 0
    remote = ray.remote(num_cpus=1, num_gpus=gpus)(run_cell)
    refs = {remote.remote(c, v, s, "cuda" if gpus else "cpu", 1): c for c, v, s in jobs}
    while refs:
        ready, _ = ray.wait(list(refs), num_returns=1)
        for ref in ready:
            yield refs.pop(ref), ray.get(ref)


def load(exp: Experiment | str | Path, store=None, missing: str = "error",
         convergence: bool = False):
    """One tidy DataFrame, a row per episode, for every finished cell of ``exp`` (public API).
    ``missing='error'`` raises if any cell has no shard; ``'skip'`` leaves them out.
    ``convergence``: the convergence check's cells instead (with an ``iterations`` column)."""
    import pandas as pd

    if not isinstance(exp, Experiment):
        exp = Experiment.from_yaml(exp)
    frames, absent = [], []
    for cell in (exp.convergence_cells() if convergence else exp.cells()):
        if read_na(cell, store) is not None:
            continue  # not applicable to its victim: no rows (grid.run said which)
        df = read_shard(cell, store)
        if df is None:
            absent.append(cell)
        else:
            frames.append(df)
    if absent and missing == "error":
        raise ValueError(f"{len(absent)} of {len(exp.cells())} cells have no results yet "
                         f"(first: {absent[0].key} {absent[0].victim} {absent[0].task} "
                         f"{absent[0].objective} eps={absent[0].eps}); run arb4wm evaluate")
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def dry_run(exp: Experiment, store=None, measure: bool = True) -> dict:
    """Cells, episodes, attacked gradient passes and a cost estimate from measured per-step
    costs (one env step of a pool of E and one forward/backward of a batch of E, measured here
    on the first victim's preset)."""
    cells = exp.every_cell()
    todo = pending(exp, store, report=lambda m: None)
    episodes = sum(len(c.seeds) for c in cells)
    steps = sum(len(c.seeds) * c.steps for c in todo)
    from .evaluator import gradient_passes

    iters = sum(c.steps * (gradient_passes(c.optimizer, c.iterations)
                           if c.eps > 0 and c.optimizer != "none"
                           else 0)
                for c in todo)  # batched gradient passes
    info = dict(cells=len(cells), pending=len(todo), episodes=episodes, agent_steps=steps,
                gradient_passes=iters)
    if measure and todo:
        env_s, grad_s = _measure_costs(exp, todo[0])
        e = len(todo[0].seeds)
        info["env_step_s"], info["grad_pass_s"] = env_s, grad_s
        info["estimate_s"] = sum(c.steps for c in todo) * env_s + iters * grad_s
        info["estimate_note"] = f"at E={e}, measured on this machine"
    return info


def _measure_costs(exp: Experiment, cell: Cell) -> tuple[float, float]:
    import torch

    from .envs import EnvPool

    victim = _victim(_paths(exp, cell)[0], exp.device)
    e = len(cell.seeds)
    with EnvPool(cell.task, cell.seeds, episode_frames=min(cell.steps, 6) * 2,
                 render=victim.render) as pool:
        obs = pool.reset()
        t0 = time.perf_counter()
        for _ in range(3):
            obs, *_ = pool.step(np.zeros((e, pool.action_dim)))
        env_s = (time.perf_counter() - t0) / 3
    x = torch.as_tensor(obs, device=victim.device).float() / 255
    state = victim.initial_state(e)
    first = torch.zeros(e, dtype=torch.bool, device=victim.device)
    t0 = time.perf_counter()
    for _ in range(3):
        xa = x.clone().requires_grad_(True)
        out, _ = victim.observe(xa, state, first)
        torch.autograd.grad(out.mean.sum(), xa)
    return env_s, (time.perf_counter() - t0) / 3


def main_evaluate(args) -> int:
    """``arb4wm evaluate <spec.yaml>``."""
    exp = Experiment.from_yaml(args.spec)
    exp.report_left_out(lambda m: print(m, file=sys.stderr))
    if args.dry_run:
        info = dry_run(exp, args.store)
        print(f"{exp.name}: {info['cells']} cells ({info['pending']} to compute), "
              f"{info['episodes']} episodes, {info['agent_steps']} agent steps and "
              f"{info['gradient_passes']} batched gradient passes to run")
        if "estimate_s" in info:
            print(f"measured: env step {info['env_step_s'] * 1000:.0f} ms, gradient pass "
                  f"{info['grad_pass_s'] * 1000:.0f} ms ({info['estimate_note']}); estimated "
                  f"{info['estimate_s'] / 3600:.2f} h on one worker")
        return 0
    n = run(exp, executor=args.executor, workers=args.workers, address=args.address,
            store=args.store)
    print(f"{exp.name}: computed {n} cells; results in {store_dir(args.store)}", file=sys.stderr)
    return 0
