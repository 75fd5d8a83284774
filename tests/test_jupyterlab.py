"""The notebooks in JupyterLab, in a real browser: a user opens a notebook and runs all cells.

Each notebook is prepared as papermill would (the smoke profile's parameters injected after its
parameters cell, outputs and store in a temporary folder) and opened in a JupyterLab started on
127.0.0.1, then run with Run > Run All Cells. ``ARB4WM_SCREENSHOTS=<folder>`` keeps the
screenshots there (the committed ones under figures/quick/ were taken so).
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import papermill as pm
import pytest

from arb4wm import notebook as nb
from browser import chromium_path, lab_run_all

pytestmark = [
    pytest.mark.skipif(chromium_path() is None,
                       reason="no Chromium here (.ci/run installs Debian's chromium)"),
    pytest.mark.skipif(shutil.which("jupyter-lab") is None, reason="JupyterLab is not installed"),
]


def _prepare(tmp_path: Path, name: str) -> str:
    params = nb.load_params("smoke", name)
    params.update(figures=str(tmp_path / "figures"))
    if "store" in params:
        params["store"] = str(tmp_path / "store")
    target = tmp_path / f"{name}.ipynb"
    pm.execute_notebook(str(nb.NOTEBOOK_DIR / f"{name}.ipynb"), str(target), parameters=params,
                        prepare_only=True, kernel_name="python3")
    return target.name


def _shot(tmp_path: Path, name: str) -> Path:
    keep = os.environ.get("ARB4WM_SCREENSHOTS")
    return (Path(keep) if keep else tmp_path) / name


@pytest.mark.parametrize("name,check", [
    ("02_attack_objectives", "attack_curves"),
    ("08_testing_interface", "Safety report"),
])
@pytest.mark.slow
def test_a_notebook_runs_all_cells_in_jupyterlab(tmp_path, name, check):
    notebook = _prepare(tmp_path, name)
    shot = _shot(tmp_path, f"jupyterlab_{name[:2]}.png")
    out = lab_run_all(tmp_path, notebook, screenshot=shot, timeout=300,
                      env=dict(ARB4WM_RESULTS=str(tmp_path / "store")))
    assert out["errors"] == [], out["errors"][0][-2000:]
    assert out["cells"] >= 4 and out["images"] >= 1, out
    assert check in out["text"] or (tmp_path / "figures" / f"{check}.csv").exists()
    assert shot.stat().st_size > 20_000
