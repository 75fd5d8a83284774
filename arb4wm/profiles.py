"""The profiles the notebooks run under and the repository they live in: names every layer may
read (the notebooks' module, the testing interface, the command line), with no import of its
own."""
from __future__ import annotations

from pathlib import Path

PROFILES = ("smoke", "quick", "standard", "paper")  # params/<profile>/, figures/<profile>/
REPO = Path(__file__).resolve().parent.parent
