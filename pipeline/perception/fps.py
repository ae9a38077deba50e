"""Farthest point sampling, exact and fast: Open3D's selection, 4-6x sooner.

FPS greedily adds the point farthest from those chosen so far. Open3D's
`PointCloud.farthest_point_down_sample` (the reference: every dataset so far was built with it)
starts from point 0, keeps each point's squared distance to the chosen set, and takes the
first point of largest distance, updating all P points for each of the K choices: O(P K),
10-15 ms for 4k voxels -> 1024 points, the largest part of a deploy tick.

Here the points are bucketed in a uniform grid (about `GRID_CELLS` cells along the cloud's
longest side) and each cell keeps its points' bounding box and its largest distance. A new
choice s can only lower a point's distance if the point is nearer to s than that distance, so
a cell whose box is at least its largest distance away from s is skipped whole; after the
first few choices most cells are. The distances are computed with the same float64
operations as the reference and ties go to the lowest index as in the reference, so the result
is the same point set, not an approximation (`tests/perception/test_fps.py` checks it against
Open3D). The bound is safe in floating point: rounding is monotone, so a box's distance never
exceeds a computed distance of a point inside it.
"""

from __future__ import annotations

import numba
import numpy as np

# Cells along the longest side of the cloud's bounding box. Measured on singulation clouds
# (3-5k voxels, 0.5-0.7 m): 8 is near the optimum (6-12 within 10%); more cells cost more box
# tests per choice, fewer prune less.
GRID_CELLS = 8


def farthest_point_indices(points: np.ndarray, k: int, cells: int = GRID_CELLS) -> np.ndarray:
    """(min(k, P),) int64 indices, ascending, of the farthest-point subset of (P, 3) points
    started from point 0: the set Open3D's `farthest_point_down_sample(k)` selects."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {points.shape}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if cells < 1:
        raise ValueError(f"cells must be >= 1, got {cells}")
    n = len(points)
    if n <= k:
        return np.arange(n, dtype=np.int64)
    if not np.isfinite(points).all():
        raise ValueError("points must be finite for farthest point sampling")
    extent = float((points.max(axis=0) - points.min(axis=0)).max())
    cell = extent / cells if extent > 0 else 1.0
    return np.sort(_fps_grid(points, int(k), cell))


# Compiled at import with its one signature (cached in __pycache__), so no call pays for it.
@numba.njit("int64[:](float64[:, ::1], int64, float64)", cache=True, nogil=True)
def _fps_grid(points: np.ndarray, k: int, cell: float) -> np.ndarray:  # pragma: no cover
    n = points.shape[0]
    # Phase: bucket the points (a stable sort keeps indices ascending inside a cell).
    lo = np.empty(3)
    size = np.empty(3, np.int64)
    for a in range(3):
        lo[a] = points[:, a].min()
        size[a] = int((points[:, a].max() - lo[a]) / cell) + 1
    key = np.empty(n, np.int64)
    for j in range(n):
        c = 0
        for a in range(3):
            c = c * size[a] + min(int((points[j, a] - lo[a]) / cell), size[a] - 1)
        key[j] = c
    order = np.argsort(key, kind="mergesort")
    starts = np.empty(n + 1, np.int64)
    m = 0
    for i in range(n):
        if i == 0 or key[order[i]] != key[order[i - 1]]:
            starts[m] = i
            m += 1
    starts[m] = n
    xyz = np.empty((n, 3))  # the points in cell order
    for i in range(n):
        xyz[i] = points[order[i]]
    box_lo = np.empty((m, 3))
    box_hi = np.empty((m, 3))
    for c in range(m):
        for a in range(3):
            box_lo[c, a] = xyz[starts[c] : starts[c + 1], a].min()
            box_hi[c, a] = xyz[starts[c] : starts[c + 1], a].max()
    dist = np.full(n, np.inf)  # squared distance to the chosen set, in cell order
    cell_max = np.full(m, np.inf)  # largest `dist` in the cell ...
    cell_arg = np.empty(m, np.int64)  # ... at this (original) index, the lowest on ties
    for c in range(m):
        cell_arg[c] = order[starts[c]]

    # Phase: the greedy choices.
    out = np.empty(k, np.int64)
    far = 0
    for i in range(k):
        out[i] = far
        sx, sy, sz = points[far, 0], points[far, 1], points[far, 2]
        for c in range(m):
            ex = max(box_lo[c, 0] - sx, 0.0, sx - box_hi[c, 0])
            ey = max(box_lo[c, 1] - sy, 0.0, sy - box_hi[c, 1])
            ez = max(box_lo[c, 2] - sz, 0.0, sz - box_hi[c, 2])
            if ex * ex + ey * ey + ez * ez >= cell_max[c]:
                continue  # no point of the cell gets nearer to the chosen set
            best, arg = -1.0, 0
            for t in range(starts[c], starts[c + 1]):
                dx, dy, dz = xyz[t, 0] - sx, xyz[t, 1] - sy, xyz[t, 2] - sz
                d = dx * dx + dy * dy + dz * dz
                if d < dist[t]:
                    dist[t] = d
                d = dist[t]
                if d > best or (d == best and order[t] < arg):
                    best, arg = d, order[t]
            cell_max[c], cell_arg[c] = best, arg
        best, arg = -1.0, 0
        for c in range(m):
            d = cell_max[c]
            if d > best or (d == best and cell_arg[c] < arg):
                best, arg = d, cell_arg[c]
        far = arg
    return out
