"""Pictures of a scene: MuJoCo's OpenGL renderer (headless EGL: `pipeline/__init__` sets it)."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np


def render(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    width: int = 640,
    height: int = 480,
    lookat=(0.55, 0.0, 0.2),
    distance: float = 1.2,
    azimuth: float = 120.0,
    elevation: float = -30.0,
) -> np.ndarray:
    """(H, W, 3) uint8 RGB image from a free camera; raises RuntimeError without OpenGL."""
    cam = mujoco.MjvCamera()
    cam.lookat[:] = lookat
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    try:
        with mujoco.Renderer(model, height, width) as r:
            r.update_scene(data, camera=cam)
            return r.render().copy()
    except Exception as e:  # GL context creation fails in many ways; the caller decides
        raise RuntimeError(f"OpenGL rendering unavailable ({e}); set MUJOCO_GL=egl") from e


def save_png(image: np.ndarray, path: str | Path) -> Path:
    """Write an RGB image atomically (temp file + rename)."""
    import matplotlib.image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    matplotlib.image.imsave(tmp, image)
    tmp.replace(path)
    return path
