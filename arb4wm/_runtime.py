"""Process-wide settings that must be in place before MuJoCo (or torch) is imported.

This is the only module that touches rendering-related environment variables; `arb4wm/__init__.py`
imports it first, so `import arb4wm` (or any submodule) configures headless rendering once.

- ``MUJOCO_GL``: if unset we choose ``egl``. On a machine without a GPU, EGL is served by Mesa's
  software rasteriser (llvmpipe); on a machine with an NVIDIA GPU the same setting renders on the
  GPU. On a laptop with a display, set ``MUJOCO_GL=glfw`` yourself before importing arb4wm.
- ``LP_NUM_THREADS``: llvmpipe's rasteriser threads. If unset we use 1: a 64x64 frame is only a
  few tiles, so extra rasteriser threads gain little, and our parallelism comes from the
  environment-pool worker processes (one per core), which would otherwise oversubscribe the cores
  together with torch. ``arb4wm bench envs`` measures the effect.
"""
from __future__ import annotations

import os

DEFAULTS = {"MUJOCO_GL": "egl", "LP_NUM_THREADS": "1"}


def configure() -> dict[str, str]:
    """Set the rendering defaults where the user has not; returns the settings in force."""
    for key, value in DEFAULTS.items():
        os.environ.setdefault(key, value)
    # PyOpenGL must agree with MuJoCo about the platform, or dm_control's EGL backend fails.
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    return {k: os.environ[k] for k in (*DEFAULTS, "PYOPENGL_PLATFORM") if k in os.environ}


SETTINGS = configure()
