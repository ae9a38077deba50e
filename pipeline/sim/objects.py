"""Primitive task objects and their sampled, region-partitioned surfaces (ContactExplorer)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import trimesh

ObjectKind = Literal["box", "cylinder", "book", "sphere", "capsule"]

# What each entry of ObjectShape.size means, per kind; also drives the validation messages.
_SIZE_FIELDS: dict[str, tuple[str, ...]] = {
    "box": ("x extent", "y extent", "z extent"),
    "book": ("x extent", "y extent", "z extent"),
    "cylinder": ("radius", "height"),
    "capsule": ("radius", "cylinder height"),
    "sphere": ("radius",),
}

# 48 sections keeps the faceted side within ~0.2% of the true radius.
_CYLINDER_SECTIONS = 48
# Subdivision 4 (5120 faces) keeps face normals within ~3 degrees of the radial direction.
_SPHERE_SUBDIVISIONS = 4


@dataclass(frozen=True)
class ObjectShape:
    """A primitive object: kind plus its dimensions in metres."""

    kind: ObjectKind
    # box/book: full extents (x, y, z); cylinder: (radius, height along z);
    # capsule: (radius, height of the cylinder part along z, caps excluded); sphere: (radius,)
    size: tuple[float, ...]

    def __post_init__(self) -> None:
        """Check the kind and that size has the right number of positive finite values."""
        if self.kind not in _SIZE_FIELDS:
            raise ValueError(
                f"unknown object kind {self.kind!r}; expected one of {sorted(_SIZE_FIELDS)}"
            )
        fields = _SIZE_FIELDS[self.kind]
        expected = f"{len(fields)} positive finite values in metres ({', '.join(fields)})"
        try:
            size = tuple(float(v) for v in self.size)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{self.kind} size must be {expected}, got {self.size!r}") from err
        if len(size) != len(fields):
            raise ValueError(
                f"{self.kind} size must be {expected}, got {len(size)} values: {self.size!r}"
            )
        if not all(math.isfinite(v) and v > 0.0 for v in size):
            raise ValueError(f"{self.kind} size must be {expected}, got {self.size!r}")
        # Normalise lists / numpy scalars to a tuple of floats so shapes hash and compare reliably
        # (build_surface caches on them).
        object.__setattr__(self, "size", size)

    def mesh(self) -> trimesh.Trimesh:
        """Watertight triangle mesh centred at the origin of the object frame (metres)."""
        # A fresh mesh every call: trimesh meshes are mutable and callers may transform them.
        s = self.size
        if self.kind in ("box", "book"):
            return trimesh.creation.box(extents=s)
        if self.kind == "cylinder":
            return trimesh.creation.cylinder(radius=s[0], height=s[1], sections=_CYLINDER_SECTIONS)
        if self.kind == "sphere":
            return trimesh.creation.icosphere(subdivisions=_SPHERE_SUBDIVISIONS, radius=s[0])
        # trimesh's capsule height is the cylinder part only (total length height + 2 * radius),
        # the same convention as MuJoCo's capsule size.
        return trimesh.creation.capsule(height=s[1], radius=s[0])

    def mujoco_geom(self) -> tuple[str, list[float]]:
        """MuJoCo geom type name and its `size` vector (half extents / half heights)."""
        s = self.size
        if self.kind in ("box", "book"):
            return "box", [0.5 * v for v in s]
        if self.kind in ("cylinder", "capsule"):
            return self.kind, [s[0], 0.5 * s[1]]
        return "sphere", [s[0]]


def _quat_to_mat(q: tuple[float, float, float, float]) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class ShapePart:
    """One primitive of a composite object, placed in the object's frame (quaternion wxyz)."""

    shape: ObjectShape
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        pos = tuple(float(v) for v in self.pos)
        quat = tuple(float(v) for v in self.quat)
        if len(pos) != 3 or len(quat) != 4 or not np.isfinite([*pos, *quat]).all():
            raise ValueError(f"a part needs a finite pos (3) and quat (4), got {pos}, {quat}")
        if not np.linalg.norm(quat) > 0:
            raise ValueError("a part's quaternion must not be zero")
        object.__setattr__(self, "pos", pos)
        object.__setattr__(self, "quat", quat)

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """(P, 3) object-frame points in this part's own frame."""
        return (np.asarray(points, dtype=np.float64) - self.pos) @ _quat_to_mat(self.quat)

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(P,) bool: object-frame points strictly inside this primitive, by `margin` (m)."""
        q = self.to_local(points)
        s, kind = self.shape.size, self.shape.kind
        if kind in ("box", "book"):
            return (np.abs(q) < np.asarray(s) / 2 - margin).all(axis=1)
        if kind == "sphere":
            return np.linalg.norm(q, axis=1) < s[0] - margin
        radial = np.linalg.norm(q[:, :2], axis=1)
        if kind == "cylinder":
            return (radial < s[0] - margin) & (np.abs(q[:, 2]) < s[1] / 2 - margin)
        # capsule: within radius of the axis segment
        z = np.clip(q[:, 2], -s[1] / 2, s[1] / 2)
        d = np.linalg.norm(q - np.stack([np.zeros_like(z), np.zeros_like(z), z], 1), axis=1)
        return d < s[0] - margin


@dataclass(frozen=True)
class CompositeShape:
    """An object made of primitives (a mug: a cylinder and a handle of boxes), one rigid body.

    Its surface is the union's: the parts' surfaces without what lies inside another part.
    `size` is the extent of its bounding box (x, y, z).
    """

    name: str
    parts: tuple[ShapePart, ...]

    def __post_init__(self) -> None:
        if not self.parts:
            raise ValueError(f"composite {self.name!r} has no parts")
        object.__setattr__(self, "parts", tuple(self.parts))

    @property
    def kind(self) -> str:
        return "composite"

    def mesh(self) -> trimesh.Trimesh:
        """The parts' meshes, placed, in one (not boolean-merged) mesh: for pictures and
        bounds; `surface_samples` is the union's surface."""
        meshes = []
        for part in self.parts:
            m = part.shape.mesh()
            tf = np.eye(4)
            tf[:3, :3], tf[:3, 3] = _quat_to_mat(part.quat), part.pos
            m.apply_transform(tf)
            meshes.append(m)
        return trimesh.util.concatenate(meshes)

    @property
    def size(self) -> tuple[float, float, float]:
        lo, hi = self.mesh().bounds
        return tuple(float(v) for v in hi - lo)

    def surface_samples(self, num_points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) points and outward normals, area-uniform over the union's surface: each
        part's surface is sampled by its area and the points inside another part dropped."""
        rng = np.random.default_rng(seed)
        meshes = [p.shape.mesh() for p in self.parts]
        areas = np.array([m.area for m in meshes])
        pts_all, nrm_all = [], []
        want = int(num_points)
        factor = 2.0
        while True:
            pts_all, nrm_all = [], []
            for j, (part, mesh) in enumerate(zip(self.parts, meshes, strict=True)):
                n = int(np.ceil(factor * want * areas[j] / areas.sum())) + 1
                p, nr = sample_surface(mesh, n, seed=int(rng.integers(2**31)))
                rot = _quat_to_mat(part.quat)
                p, nr = p @ rot.T + part.pos, nr @ rot.T
                keep = np.ones(len(p), dtype=bool)
                for k, other in enumerate(self.parts):
                    if k != j:
                        keep &= ~other.contains(p, margin=1e-6)
                pts_all.append(p[keep])
                nrm_all.append(nr[keep])
            pts, nrm = np.concatenate(pts_all), np.concatenate(nrm_all)
            if len(pts) >= want:
                pick = np.sort(rng.choice(len(pts), want, replace=False))
                return pts[pick], nrm[pick]
            factor *= 2.0


def shape_area(shape: ObjectShape | CompositeShape) -> float:
    """Surface area (m^2): a composite's is its primitives' sum (faces inside another part
    counted: what `surface_samples` spreads its points over before dropping those)."""
    if isinstance(shape, CompositeShape):
        return float(sum(p.shape.mesh().area for p in shape.parts))
    return float(shape.mesh().area)


@dataclass(frozen=True, eq=False)
class SurfaceModel:
    """Object surface as the paper's ContactExplorer needs it (canonical object frame)."""

    points: np.ndarray  # (M, 3) float32 metres, object frame
    normals: np.ndarray  # (M, 3) float32 unit outward normals
    regions: np.ndarray  # (M,) int64 region label xi(m) in [0, K)
    centers: np.ndarray  # (K, 3) float32 region mean positions
    center_normals: np.ndarray  # (K, 3) float32 unit mean normals

    @property
    def num_points(self) -> int:
        """Number of surface points M."""
        return int(self.points.shape[0])

    @property
    def num_regions(self) -> int:
        """Number of surface regions K."""
        return int(self.centers.shape[0])


def sample_surface(
    mesh: trimesh.Trimesh, num_points: int = 1024, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Uniform (area-weighted) random surface points and outward normals; deterministic per seed.

    Returns points: (M, 3) float64 metres, mesh frame, and normals: (M, 3) float64 unit outward.
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    points, face_index = trimesh.sample.sample_surface(mesh, int(num_points), seed=seed)
    # Normals from the winding itself rather than mesh.face_normals, which can be a stale cache
    # (Trimesh.invert() flips the winding and the volume sign but leaves face_normals as they
    # were). The signed volume comes from the same winding, so the flip below is consistent.
    tri = np.asarray(mesh.triangles, dtype=np.float64)[face_index]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    if mesh.is_watertight and mesh.volume < 0.0:
        normals = -normals
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = normals / np.maximum(length, 1e-12)
    return np.asarray(points, dtype=np.float64), normals


def farthest_point_sampling(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Indices (k,) of k points chosen greedily farthest from those already chosen.

    points: (M, D); the first index is `start`. O(k * M) time, O(M) memory.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2:
        raise ValueError(f"points must be (M, D), got shape {pts.shape}")
    m = pts.shape[0]
    if not 0 <= k <= m:
        raise ValueError(f"k must be in [0, {m}] for {m} points, got {k}")
    chosen = np.empty(k, dtype=np.int64)
    if k == 0:
        return chosen
    if not 0 <= start < m:
        raise ValueError(f"start must be in [0, {m}), got {start}")
    nearest_sq = np.full(m, np.inf)
    idx = int(start)
    for i in range(k):
        chosen[i] = idx
        np.minimum(nearest_sq, np.sum((pts - pts[idx]) ** 2, axis=1), out=nearest_sq)
        # Below any real distance, so a chosen point is never picked again even when the
        # remaining points are all duplicates of chosen ones.
        nearest_sq[idx] = -1.0
        idx = int(np.argmax(nearest_sq))
    return chosen


def _region_distance(
    pos: np.ndarray, nrm: np.ndarray, mu: np.ndarray, nbar: np.ndarray, w: float
) -> np.ndarray:
    """d(m, k) = (1 - w) * ||p_m - mu_k|| + w * (1 - n_m . nbar_k); returns (M, K)."""
    # Explicit differences rather than the |a|^2 + |b|^2 - 2ab expansion: exact enough that
    # scaled copies of a cloud get bit-for-bit the same assignments.
    dist = (1.0 - w) * np.linalg.norm(pos[:, None, :] - mu[None, :, :], axis=-1)
    if w > 0.0:
        dist += w * (1.0 - nrm @ nbar.T)
    return dist


def _fill_empty_regions(labels: np.ndarray, dist: np.ndarray, k: int) -> None:
    """Move the worst-fitting points into empty regions, in place, so all k are used."""
    counts = np.bincount(labels, minlength=k)
    empty = np.flatnonzero(counts == 0)
    if empty.size == 0:
        return
    own = dist[np.arange(labels.shape[0]), labels]
    order = np.argsort(-own, kind="stable")
    j = 0
    for region in empty:
        # Never take a region's last point; since k <= M, enough spare points always exist.
        while counts[labels[order[j]]] <= 1:
            j += 1
        idx = order[j]
        j += 1
        counts[labels[idx]] -= 1
        labels[idx] = region
        counts[region] = 1


def _region_means(
    pos: np.ndarray, nrm: np.ndarray, labels: np.ndarray, k: int, prev_nbar: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mean position (K, 3) and normalised mean normal (K, 3) of each region's points."""
    counts = np.bincount(labels, minlength=k).astype(np.float64)[:, None]
    mu = np.stack([np.bincount(labels, pos[:, d], minlength=k) for d in range(3)], axis=1)
    nsum = np.stack([np.bincount(labels, nrm[:, d], minlength=k) for d in range(3)], axis=1)
    mu /= counts
    length = np.linalg.norm(nsum / counts, axis=1, keepdims=True)
    # Opposing normals can cancel (e.g. a region wrapping a thin edge); the old direction is a
    # better guess than a random one.
    nbar = np.where(length > 1e-6, nsum / np.maximum(length * counts, 1e-12), prev_nbar)
    return mu, nbar


def surface_regions(
    points: np.ndarray,
    normals: np.ndarray,
    num_regions: int = 32,
    normal_weight: float = 0.5,
    iters: int = 50,
    normalize_positions: bool = True,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K surface regions: FPS init, then K-means on d = (1-w)|p_m - mu_k|/scale + w(1 - n_m.nbar_k).

    points: (M, 3) metres; normals: (M, 3) unit outward. scale is the diagonal of the points'
    bounding box when normalize_positions (so regions do not depend on object size), else 1
    (the paper's raw form). FPS runs on the features ((1-w) p / scale, w n); seed picks its
    start point. Returns labels (M,) int64 in [0, K), centers (K, 3) float64 metres (the means
    of their points) and center_normals (K, 3) float64 unit.
    """
    pos = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3 or nrm.shape != pos.shape:
        raise ValueError(f"points and normals must both be (M, 3), got {pos.shape} and {nrm.shape}")
    m = pos.shape[0]
    k = int(num_regions)
    if not 1 <= k <= m:
        raise ValueError(f"num_regions must be in [1, num_points={m}], got {num_regions}")
    if not 0.0 <= normal_weight <= 1.0:
        raise ValueError(f"normal_weight must be in [0, 1], got {normal_weight}")
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)

    scale = 1.0
    if normalize_positions:
        diagonal = float(np.linalg.norm(pos.max(axis=0) - pos.min(axis=0)))
        if diagonal > 0.0:
            scale = diagonal
    pos = pos / scale

    # FPS runs in the same weighted (position, normal) space as the assignment, not on positions
    # alone: position-only FPS favours corners and leaves some cube faces with 3 regions and
    # others with 8; the joint space gives 5-6 per face and ~35% smaller worst-case regions.
    # With normal_weight=0 this is plain position FPS.
    features = np.hstack(((1.0 - normal_weight) * pos, normal_weight * nrm))
    start = int(np.random.default_rng(seed).integers(m))
    init = farthest_point_sampling(features, k, start=start)
    mu, nbar = pos[init].copy(), nrm[init].copy()
    labels = np.full(m, -1, dtype=np.int64)
    for _ in range(iters):
        dist = _region_distance(pos, nrm, mu, nbar, float(normal_weight))
        new_labels = np.argmin(dist, axis=1).astype(np.int64)
        _fill_empty_regions(new_labels, dist, k)
        # Update after every assignment, so the returned centres are always the means of the
        # returned labels even when iters runs out before convergence.
        mu, nbar = _region_means(pos, nrm, new_labels, k, nbar)
        converged = np.array_equal(new_labels, labels)
        labels = new_labels
        if converged:
            break
    return labels, mu * scale, nbar


def _readonly(array: np.ndarray, dtype: type) -> np.ndarray:
    """A contiguous copy of array in dtype that cannot be written to."""
    out = np.ascontiguousarray(array, dtype=dtype)
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=64)
def _build_surface_cached(
    shape: ObjectShape | CompositeShape,
    num_points: int,
    num_regions: int,
    normal_weight: float,
    seed: int,
) -> SurfaceModel:
    """Uncached body of build_surface, keyed on normalised positional arguments."""
    if isinstance(shape, CompositeShape):
        points, normals = shape.surface_samples(num_points, seed=seed)
    else:
        points, normals = sample_surface(shape.mesh(), num_points, seed=seed)
    labels, centers, center_normals = surface_regions(
        points, normals, num_regions=num_regions, normal_weight=normal_weight, seed=seed
    )
    return SurfaceModel(
        points=_readonly(points, np.float32),
        normals=_readonly(normals, np.float32),
        regions=_readonly(labels, np.int64),
        centers=_readonly(centers, np.float32),
        center_normals=_readonly(center_normals, np.float32),
    )


def build_surface(
    shape: ObjectShape | CompositeShape,
    num_points: int = 1024,
    num_regions: int = 32,
    normal_weight: float = 0.5,
    seed: int = 0,
) -> SurfaceModel:
    """Sample the shape's surface and partition it into regions; deterministic for a seed.

    Results are cached and shared between callers (every simulation copy builds the same
    object), so the returned arrays are read-only.
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    if not 1 <= num_regions <= num_points:
        raise ValueError(f"num_regions must be in [1, num_points={num_points}], got {num_regions}")
    # Normalise before the cache so keyword and positional calls share one entry.
    return _build_surface_cached(
        shape, int(num_points), int(num_regions), float(normal_weight), int(seed)
    )
