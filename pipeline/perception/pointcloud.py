"""Depth frames -> one fused, cropped, masked point cloud: the path shared by sim and the real rig.

The stages, in order (`PointCloudBuilder.build`):
1. back-project every valid pixel (z-depth > 0) to a 3-D point and map it to the base frame;
2. crop to the rig's workspace box (inclusive bounds) - the floor, walls and far clutter go;
3. fuse the views and voxel-downsample (Open3D's voxels and means, computed 5-10x faster by
   `voxel.py`; points of a voxel are averaged), which evens out the density: near surfaces
   and overlapping views would otherwise take most of the samples;
   if more than `max_fps_points` voxels remain, a second pass at a coarser voxel brings them
   near that count (FPS costs O(voxels x num_points); depth noise thickens surfaces and doubles
   the 1 cm voxels of a noisy 640x480 pair to ~12k);
4. farthest point sampling to `num_points`, for even coverage of what is left (`fps`: the point
   set Open3D's `farthest_point_down_sample` selects, from a grid-pruned search 4-6x faster).
The target mask rides along as a colour channel: a voxel's mask is the mean of its pixels'
masks, re-thresholded at 0.5 (majority vote). The output is (num_points, 4) float32 x, y, z, m
with m in {0, 1}, base frame, metres.

Edge cases, decided here:
- fewer than `num_points` voxels: the cloud is padded deterministically by repetition: the
  V distinct points first (voxel order), then the same sequence again from its start, until
  `num_points` rows (`BuiltCloud.num_distinct` tells V);
- no point at all inside the box: `EmptyPointCloudError` (a ValueError). A healthy rig always
  sees the workspace, so an empty cloud means a broken camera or calibration; a policy must not
  silently receive zeros.
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.perception.calibration import Intrinsics, RigCalibration, rotate
from pipeline.perception.cameras import Frame
from pipeline.perception.fps import farthest_point_indices
from pipeline.perception.voxel import voxel_means

# A voxel of 1 cm keeps the book spines (3 cm) and the cube (7 cm) several voxels wide. Measured
# on the default rig: ~1k voxels in retrieval (a small scene: slight padding at 160x120), 5-6k in
# singulation, ~12k with depth noise at 640x480 (then capped, below).
DEFAULT_VOXEL_SIZE = 0.01
DEFAULT_NUM_POINTS = 1024
# FPS input cap: 4096 -> 1024 takes ~2 ms on one core (fps.py; Open3D 10-12 ms); 4x the output
# keeps FPS's even spread.
DEFAULT_MAX_FPS_POINTS = 4096
PREPARED = 8  # views `PointCloudBuilder.prepare` keeps (half a second of two 30 Hz cameras)


class EmptyPointCloudError(ValueError):
    """No valid depth pixel of any view fell inside the workspace box."""


# ----- the stages as functions ------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def _camera_rays(intrinsics: Intrinsics) -> np.ndarray:
    """(H * W, 3) float32 camera-frame pixel rays, cached per intrinsics (read-only)."""
    rays = intrinsics.pixel_rays().astype(np.float32)
    rays.flags.writeable = False
    return rays


def backproject(depth: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of the valid pixels of an (H, W) z-depth image (m, 0 = invalid).

    Returns (P, 3) float32 points (OpenCV camera axes) and (P,) int64 flat pixel indices
    (v * W + u), so a per-pixel mask follows with `mask.reshape(-1)[index]`.
    """
    depth = _check_depth(depth, intrinsics)
    z = depth.reshape(-1)
    index = np.flatnonzero(np.isfinite(z) & (z > 0))
    points = _camera_rays(intrinsics)[index] * z[index, None]
    return points.astype(np.float32, copy=False), index


def crop_to_box(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(P,) bool: which of (P, 3) points lie inside the box [low, high] (bounds included)."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {points.shape}")
    low, high = np.asarray(low), np.asarray(high)
    return np.all((points >= low) & (points <= high), axis=1)


def voxel_downsample(
    points: np.ndarray, mask: np.ndarray, voxel_size: float
) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float32 voxel means of (P, 3) points and their (V,) bool majority mask (Open3D's
    voxels, in the order of their first points)."""
    means, frac = voxel_means(points, mask, _check_voxel(voxel_size))  # (it checks shapes)
    return means.astype(np.float32), frac >= 0.5


def farthest_point_sample(
    points: np.ndarray, mask: np.ndarray, num_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) float32 farthest-point subset of (P, 3) points (K = min(num_points, P)) and mask.

    Deterministic: starts from the first point; the rows keep their input order.
    """
    points, mask = np.asarray(points), np.asarray(mask)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {points.shape}")
    if mask.shape != (len(points),):
        raise ValueError(f"mask must have shape ({len(points)},), got {mask.shape}")
    if len(points) <= num_points:
        return points.astype(np.float32), mask.astype(bool)
    idx = farthest_point_indices(points, num_points)
    return points[idx].astype(np.float32), mask[idx].astype(bool)


def pad_by_repetition(cloud: np.ndarray, num_points: int) -> np.ndarray:
    """(num_points, C): an (N, C) cloud, 0 < N <= num_points, repeated cyclically from its start."""
    n = len(cloud)
    if n == 0:
        raise EmptyPointCloudError("cannot pad an empty cloud")
    if n > num_points:
        raise ValueError(f"cloud has {n} points, more than the {num_points} requested")
    return cloud[np.arange(num_points) % n]


# ----- the builder ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BuiltCloud:
    """A built cloud and what happened on the way (for logging and tests)."""

    points: np.ndarray  # (num_points, 4) float32 x, y, z, m in the base frame
    num_cropped: int  # points inside the workspace box, all views together
    num_cropped_masked: int  # of which masked (target) pixels
    num_voxels: int  # occupied voxels, the points FPS chooses from
    voxel_size: float  # m, of the last voxel pass (coarser than configured if it was capped)

    @property
    def num_distinct(self) -> int:
        """Distinct rows of `points`; the rest repeat them."""
        return min(self.num_voxels, len(self.points))

    @property
    def padded(self) -> bool:
        """Whether rows were repeated to reach num_points."""
        return self.num_voxels < len(self.points)


@dataclass(frozen=True, eq=False)
class _View:
    """Per camera and image size: base-frame pixel rays and the camera centre."""

    rays: np.ndarray  # (3, N) float32, R @ ray_cam per (strided) pixel
    origin: np.ndarray  # (3,) float32


class PointCloudBuilder:
    """Builds the (num_points, 4) masked cloud from one frame per rig camera.

    Frames are matched to rig cameras by `Frame.camera`. A frame whose size differs from its
    calibration but keeps the aspect ratio (a simulated 160x120 view of a 640x480 calibration)
    is back-projected with the intrinsics scaled to it. `pixel_stride` > 1 reads every s-th
    pixel of every s-th row (s^2 fewer points, same geometry): an option for slow machines; the
    default 1 uses every pixel.
    """

    def __init__(
        self,
        rig: RigCalibration,
        num_points: int = DEFAULT_NUM_POINTS,
        voxel_size: float = DEFAULT_VOXEL_SIZE,
        pixel_stride: int = 1,
        max_fps_points: int = DEFAULT_MAX_FPS_POINTS,
    ):
        if num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {num_points}")
        if pixel_stride < 1:
            raise ValueError(f"pixel_stride must be >= 1, got {pixel_stride}")
        if max_fps_points < 2 * num_points:
            raise ValueError(f"max_fps_points must be >= 2 * num_points, got {max_fps_points}")
        self.rig = rig
        self.num_points = int(num_points)
        self.voxel_size = _check_voxel(voxel_size)
        self.pixel_stride = int(pixel_stride)
        self.max_fps_points = int(max_fps_points)
        self._low = rig.workspace_min.astype(np.float32)
        self._high = rig.workspace_max.astype(np.float32)
        self._views: dict[tuple[str, int, int], _View] = {}
        # Views cropped ahead of `build` (`prepare`), by frame: (frame, mask, result).
        self._prepared: dict[int, tuple[Frame, np.ndarray | None, tuple]] = {}
        self._prepared_lock = threading.Lock()

    def prepare(self, frame: Frame, mask: np.ndarray | None = None) -> None:
        """Back-project and crop one view now (a deploy loop does it when the frame arrives),
        so that a later `build` given this same frame and mask object reuses the result.
        The newest `PREPARED` views are kept."""
        part = self._crop_view(frame, mask)
        with self._prepared_lock:
            self._prepared[id(frame)] = (frame, mask, part)
            while len(self._prepared) > PREPARED:
                del self._prepared[next(iter(self._prepared))]

    def _view_points(self, frame: Frame, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        with self._prepared_lock:
            got = self._prepared.get(id(frame))
        if got is not None and got[0] is frame and got[1] is mask:
            return got[2]
        return self._crop_view(frame, mask)

    def __call__(
        self, frames: Sequence[Frame], masks: Sequence[np.ndarray | None] | None = None
    ) -> np.ndarray:
        """(num_points, 4) float32 cloud of `frames` with per-frame (H, W) bool target `masks`."""
        return self.build(frames, masks).points

    def build(
        self, frames: Sequence[Frame], masks: Sequence[np.ndarray | None] | None = None
    ) -> BuiltCloud:
        """The cloud with its diagnostics; masks=None (or a None entry) marks nothing."""
        if isinstance(frames, Frame):
            raise TypeError("frames must be a sequence of Frame (one per camera), got one Frame")
        if not frames:
            raise ValueError("no frames given")
        if masks is None:
            masks = [None] * len(frames)
        if len(masks) != len(frames):
            raise ValueError(f"got {len(frames)} frames but {len(masks)} masks")
        names = [f.camera for f in frames]
        if len(set(names)) != len(names):
            raise ValueError(f"one frame per camera expected, got cameras {names}")

        # Phase: back-project, transform and crop each view (dense, vectorised, float32), or
        # take what `prepare` did when the frame arrived.
        parts = [self._view_points(f, m) for f, m in zip(frames, masks, strict=True)]
        total = sum(len(p[0]) for p in parts)
        if total == 0:
            counts = ", ".join(f"{f.camera}: {int((f.depth > 0).sum())} valid" for f in frames)
            raise EmptyPointCloudError(
                f"no depth point inside the workspace box {self._low.tolist()} - "
                f"{self._high.tolist()} ({counts}); check the extrinsics and the crop box"
            )
        points = np.empty((total, 3), dtype=np.float64)
        masked = np.empty(total, dtype=np.float64)
        k = 0
        for xyz, m in parts:
            n = len(m)
            points[k : k + n] = xyz
            masked[k : k + n] = m
            k += n
        num_masked = int(masked.sum())

        # Phase: fuse, voxel-downsample (Open3D's voxels and means, `voxel.py`), farthest point
        # sampling.
        voxel = self.voxel_size
        means, frac = voxel_means(points, masked, voxel)
        if len(means) > self.max_fps_points:
            # Surfaces: the voxel count goes as 1 / size^2. The voxel means are re-averaged
            # (and so is the mask fraction, thresholded once at the end).
            voxel *= math.sqrt(len(means) / self.max_fps_points)
            means, frac = voxel_means(means, frac, voxel)
        num_voxels = len(means)
        if num_voxels > self.num_points:
            idx = farthest_point_indices(means, self.num_points)
            means, frac = means[idx], frac[idx]
        xyz, m = means, frac >= 0.5
        cloud = np.empty((len(xyz), 4), dtype=np.float32)
        cloud[:, :3] = xyz
        cloud[:, 3] = m

        # Phase: pad (rare at 640x480; see the module docstring).
        if num_voxels < self.num_points:
            cloud = pad_by_repetition(cloud, self.num_points)
        return BuiltCloud(cloud, total, num_masked, num_voxels, voxel)

    def crop_points(
        self, frames: Sequence[Frame], masks: Sequence[np.ndarray | None] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The fused cropped points before voxelisation: (P, 3) float32 and (P,) bool mask."""
        if masks is None:
            masks = [None] * len(frames)
        parts = [self._crop_view(f, m) for f, m in zip(frames, masks, strict=True)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def _crop_view(self, frame: Frame, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(P, 3) float32 base-frame points of one view inside the box and their (P,) bool mask."""
        view = self._view(frame)
        s = self.pixel_stride
        depth = frame.depth if s == 1 else frame.depth[::s, ::s]
        z = depth.reshape(-1)
        # Dense over all pixels: cheaper than compacting first when most pixels are valid.
        # Invalid (0) pixels land on the camera centre, which the z > 0 test drops.
        keep = z > 0
        coords = []
        for axis in range(3):
            c = z * view.rays[axis]
            c += view.origin[axis]
            keep &= c >= self._low[axis]
            keep &= c <= self._high[axis]
            coords.append(c)
        index = np.flatnonzero(keep)
        xyz = np.empty((len(index), 3), dtype=np.float32)
        for axis in range(3):
            np.take(coords[axis], index, out=xyz[:, axis])
        if mask is None:
            return xyz, np.zeros(len(index), dtype=bool)
        mask = np.asarray(mask)
        if mask.shape != frame.shape or mask.dtype != bool:
            raise ValueError(
                f"mask for camera {frame.camera!r} must be bool of shape {frame.shape}, "
                f"got {mask.dtype} {mask.shape}"
            )
        if s != 1:
            mask = mask[::s, ::s]
        return xyz, mask.reshape(-1)[index]

    def _view(self, frame: Frame) -> _View:
        h, w = frame.shape
        key = (frame.camera, h, w)
        view = self._views.get(key)
        if view is not None:
            return view
        try:
            cal = self.rig.camera(frame.camera)
        except KeyError as e:
            raise ValueError(f"frame from unknown camera: {e.args[0]}") from None
        intr = cal.intrinsics
        if (w, h) != intr.resolution:
            if w * intr.height != h * intr.width:
                raise ValueError(
                    f"frame from {frame.camera!r} is {w}x{h}; its calibration is "
                    f"{intr.width}x{intr.height}, a different aspect ratio (recalibrate)"
                )
            intr = intr.scaled(w, h)
        rays = rotate(_camera_rays(intr), cal.extrinsics.rotation)  # (N, 3) float32
        if self.pixel_stride != 1:
            s = self.pixel_stride
            rays = rays.reshape(h, w, 3)[::s, ::s].reshape(-1, 3)
        view = _View(np.ascontiguousarray(rays.T), cal.extrinsics.translation.astype(np.float32))
        self._views[key] = view
        return view


# ----- helpers ----------------------------------------------------------------------------


def _check_depth(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth has shape {depth.shape}, intrinsics are for "
            f"(H, W) = ({intrinsics.height}, {intrinsics.width})"
        )
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth must be float metres, got {depth.dtype}")
    return depth


def _check_voxel(voxel_size: float) -> float:
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0 m, got {voxel_size}")
    return float(voxel_size)
