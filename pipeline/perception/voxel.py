"""Voxel downsampling, exact and fast: Open3D's voxels and means, in one pass over the points.

Open3D's `PointCloud.voxel_down_sample(v)` (the reference: every dataset so far was built with
it) puts its grid's corner half a voxel below the cloud's lowest point on each axis, maps a
point p to the voxel floor((p - corner) / v), and returns each occupied voxel's mean point and
mean colour, summed in float64 in point order. Its output order is that of a C++ hash map.

Here the same voxels are found with a dense table over the cloud's bounding box (a cropped
workspace at 1 cm is a few hundred thousand cells: a 1-2 MB table), filled in one pass: the
first point of a voxel opens its slot, every point adds to its slot's sums. The float64
operations are the reference's, in the same order, so every voxel's mean point and mask
fraction are bit-identical to Open3D's (`tests/perception/test_voxel.py`); the voxels come out
in the order their first points came in (deterministic, and for a fused cloud: camera by
camera, raster order), not in the hash map's. On the deploy tick's singulation clouds
(2 x 160 x 120 pixels, about 20k cropped points) it is 5-10x faster than Open3D with its
conversions. The table is too large only for a voxel far smaller than the cloud (more than
`MAX_CELLS` cells): then NumPy's sort-based grouping, slower, same result.
"""

from __future__ import annotations

import numba
import numpy as np

# Dense table limit: 2^25 int32 slots = 128 MB. A 1 cm grid over a 3 x 3 x 3 m cloud is 27M.
MAX_CELLS = 1 << 25


def voxel_means(
    points: np.ndarray, values: np.ndarray, voxel: float
) -> tuple[np.ndarray, np.ndarray]:
    """Mean point and mean value of each occupied voxel of a cloud, as Open3D voxelises it.

    points (P, 3) and values (P,) (a mask as 0 / 1, or any per-point scalar); voxel > 0 m.
    Returns (V, 3) float64 means and (V,) float64 mean values, voxels in the order of their
    first points.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    values = np.ascontiguousarray(values, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {points.shape}")
    if values.shape != (len(points),):
        raise ValueError(f"values must have shape ({len(points)},), got {values.shape}")
    if not voxel > 0:
        raise ValueError(f"voxel size must be > 0 m, got {voxel}")
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    lo, hi = _bounds(points)  # NumPy's axis-0 min / max of a (P, 3) array cost 1 ms each
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError("points must be finite to voxelise them")
    corner = lo - voxel * 0.5
    # Cells per axis from the same float operations as the points' own indices, plus one.
    shape = np.floor((hi - corner) / voxel).astype(np.int64) + 1
    if int(np.prod(shape)) > MAX_CELLS:
        return _voxel_means_sorted(points, values, corner, float(voxel))
    return _voxel_means_dense(points, values, corner, float(voxel), shape)


# Compiled at import with their one signature (cached in __pycache__), so no call pays for it.
@numba.njit("UniTuple(float64[::1], 2)(float64[:, ::1])", cache=True, nogil=True)
def _bounds(points):  # pragma: no cover
    """(3,) lowest and highest coordinates; a NaN anywhere makes both NaN on its axis."""
    lo = points[0].copy()
    hi = points[0].copy()
    for i in range(points.shape[0]):
        for a in range(3):
            x = points[i, a]
            if x != x:  # NaN: min / max would skip it
                lo[a] = x
                hi[a] = x
            elif x < lo[a]:
                lo[a] = x
            elif x > hi[a]:
                hi[a] = x
    return lo, hi


@numba.njit(
    "Tuple((float64[:, ::1], float64[::1]))"
    "(float64[:, ::1], float64[::1], float64[::1], float64, int64[::1])",
    cache=True,
    nogil=True,
)
def _voxel_means_dense(points, values, corner, voxel, shape):  # pragma: no cover
    n = points.shape[0]
    slot = np.full(shape[0] * shape[1] * shape[2], -1, np.int32)
    sums = np.zeros((n, 3))
    vsum = np.zeros(n)
    count = np.zeros(n, np.int64)
    m = 0
    for i in range(n):
        ix = int(np.floor((points[i, 0] - corner[0]) / voxel))
        iy = int(np.floor((points[i, 1] - corner[1]) / voxel))
        iz = int(np.floor((points[i, 2] - corner[2]) / voxel))
        key = (ix * shape[1] + iy) * shape[2] + iz
        s = slot[key]
        if s < 0:
            s = m
            slot[key] = m
            m += 1
        sums[s, 0] += points[i, 0]
        sums[s, 1] += points[i, 1]
        sums[s, 2] += points[i, 2]
        vsum[s] += values[i]
        count[s] += 1
    means = np.empty((m, 3))
    vmean = np.empty(m)
    for s in range(m):
        c = float(count[s])
        means[s, 0] = sums[s, 0] / c
        means[s, 1] = sums[s, 1] / c
        means[s, 2] = sums[s, 2] / c
        vmean[s] = vsum[s] / c
    return means, vmean


def _voxel_means_sorted(
    points: np.ndarray, values: np.ndarray, corner: np.ndarray, voxel: float
) -> tuple[np.ndarray, np.ndarray]:
    """The dense table's result by sorting voxel indices (for grids too large to tabulate)."""
    idx = np.floor((points - corner) / voxel).astype(np.int64)
    _, first, inverse = np.unique(idx, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    # Renumber the voxels by their first points, as the dense table numbers them.
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    label = rank[inverse]
    v = len(first)
    count = np.bincount(label, minlength=v).astype(np.float64)
    # np.add.at adds in index order: each voxel's sum is accumulated in point order.
    sums = np.zeros((v, 3))
    np.add.at(sums, label, points)
    vsum = np.zeros(v)
    np.add.at(vsum, label, values)
    return sums / count[:, None], vsum / count
