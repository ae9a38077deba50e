"""Sim-to-real pipeline for a LEAP hand on an xArm around the ContactExplorer exploration reward."""

import os
import sys
import warnings

# Headless machines have no display: MuJoCo's renderer must use EGL, chosen before import.
os.environ.setdefault("MUJOCO_GL", "egl")
# Torch's OpenMP workers otherwise spin after every batched op and steal the cores the
# simulation threads need (measured: 2-thread speed-up 1.1x spinning, 1.8x passive).
# It must be set before torch is imported; `pipeline` is imported first by every entry point.
if "torch" in sys.modules and "OMP_WAIT_POLICY" not in os.environ:
    warnings.warn(
        "torch was imported before pipeline: its OpenMP threads will spin and slow the batched "
        "simulation; import pipeline first or set OMP_WAIT_POLICY=PASSIVE",
        stacklevel=2,
    )
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# numpy's OpenBLAS pool: our numpy products are small, and its spinning workers were measured
# slowing the ray-cast cameras by 50-100 ms under load. Torch keeps its own thread setting.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
