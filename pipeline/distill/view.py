"""`pipeline view`: pictures of a collected episode's fused point clouds, target mask coloured.

LeRobot's own tools open our datasets (see the README), but its visualiser shows images and
plots, not point clouds. This writes a PNG strip of evenly spaced frames of one episode (two
views each: from the robot's side and from above), target points in red, the rest grey, and
with `--gif` an animated GIF of every frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class ViewConfig:
    """Write a PNG strip (and optionally a GIF) of an episode's fused, masked point clouds."""

    dataset: Path  # a LeRobot dataset written by `pipeline collect`
    episode: int = 0
    frames: int = 6  # frames in the strip, evenly spaced over the episode
    gif: bool = False  # also an animated GIF of every frame
    out: Path | None = None  # default: <dataset>/views/episode<K>.png


def episode_clouds(root: Path, index: int) -> np.ndarray:
    """(T, P, 4) the episode's point clouds (x, y, z, mask) in frame order."""
    from pipeline.distill.dataset import episode_frames

    sub, order = episode_frames(root, index, ("observation.point_cloud",), "nothing to view")
    return np.asarray(sub["observation.point_cloud"], dtype=np.float32)[order]


def _draw(ax, cloud: np.ndarray, axes: tuple[int, int], lims, title: str) -> None:
    target = cloud[:, 3] > 0.5
    a, b = axes
    ax.scatter(cloud[~target, a], cloud[~target, b], s=1.5, c="0.55", linewidths=0)
    ax.scatter(cloud[target, a], cloud[target, b], s=3, c="tab:red", linewidths=0)
    ax.set_xlim(*lims[a])
    ax.set_ylim(*lims[b])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8)


def _limits(clouds: np.ndarray) -> list[tuple[float, float]]:
    pts = clouds[..., :3].reshape(-1, 3)
    lo, hi = np.percentile(pts, 0.5, axis=0), np.percentile(pts, 99.5, axis=0)
    pad = 0.05 * (hi - lo).max()
    return [(float(lo[k] - pad), float(hi[k] + pad)) for k in range(3)]


def render_strip(clouds: np.ndarray, frames: int, path: Path, title: str) -> Path:
    """PNG: `frames` evenly spaced frames, side view (x-z) above, top view (x-y) below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.sim.render import save_png

    t = len(clouds)
    picks = np.unique(np.linspace(0, t - 1, min(frames, t)).round().astype(int))
    lims = _limits(clouds)
    fig, axs = plt.subplots(2, len(picks), figsize=(2.2 * len(picks), 4.6), squeeze=False)
    for j, k in enumerate(picks):
        n_t = int((clouds[k, :, 3] > 0.5).sum())
        _draw(axs[0, j], clouds[k], (0, 2), lims, f"frame {k}: {n_t} target pts\nside (x-z)")
        _draw(axs[1, j], clouds[k], (0, 1), lims, "top (x-y)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return save_png(image, path)


def render_gif(clouds: np.ndarray, path: Path, fps: float) -> Path:
    """Animated GIF of every frame's side view (written whole to a temp file, then renamed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    lims = _limits(clouds)
    fig, ax = plt.subplots(figsize=(4, 3.4))

    def frame(k: int):
        ax.clear()
        _draw(ax, clouds[k], (0, 2), lims, f"frame {k} (side, x-z)")
        return []

    anim = FuncAnimation(fig, frame, frames=len(clouds))
    tmp = path.with_suffix(".tmp.gif")
    anim.save(tmp, writer=PillowWriter(fps=fps))
    plt.close(fig)
    tmp.replace(path)
    return path


def run_view(cfg: ViewConfig) -> dict[str, Path]:
    """Write the pictures; prints a one-line summary and the paths."""
    import json

    from pipeline.config import output_folder

    root = Path(cfg.dataset)
    if cfg.frames < 1:
        raise ValueError("--frames must be >= 1")
    clouds = episode_clouds(root, cfg.episode)
    fps = float(json.loads((root / "meta" / "info.json").read_text()).get("fps", 10))
    png = Path(cfg.out) if cfg.out is not None else root / "views" / f"episode{cfg.episode}.png"
    title = f"{root.name} episode {cfg.episode}: {len(clouds)} frames, target in red"
    with output_folder(png.parent):
        out = {"png": render_strip(clouds, cfg.frames, png, title)}
        if cfg.gif:
            out["gif"] = render_gif(clouds, png.with_suffix(".gif"), fps)
    target = float((clouds[..., 3] > 0.5).mean())
    print(
        f"view {root.name} episode {cfg.episode}: {len(clouds)} frames of "
        f"{clouds.shape[1]} points, {100 * target:.0f}% of them on the target"
    )
    for kind, path in out.items():
        print(f"  {kind:<4} {path}")
    return out
