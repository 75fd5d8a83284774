"""The robustness testing interface (paper §6.6, Fig. 9) as an ipywidgets 8 app.

``TestingApp().widget`` is the whole app: configuration on the left, the clean and attacked
replays of one seed (and the amplified perturbation) in the centre with the per-step
diagnostics under them, the safety report on the right. Every run it shows is a cell of the
grid (:func:`plan`), computed by :func:`arb4wm.grid.run_cells` into the results store and read
back from it — the app adds no second evaluation path, and a cell a notebook or ``arb4wm
evaluate`` already computed is not computed again. :func:`run_config` is the logic without
widgets (tests compare it with ``arb4wm.evaluate`` directly).

Two modules: :mod:`.report` (the configuration, the runs, the report, its findings and HTML)
and :mod:`.app` (the widgets); every public name of each is importable from here.
"""
from __future__ import annotations

from .app import TestingApp  # noqa: F401
from .report import (  # noqa: F401
    DIAG_LABELS,
    Report,
    Run,
    UIConfig,
    attacked_image,
    audit_findings,
    audit_frame,
    diagnostics_figure,
    findings,
    frame_image,
    load_victim_for,
    perturbation_image,
    plan,
    png_bytes,
    presets,
    replay_gif,
    report_html,
    run_config,
    save_report,
    victim_path,
)
