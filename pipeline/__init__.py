"""Sim-to-real pipeline for a LEAP hand on an xArm around the ContactExplorer exploration reward."""

import os
import sys
import warnings

# Headless machines have no display: MuJoCo's renderer must use EGL, chosen before import.
os.environ.setdefault("MUJOCO_GL", "egl")
# Torch's OpenMP workers spin after every parallel op: by default long enough to steal the
# cores the simulation threads need (measured: 2-thread speed-up 1.1x spinning, 1.8x without),
# but never spinning (OMP_WAIT_POLICY=PASSIVE) makes each op wait for a sleeping worker, so two
# torch threads ran the bonus slower than one (2.7 against 1.9 ms per step). A short spin
# keeps both: the bonus then takes 1.5 ms on two threads. GOMP_SPINCOUNT is GNU OpenMP's (the
# libgomp that pip's torch wheels ship); other OpenMP runtimes ignore it and keep their own
# default: set OMP_WAIT_POLICY there. Set before torch is imported;
# `pipeline` is imported first by every entry point. A user's own OMP settings win.
_OMP_KEYS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")
if "torch" in sys.modules and not any(k in os.environ for k in _OMP_KEYS):
    warnings.warn(
        "torch was imported before pipeline: its OpenMP threads will spin and slow the batched "
        "simulation; import pipeline first or set GOMP_SPINCOUNT=10000",
        stacklevel=2,
    )
if not any(k in os.environ for k in _OMP_KEYS):
    os.environ["GOMP_SPINCOUNT"] = "10000"
# numpy's OpenBLAS pool: our numpy products are small, and its spinning workers were measured
# slowing the ray-cast cameras by 50-100 ms under load. Torch keeps its own thread setting.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
