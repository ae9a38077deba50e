"""The energy term's per-point occlusion test as one compiled loop (CPU).

The paper drops a surface point p from keypoint l_f's energy when an obstacle lies on the
segment l_f -> p. `ContactExplorer._mask_occluded` does this as batched torch (the path for a
GPU); on a CPU its gathers and temporaries cost several times the tests themselves, so there
the point mode runs this kernel instead: the same face-plane culling (a region of points is
cleared against a box at once when the keypoint and all corners of the region's bounding box
lie beyond one face plane of the box) and the same slab test, in float32, term by term, with
no intermediate arrays. The two agree term for term up to float rounding at a shadow's edge
(`tests/teacher/test_explorer.py`).
"""

from __future__ import annotations

import numba
import numpy as np
import torch

# An obstacle box row (15): centre (3), half sizes (3), rotation box frame -> object frame
# (row-major 3 x 3); points go into the box frame as R^T (p - c).


@numba.njit(cache=True, nogil=True, inline="always")
def _to_box(p0, p1, p2, box):
    d0, d1, d2 = p0 - box[0], p1 - box[1], p2 - box[2]
    x = d0 * box[6] + d1 * box[9] + d2 * box[12]
    y = d0 * box[7] + d1 * box[10] + d2 * box[13]
    z = d0 * box[8] + d1 * box[11] + d2 * box[14]
    return x, y, z


@numba.njit(cache=True, nogil=True, inline="always")
def _sides(x, y, z, box):
    """Six bits: beyond the box's +x, -x, +y, -y, +z, -z face plane (plane included)."""
    bits = 0
    if x >= box[3]:
        bits |= 1
    if x <= -box[3]:
        bits |= 2
    if y >= box[4]:
        bits |= 4
    if y <= -box[4]:
        bits |= 8
    if z >= box[5]:
        bits |= 16
    if z <= -box[5]:
        bits |= 32
    return bits


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _slab_axis(o, e, h, t_near, t_far):
    inv = np.float32(1.0) / (e - o)  # +-inf for a segment parallel to the slab
    t1 = (-h - o) * inv
    t2 = (h - o) * inv
    lo = min(t1, t2)
    hi = max(t1, t2)
    return max(t_near, lo), min(t_far, hi)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _occlude(w, floor, kp, ends, corners, group_of, boxes, eps):
    """Zero w[n, f, q] (> floor) where segment kp[n, f] -> ends[n or 0, q] crosses a box of
    boxes[n]; `corners` (N or 1, K, C, 3) bound each group of ends, group_of (Q,)."""
    n, f, q = w.shape
    nb = boxes.shape[1]
    k, c = corners.shape[1], corners.shape[2]
    apart = np.empty((k, nb), np.int64)
    kp_bits = np.empty((f, nb), np.int64)
    kp_local = np.empty((f, nb, 3), np.float32)
    far = np.float32(1.0 - eps)
    near = np.float32(eps)
    for i in range(n):
        ci = 0 if corners.shape[0] == 1 else i
        ei = 0 if ends.shape[0] == 1 else i
        for b in range(nb):
            box = boxes[i, b]
            for g in range(k):
                bits = 63
                for j in range(c):
                    x, y, z = _to_box(corners[ci, g, j, 0], corners[ci, g, j, 1],
                                      corners[ci, g, j, 2], box)  # fmt: skip
                    bits &= _sides(x, y, z, box)
                apart[g, b] = bits
            for a in range(f):
                x, y, z = _to_box(kp[i, a, 0], kp[i, a, 1], kp[i, a, 2], box)
                kp_local[a, b, 0], kp_local[a, b, 1], kp_local[a, b, 2] = x, y, z
                kp_bits[a, b] = _sides(x, y, z, box)
        for a in range(f):
            for m in range(q):
                if not w[i, a, m] > floor:
                    continue
                g = group_of[m]
                for b in range(nb):
                    if kp_bits[a, b] & apart[g, b]:
                        continue  # keypoint and group beyond one face plane: no segment enters
                    box = boxes[i, b]
                    x, y, z = _to_box(ends[ei, m, 0], ends[ei, m, 1], ends[ei, m, 2], box)
                    t_near, t_far = np.float32(-np.inf), np.float32(np.inf)
                    t_near, t_far = _slab_axis(kp_local[a, b, 0], x, box[3], t_near, t_far)
                    t_near, t_far = _slab_axis(kp_local[a, b, 1], y, box[4], t_near, t_far)
                    t_near, t_far = _slab_axis(kp_local[a, b, 2], z, box[5], t_near, t_far)
                    if t_far >= t_near and t_far > near and t_near < far:
                        w[i, a, m] = 0.0
                        break


def occlude_points(
    w: torch.Tensor,
    kp: torch.Tensor,
    ends: torch.Tensor,
    obstacles: torch.Tensor,
    corners: torch.Tensor,
    group_of: torch.Tensor,
    floor: float,
    eps: float = 1e-4,
) -> torch.Tensor:
    """w (N, F, Q) with every term above `floor` whose segment kp[n, f] (N, F, 3) ->
    ends[n, q] ((N or 1), Q, 3) crosses one of obstacles[n] (N, B, 15) set to zero (a new
    tensor); corners ((N or 1), K, C, 3) bound each group of ends, group_of (Q,) its group.
    `eps` as `explorer.slab_hits`: a segment that ends on a box face stays clear."""
    out = w.detach().to(torch.float32, copy=True).contiguous()

    def arr(t: torch.Tensor) -> np.ndarray:
        return t.detach().to(torch.float32).contiguous().numpy()

    _occlude(
        out.numpy(),
        np.float32(floor),
        arr(kp),
        arr(ends),
        arr(corners),
        group_of.detach().to(torch.int64).contiguous().numpy(),
        arr(obstacles),
        eps,
    )
    return out if w.dtype == torch.float32 else out.to(w.dtype)
