"""``arb4wm reproduce``: run the notebook suite through papermill with a profile's parameters.

Each ``notebooks/NN_name.ipynb`` runs with ``params/<profile>/NN_name.yaml``; the executed copy is
written to ``figures/<profile>/notebooks/`` (first to a temporary name, renamed when the notebook
finished, so a killed run never leaves a half-executed copy that looks complete). A failing
notebook stops the run with its name, the failing cell and the error.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from .notebook import (NOTEBOOK_DIR, PROFILES, REPO, SCHEMAS, check_parameters,  # noqa: F401
                       git_commit, load_params, machine,  # load_params: this module's API too
                       notebook_defaults)


class NotebookFailed(RuntimeError):
    pass


def notebooks() -> list[str]:
    """Notebook names in run order (those with a parameter schema)."""
    found = sorted(p.stem for p in NOTEBOOK_DIR.glob("[0-9][0-9]_*.ipynb"))
    return [n for n in found if n in SCHEMAS]


def source_cell(executed, index: int) -> str:
    """Where a failing cell is in the source notebook: papermill's ``cell_index`` counts the
    executed copy, which has the injected-parameters cell the source does not."""
    import nbformat

    try:
        cells = nbformat.read(str(executed), as_version=4).cells
    except Exception:  # noqa: BLE001 (the copy may be unreadable; say what we know)
        return f"cell {index + 1} of the executed copy"
    # papermill's index counts its copy before it marked the error with extra markdown cells
    cells = [c for c in cells
             if "papermill-error-cell-tag" not in c.get("metadata", {}).get("tags", [])]
    injected = [i for i, c in enumerate(cells)
                if "injected-parameters" in c.get("metadata", {}).get("tags", [])]
    number = index - sum(1 for i in injected if i < index)
    first = next((ln for ln in str(cells[index].source).splitlines() if ln.strip()), "") \
        if 0 <= index < len(cells) else ""
    return f"cell {number + 1} of the source notebook" + (f" ({first.strip()[:60]!r})"
                                                           if first else "")


def declared_parameters(name: str) -> set[str]:
    """The names the notebook's parameters cell assigns."""
    return set(notebook_defaults(name))


def record_timing(out: Path, profile: str, record: dict) -> Path:
    """Merge one notebook's wall time into ``<out>/timings.json`` (commit, machine, date per
    notebook), so the committed figures say how long each notebook took to produce them."""
    import json


    path = Path(out) / "timings.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    data.setdefault("profile", profile)
    data.setdefault("notebooks", {})[record["notebook"]] = dict(
        seconds=record["seconds"], commit=git_commit(),
        finished=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        machine=machine())
    data["total_seconds"] = round(sum(r["seconds"] for r in data["notebooks"].values()), 1)
    tmp = path.with_name(".timings.json.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return path


def select(only: list[str] | None = None) -> list[str]:
    """The notebooks ``only`` names (names or number prefixes; None: all), in run order."""
    names = notebooks()
    if only:
        unknown = [o for o in only if not any(n == o or n.startswith(o) or n[3:] == o for n in names)]
        if unknown:
            raise ValueError(f"--only {unknown}: no such notebook; valid: {', '.join(names)}")
        names = [n for n in names if any(n == o or n.startswith(o) or n[3:] == o for o in only)]
    return names


def profile_params(profile: str, name: str, extra: dict | None = None) -> dict:
    """A notebook's checked parameters for ``profile``, with those of ``extra`` (overrides,
    --executor/--workers) that the notebook declares laid over them."""
    # a folder given as a Path is a path string to papermill (it injects literals)
    extra = {k: str(v) if isinstance(v, os.PathLike) else v for k, v in (extra or {}).items()}
    declared = declared_parameters(name)
    params = dict(load_params(profile, name), **{k: v for k, v in extra.items() if k in declared})
    return check_parameters(params, name, f"{name} ({profile} profile, with --executor/"
                            f"--workers and overrides)", complete=False)


def plan(profile: str = "quick", only: list[str] | None = None,
         overrides: dict | None = None, measure: bool = False) -> list[dict]:
    """What ``run`` would evaluate, computing nothing: per notebook, its grid's cells, those
    missing from the results store it would use, and the work those take (episodes, agent
    steps, batched gradient passes: :func:`arb4wm.grid.dry_run`). A cell two notebooks share is
    counted in the first that runs it, as the run computes it once. ``measure``: also each
    notebook's estimated grid time (``estimate_s``, on one worker, from costs measured here with
    the notebook's other local workers measuring alongside; and ``wall_s``, that over its
    ``workers``). A notebook without a grid of its own
    (saliency, ranking, the interface) has ``grid`` False."""
    from types import SimpleNamespace

    from .grid.executors import dry_run
    from .notebook import GRID_NOTEBOOKS, notebook_experiment, results_store

    rows, counted = [], set()
    for name in select(only):
        if name not in GRID_NOTEBOOKS:
            rows.append(dict(notebook=name, grid=False))
            continue
        p = SimpleNamespace(**profile_params(profile, name, overrides))
        exp = notebook_experiment(name, p)
        try:
            pairs = exp.victim_tasks()
        except ValueError as err:  # e.g. pairs: gated before any of its victims is judged
            rows.append(dict(notebook=name, grid=True, pairs=0, cells=0, pending=0, episodes=0,
                             agent_steps=0, gradient_passes=0, why=str(err)))
            continue
        local = (p.executor or "local") == "local"
        info = dry_run(exp, results_store(p), measure=measure, skip=frozenset(counted),
                       workers=p.workers if local else None)
        counted |= info.pop("keys")
        if "estimate_s" in info and local:
            info["wall_s"] = info["estimate_s"] / max(1, p.workers or 0)
        rows.append(dict(notebook=name, grid=True, pairs=len(pairs), **info))
    return rows


STATUS = "STATUS.json"  # in a profile's results store: which notebooks' cells are complete


def status(profile: str, overrides: dict | None = None) -> dict:
    """Per grid notebook of ``profile``: its cells and how many its results store lacks, and
    the notebooks whose cells are all there (``complete``), computing nothing. A notebook whose
    grid cannot be planned yet (e.g. ``pairs: gated`` before any victim is judged) is listed
    with the reason."""
    from types import SimpleNamespace

    from . import grid
    from .notebook import GRID_NOTEBOOKS, notebook_experiment, results_store

    rows = {}
    for name in GRID_NOTEBOOKS:
        p = SimpleNamespace(**profile_params(profile, name, overrides))
        try:
            exp = notebook_experiment(name, p)
            cells = exp.every_cell()
        except ValueError as err:
            rows[name] = dict(cells=None, pending=None, why=str(err))
            continue
        todo = grid.pending(cells, results_store(p), report=lambda m: None)
        rows[name] = dict(cells=len(cells), pending=len(todo))
    return dict(profile=profile, complete=[n for n, r in rows.items() if r["pending"] == 0],
                notebooks=rows)


def write_status(profile: str, overrides: dict | None = None) -> Path:
    """:func:`status` written to the profile's store as ``STATUS.json`` (atomically), the
    protocol version and date beside it; the store of the profile's first grid notebook."""
    import datetime
    import json
    from types import SimpleNamespace

    from .grid.spec import PROTOCOL_VERSION
    from .io import atomic_write
    from .notebook import GRID_NOTEBOOKS, results_store

    rec = dict(status(profile, overrides), protocol=PROTOCOL_VERSION,
               at=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
    p = SimpleNamespace(**profile_params(profile, GRID_NOTEBOOKS[0], overrides))
    path = results_store(p) / STATUS
    text = json.dumps(rec, indent=1) + "\n"
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))
    return path


def compute(profile: str, only: list[str] | None = None, workers: int | None = None,
            overrides: dict | None = None, progress: bool = True) -> dict:
    """Compute the missing cells of the grid notebooks ``only`` names, in run order, without
    running the notebooks (a background job fills a profile's store this way; ``reproduce``
    then renders the tables from it computing nothing). A cell whose victim misbehaves is
    marked and the rest go on (:class:`arb4wm.grid.CellsFailed` at the end). Updates the
    store's ``STATUS.json`` after each notebook. Returns ``{notebook: cells computed}``."""
    from types import SimpleNamespace

    from . import grid
    from .notebook import GRID_NOTEBOOKS, notebook_experiment, results_store

    done, failed = {}, []
    for name in select(only):
        if name not in GRID_NOTEBOOKS:
            continue
        p = SimpleNamespace(**profile_params(profile, name, overrides))
        exp = notebook_experiment(name, p)
        exp.report_left_out()
        try:
            done[name] = grid.run(exp, executor="local", store=results_store(p),
                                  workers=p.workers if workers is None else workers,
                                  progress=progress)
        except grid.CellsFailed as err:
            failed.append(err)
            done[name] = None
        write_status(profile, overrides)
    if failed:
        raise failed[0]
    return done


def run(profile: str = "quick", only: list[str] | None = None, executor: str | None = None,
        workers: int | None = None, out_root: Path | None = None, progress: bool = True,
        overrides: dict | None = None) -> list[dict]:
    """Execute the suite; returns per-notebook records (name, seconds, output path).

    ``out_root``: where executed copies go (default ``figures/<profile>``, under ``notebooks/``);
    ``overrides``: parameter values applied to every notebook (e.g. ``store``, ``figures``)."""
    import papermill as pm
    from papermill.exceptions import PapermillExecutionError
    from tqdm.auto import tqdm

    names = select(only)
    # validate every YAML before running anything
    extra = dict(overrides or {}, **{k: v for k, v in (("executor", executor),
                                                        ("workers", workers)) if v is not None})
    params = {n: profile_params(profile, n, extra) for n in names}
    out_dir = Path(out_root or REPO / "figures" / profile) / "notebooks"
    out_dir.mkdir(parents=True, exist_ok=True)
    env_backup = os.environ.get("MPLBACKEND")
    os.environ.setdefault("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    records = []
    bar = tqdm(names, desc=f"reproduce {profile}", unit="notebook", disable=not progress)
    try:
        for name in bar:
            bar.set_postfix_str(name)
            final = out_dir / f"{name}.ipynb"
            tmp = out_dir / f".{name}.running.ipynb"
            t0 = time.time()
            try:
                pm.execute_notebook(str(NOTEBOOK_DIR / f"{name}.ipynb"), str(tmp),
                                    parameters=params[name], cwd=str(NOTEBOOK_DIR),
                                    kernel_name="python3", progress_bar=False,
                                    report_mode=False)
            except PapermillExecutionError as err:
                raise NotebookFailed(
                    f"notebook {name} failed in {source_cell(tmp, err.cell_index)} "
                    f"({err.ename}: {err.evalue}); the partly executed copy is {tmp}") from None
            os.replace(tmp, final)
            records.append(dict(notebook=name, seconds=round(time.time() - t0, 1),
                                output=str(final)))
            record_timing(out_dir.parent, profile, records[-1])
            print(f"{name}: {records[-1]['seconds']:.0f} s -> {final}", file=sys.stderr)
    finally:
        bar.close()
        if env_backup is None:
            os.environ.pop("MPLBACKEND", None)
    return records
