"""Sim-to-real pipeline for a LEAP hand on an xArm around the ContactExplorer exploration reward."""

import os

# Headless machines have no display: MuJoCo's renderer must use EGL, chosen before import.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
