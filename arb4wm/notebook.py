"""Helpers the notebooks share: parameter validation, output folders, figure/table writers and
the provenance record written next to every output.

A notebook's ``parameters`` cell (papermill's tag) holds plain assignments; the cell after it
calls :func:`parameters`, which checks them against the notebook's schema in :data:`SCHEMAS`
(a dataclass per notebook: an unknown key, e.g. one papermill injected from a YAML with a typo,
is an error naming the valid keys; a value of the wrong type is never coerced).
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from pathlib import Path
from dataclasses import dataclass, fields
from types import SimpleNamespace
from typing import Literal

from .profiles import PROFILES, REPO  # noqa: F401 - their names here too
from .schema import SchemaError, build, check, hints, number, positive_int, read_yaml, seeds

NOTEBOOK_DIR = REPO / "notebooks"
PARAMS_DIR = REPO / "params"


# ----------------------------------------------------------------------------- parameter schemas
# One dataclass per notebook: its fields are exactly the names its parameters cell assigns, their
# annotations the types (checked strictly by arb4wm.schema: nothing coerced), and VALUE_CHECKS
# the ranges beyond the type. A YAML under params/ is checked against the same schema, naming
# the file.


@dataclass
class Common:
    """Parameters every grid notebook shares."""

    profile: Literal["smoke", "quick", "standard", "paper"]
    """which params/<profile>/ the outputs belong to (figures/<profile>/)"""
    victims: list[str | dict] | Literal["zoo"]
    """agent names: dreamer | r2dreamer | infonce | dreamerpro (checkpoints from
    ``checkpoints``), or {name, checkpoint, agent}: a checkpoint of one's own beside them (a
    path relative to the repository root, or a template with {task}, {task_slug}); or zoo:
    every agent the zoo holds (resolved when the notebook runs; the provenance records the
    list)"""
    tasks: list[str] | Literal["zoo", "zoo:dmc", "zoo:metaworld"]
    """task ids (arb4wm tasks); or zoo: every task the zoo holds a victim for (zoo:dmc,
    zoo:metaworld: those of one benchmark), in the paper's order, resolved when it runs"""
    pairs: Literal["all", "available", "gated"] | list[str]
    """all: every victim on every task; available: the pairs the zoo (or template) has; gated:
    the zoo's victims that pass the competence gate on the gate block at this horizon (and, at
    full length, the convergence floor); or a list of agent@task"""
    seeds: list[int]
    """evaluation episode seeds (distinct, >= 0; the paper: 20-39)"""
    episode_frames: int | None
    """episode length in frames (null: the task's full length)"""
    checkpoints: str
    """'zoo' (the shipped victims), a zoo directory (one holding a manifest.json, as `arb4wm zoo
    train` writes) or a path template with {agent}, {task}, {task_slug}"""
    store: str | None
    """results folder, relative to the repository root (null: $ARB4WM_RESULTS or results/)"""
    figures: str | None
    """output folder (null: figures/<profile>/)"""
    executor: Literal["local", "ray"] | None
    """local | ray (null: local)"""
    workers: int | None
    """local worker processes (0 or null: in the notebook's process)"""
    confidence: float
    """level of every confidence interval, in (0, 1)"""
    n_resamples: int
    """resamples of the bootstraps left (win shares, setting share, ranks); no interval is one"""
    seed: int
    """seed of every random draw inside a cell (and of the bootstrap)"""


@dataclass
class Attack(Common):
    """A grid notebook that attacks."""

    objectives: list[str]
    """attack objectives (arb4wm.attacks.OBJECTIVES)"""
    optimizers: list[str]
    """fgsm | pgd | mifgsm | pgd_madry | apgd, or an attack setting: paper (fgsm, pgd) |
    strong (fgsm, apgd); [paper, strong] runs both"""
    eps: list[float]
    """L-inf budgets on the [0, 1] scale, from 0, strictly increasing"""
    convergence: int
    """undefended iterative attack curves run again with twice the iterations for the attack
    audit's convergence check (check 7), drawn with ``seed``; 0: none"""


@dataclass
class CleanPerformance(Common):
    """01: clean scores (Table 1) and training curves."""


@dataclass
class AttackObjectives(Attack):
    """02: nAUC per objective (Tables 2-3, Figs. 2-3)."""


@dataclass
class TemporalModes(Attack):
    """03: temporal attack modes (Table 4)."""

    modes: list[str]
    """full | first_half | second_half | sparse:N | timed:N (Lin et al.'s strategically-timed
    attack: ceil(T/N) steps chosen online from the victim's value gradient)"""
    drift_objective: str
    """objective of the latent-drift-over-time plot"""
    drift_optimizer: str
    """its optimizer"""
    drift_eps: float
    """its budget, in (0, 1)"""


@dataclass
class Defenses(Attack):
    """04: input defenses, naive and adaptive (Figs. 4-6)."""

    defenses: list[str]
    """jpeg | median | noise"""
    adaptive: list[bool]
    """false: naive attacker; true: BPDA/EOT through the defense"""


@dataclass
class Transfer(Attack):
    """05: transfer between victims (Fig. 7)."""


@dataclass
class Saliency:
    """06: occlusion saliency of one frame (Fig. 8, Table 5)."""

    profile: Literal["smoke", "quick", "standard", "paper"]
    """which params/<profile>/ the outputs belong to"""
    victims: list[str | dict]
    """agent names, or {name, checkpoint, agent} (as in the grid notebooks)"""
    task: str
    """the one task id"""
    pairs: Literal["all", "available", "gated"] | list[str]
    """all | available | gated | a list of agent@task"""
    checkpoints: str
    """'zoo' or a path template"""
    figures: str | None
    """output folder (null: figures/<profile>/)"""
    seed: int
    """episode seed whose frame is explained"""
    frame: int
    """the frame explained, 1-based as the paper counts"""
    objectives: list[str]
    """objectives whose perturbation is shown"""
    eps: float
    """their budget, in (0, 1)"""
    steps: int
    """PGD iterations"""
    patch: int
    """occluding patch side in pixels"""
    stride: int
    """patch stride in pixels"""
    fill: float
    """occluder value on the [0, 1] scale"""
    attack_seed: int
    """seed of the attack's random draws"""


@dataclass
class Ranking:
    """07: the overall robustness ranking."""

    profile: Literal["smoke", "quick", "standard", "paper"]
    """which profile's results are ranked"""
    store: str | None
    """results folder, relative to the repository root (null: $ARB4WM_RESULTS or results/)"""
    figures: str | None
    """output folder (null: figures/<profile>/)"""
    weights: list[float]
    """four non-negative weights summing to 1"""
    n_resamples: int
    """resamples of the bootstraps left (win shares, setting share, ranks); no interval is one"""
    confidence: float
    """interval level, in (0, 1)"""
    seed: int
    """bootstrap seed"""


@dataclass
class TestingInterface:
    """08: the testing interface."""

    profile: Literal["smoke", "quick", "standard", "paper"]
    """which profile the saved report belongs to"""
    config: dict
    """the interface's starting settings (arb4wm.ui.UIConfig fields)"""
    autorun: bool
    """run the configuration once when the notebook executes"""
    save_report: bool
    """write the report under figures/<profile>/"""
    figures: str | None
    """output folder (null: figures/<profile>/)"""
    store: str | None
    """results folder its cells go to and come from (null: $ARB4WM_RESULTS or results/)"""


SCHEMAS: dict[str, type] = {
    "01_clean_performance": CleanPerformance,
    "02_attack_objectives": AttackObjectives,
    "03_temporal_modes": TemporalModes,
    "04_defenses": Defenses,
    "05_transfer": Transfer,
    "06_saliency": Saliency,
    "07_ranking": Ranking,
    "08_testing_interface": TestingInterface,
}


ZOO_VALUES = {"victims": ("zoo",), "tasks": ("zoo", "zoo:dmc", "zoo:metaworld")}


def resolve_zoo(values: dict) -> dict:
    """``values`` with ``victims: zoo`` and ``tasks: zoo[:benchmark]`` replaced by what the zoo
    holds now (the shipped one, or the zoo directory ``checkpoints`` names): its agents in the
    package's order, its tasks (of that benchmark) in the paper's order. An empty result is an
    error naming the parameter."""
    from . import zoo
    from .agents import AGENTS
    from .envs import tasks as all_tasks

    out = dict(values)
    ckpts = out.get("checkpoints", "zoo")
    folder = None if ckpts == "zoo" else _repo_path(ckpts)
    if folder is not None and not zoo.is_zoo_dir(folder):
        if out.get("victims") == "zoo" or (isinstance(out.get("tasks"), str)
                                            and out["tasks"] in ZOO_VALUES["tasks"]):
            raise SchemaError(f"parameters 'victims'/'tasks': zoo needs 'checkpoints' to be zoo "
                              f"or a zoo directory (one with a manifest.json), not "
                              f"{ckpts!r}")
        folder = None
    entries = zoo.entries(folder)
    if out.get("victims") == "zoo":
        held = {e["agent"] for e in entries}
        out["victims"] = [a for a in AGENTS if a in held] + sorted(held - set(AGENTS))
        if not out["victims"]:
            raise SchemaError("parameter 'victims': zoo, and the zoo holds no victim")
    if isinstance(out.get("tasks"), str) and out["tasks"] in ZOO_VALUES["tasks"]:
        _, _, bench = out["tasks"].partition(":")
        held = {e["task"] for e in entries}
        out["tasks"] = [t for t in all_tasks() if t in held and (not bench or
                                                                t.startswith(bench + "/"))]
        if not out["tasks"]:
            raise SchemaError(f"parameter 'tasks': {values['tasks']}, and the zoo holds no "
                              f"victim on such a task")
    return out


def _victims(v, where):
    from .agents import known_agents, plugin_hint
    from .grid import Experiment

    if v in ZOO_VALUES["victims"]:
        return
    agents = known_agents()  # ours and any registered through $ARB4WM_PLUGINS
    # the {name, checkpoint, agent} entries (their files are checked when the grid is made)
    own = Experiment(victims=list(v))._own_entries(where, agents, keys=False)
    bad = [a for a in v if isinstance(a, str) and a not in agents and a not in own]
    if bad or not v:
        raise SchemaError(f"{where}: victims {list(v)!r}: " + (f"unknown {bad}" if bad else
                          "empty") + f"; valid: {', '.join(agents)}"
                          + (plugin_hint() if bad else ""))


def _nonempty(v, where):
    if not v:
        raise SchemaError(f"{where}: is an empty list")


def _tasks(v, where):
    from .envs import tasks

    if where.endswith("'tasks'") and v in ZOO_VALUES["tasks"]:
        return
    _nonempty(v, where)
    for t in [v] if isinstance(v, str) else v:
        if t not in tasks():
            raise SchemaError(f"{where}: unknown task {t!r}; valid: the 20 ids of arb4wm tasks "
                              f"(e.g. dmc/reacher-easy, metaworld/reach)")


def _unit(v, where):
    number(v, where, 0.0, 1.0, open_lo=True, open_hi=True)


def _weights(v, where):
    if len(v) != 4 or abs(sum(v) - 1) > 1e-9 or min(v) < 0:
        raise SchemaError(f"{where}: {v!r}: expected four non-negative weights summing to 1")


def _ui_config(v, where):
    from .ui import UIConfig

    try:
        build(UIConfig, v, where).validate()
    except SchemaError:
        raise
    except (ValueError, TypeError) as err:
        raise SchemaError(f"{where}: {err}") from None


VALUE_CHECKS = dict(
    victims=_victims, tasks=_tasks, task=_tasks, objectives=_nonempty, optimizers=_nonempty, eps=_nonempty,
    modes=_nonempty, defenses=_nonempty, adaptive=_nonempty,
    seeds=lambda v, w: seeds(v, w),
    episode_frames=lambda v, w: v is None or positive_int(v, w, 2),
    workers=lambda v, w: v is None or positive_int(v, w, 0),
    confidence=_unit, drift_eps=_unit, n_resamples=lambda v, w: positive_int(v, w),
    frame=lambda v, w: positive_int(v, w), steps=lambda v, w: positive_int(v, w),
    patch=lambda v, w: positive_int(v, w), stride=lambda v, w: positive_int(v, w),
    weights=_weights, config=_ui_config,
    seed=lambda v, w: positive_int(v, w, 0), attack_seed=lambda v, w: positive_int(v, w, 0),
)


def _a_gradient_objective(v, where):
    from .attacks import OBJECTIVES

    if v and all(o == "random" for o in v):
        raise SchemaError(f"{where}: {list(v)!r}: Table 3 (the strongest objective) needs at "
                          f"least one gradient objective; add one of "
                          f"{', '.join(o for o in OBJECTIVES if o != 'random')}")


# checks of one notebook's parameters, beyond VALUE_CHECKS
NOTEBOOK_CHECKS = {"02_attack_objectives": dict(objectives=_a_gradient_objective)}
_IPYTHON_NAMES = {"In", "Out", "get_ipython", "exit", "quit", "open"}


def check_parameters(values: dict, notebook: str, source: str, complete: bool = True) -> dict:
    """``values`` checked against the notebook's schema (types, then ranges); ``complete``: every
    field must be present (a parameters cell), else a subset is fine (a YAML overlay)."""
    if notebook not in SCHEMAS:
        raise ValueError(f"unknown notebook {notebook!r}; valid: {', '.join(SCHEMAS)}")
    schema = SCHEMAS[notebook]
    names = [f.name for f in fields(schema)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise SchemaError(f"{source}: unknown parameter(s) {unknown}; {notebook}'s parameters "
                          f"are {', '.join(names)}")
    if complete:
        missing = [k for k in names if k not in values]
        if missing:
            raise SchemaError(f"{source}: the parameters cell lacks {missing}")
    types_ = hints(schema)
    out = {}
    for k, v in values.items():
        where = f"{source}: parameter {k!r}"
        out[k] = check(v, types_[k], where)
        if k in VALUE_CHECKS:
            VALUE_CHECKS[k](out[k], where)
        if k in NOTEBOOK_CHECKS.get(notebook, {}):
            NOTEBOOK_CHECKS[notebook][k](out[k], where)
    return out


DEMO_PROFILES = ("smoke", "quick")  # profiles that demonstrate the pipeline, not evidence
DEMO_LINE = ("*Pipeline demonstration ({profile} profile: short episodes on a few seeds). It "
             "shows that the pipeline runs end to end; its numbers are not evidence for or "
             "against any finding: the standard profile's are (figures/standard/).*")
_DEMO: dict = {"profile": None}  # the profile of the notebook running in this kernel


def _in_kernel() -> bool:
    """Whether this runs in an IPython kernel (a notebook), where display() renders."""
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    return get_ipython() is not None


def demo_line(profile: str | None = None) -> str:
    """The first line of every table and notebook of a demonstration profile (""
    otherwise); ``profile``: default, the one :func:`parameters` last resolved."""
    profile = _DEMO["profile"] if profile is None else profile
    return DEMO_LINE.format(profile=profile) if profile in DEMO_PROFILES else ""


def parameters(namespace: dict, notebook: str) -> SimpleNamespace:
    """Validate a notebook's parameters (its globals after the parameters cell). A profile other
    than quick set in the cell lays its overlay over the cell (:func:`lay_profile`). In a
    demonstration profile (:data:`DEMO_PROFILES`) the notebook's first output says so, and so
    does the first line of each Markdown table it writes (:func:`demo_line`)."""
    given = {k: v for k, v in namespace.items()
             if not k.startswith("_") and k not in _IPYTHON_NAMES and not callable(v)
             and type(v).__name__ != "module"}
    checked = check_parameters(given, notebook, notebook)
    checked = resolve_zoo(lay_profile(checked, notebook, injected_names(namespace)))
    _DEMO["profile"] = checked.get("profile")
    if demo_line() and _in_kernel():  # a notebook's output (a script calling this prints none)
        from IPython.display import Markdown, display

        display(Markdown(demo_line()))
    return SimpleNamespace(**{f.name: checked[f.name] for f in fields(SCHEMAS[notebook])})


def injected_names(namespace: dict) -> set:
    """The names papermill's injected parameters cell assigned (it starts with
    ``# Parameters``), read from the kernel's input history ``In``; empty without one."""
    import ast

    names = set()
    for source in namespace.get("In") or []:
        if isinstance(source, str) and source.startswith("# Parameters\n"):
            try:
                names |= {t.id for node in ast.parse(source).body
                          if isinstance(node, ast.Assign) for t in node.targets
                          if isinstance(t, ast.Name)}
            except SyntaxError:
                pass
    return names


def committed_defaults(name: str) -> dict | None:
    """The notebook's parameters cell as committed (git HEAD), else as saved if it still holds
    the quick profile; None when neither is known. JupyterLab autosaves an edited cell, so the
    saved file alone does not tell the cell's defaults from the user's edits."""
    path = NOTEBOOK_DIR / f"{name}.ipynb"
    try:
        rel = path.resolve().relative_to(REPO)
        text = subprocess.run(["git", "show", f"HEAD:{rel.as_posix()}"], capture_output=True,
                              text=True, cwd=REPO, timeout=10)
        if text.returncode == 0 and text.stdout.strip():
            return notebook_defaults(name, text.stdout)
    except (ValueError, OSError, subprocess.SubprocessError, SchemaError):
        pass
    saved = notebook_defaults(name)
    return saved if saved.get("profile") == DEFAULT_PROFILE else None

def lay_profile(values: dict, notebook: str, injected=()) -> dict:
    """``values`` (a checked parameters cell) with ``params/<profile>/<notebook>.yaml`` laid
    over it when the cell sets a profile other than quick: in JupyterLab, changing only
    ``profile`` then computes that profile, not the quick grid filed under its name. A value
    the cell changed from its defaults, or one papermill injected (``injected``), wins over the
    overlay. Prints one line naming what was laid and what was kept."""
    profile = values["profile"]
    if profile == DEFAULT_PROFILE:
        return values
    cell = committed_defaults(notebook)
    yaml = PARAMS_DIR / profile / f"{notebook}.yaml"
    if cell is None:
        print(f"profile {profile}: {shown(yaml)} not laid over the parameters cell: its "
              f"defaults are unknown (the saved notebook no longer holds profile "
              f"{DEFAULT_PROFILE}, and no git checkout holds it)")
        return values
    laid = load_params(profile, notebook, cell)
    overlay = [k for k in laid if k != "profile" and laid[k] != cell.get(k)]
    kept = [k for k in overlay if values[k] != laid[k]
            and (k in injected or values[k] != cell.get(k))]
    taken = [k for k in overlay if values[k] != laid[k] and k not in kept]
    if not taken:
        return values  # the overlay is there already (papermill, reproduce) or all overridden
    print(f"profile {profile}: {shown(yaml)} laid over the parameters cell ({', '.join(taken)})"
          + (f"; kept as set in the cell: {', '.join(kept)}" if kept else ""))
    return {**values, **{k: laid[k] for k in taken}}


STAGING = ".staging"  # figures/<profile>/.staging/<notebook>/: a run's outputs until it ends


def output_dir(p: SimpleNamespace, notebook: str | None = None) -> Path:
    """Where a notebook writes: ``figures/<profile>/`` (or the ``figures`` parameter).

    With ``notebook`` the outputs go first to a fresh staging folder
    (``<figures>/.staging/<notebook>/``, returned) and :func:`provenance`, the notebook's last
    step, moves them all into place: a notebook that fails part-way leaves the previous run's
    outputs as they were, not a mix of two runs."""
    final = Path(p.figures) if p.figures else REPO / "figures" / p.profile
    final.mkdir(parents=True, exist_ok=True)
    if notebook is None:
        return final
    import shutil

    staging = final / STAGING / notebook
    shutil.rmtree(staging, ignore_errors=True)  # a failed run's leftovers
    staging.mkdir(parents=True)
    return staging


def final_dir(out: Path) -> Path:
    """The folder a (possibly staging) output folder publishes to."""
    out = Path(out)
    return out.parent.parent if out.parent.name == STAGING else out


def shown(path) -> str:
    """A path as a notebook prints it: relative to the repository when inside it."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def publish(staging: Path, notebook: str, outputs: list[str]) -> Path:
    """Move a finished run's outputs from ``staging`` into the final folder (its provenance
    last, so a complete record always describes the files beside it), remove the outputs of
    this notebook's previous run that this run did not write again, and drop the staging
    folder. Returns the final folder."""
    import shutil

    staging, final = Path(staging), final_dir(staging)
    record = f"{notebook}.provenance.json"
    previous = []
    if (final / record).exists():
        try:
            previous = json.loads((final / record).read_text()).get("outputs", [])
        except (OSError, ValueError):
            previous = []
    files = sorted(f for f in staging.rglob("*") if f.is_file() and f.name != record)
    for f in files:
        target = final / f.relative_to(staging)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(f, target)
    os.replace(staging / record, final / record)
    for name in set(previous) - set(outputs):
        stale = final / name
        if stale.is_file() and stale.resolve().parent == final.resolve():
            stale.unlink()
    shutil.rmtree(staging, ignore_errors=True)
    return final


def git_commit() -> str:
    """HEAD's hash, with ``-dirty`` when tracked files outside ``figures/`` (which a run itself
    rewrites) differ from it: the outputs then came from code or victims no commit holds."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=REPO, timeout=5).stdout.strip()
        if not head:
            return "unknown"
        changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                                  ".", ":(exclude)figures"], capture_output=True, text=True,
                                 cwd=REPO, timeout=10).stdout.strip()
        return head + ("-dirty" if changed else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def machine() -> str:
    """The machine that computed the results: architecture, cores, CPU model and the kernels
    torch dispatches to. Closed-loop scores depend on float rounding, which differs between CPUs
    (docs/guide.md, "Across machines"), so a figure names the CPU it came from."""
    import torch

    model = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{platform.machine()}, {os.cpu_count()} cores, {model}, torch {torch.__version__} "
            f"({torch.backends.cpu.get_cpu_capability()})")


def provenance(out: Path, notebook: str, p: SimpleNamespace, outputs: list[str],
               extra: dict | None = None) -> Path:
    """``<out>/<notebook>.provenance.json``: commit, parameters (seeds included), outputs; from a
    staging folder (:func:`output_dir` with a notebook) it then publishes the run's outputs.
    Returns the record's final path."""
    from . import __version__

    rec = dict(notebook=notebook, commit=git_commit(), version=__version__,
               written=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               machine=machine(), parameters=vars(p), outputs=sorted(outputs), **(extra or {}))
    path = Path(out) / f"{notebook}.provenance.json"
    path.write_text(json.dumps(rec, indent=1, default=str) + "\n")
    if final_dir(out) != Path(out):  # a staging folder: the run finished, publish it whole
        return publish(Path(out), notebook, list(outputs)) / path.name
    return path


def save_figure(fig, out: Path, name: str) -> list[str]:
    """PNG (150 dpi) and PDF; returns the file names."""
    names = []
    for ext in ("png", "pdf"):
        fig.savefig(out / f"{name}.{ext}", dpi=150, bbox_inches="tight",
                    metadata={"CreationDate": None} if ext == "pdf" else None)
        names.append(f"{name}.{ext}")
    return names


def save_table(df, out: Path, name: str, floatfmt: str = ".3f") -> list[str]:
    """CSV and Markdown (its first line :func:`demo_line` in a demonstration profile); returns
    the file names."""
    df.to_csv(out / f"{name}.csv", index=False)
    first = demo_line()
    (out / f"{name}.md").write_text((first + "\n\n" if first else "")
                                    + markdown_table(df, floatfmt) + "\n")
    return [f"{name}.csv", f"{name}.md"]


def audit(df, out: Path, p: SimpleNamespace, name: str = "attack_audit",
          exp=None) -> list[str]:
    """The attack audit of a notebook's results (:func:`arb4wm.analysis.attack_audit`; with
    ``exp``, its convergence cells too): the summary as ``name`` and every comparison as
    ``name_comparisons`` (CSV and Markdown), displayed with a warning line for each failing
    check. Returns the file names."""
    from IPython.display import Markdown, display

    from . import analysis, grid

    conv = None
    if exp is not None and exp.convergence_cells():
        conv = grid.load(exp, store=results_store(p), convergence=True)
    summary, comparisons = analysis.attack_audit(df, confidence=p.confidence,
                                                 n_resamples=p.n_resamples, seed=p.seed,
                                                 convergence=conv)
    written = save_table(summary, out, name) + save_table(comparisons, out,
                                                          f"{name}_comparisons")
    display(Markdown(analysis.audit_markdown(summary, comparisons)))
    return written


def gate_zoo(exp):
    """The zoo whose gate-block records the exclusion rule of Tables 2-4 reads for ``exp``:
    None (the shipped zoo) or the folder ``checkpoints`` names (a path template names no zoo:
    its victims have no gate record, and the rule says so)."""
    return None if exp.checkpoints == "zoo" else Path(exp.checkpoints)


def both_tables(table_fn, out: Path, name: str, floatfmt: str = ".3f", title: str = ""):
    """A Table 2-4 twice, displayed and saved: the literal Eq. 15 (``table_fn(literal=True)``:
    every task, zeros kept; as ``name``) and under the exclusion rule (``table_fn()``,
    :func:`arb4wm.analysis.exclusion`: the tasks on which some victim's gate-block lower bound
    does not clear the blind baseline left out for every victim, named; as ``name_gated``).
    Where the zoo holds no gate record at the table's horizon the second is not computed and
    the reason is printed. Returns (file names, literal table, gated table or None)."""
    from IPython.display import Markdown, display

    from . import analysis

    literal = table_fn(literal=True)
    written = save_table(literal, out, name, floatfmt)
    display(Markdown(f"**{title}literal** ({analysis.LITERAL_RULE})\n\n"
                     + markdown_table(literal, floatfmt)))
    try:
        gated = table_fn()
    except ValueError as err:
        if "gate" not in str(err) and "horizon" not in str(err):
            raise
        print(f"{title}under the exclusion rule: not computed ({err})")
        return written, literal, None
    written += save_table(gated, out, f"{name}_gated", floatfmt)
    display(Markdown(f"**{title}under the exclusion rule** ({analysis.exclusion_note(gated)})"
                     "\n\n" + markdown_table(gated, floatfmt)))
    return written, literal, gated


def like_for_like(coverage_df, frames: list, table_fn, out: Path, name: str,
                  floatfmt: str = ".3f") -> list[str]:
    """With a ragged zoo (victims evaluated on different task sets): display which victim has
    which task and, when every victim shares some tasks, ``table_fn(*frames)`` recomputed on those
    tasks only, saved as ``name``. ``frames`` are the per-cell tables the notebook's table came
    from (each with a ``task`` column); the shared tasks are those of ``frames[0]``. Returns the
    file names written (none when the zoo is not ragged or the victims share no task)."""
    from IPython.display import Markdown, display

    from . import analysis

    coverage = analysis.task_coverage(coverage_df)
    if not coverage:
        return []
    display(Markdown(coverage))
    common = analysis.common_tasks(frames[0])
    if not common:
        return []
    table = table_fn(*[f[f.task.isin(common)] for f in frames])
    display(Markdown("Like for like, on the tasks every victim has (" + ", ".join(common)
                     + "):\n\n" + markdown_table(table, floatfmt)))
    return save_table(table, out, name, floatfmt)


def markdown_table(df, floatfmt: str) -> str:
    cols = list(df.columns)

    def fmt(v):
        if isinstance(v, float):
            return format(v, floatfmt)
        return str(v)

    lines = ["| " + " | ".join(map(str, cols)) + " |", "|" + "---|" * len(cols)]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(fmt(row[c]) for c in cols) + " |")
    return "\n".join(lines)


def _repo_path(ckpts: str) -> str:
    return ckpts if ckpts == "zoo" or Path(ckpts).is_absolute() else str(REPO / ckpts)


def own_paths(entries) -> list:
    """``entries`` (victims or sources) with the checkpoint of each {name, checkpoint, agent}
    entry made relative to the repository root, as ``checkpoints`` is."""
    return [dict(e, checkpoint=_repo_path(e["checkpoint"])) if isinstance(e, dict) else e
            for e in entries]


def checkpoints_template(p: SimpleNamespace) -> str:
    """``p.checkpoints`` with a relative path (template or zoo directory) made relative to the
    repository root."""
    return _repo_path(p.checkpoints)


def experiment(p: SimpleNamespace, name: str, **grid):
    """The :class:`arb4wm.grid.Experiment` of a notebook: its common parameters plus ``grid``."""
    from .grid import Experiment

    ckpts = checkpoints_template(p)
    pairs = resolve_zoo(dict(victims=p.victims, tasks=p.tasks, checkpoints=p.checkpoints))  # "zoo" where not yet resolved
    if "sources" in grid:
        grid["sources"] = own_paths(grid["sources"])
    return Experiment.from_dict(dict(name=name, victims=own_paths(pairs["victims"]),
                                     tasks=list(pairs["tasks"]),
                                     pairs=getattr(p, "pairs", "all"), checkpoints=ckpts,
                                     seeds=list(p.seeds), episode_frames=p.episode_frames,
                                     seed=p.seed, **grid),
                                source=f"{name} parameters")


DEFAULT_PROFILE = "quick"  # what a notebook's own parameters cell holds


def notebook_defaults(name: str, text: str | None = None) -> dict:
    """The values a notebook's parameters cell assigns (the quick profile): what "Run All" in
    JupyterLab computes. The cell holds only assignments of literals, read without running it.
    ``text``: the notebook's JSON (default: read from its file)."""
    import ast

    import nbformat

    path = NOTEBOOK_DIR / f"{name}.ipynb"
    doc = (nbformat.read(str(path), as_version=4) if text is None
           else nbformat.reads(text, as_version=4))
    cells = [c for c in doc.cells
             if "parameters" in c.get("metadata", {}).get("tags", [])]
    if len(cells) != 1:
        raise SchemaError(f"{path}: {len(cells)} cells tagged 'parameters'; a notebook has one")
    values = {}
    for node in ast.parse(cells[0].source).body:
        if not (isinstance(node, ast.Assign) and len(node.targets) == 1
                and isinstance(node.targets[0], ast.Name)):
            raise SchemaError(f"{path}: the parameters cell holds only 'name = value' lines "
                              f"(line {node.lineno} is not one)")
        try:
            values[node.targets[0].id] = ast.literal_eval(node.value)
        except ValueError:
            raise SchemaError(f"{path}: parameter {node.targets[0].id!r} (line {node.lineno}) "
                              f"is not a literal value") from None
    return values


UI_NOTEBOOK = "08_testing_interface"
UI_INTERACTIVE = {"autorun": False, "save_report": False}  # what `arb4wm ui` lays over its cell


def served_notebook(folder: Path) -> Path:
    """The copy of the testing interface that ``arb4wm ui`` serves, written into ``folder``:
    notebook 08 with ``autorun`` and ``save_report`` set False in an injected cell after its
    parameters cell (papermill's convention), so opening the page runs nothing and writes
    nothing until the user presses Run or Save report. The notebook's own cell holds the quick
    profile (a headless run evaluates and saves); serving it unchanged made every page load do
    that and overwrite ``figures/quick/``."""
    import nbformat
    from papermill.iorw import load_notebook_node
    from papermill.parameterize import parameterize_notebook

    source = load_notebook_node(str(NOTEBOOK_DIR / f"{UI_NOTEBOOK}.ipynb"))
    served = parameterize_notebook(source, dict(UI_INTERACTIVE), kernel_name="python3",
                                   language="python")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{UI_NOTEBOOK}.ipynb"
    nbformat.write(served, str(path))
    return path


def load_params(profile: str, name: str, cell: dict | None = None) -> dict:
    """A notebook's parameters for ``profile``: its parameters cell (the quick profile; ``cell``:
    its values, default :func:`notebook_defaults`), with ``params/<profile>/<name>.yaml`` laid
    over it for the other profiles (only what differs), checked against the notebook's schema."""
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; valid: {', '.join(PROFILES)}")
    params = dict(notebook_defaults(name) if cell is None else cell)
    source = str(NOTEBOOK_DIR / f"{name}.ipynb")
    if profile != DEFAULT_PROFILE:
        path = PARAMS_DIR / profile / f"{name}.yaml"
        if not path.exists():
            raise FileNotFoundError(f"{path} is missing: every notebook needs an overlay per "
                                    f"profile other than {DEFAULT_PROFILE} (an empty one if "
                                    f"nothing differs)")
        overlay = read_yaml(path, f"{name} parameters", allow_empty=True)
        if "profile" in overlay:
            raise SchemaError(f"{path}: key 'profile' is set by the folder ({profile}), not in "
                              f"the file")
        check_parameters(overlay, name, str(path), complete=False)  # names the overlay's file
        params.update(overlay)
        source = f"{path} over {source}"
    params["profile"] = profile
    return check_parameters(params, name, source, complete=True)


# the notebooks that evaluate a grid of their own (notebook_experiment); the others read theirs
# (ranking), compute saliency, or plan cells per configuration (the testing interface)
GRID_NOTEBOOKS = ("01_clean_performance", "02_attack_objectives", "03_temporal_modes",
                  "04_defenses", "05_transfer")


def notebook_experiment(notebook: str, p: SimpleNamespace):
    """The grid a notebook evaluates, from its parameters (one definition, shared by the
    notebook itself and by the ranking notebook that re-reads its results)."""
    def attack():
        return dict(objectives=list(p.objectives), optimizers=list(p.optimizers),
                    eps=list(p.eps), convergence=p.convergence)

    grids = {
        "01_clean_performance": lambda: dict(objectives=["random"], optimizers=["fgsm"],
                                             eps=[0.0]),
        "02_attack_objectives": attack,
        "03_temporal_modes": lambda: dict(attack(), modes=list(p.modes)),
        "04_defenses": lambda: dict(attack(), defenses=[None] + list(p.defenses),
                                    adaptive=list(p.adaptive)),
        "05_transfer": lambda: dict(attack(), sources=[None] + list(p.victims)),
    }
    assert tuple(grids) == GRID_NOTEBOOKS
    if notebook not in grids:
        raise ValueError(f"{notebook} evaluates no grid; valid: {', '.join(GRID_NOTEBOOKS)}")
    return experiment(p, notebook, **grids[notebook]())


def load_results(p: SimpleNamespace, notebooks: list[str]) -> tuple[dict, dict]:
    """The episode tables other notebooks of ``p.profile`` produced (their YAML parameters, this
    notebook's store); a notebook that has not run yet is an error that names it."""
    from . import grid

    frames, exps = {}, {}
    for name in notebooks:
        q = SimpleNamespace(**load_params(p.profile, name))  # experiment() resolves "zoo"
        q.store = p.store
        exp = notebook_experiment(name, q)
        try:
            frames[name] = grid.load(exp, store=results_store(q), missing="error")
        except ValueError as err:
            raise ValueError(f"{name} ({p.profile} profile) has not produced its results yet; "
                             f"run it first (arb4wm reproduce --profile {p.profile} --only "
                             f"{name[:2]}): {err}") from None
        exps[name] = exp
    return frames, exps


def victims(p: SimpleNamespace, task: str) -> dict:
    """``{agent: victim}`` for ``p.victims`` on ``task`` from ``p.checkpoints`` (zoo or template);
    with ``p.pairs == "available"`` only the agents that have a checkpoint for ``task``."""
    from .io import load_victim
    from .grid import Experiment, checkpoint_path

    exp = Experiment(name=f"victims on {task}", victims=own_paths(p.victims), tasks=[task],
                     pairs=getattr(p, "pairs", "all"), checkpoints=checkpoints_template(p))
    exp.validate(exp.name)
    exp.report_left_out()
    return {a: load_victim(checkpoint_path(exp, a, task), device="cpu")
            for a, _ in exp.victim_tasks()}


def compute(exp, p: SimpleNamespace):
    """Run the missing cells of ``exp`` (progress bar) and load its episode table."""
    from . import grid

    exp.report_left_out()
    store = results_store(p)
    grid.run(exp, executor=p.executor or "local", workers=p.workers or 0, store=store)
    return grid.load(exp, store=store)


def results_store(p: SimpleNamespace) -> Path:
    """The ``store`` parameter (a relative path: from the repository root, as ``checkpoints``),
    else $ARB4WM_RESULTS, else ``results/`` at the repository root (not the notebook's folder:
    every notebook and the CLI share one store)."""
    from .grid import default_store

    return default_store(_repo_path(p.store) if p.store else p.store)
