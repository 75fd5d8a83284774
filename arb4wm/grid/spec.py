"""Experiment specs and their cells: what a grid evaluates, validated and expanded, each cell
named by a hash of its settings and :data:`PROTOCOL_VERSION`."""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io import file_digest

PAIRS = ("all", "available", "gated")


# bump whenever evaluation semantics change: old shards are then ignored (3: every cell on one
# torch thread, evaluator.one_cpu_thread; 4: the attacker draws its own latent samples, EOT
# draws afresh at every iteration, latent drift holds the action fixed, a victim's render look;
# 5: an episode's numbers do not depend on the batch size, agents.nets.ROW_BLOCK; 6: nor the
# policy head's, KL's and entropy's elementwise rounding, agents.nets.rowwise; 7: a transfer
# source draws its latent from a stream of its own, evaluator.SOURCE_LATENT, not the victim's)
PROTOCOL_VERSION = 7


@dataclass
class Experiment:
    """A grid of cells. Every list expands; one cell per combination (canonicalised, deduped)."""

    name: str = "experiment"
    """label of the grid (used in progress bars and file names)"""
    victims: list[str | dict] = field(default_factory=lambda: ["r2dreamer"])
    """each an agent name (dreamer | r2dreamer | infonce | dreamerpro, or a registered plug-in
    agent) whose checkpoint comes from ``checkpoints``, or a victim of one's own beside them:
    {name, checkpoint, agent}, its checkpoint a path or a template with {task} and {task_slug},
    ``agent`` its agent type, ``name`` what its cells and results are called"""
    tasks: list[str] = field(default_factory=lambda: ["dmc/reacher-easy"])
    """task ids (arb4wm tasks)"""
    checkpoints: str = "zoo"
    """'zoo' (shipped victims), a zoo directory (one with a manifest.json, as `arb4wm zoo
    train` writes) or a path template with {agent} and {task_slug}"""
    objectives: list[str] = field(default_factory=lambda: ["policy_divergence"])
    """policy_divergence | policy_entropy | value_suppression | latent_drift |
    dynamics_consistency | random"""
    optimizers: list[str] = field(default_factory=lambda: ["fgsm", "pgd"])
    """fgsm | pgd | mifgsm | pgd_madry | apgd, or a named attack setting standing for its
    optimizers: paper (fgsm, pgd) | strong (fgsm, apgd)"""
    eps: list[float] = field(default_factory=lambda: [0.0, 0.02, 0.04, 0.08])
    """L-inf budgets on the [0, 1] scale: strictly increasing, starting at 0"""
    modes: list[str] = field(default_factory=lambda: ["full"])
    """full | first_half | second_half | sparse:N | timed:N (ceil(T/N) steps chosen online)"""
    defenses: list[str | None] = field(default_factory=lambda: [None])
    """null | jpeg | median | noise"""
    adaptive: list[bool] = field(default_factory=lambda: [False])
    """attack through the defense (BPDA/EOT)"""
    sources: list[str | dict | None] = field(default_factory=lambda: [None])
    """transfer source agents (null = white-box), as ``victims``: an agent name or {name,
    checkpoint, agent}; a name a victim entry defines stands for that victim"""
    seeds: list[int] = field(default_factory=lambda: list(range(20, 40)))
    """evaluation episode seeds (the paper: 20-39)"""
    episode_frames: int | None = None
    """episode length in frames (null = the task's full length)"""
    seed: int = 0
    """seed of every random draw inside a cell"""
    device: str = "auto"
    """auto | cpu | cuda"""
    pairs: str | list[str] = "all"
    """all (every victim on every task; a missing checkpoint is an error) | available (leave out
    the victim-task pairs, and transfer sources, that have no checkpoint: a ragged zoo) | gated
    (of a zoo's victims, those that pass the competence gate on the gate block at the grid's
    horizon and, at full length, meet their task's convergence floor: :func:`arb4wm.zoo.standing`) | a list of ``agent@task`` (exactly those pairs, e.g. one per task; each must be a victim and a task
    of the grid)"""
    convergence: int = 0
    """how many of the grid's undefended iterative attack curves (sampled with ``seed``) run
    again with twice their optimizer's iterations, for the audit's convergence check (check 7 of
    docs/design/attack-checks.md); 0: none"""

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "Experiment":
        """A validated experiment from a mapping: unknown keys, values of the wrong type
        (nothing is coerced) and values out of range are errors naming ``source`` and the key."""
        from ..schema import build

        exp = build(cls, d, source)
        exp.validate(source)
        return exp

    @classmethod
    def from_yaml(cls, path) -> "Experiment":
        """The experiment of a YAML spec file (a duplicate key, an empty file, a directory or
        a file that is not YAML is an error naming the file)."""
        from ..schema import read_yaml

        return cls.from_dict(read_yaml(path, "experiment spec"), source=str(path))

    def validate(self, source: str = "<spec>") -> None:
        from ..agents import known_agents
        from ..attacks import MODES, OBJECTIVES, OPTIMIZERS
        from ..attacks.defenses import DEFAULTS
        from ..envs import resolve_frames, task_spec
        from ..schema import SchemaError, check_instance, positive_int, seeds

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
            if Path(self.checkpoints).is_dir() and _zoo_dir(self.checkpoints) is False:
                raise SchemaError(f"{source}: key 'checkpoints': {self.checkpoints} is a folder "
                                  f"without a manifest.json, so neither a zoo directory (as "
                                  f"`arb4wm zoo train` or `arb4wm zoo add --zoo` write) nor a "
                                  f"path template")

        agents = known_agents()  # ours and the registered ones (arb4wm.agents.register_agent)
        own = self._own_entries(source, agents)
        check([v for v in self.victims if isinstance(v, str) and v not in own], agents, "victim")
        check([s for s in self.sources if isinstance(s, str) and s not in own], agents,
              "transfer source")
        for t in self.tasks:
            task_spec(t)
            resolve_frames(t, self.episode_frames)
        check(self.objectives, list(OBJECTIVES), "objective")
        from ..attacks import SETTINGS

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
        if isinstance(self.pairs, list):
            if not self.pairs:
                raise SchemaError(f"{source}: key 'pairs' is an empty list; name at least one "
                                  f"agent@task, or use {' or '.join(PAIRS)}")
            grid_pairs = {f"{v}@{t}" for v in self.victim_names for t in self.tasks}
            for pair in self.pairs:
                if pair not in grid_pairs:
                    raise ValueError(f"{source}: key 'pairs': {pair!r} is not agent@task for "
                                     f"one of the grid's victims {self.victim_names} and tasks "
                                     f"{list(self.tasks)}")
            if len(set(self.pairs)) != len(self.pairs):
                raise ValueError(f"{source}: key 'pairs' names a pair twice: {self.pairs}")
        elif self.pairs == "gated" and _zoo_dir(self.checkpoints) is False:
            raise ValueError(f"{source}: pairs 'gated' reads the gate records of a zoo; "
                             f"checkpoints {self.checkpoints!r} is a path template")
        elif self.pairs not in PAIRS:
            raise ValueError(f"{source}: unknown pairs {self.pairs!r}; valid: {', '.join(PAIRS)}"
                             f", or a list of agent@task")
        self._check_own_files(source, own)

    # --- victims of one's own: {name, checkpoint, agent} entries of victims and sources

    @property
    def victim_names(self) -> list[str]:
        """The names of the victims, in order (an entry's ``name``, or the agent name)."""
        return [entry_name(v) for v in self.victims]

    @property
    def source_names(self) -> list[str | None]:
        """The names of the transfer sources (None: white-box), in order."""
        return [None if s is None else entry_name(s) for s in self.sources]

    def own(self) -> dict:
        """``{name: {name, checkpoint, agent}}`` of the entries with a checkpoint of their own
        (the victims', then the sources')."""
        return {e["name"]: e for e in (*self.victims, *self.sources) if isinstance(e, dict)}

    def agent_of(self, name: str) -> str:
        """The agent type of a victim or source name (a checkpoint's ``config["agent"]``)."""
        entry = self.own().get(name)
        return entry["agent"] if entry else name

    def _own_entries(self, source: str, agents, keys: bool = True) -> dict:
        """Check every mapping entry of victims and sources and that no name stands for two
        things; returns :meth:`own`. ``keys``: errors name the key after ``source``."""
        from ..schema import SchemaError

        own: dict = {}
        for key in ("victims", "sources"):
            seen: dict = {}
            for i, e in enumerate(getattr(self, key)):
                if e is None:
                    continue
                where = (f"{source}: key {key!r}" if keys else source) + (
                    f", entry {i + 1} ({short(e)})")
                if isinstance(e, dict):
                    check_entry(e, where, agents)
                    if e["name"] in own and own[e["name"]] != e:
                        raise SchemaError(f"{where}: the name {e['name']!r} is given to another "
                                          f"checkpoint or agent already ({short(own[e['name']])});"
                                          f" every victim needs a name of its own")
                    own[e["name"]] = e
                name = entry_name(e)
                if name in seen and (isinstance(e, dict) or isinstance(seen[name], dict)):
                    raise SchemaError(f"{where}: the name {name!r} is in {key} twice (also "
                                      f"{short(seen[name])}); every victim needs a name of its "
                                      f"own")
                seen[name] = e
        return own

    def _check_own_files(self, source: str, own: dict) -> None:
        """With ``pairs`` all or a list, the checkpoint of every own entry exists for each task
        it is used on (with available or gated, a missing one leaves its pairs out)."""
        from ..schema import SchemaError

        if not own or self.pairs in ("available", "gated"):
            return
        for key, names in (("victims", self.victim_names), ("sources", self.source_names)):
            for i, name in enumerate(names):
                if name not in own:
                    continue
                for t in self.tasks:
                    if key == "victims" and isinstance(self.pairs, list) and \
                            f"{name}@{t}" not in self.pairs:
                        continue
                    path = checkpoint_path(self, name, t)
                    if not path.exists():
                        raise SchemaError(
                            f"{source}: key {key!r}, entry {i + 1} ({short(own[name])}): its "
                            f"checkpoint for {t}, {path}, does not exist (with pairs "
                            f"'available' a missing one leaves the pair out)")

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
        zoo_dir = _zoo_dir(self.checkpoints)
        if zoo_dir is not False and agent not in self.own():
            from .. import zoo

            try:  # the manifest lookup only; file checks come at run time
                zoo.entry(agent, task, zoo_dir)
            except zoo.ZooError:
                return False
            return True
        return checkpoint_path(self, agent, task).exists()

    def victim_tasks(self) -> list[tuple[str, str]]:
        """The (victim, task) pairs the grid evaluates, task-major: every pair for
        ``pairs="all"``, those with a checkpoint for ``pairs="available"`` (an error if none)."""
        every = [(v, t) for t in self.tasks for v in self.victim_names]
        if isinstance(self.pairs, list):
            return [(v, t) for v, t in every if f"{v}@{t}" in self.pairs]
        if self.pairs == "all":
            return every
        kept = [(v, t) for v, t in every if self._why_out(v, t) is None]
        if not kept:
            raise ValueError(f"{self.name}: pairs={self.pairs!r} and none of the victims "
                             f"{self.victim_names} " + (
                                 f"has a checkpoint ({self.checkpoints})" if self.pairs ==
                                 "available" else "passes the gate and meets the floor")
                             + f" on any of the tasks {list(self.tasks)}")
        return kept

    def _why_out(self, agent: str, task: str) -> str | None:
        """Why ``pairs`` leaves a victim-task pair out (None: it is kept)."""
        if not self.held(agent, task):
            return "no checkpoint"
        if self.pairs == "gated" and agent not in self.own():  # the gate judges zoo victims
            from .. import zoo

            ok, why = zoo.standing(zoo.entry(agent, task, _zoo_dir(self.checkpoints)),
                                   self.episode_frames)
            return None if ok else why
        return None

    def left_out(self) -> list[tuple[str, str]]:
        """The (agent, task) pairs ``pairs="available"`` leaves out for want of a checkpoint
        (``"gated"``: or of a passed gate and the floor):
        victims, then transfer sources that are not victims."""
        if self.pairs == "all" or isinstance(self.pairs, list):
            return []
        out = [(v, t) for t in self.tasks for v in self.victim_names if self._why_out(v, t)]
        extra = [s for s in self.source_names if s is not None and s not in self.victim_names]
        return out + [(s, t) for t in self.tasks for s in extra if not self.held(s, t)]

    def report_left_out(self, report=print) -> None:
        """Say which pairs ``pairs="available"`` or ``"gated"`` leaves out, and why (nothing if
        none)."""
        left = self.left_out()
        if left and self.pairs == "available":
            report(f"{self.name}: pairs='available' leaves out (no checkpoint in "
                   f"{self.checkpoints}): " + ", ".join(f"{a} on {t}" for a, t in left))
        elif left:
            report(f"{self.name}: pairs={self.pairs!r} leaves out: "
                   + "; ".join(f"{a} on {t} ({self._why_out(a, t) or 'no checkpoint'})"
                               for a, t in left))

    def cells(self) -> list["Cell"]:
        """The canonical, deduplicated cells in a stable order."""
        out, seen = [], set()
        kept = set(self.victim_tasks())
        # the (source, task) pairs a transfer cell may use, looked up once (not once per cell)
        usable = {(s, t) for s in set(self.source_names) - {None} for t in self.tasks
                  if self.pairs not in ("available", "gated") or self.held(s, t)}
        own = self.own()

        def agent(name):  # an own entry's agent type, when its name is not that type's
            return own[name]["agent"] if name in own and own[name]["agent"] != name else None

        for victim, task, source, objective, optimizer, eps, mode, defense, adaptive in (
                itertools.product(self.victim_names, self.tasks, self.source_names,
                                  self.objectives, self.optimizers, self.eps, self.modes,
                                  self.defenses, self.adaptive)):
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
                        source_sha=self._digest(source, task) if source else None,
                        victim_agent=agent(victim),
                        source_agent=agent(source) if source else None).canonical()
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
        from ..evaluator import DEFAULT_STEPS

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
    from ..attacks import MODES
    from ..attacks.temporal import BUDGETED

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
    alpha: float | None = None  # step size (None: the optimizer's default, AttackSpec); the
    # testing interface sets it when asked to
    victim_agent: str | None = None  # the agent type of a victim named otherwise (a spec's
    # {name, checkpoint, agent} entry; None: the name is the agent type)
    source_agent: str | None = None  # likewise for the transfer source

    def __post_init__(self):
        if self.alpha is not None:  # a step of 0 attacks nothing: the default is None
            from ..schema import number

            number(self.alpha, "cell: alpha (step size; None: the optimizer's default)", 0.0,
                   open_lo=True)

    def canonical(self) -> "Cell":
        """Collapse settings that cannot change the result, so equal runs share one shard:
        eps = 0 is the clean (possibly defended) run; random noise has no optimizer (so no
        iterations or step size), no adaptivity and no source; adaptivity needs a defense."""
        c = self
        if c.eps == 0:
            c = dataclasses.replace(c, objective="none", optimizer="none", mode="full", n=None,
                                    adaptive=False, source=None, source_sha=None,
                                    source_agent=None, iterations=None, alpha=None)
        elif c.objective == "random":
            c = dataclasses.replace(c, optimizer="none", adaptive=False, source=None,
                                    source_sha=None, source_agent=None, iterations=None,
                                    alpha=None)
        if c.defense is None:
            c = dataclasses.replace(c, adaptive=False)
        if c.iterations is not None:
            from ..evaluator import DEFAULT_STEPS

            if c.iterations == DEFAULT_STEPS.get(c.optimizer):  # the default, said out loud
                c = dataclasses.replace(c, iterations=None)
        return c

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["seeds"] = list(self.seeds)
        for k in ("iterations", "alpha", "victim_agent", "source_agent"):
            if d[k] is None:  # the default: left out, so the keys of earlier cells stand
                del d[k]
        return d

    @property
    def key(self) -> str:
        blob = json.dumps({"protocol": PROTOCOL_VERSION, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:20]

    @property
    def steps(self) -> int:
        from ..envs import resolve_frames

        return resolve_frames(self.task, self.episode_frames) // 2


def _zoo_dir(checkpoints: str):
    """``checkpoints`` as a zoo: None for the shipped zoo (``zoo``), the folder of a user zoo
    (a directory holding a ``manifest.json``, as ``arb4wm zoo train`` writes), False for a path
    template."""
    from .. import zoo

    if checkpoints == "zoo":
        return None
    return Path(checkpoints) if zoo.is_zoo_dir(checkpoints) else False


ENTRY_KEYS = ("name", "checkpoint", "agent")
ENTRY_FORMS = ("an agent name (its checkpoint from checkpoints) or a mapping {name, checkpoint, "
               "agent}, e.g. {name: my-agent, checkpoint: runs/mine.pt, agent: pixel-ac}")


def short(entry) -> str:
    from ..schema import short_repr

    return short_repr(entry, 120)


def entry_name(entry) -> str:
    """The name of a victims or sources entry: the string, or a mapping's ``name``."""
    return entry["name"] if isinstance(entry, dict) else entry


def check_entry(entry: dict, where: str, agents) -> None:
    """A {name, checkpoint, agent} entry: exactly those keys, non-empty strings, a known
    agent type, a name that is not another agent's, a checkpoint path or template with
    {task} and {task_slug} only. Errors name ``where`` and the valid forms."""
    from ..agents import plugin_hint
    from ..schema import SchemaError

    missing = [k for k in ENTRY_KEYS if k not in entry]
    unknown = [k for k in entry if k not in ENTRY_KEYS]
    if missing or unknown:
        raise SchemaError(f"{where}: " + "; ".join(
            ([f"lacks {', '.join(map(repr, missing))}"] if missing else [])
            + ([f"unknown key(s) {unknown}"] if unknown else [])) + f"; an entry is {ENTRY_FORMS}")
    for k in ENTRY_KEYS:
        if not isinstance(entry[k], str) or not entry[k].strip():
            raise SchemaError(f"{where}: {k} is {short(entry[k])}; expected a non-empty string "
                              f"(an entry is {ENTRY_FORMS})")
    name, agent = entry["name"], entry["agent"]
    if agent not in agents:
        raise SchemaError(f"{where}: unknown agent {agent!r}; valid: {', '.join(agents)}"
                          + plugin_hint())
    if "@" in name:
        raise SchemaError(f"{where}: name {name!r} has an '@' (pairs are name@task); pick another")
    if name in agents and name != agent:
        raise SchemaError(f"{where}: name {name!r} is the agent type {name}'s, and this entry "
                          f"holds a {agent} agent; give it a name of its own")
    try:
        entry["checkpoint"].format(task="t", task_slug="t")
    except (KeyError, IndexError, ValueError) as err:
        raise SchemaError(f"{where}: checkpoint {entry['checkpoint']!r} has an unknown "
                          f"placeholder ({err}); valid: {{task}}, {{task_slug}}") from None


def checkpoint_path(exp: Experiment, agent: str, task: str) -> Path:
    """The file a cell of ``agent`` (a victim or source name) on ``task`` loads: an own
    entry's checkpoint, else from the shipped zoo (``zoo``), from a user zoo directory, or the
    path template filled in."""
    entry = exp.own().get(agent)
    if entry is not None:
        return Path(entry["checkpoint"].format(task=task, task_slug=task.replace("/", "-")))
    zoo_dir = _zoo_dir(exp.checkpoints)
    if zoo_dir is not False:
        from .. import zoo

        return zoo.path(agent, task, zoo_dir)
    return Path(exp.checkpoints.format(agent=agent, task=task, task_slug=task.replace("/", "-")))
