"""Helpers the notebooks share: parameter validation, output folders, figure/table writers and
the provenance record written next to every output.

A notebook's ``parameters`` cell (papermill's tag) holds plain assignments; the cell after it
calls :func:`parameters`, which checks them against :data:`SCHEMAS` (an unknown key, e.g. one
papermill injected from a YAML with a typo, is an error naming the valid keys).
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from pathlib import Path
from types import SimpleNamespace

from .agents import AGENTS

PROFILES = ("smoke", "quick", "paper")
REPO = Path(__file__).resolve().parent.parent
NOTEBOOK_DIR = REPO / "notebooks"
PARAMS_DIR = REPO / "params"


def _profile(v):
    if v not in PROFILES:
        raise ValueError(f"profile {v!r}; valid: {', '.join(PROFILES)}")


def _list(v, of: str = "", valid=()):
    if not isinstance(v, (list, tuple)) or not v:
        raise ValueError(f"expected a non-empty list{' of ' + of if of else ''}, got {v!r}"
                         + (f"; valid {of}: {', '.join(valid)}" if valid else ""))


def _victims(v):
    _list(v, "victims", AGENTS)
    bad = [a for a in v if a not in AGENTS]
    if bad:
        raise ValueError(f"victims {list(v)!r}: unknown {bad}; valid: {', '.join(AGENTS)}")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _unit(v):
    if not _number(v) or not 0 < v < 1:
        raise ValueError(f"{v!r} must be a number in (0, 1)")


def _pos_int(v):
    if not _number(v) or int(v) != v or v < 1:
        raise ValueError(f"{v!r} must be a positive integer")


def _frames(v):
    if v is not None:
        _pos_int(v)


def _any(v):
    return None


def _pairs(v):
    from .grid import PAIRS

    if v not in PAIRS:
        raise ValueError(f"{v!r}; valid: {', '.join(PAIRS)}")


# parameter name -> validator, per notebook; the parameters cell must define exactly these
COMMON = dict(profile=_profile, victims=_victims, tasks=_list, pairs=_pairs, seeds=_list,
              episode_frames=_frames, checkpoints=_any, store=_any, figures=_any,
              executor=_any, workers=_any, confidence=_unit, n_resamples=_pos_int, seed=_any)
def _weights(v):
    if (not isinstance(v, (list, tuple)) or len(v) != 4 or not all(map(_number, v))
            or abs(sum(v) - 1) > 1e-9 or min(v) < 0):
        raise ValueError(f"{v!r}: four non-negative weights summing to 1")


def _ui_config(v):
    from .ui import UIConfig

    if not isinstance(v, dict):
        raise ValueError(f"expected a mapping of UIConfig fields, got {v!r}")
    UIConfig(**v).validate()


ATTACK = dict(objectives=_list, optimizers=_list, eps=_list)
SCHEMAS: dict[str, dict] = {
    "01_clean_performance": dict(COMMON),
    "02_attack_objectives": dict(COMMON, **ATTACK),
    "03_temporal_modes": dict(COMMON, **ATTACK, modes=_list, drift_objective=_any,
                              drift_optimizer=_any, drift_eps=_unit),
    "04_defenses": dict(COMMON, **ATTACK, defenses=_list, adaptive=_list),
    "05_transfer": dict(COMMON, **ATTACK),
    "06_saliency": dict(profile=_profile, victims=_victims, task=_any, pairs=_pairs,
                        checkpoints=_any,
                        figures=_any, seed=_any, frame=_pos_int, objectives=_list, eps=_unit,
                        steps=_pos_int, patch=_pos_int, stride=_pos_int, fill=_any,
                        attack_seed=_any),
    "08_testing_interface": dict(profile=_profile, config=_ui_config, autorun=_any,
                                 save_report=_any, figures=_any),
    "07_ranking": dict(profile=_profile, store=_any, figures=_any, weights=_weights,
                       n_resamples=_pos_int, confidence=_unit, seed=_any),
}
_IPYTHON_NAMES = {"In", "Out", "get_ipython", "exit", "quit", "open"}


def parameters(namespace: dict, notebook: str) -> SimpleNamespace:
    """Validate a notebook's parameters (its globals after the parameters cell)."""
    if notebook not in SCHEMAS:
        raise ValueError(f"unknown notebook {notebook!r}; valid: {', '.join(SCHEMAS)}")
    schema = SCHEMAS[notebook]
    given = {k: v for k, v in namespace.items()
             if not k.startswith("_") and k not in _IPYTHON_NAMES and not callable(v)
             and type(v).__name__ != "module"}
    unknown = sorted(set(given) - set(schema))
    if unknown:
        raise ValueError(f"{notebook}: unknown parameter(s) {unknown}; valid: "
                         f"{', '.join(schema)}")
    missing = sorted(set(schema) - set(given))
    if missing:
        raise ValueError(f"{notebook}: parameters cell lacks {missing}")
    for k, check in schema.items():
        try:
            check(given[k])
        except (ValueError, TypeError) as err:
            raise ValueError(f"{notebook}: parameter {k}: {err}") from None
    return SimpleNamespace(**{k: given[k] for k in schema})


def output_dir(p: SimpleNamespace) -> Path:
    """``figures/<profile>/`` (or the ``figures`` parameter when set)."""
    out = Path(p.figures) if p.figures else REPO / "figures" / p.profile
    out.mkdir(parents=True, exist_ok=True)
    return out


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
    (README, "Reproducibility"), so a figure names the CPU it came from."""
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
    """``<out>/<notebook>.provenance.json``: commit, parameters (seeds included), outputs."""
    from . import __version__

    rec = dict(notebook=notebook, commit=git_commit(), version=__version__,
               written=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               machine=machine(), parameters=vars(p), outputs=sorted(outputs), **(extra or {}))
    path = out / f"{notebook}.provenance.json"
    path.write_text(json.dumps(rec, indent=1, default=str) + "\n")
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
    """CSV and Markdown; returns the file names."""
    df.to_csv(out / f"{name}.csv", index=False)
    (out / f"{name}.md").write_text(_markdown(df, floatfmt) + "\n")
    return [f"{name}.csv", f"{name}.md"]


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
                     + "):\n\n" + _markdown(table, floatfmt)))
    return save_table(table, out, name, floatfmt)


def _markdown(df, floatfmt: str) -> str:
    cols = list(df.columns)

    def fmt(v):
        if isinstance(v, float):
            return format(v, floatfmt)
        return str(v)

    lines = ["| " + " | ".join(map(str, cols)) + " |", "|" + "---|" * len(cols)]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(fmt(row[c]) for c in cols) + " |")
    return "\n".join(lines)


def checkpoints_template(p: SimpleNamespace) -> str:
    """``p.checkpoints`` with a relative path template made relative to the repository root."""
    ckpts = p.checkpoints
    if ckpts != "zoo" and not Path(ckpts).is_absolute():
        ckpts = str(REPO / ckpts)
    return ckpts


def experiment(p: SimpleNamespace, name: str, **grid):
    """The :class:`arb4wm.grid.Experiment` of a notebook: its common parameters plus ``grid``."""
    from .grid import Experiment

    ckpts = checkpoints_template(p)
    return Experiment.from_dict(dict(name=name, victims=list(p.victims), tasks=list(p.tasks),
                                     pairs=getattr(p, "pairs", "all"), checkpoints=ckpts,
                                     seeds=list(p.seeds), episode_frames=p.episode_frames,
                                     seed=p.seed, **grid),
                                source=f"{name} parameters")


def notebook_experiment(notebook: str, p: SimpleNamespace):
    """The grid a notebook evaluates, from its parameters (one definition, shared by the
    notebook itself and by the ranking notebook that re-reads its results)."""
    def attack():
        return dict(objectives=list(p.objectives), optimizers=list(p.optimizers),
                    eps=list(p.eps))

    grids = {
        "01_clean_performance": lambda: dict(objectives=["random"], optimizers=["fgsm"],
                                             eps=[0.0]),
        "02_attack_objectives": attack,
        "03_temporal_modes": lambda: dict(attack(), modes=list(p.modes)),
        "04_defenses": lambda: dict(attack(), defenses=[None] + list(p.defenses),
                                    adaptive=list(p.adaptive)),
        "05_transfer": lambda: dict(attack(), sources=[None] + list(p.victims)),
    }
    if notebook not in grids:
        raise ValueError(f"{notebook} evaluates no grid; valid: {', '.join(grids)}")
    return experiment(p, notebook, **grids[notebook]())


def load_results(p: SimpleNamespace, notebooks: list[str]) -> tuple[dict, dict]:
    """The episode tables other notebooks of ``p.profile`` produced (their YAML parameters, this
    notebook's store); a notebook that has not run yet is an error that names it."""
    from . import grid
    from .reproduce import load_params

    frames, exps = {}, {}
    for name in notebooks:
        q = SimpleNamespace(**load_params(p.profile, name))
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
    from .agents import load_victim
    from .grid import Experiment, checkpoint_path

    exp = Experiment(name=f"victims on {task}", victims=list(p.victims), tasks=[task],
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
    """The ``store`` parameter, else $ARB4WM_RESULTS, else ``results/`` at the repository root
    (not the notebook's folder: every notebook and the CLI share one store)."""
    from .grid import STORE_ENV

    return Path(p.store or os.environ.get(STORE_ENV) or REPO / "results")
