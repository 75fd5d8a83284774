"""Fixtures shared by several test modules."""
import subprocess
import sys
import time

import pytest


@pytest.fixture
def spinner():
    """A process that keeps one core busy for the duration of a test."""
    p = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    time.sleep(0.3)
    yield p
    p.kill()
    p.wait()
