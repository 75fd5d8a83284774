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
- ``ATEN_CPU_CAPABILITY`` and ``ONEDNN_MAX_CPU_ISA``: the CPU instruction set torch's and
  oneDNN's kernels may use. If unset we pin AVX2. Kernels are chosen by instruction set and round
  differently, and an attack's sign steps amplify the rounding: the same cell gave other scores
  on an AVX-512 machine than on an AVX2 one (13 of 144 quick nAUC cells, up to 0.032). Pinned,
  every machine with AVX2 or better computes the same numbers (the AVX-512 machine reproduced
  the AVX2 cell exactly, and ran faster). They must be set before torch loads: ``import arb4wm``
  first, or set them yourself; :func:`cpu_capability` says what torch runs with, and every
  stored shard records it. Worker processes inherit them.
"""
from __future__ import annotations

import os

DEFAULTS = {"MUJOCO_GL": "egl", "LP_NUM_THREADS": "1",
            "ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}


def configure() -> dict[str, str]:
    """Set the rendering defaults where the user has not; returns the settings in force."""
    for key, value in DEFAULTS.items():
        os.environ.setdefault(key, value)
    # PyOpenGL must agree with MuJoCo about the platform, or dm_control's EGL backend fails.
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    return {k: os.environ[k] for k in (*DEFAULTS, "PYOPENGL_PLATFORM") if k in os.environ}


def cpu_capability() -> str:
    """The instruction set torch's CPU kernels run with in this process (e.g. ``AVX2``); torch
    is imported if it was not."""
    import torch

    return str(torch.backends.cpu.get_cpu_capability())


SETTINGS = configure()
