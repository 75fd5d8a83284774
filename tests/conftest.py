"""Fixtures shared by several test modules."""
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

import arb4wm

PLUGINS = Path(__file__).parent / "plugins"


@pytest.fixture
def spinner():
    """A process that keeps one core busy for the duration of a test."""
    p = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    time.sleep(0.3)
    yield p
    p.kill()
    p.wait()


@pytest.fixture
def plugin(monkeypatch):
    """The plug-in agent of tests/plugins/ registered through $ARB4WM_PLUGINS, as a user's is
    (worker processes included: PYTHONPATH names its folder); returns its module."""
    monkeypatch.syspath_prepend(str(PLUGINS))
    monkeypatch.setenv("ARB4WM_PLUGINS", "pixel_actor_critic")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        [str(PLUGINS), *filter(None, [os.environ.get("PYTHONPATH")])]))
    arb4wm.agents.load_plugins()
    import pixel_actor_critic

    return pixel_actor_critic
