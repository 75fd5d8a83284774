"""The results store: one parquet shard per cell (``<key>.parquet``) and its per-step sidecar
(``<key>.steps.npz``, kept as the store's ``FORMAT.json`` says), written atomically, verified
against their cell on load."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..io import atomic_write
from .spec import PROTOCOL_VERSION, Cell, Experiment

DEFAULT_STORE = "results"


STORE_ENV = "ARB4WM_RESULTS"


def _checkout() -> Path | None:
    """The source checkout this package runs from (``pip install -e .``, the README's way), or
    None for an installed copy (site-packages)."""
    repo = Path(__file__).resolve().parents[2]
    return repo if (repo / "pyproject.toml").is_file() and (repo / "notebooks").is_dir() else None


def store_dir(store: str | Path | None = None) -> Path:
    """The results store: ``store``, else $ARB4WM_RESULTS, else ``results/`` at the root of the
    source checkout, wherever the command or the kernel was started, so that ``arb4wm
    evaluate``, the notebooks and the testing interface share one store (an installed copy
    without a checkout: ``results/`` in the working directory)."""
    if store or os.environ.get(STORE_ENV):
        return Path(store or os.environ[STORE_ENV])
    repo = _checkout()
    return (repo if repo is not None else Path.cwd()) / DEFAULT_STORE


default_store = store_dir  # the notebooks' and the interface's name for the same store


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


class Claims:
    """Claims on the cells of one store, so two runners (two ``arb4wm evaluate``, two Ray
    drivers, a notebook beside a background job) never compute the same cell: a runner claims a
    cell before computing it and holds the claim until its shard is written.

    A claim is an OS record lock (``fcntl.lockf``) on one byte of the store's ``.claims`` file,
    the byte at the cell key's first 40 bits: one open file per store and process, however many
    cells (one file per cell would run out of file descriptors on a large grid). The kernel drops
    a process's locks when it dies however it dies, so a dead runner's claims expire at once,
    with no wall clock and no pid to test (a pid can be reused). Local and NFS filesystems both
    lock records. Locks belong to the process: threads of one process share its claims, and
    closing any descriptor of the file would drop them all, so each store's file is opened once
    per process and kept open.

    While a runner holds a cell's claim no one else writes that cell, so any temporary file of it
    in the store (``.<key>.*.tmp<pid>``, left by a writer killed inside an atomic write) is
    stale: :meth:`claim` sweeps them."""

    NAME = ".claims"
    _files: dict = {}  # (store path, pid) -> the open file

    def __init__(self, store=None):
        import os

        self.dir = store_dir(store)
        key = (str(self.dir.resolve()), os.getpid())
        if key not in Claims._files:
            self.dir.mkdir(parents=True, exist_ok=True)
            Claims._files[key] = open(self.dir / self.NAME, "a+b")
        self._f = Claims._files[key]
        self.held: set[str] = set()

    def _lock(self, key: str, flags: int) -> None:
        import fcntl

        fcntl.lockf(self._f, flags, 1, int(key[:10], 16), 0)

    def claim(self, key: str, wait: bool = False) -> bool:
        """Claim cell ``key`` (True), or False if another runner holds it (``wait``: block
        until it lets go, then claim). A new claim sweeps the cell's stale temporary files."""
        import fcntl

        try:
            self._lock(key, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except (BlockingIOError, PermissionError):
            return False
        self.held.add(key)
        for tmp in self.dir.glob(f".{key}.*.tmp*"):
            tmp.unlink(missing_ok=True)
        return True

    def release(self, key: str) -> None:
        import fcntl

        if key in self.held:
            self.held.discard(key)
            self._lock(key, fcntl.LOCK_UN)

    def release_all(self) -> None:
        for key in list(self.held):
            self.release(key)


FORMAT = "FORMAT.json"  # a store's choice of which per-step sidecars it keeps, and their type
STEPS_KEPT = ("all", "temporal", "none")  # every cell's | those of a temporal mode | none
STEPS_DTYPES = ("float32", "float16")


def store_format(store=None) -> dict:
    """What a store keeps of each cell's per-step diagnostics, from its ``FORMAT.json`` (none:
    every cell's sidecar, float32): ``steps`` all | temporal (the cells of a temporal mode, the
    only ones a figure reads: notebook 03's latent drift over time) | none; ``steps_dtype``
    float32 | float16. A committed store keeps few (its size is bounded)."""
    path = store_dir(store) / FORMAT
    fmt = dict(steps="all", steps_dtype="float32")
    if not path.exists():
        return fmt
    try:
        given = json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"{path}: not JSON ({err})") from None
    unknown = set(given) - set(fmt) if isinstance(given, dict) else {"(not an object)"}
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {sorted(unknown)}; valid: steps, steps_dtype")
    fmt.update(given)
    for key, valid in (("steps", STEPS_KEPT), ("steps_dtype", STEPS_DTYPES)):
        if fmt[key] not in valid:
            raise ValueError(f"{path}: {key} {fmt[key]!r}; valid: {', '.join(valid)}")
    return fmt


def keeps_steps(cell: Cell, fmt: dict) -> bool:
    """Whether a store of format ``fmt`` (:func:`store_format`) keeps ``cell``'s sidecar."""
    return fmt["steps"] == "all" or (fmt["steps"] == "temporal" and cell.mode != "full")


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
    if keeps_steps(cell, store_format(store)) or path.with_suffix(".steps.npz").exists():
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
                   max_linf=ep["max_linf"],
                   # where it was computed (an episode is reproduced bitwise on the same three)
                   device=result.config.get("device"), torch=result.config.get("torch"),
                   cpu_capability=result.config.get("cpu_capability"))
        for name in STEP_KEYS:
            v = result.steps[name][i]  # all NaN for an agent without that part (a latent)
            row[f"mean_{name}"] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
        rows.append(row)
    df = pd.DataFrame(rows)
    if not np.isfinite(df[["ret", "score"]].to_numpy(np.float64)).all():
        raise ValueError(f"cell {cell.key} ({cell.victim} on {cell.task}): an episode's return "
                         f"or score is not finite; a cell is never stored from such an episode")
    path = shard_path(cell, store)
    fmt = store_format(store)
    steps = {k: np.asarray(v, dtype=fmt["steps_dtype"]) for k, v in result.steps.items()}

    def write_steps(tmp):
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **steps)

    if keeps_steps(cell, fmt):
        atomic_write(path.with_suffix(".steps.npz"), write_steps)
    atomic_write(path, lambda tmp: df.to_parquet(tmp, index=False))  # the shard last: it marks done
    return path


def _read_marker(path: Path, field: str) -> str | None:
    """A cell marker's ``field``, or None where there is no marker; a damaged marker is None
    too, so the cell is computed (and marked) again."""
    if not path.exists():
        return None
    try:
        return str(json.loads(path.read_text())[field])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def na_path(cell: Cell, store=None) -> Path:
    """The marker of a cell whose objective does not apply to its victim (arb4wm.protocol)."""
    return store_dir(store) / f"{cell.key}.na.json"


def read_na(cell: Cell, store=None) -> str | None:
    """Why the cell is not applicable, or None (it is an ordinary cell)."""
    return _read_marker(na_path(cell, store), "reason")


def write_na(cell: Cell, reason: str, store=None) -> Path:
    path = na_path(cell, store)
    text = json.dumps(dict(cell_key=cell.key, protocol=PROTOCOL_VERSION, reason=reason,
                           cell=cell.to_dict()), indent=1)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))
    return path


def error_path(cell: Cell, store=None) -> Path:
    """The marker of a cell whose victim returned an output outside its contract (a NaN value,
    a std <= 0, ...; :class:`arb4wm.protocol.BadOutput`): the cell is skipped, never stored as a
    result. Delete the marker (or fix the victim: a new file is a new cell) to compute it again."""
    return store_dir(store) / f"{cell.key}.error.json"


def read_error(cell: Cell, store=None) -> str | None:
    """Why the cell's victim failed it, or None."""
    return _read_marker(error_path(cell, store), "error")


def write_error(cell: Cell, error: str, store=None) -> Path:
    path = error_path(cell, store)
    text = json.dumps(dict(cell_key=cell.key, protocol=PROTOCOL_VERSION, error=error,
                           cell=cell.to_dict()), indent=1)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))
    return path


def replay_path(cell: Cell, store=None) -> Path:
    """The recorded first episode of a cell (``<key>.replay.npz``): written only where a replay
    was asked for (the testing interface), never by a grid run."""
    return store_dir(store) / f"{cell.key}.replay.npz"


def write_replay(cell: Cell, frames: dict, score: float, store=None) -> Path:
    """``frames``: :attr:`arb4wm.evaluator.EvalResult.frames` of the cell's first episode
    (``obs`` uint8 (1, T, 3, 64, 64), ``delta`` float32), with that episode's seed and score."""
    path = replay_path(cell, store)

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez_compressed(f, obs=np.asarray(frames["obs"][:1], np.uint8),
                                delta=np.asarray(frames["delta"][:1], np.float32),
                                episode_seed=np.int64(cell.seeds[0]), score=np.float64(score))

    atomic_write(path, write)
    return path


def read_replay(cell: Cell, store=None) -> dict | None:
    """The cell's recorded first episode (``obs``, ``delta``), or None if it has none or the
    file is damaged or belongs to other seeds (it is then recorded again)."""
    import zipfile

    path = replay_path(cell, store)
    if not path.exists():
        return None
    try:
        with np.load(path) as d:
            if int(d["episode_seed"]) != int(cell.seeds[0]):
                return None
            return dict(obs=d["obs"], delta=d["delta"], score=float(d["score"]))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None


def load_steps(cell: Cell, store=None) -> dict[str, np.ndarray]:
    """Per-step diagnostics (E, T) of a finished cell (an error where its store does not keep
    them: :func:`store_format`)."""
    path = shard_path(cell, store).with_suffix(".steps.npz")
    if not path.exists():
        fmt = store_format(store)
        raise ValueError(f"cell {cell.key} ({cell.victim} on {cell.task}, mode {cell.mode}) has no "
                         f"per-step diagnostics in {store_dir(store)}: "
                         + (f"its {FORMAT} keeps steps={fmt['steps']!r}" if not
                            keeps_steps(cell, fmt) else "the shard has no sidecar"))
    with np.load(path) as d:
        return {k: d[k] for k in d.files}


def pending(exp: Experiment | list[Cell], store=None, report=print) -> list[Cell]:
    """Cells (of an experiment, or a list of cells) without a valid shard; corrupt shards are
    reported (and will be recomputed)."""
    out = []
    for cell in (exp.every_cell() if isinstance(exp, Experiment) else exp):
        if read_na(cell, store) is not None or read_error(cell, store) is not None:
            continue  # not applicable, or its victim failed it: marked, not computed again
        try:
            if read_shard(cell, store) is None:
                out.append(cell)
        except ValueError as err:
            report(f"arb4wm: {err}; recomputing")
            out.append(cell)
    return out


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


# --- a committed store's integrity ----------------------------------------------------------

# what a store may hold besides shards: the claims file and the status of its notebooks
STORE_EXTRAS = (Claims.NAME, "STATUS.json", "README.md", FORMAT, ".lock")


def cell_of_shard(df) -> Cell:
    """The cell a shard's rows describe (their configuration columns, the episode seeds in
    row order), rebuilt so its key can be compared with the shard's name and ``cell_key``."""
    import dataclasses
    import math

    row = df.iloc[0].to_dict()
    kw = {}
    for f in dataclasses.fields(Cell):
        if f.name == "seeds":
            continue
        v = row.get(f.name)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            v = None
        elif isinstance(v, np.generic):
            v = v.item()
        if f.name in ("n", "episode_frames", "seed", "iterations") and v is not None:
            v = int(v)
        if f.name in ("eps", "alpha") and v is not None:
            v = float(v)
        if f.name == "adaptive":
            v = bool(v)
        kw[f.name] = v
    return Cell(seeds=tuple(int(s) for s in df["episode_seed"]), **kw)


def verify(store=None, shas: dict | None = None) -> list[str]:
    """Every problem of a results store, one sentence each (an empty list: sound). A sound
    store holds only shards (``<key>.parquet``), their sidecars, markers of cells that do not
    apply (``<key>.na.json``) and :data:`STORE_EXTRAS`; each shard is named by its cell's key,
    its rows' ``cell_key`` and configuration give that key again (so no file was renamed or
    edited), its protocol is this package's, no episode seed repeats, its scores are finite;
    no sidecar or marker is left without its shard (an orphan), no temporary or error file is
    left. ``shas``: ``{agent@task: sha256}`` of the victims the store should have been computed
    from (e.g. the shipped zoo's); a shard of another file is named."""
    import pandas as pd

    path = store_dir(store)
    if not path.is_dir():
        return [f"{path} is not a folder"]
    problems, keys = [], set()
    try:
        fmt = store_format(path)
    except ValueError as err:
        return [str(err)]
    for p in sorted(path.glob("*.parquet")):
        key = p.stem
        keys.add(key)
        try:
            df = pd.read_parquet(p)
        except Exception as err:  # noqa: BLE001 - any unreadable file is the problem reported
            problems.append(f"{p.name}: unreadable ({err})")
            continue
        if df.empty or "cell_key" not in df:
            problems.append(f"{p.name}: no rows or no cell_key column")
            continue
        if set(df["cell_key"]) != {key}:
            problems.append(f"{p.name}: its rows name cell {sorted(set(df['cell_key']))}")
        if set(df.get("protocol", [])) != {PROTOCOL_VERSION}:
            problems.append(f"{p.name}: protocol {sorted(set(df.get('protocol', [])))}, this "
                            f"package writes {PROTOCOL_VERSION}")
        if df["episode_seed"].duplicated().any():
            problems.append(f"{p.name}: an episode seed repeats")
        if not np.isfinite(df["score"].to_numpy(np.float64)).all():
            problems.append(f"{p.name}: a score is not finite")
        try:
            cell = cell_of_shard(df)
        except (TypeError, ValueError) as err:
            problems.append(f"{p.name}: its configuration does not make a cell ({err})")
            continue
        if cell.key != key:
            problems.append(f"{p.name}: its configuration gives the key {cell.key} (edited, or "
                            f"another protocol's key)")
        if keeps_steps(cell, fmt) and not p.with_suffix(".steps.npz").exists():
            problems.append(f"{p.name}: no per-step sidecar, which this store keeps "
                            f"(steps={fmt['steps']!r})")
        if shas is not None:
            want = shas.get(f"{cell.victim}@{cell.task}")
            if cell.victim_sha not in (None, want):
                problems.append(f"{p.name}: computed from {cell.victim} on {cell.task} with "
                                f"sha256 {cell.victim_sha[:12]}, the zoo ships "
                                f"{(want or 'none')[:12]}")
    for p in sorted(path.iterdir()):
        name = p.name
        if name.endswith(".parquet") or name in STORE_EXTRAS:
            continue
        if ".tmp" in name or name.startswith(".write-test-"):
            problems.append(f"{name}: a temporary file left by a killed write")
        elif name.endswith(".error.json"):
            problems.append(f"{name}: a cell that failed (its victim misbehaved): fix or remove")
        elif name.endswith(".steps.npz") or name.endswith(".replay.npz"):
            if name.split(".")[0] not in keys:
                problems.append(f"{name}: a sidecar without its shard (an orphan)")
        elif name.endswith(".na.json"):
            continue
        else:
            problems.append(f"{name}: not a file a results store holds")
    return problems
