"""Experiment specs -> cells -> results store, with local and Ray executors (public API:
``Experiment``, ``run``, ``load``).

A spec (YAML under ``params/``) names victims, tasks and the attack grid; it is validated into an
:class:`Experiment` (unknown keys are errors) and expanded into :class:`Cell` s. Each cell's
episodes go into one parquet shard ``<store>/<key>.parquet`` (and its per-step diagnostics into
``<key>.steps.npz``), keyed by a hash of the cell and :data:`PROTOCOL_VERSION`, written to a
temporary name and renamed: a killed run loses no finished cell, a re-run computes only missing
cells, and a corrupt shard is reported and recomputed.

Three modules: :mod:`.spec` (the experiment and its cells), :mod:`.store` (shards on disk) and
:mod:`.executors` (computing cells); every public name of each is importable from here.
"""
from __future__ import annotations

from ..io import file_digest  # noqa: F401 (the grid's keys hash checkpoint files with it)
from .executors import (  # noqa: F401
    cached_victim,
    cell_attack,
    cell_work,
    cost_key,
    dry_run,
    estimate_seconds,
    init_ray,
    main_evaluate,
    measure_costs,
    replay,
    run,
    run_cell,
    CellsFailed,
    claim_cells,
    run_cells,
    store_result,
)
from .spec import PAIRS, PROTOCOL_VERSION, Cell, Experiment, checkpoint_path, parse_mode  # noqa: F401
from .store import (  # noqa: F401
    DEFAULT_STORE,
    Claims,
    error_path,
    read_error,
    write_error,
    STEP_KEYS,
    STORE_ENV,
    check_store,
    default_store,
    load,
    load_steps,
    na_path,
    pending,
    read_na,
    read_replay,
    read_shard,
    replay_path,
    shard_path,
    store_dir,
    write_na,
    write_replay,
    write_shard,
)

__all__ = ['CellsFailed', 'Claims', 'claim_cells', 'error_path', 'read_error', 'write_error',
           'cached_victim', 'Cell', 'cell_attack', 'cell_work', 'cost_key', 'estimate_seconds',
           'measure_costs', 'check_store', 'checkpoint_path', 'DEFAULT_STORE', 'default_store', 'dry_run', 'Experiment',
           'file_digest', 'init_ray', 'load', 'load_steps', 'main_evaluate', 'na_path',
           'PAIRS', 'parse_mode', 'pending', 'PROTOCOL_VERSION', 'read_na', 'read_replay',
           'read_shard', 'replay', 'replay_path', 'run', 'run_cell', 'run_cells',
           'shard_path', 'STEP_KEYS', 'store_dir', 'store_result', 'STORE_ENV', 'write_na',
           'write_replay', 'write_shard']
