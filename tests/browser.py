"""A real browser for the tests: Debian's Chromium driven by Playwright (browsers cannot be
downloaded here; .ci/run installs the chromium package). Two servers are driven:

- ``voila_run``: the testing interface as ``arb4wm ui`` serves it (Voila);
- ``lab_run_all``: a notebook opened in JupyterLab and run with Run > Run All Cells, as a user
  would.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path


def chromium_path() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _serve(cmd: list[str], url: str, env: dict | None = None, cwd=None, wait: float = 180):
    """Start a server (its own process group), wait until ``url`` answers, stop it after."""
    log = open(Path(cwd or ".") / ".server.log", "wb") if cwd else subprocess.DEVNULL
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=cwd,
                            env=dict(os.environ, **(env or {})), start_new_session=True)
    try:
        deadline = time.time() + wait
        while True:
            try:
                urllib.request.urlopen(url, timeout=2)
                break
            except OSError:
                if time.time() > deadline or proc.poll() is not None:
                    raise RuntimeError(f"{cmd[2] if len(cmd) > 2 else cmd[0]} did not come up "
                                       f"on {url}") from None
                time.sleep(1)
        yield url
    finally:
        with contextlib.suppress(ProcessLookupError):  # it may have died on its own
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        if log is not subprocess.DEVNULL:
            log.close()


@contextlib.contextmanager
def _page(width: int = 1400, height: int = 1500):
    from playwright.sync_api import sync_playwright

    exe = chromium_path()
    if exe is None:
        raise RuntimeError("no chromium on PATH (Debian: apt-get install chromium)")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, args=["--no-sandbox", "--disable-gpu"])
        try:
            yield browser.new_page(viewport={"width": width, "height": height})
        finally:
            browser.close()


def voila_run(preset: str = "smoke", checkpoint: str | None = None, screenshot=None,
              timeout: float = 600.0, env: dict | None = None) -> dict:
    """Serve the app with ``arb4wm ui``, choose ``preset`` in its configuration menu (and type
    ``checkpoint`` if given), click Run, wait for the report and return its text (``report``,
    ``findings``); ``screenshot`` saves the page as a PNG."""
    port = _free_port()
    cmd = [sys.executable, "-m", "arb4wm.cli", "ui", "--port", str(port)]
    with _serve(cmd, f"http://127.0.0.1:{port}/", env=env, wait=120) as url, _page() as page:
        page.goto(url, timeout=timeout * 1000)
        run = page.get_by_role("button", name="Run")
        run.wait_for(timeout=timeout * 1000)
        menu = page.locator(".widget-dropdown", has_text="configuration").locator("select")
        menu.select_option(preset)
        if checkpoint:
            box = page.get_by_placeholder("path to a checkpoint (overrides the zoo)")
            box.fill(str(checkpoint))
            box.press("Enter")
        run.click()
        report = page.locator(".arb4wm-report")
        report.wait_for(timeout=timeout * 1000)
        page.wait_for_timeout(1500)  # let the replay images and the plot arrive
        out = dict(report=report.inner_text(),
                   findings=page.locator(".arb4wm-findings").inner_text())
        if screenshot:
            page.screenshot(path=str(screenshot), full_page=True)
    return out


def lab_run_all(root: Path, notebook: str, screenshot=None, timeout: float = 900.0,
                env: dict | None = None) -> dict:
    """Start JupyterLab on 127.0.0.1 in ``root``, open ``notebook`` there, choose Run > Run All
    Cells, and wait until every code cell has run. Returns ``errors`` (the text of each output
    that shows a traceback), ``images`` (rendered images in outputs), ``text`` (all output text)
    and ``cells`` (code cells); ``screenshot`` saves the window."""
    port = _free_port()
    cmd = [sys.executable, "-m", "jupyterlab", "--no-browser", f"--port={port}",
           "--ServerApp.ip=127.0.0.1", "--IdentityProvider.token=", "--ServerApp.password=",
           f"--ServerApp.root_dir={root}", "--LabApp.news_url=None",
           *(["--allow-root"] if hasattr(os, "geteuid") and os.geteuid() == 0 else []),
           "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate"]
    config = root / ".jupyter-config"
    (config / "labconfig").mkdir(parents=True, exist_ok=True)  # no news toast over the page
    (config / "labconfig" / "page_config.json").write_text(
        '{"disabledExtensions": {"@jupyterlab/apputils-extension:announcements": true}}')
    lab_env = dict(env or {}, JUPYTER_CONFIG_DIR=str(config),
                   JUPYTERLAB_WORKSPACES_DIR=str(root / ".jupyter-workspaces"))
    with _serve(cmd, f"http://127.0.0.1:{port}/lab", env=lab_env, cwd=root) as url, \
            _page(1400, 1000) as page:
        page.goto(f"{url}/tree/{notebook}", timeout=timeout * 1000)
        idle = page.locator(".jp-Notebook-ExecutionIndicator[data-status='idle']")
        idle.first.wait_for(timeout=timeout * 1000)  # the kernel has started
        cells = page.locator(".jp-CodeCell .jp-InputArea-prompt")
        cells.first.wait_for(timeout=timeout * 1000)

        def prompts():
            return [p.strip() for p in cells.all_inner_texts()]

        for _ in range(5):  # Run All is a no-op until the notebook panel is active: retry
            page.locator(".jp-Notebook .jp-Cell").first.click()
            page.locator(".lm-MenuBar-itemLabel", has_text="Run").first.click()
            page.locator(".lm-Menu-itemLabel", has_text="Run All Cells").first.click()
            started = time.time() + 20
            while time.time() < started and all(p in ("", "[ ]:") for p in prompts()):
                page.wait_for_timeout(500)
            if not all(p in ("", "[ ]:") for p in prompts()):
                break
        deadline = time.time() + timeout
        while True:
            now = prompts()
            done = now and all(p[1:-2].strip().isdigit() for p in now if p)
            if done and idle.count() > 0:
                break
            if time.time() > deadline:
                page.screenshot(path=str(root / "timed_out.png"))
                raise TimeoutError(f"{notebook}: cells not all run after {timeout:.0f} s: "
                                   f"{now} (the window: {root / 'timed_out.png'})")
            page.wait_for_timeout(1000)
        page.wait_for_timeout(1000)  # let the last outputs render
        outputs = page.locator(".jp-OutputArea-output")
        texts = outputs.all_inner_texts()
        out = dict(cells=len(now), images=page.locator(".jp-OutputArea-output img").count(),
                   errors=[t for t in texts if "Traceback (most recent call last)" in t],
                   text="\n".join(texts))
        if screenshot:
            if out["images"]:  # show the notebook at its first figure
                page.locator(".jp-OutputArea-output img").first.scroll_into_view_if_needed()
                page.wait_for_timeout(500)
            page.screenshot(path=str(screenshot))
    return out
