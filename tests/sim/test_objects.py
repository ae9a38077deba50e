"""Behavioural tests for pipeline.sim.objects: shapes, surface sampling, FPS and regions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from pipeline.sim.objects import (
    ObjectShape,
    SurfaceModel,
    build_surface,
    farthest_point_sampling,
    sample_surface,
    surface_regions,
)

EDGE = 0.05
CUBE = ObjectShape("box", (EDGE, EDGE, EDGE))
FLAT_BOX = ObjectShape("box", (0.2, 0.1, 0.05))
BOOK = ObjectShape("book", (0.03, 0.11, 0.15))
CYLINDER = ObjectShape("cylinder", (0.03, 0.12))
SPHERE = ObjectShape("sphere", (0.04,))
CAPSULE = ObjectShape("capsule", (0.02, 0.08))
ALL_SHAPES = [CUBE, FLAT_BOX, BOOK, CYLINDER, SPHERE, CAPSULE]


def _winding_number(mesh: trimesh.Trimesh, queries: np.ndarray) -> np.ndarray:
    """Generalised winding number (Q,) of a closed mesh at queries (Q, 3): ~1 inside, ~0 outside."""
    # trimesh's own contains()/signed_distance() need rtree, which the project does not depend
    # on; the solid-angle sum (Van Oosterom & Strackee) needs only numpy.
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    out = []
    for chunk in np.array_split(queries, max(1, len(queries) // 64)):
        a, b, c = (tri[None, :, i, :] - chunk[:, None, :] for i in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("qfi,qfi->qf", a, np.cross(b, c))
        denom = (
            la * lb * lc
            + np.einsum("qfi,qfi->qf", a, b) * lc
            + np.einsum("qfi,qfi->qf", a, c) * lb
            + np.einsum("qfi,qfi->qf", b, c) * la
        )
        out.append(2.0 * np.arctan2(det, denom).sum(axis=1) / (4.0 * math.pi))
    return np.concatenate(out)


def _box_face_axis(points: np.ndarray, extents: tuple[float, ...]) -> np.ndarray:
    """Outward axis direction (M, 3) of the box face each surface point lies on."""
    half = np.asarray(extents) / 2.0
    rel = np.abs(points) / half
    axis = np.argmax(rel, axis=1)
    out = np.zeros_like(points, dtype=np.float64)
    out[np.arange(len(points)), axis] = np.sign(points[np.arange(len(points)), axis])
    return out


def _face_counts(points: np.ndarray, extents: tuple[float, ...]) -> dict[tuple[int, ...], int]:
    """Number of points on each of the six box faces, keyed by the face's outward axis."""
    axes = _box_face_axis(points, extents).astype(int)
    keys, counts = np.unique(axes, axis=0, return_counts=True)
    return {tuple(k): int(n) for k, n in zip(keys, counts, strict=True)}


# ----------------------------------------------------------------------------- ObjectShape


@pytest.mark.parametrize(
    ("kind", "size", "match"),
    [
        ("box", (0.1, 0.1), "3 positive finite values"),
        ("box", (0.1, -0.1, 0.1), "3 positive finite values"),
        ("book", (0.03, 0.0, 0.15), "3 positive finite values"),
        ("cylinder", (0.03,), "2 positive finite values"),
        ("capsule", (0.02, 0.08, 0.1), "2 positive finite values"),
        ("sphere", (0.04, 0.04), "1 positive finite values"),
        ("sphere", (float("nan"),), "radius"),
        ("box", (0.1, float("inf"), 0.1), "x extent, y extent, z extent"),
        ("cube", (0.1, 0.1, 0.1), "unknown object kind"),
    ],
)
def test_bad_shapes_raise(kind: str, size: tuple[float, ...], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ObjectShape(kind, size)  # type: ignore[arg-type]


def test_shape_size_is_normalised_to_float_tuple_and_hashable() -> None:
    shape = ObjectShape("box", [np.float32(0.05), 0.05, 1])  # type: ignore[arg-type]
    assert shape.size == (pytest.approx(0.05), 0.05, 1.0)
    assert all(type(v) is float for v in shape.size)
    assert hash(shape) == hash(ObjectShape("box", shape.size))


@pytest.mark.parametrize("shape", ALL_SHAPES, ids=lambda s: s.kind)
def test_mesh_is_watertight_centred_with_expected_bounds(shape: ObjectShape) -> None:
    mesh = shape.mesh()
    assert mesh.is_watertight
    assert mesh.volume > 0
    if shape.kind in ("box", "book"):
        expected = np.asarray(shape.size)
    elif shape.kind == "sphere":
        expected = np.full(3, 2 * shape.size[0])
    elif shape.kind == "cylinder":
        expected = np.array([2 * shape.size[0], 2 * shape.size[0], shape.size[1]])
    else:  # capsule: height is the cylinder part, the caps add a radius at each end
        r, h = shape.size
        expected = np.array([2 * r, 2 * r, h + 2 * r])
    np.testing.assert_allclose(mesh.extents, expected, rtol=1e-6)
    np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-9)


def test_mujoco_geom() -> None:
    assert CUBE.mujoco_geom() == ("box", [EDGE / 2] * 3)
    kind, size = BOOK.mujoco_geom()
    assert kind == "box"
    np.testing.assert_allclose(size, [0.015, 0.055, 0.075])
    assert CYLINDER.mujoco_geom() == ("cylinder", [0.03, 0.06])
    assert CAPSULE.mujoco_geom() == ("capsule", [0.02, 0.04])
    assert SPHERE.mujoco_geom() == ("sphere", [0.04])


def test_capsule_mujoco_size_matches_mesh_length() -> None:
    _, (radius, half_height) = CAPSULE.mujoco_geom()
    assert CAPSULE.mesh().extents[2] == pytest.approx(2 * (half_height + radius))


# ----------------------------------------------------------------------------- sample_surface


def test_sample_surface_is_deterministic_per_seed() -> None:
    mesh = CYLINDER.mesh()
    p1, n1 = sample_surface(mesh, 500, seed=3)
    p2, n2 = sample_surface(mesh, 500, seed=3)
    p3, _ = sample_surface(mesh, 500, seed=4)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(n1, n2)
    assert not np.allclose(p1, p3)


@pytest.mark.parametrize("shape", ALL_SHAPES, ids=lambda s: s.kind)
def test_sample_surface_counts_and_unit_normals(shape: ObjectShape) -> None:
    points, normals = sample_surface(shape.mesh(), 300, seed=0)
    assert points.shape == (300, 3)
    assert normals.shape == (300, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)


@pytest.mark.parametrize("shape", [CUBE, FLAT_BOX, CYLINDER, SPHERE, CAPSULE], ids=lambda s: s.kind)
def test_points_lie_on_the_surface(shape: ObjectShape) -> None:
    mesh = shape.mesh()
    points, _ = sample_surface(mesh, 200, seed=1)
    _, distance, _ = trimesh.proximity.closest_point_naive(mesh, points)
    assert np.abs(distance).max() < 1e-5


def test_box_normals_are_face_axes() -> None:
    points, normals = sample_surface(FLAT_BOX.mesh(), 2000, seed=0)
    axes = _box_face_axis(points, FLAT_BOX.size)
    assert np.einsum("ij,ij->i", normals, axes).min() > 0.999


def test_sphere_normals_are_radial() -> None:
    points, normals = sample_surface(SPHERE.mesh(), 2000, seed=0)
    radial = points / np.linalg.norm(points, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", normals, radial).min() > 0.99


@pytest.mark.parametrize("shape", ALL_SHAPES, ids=lambda s: s.kind)
def test_normals_point_outward(shape: ObjectShape) -> None:
    mesh = shape.mesh()
    points, normals = sample_surface(mesh, 200, seed=2)
    outside = _winding_number(mesh, points + 1e-3 * normals)
    inside = _winding_number(mesh, points - 1e-3 * normals)
    assert np.all(outside < 0.5)
    assert np.all(inside > 0.5)


def test_inside_out_mesh_still_gets_outward_normals() -> None:
    mesh = CUBE.mesh()
    mesh.invert()
    assert mesh.volume < 0
    points, normals = sample_surface(mesh, 500, seed=0)
    axes = _box_face_axis(points, CUBE.size)
    assert np.einsum("ij,ij->i", normals, axes).min() > 0.999


def test_cube_faces_get_equal_shares() -> None:
    m = 6000
    points, _ = sample_surface(CUBE.mesh(), m, seed=0)
    counts = _face_counts(points, CUBE.size)
    assert len(counts) == 6
    p = 1.0 / 6.0
    sigma = math.sqrt(m * p * (1 - p))
    for face, n in counts.items():
        assert abs(n - m * p) < 5 * sigma, (face, n)


def test_box_face_counts_follow_face_areas() -> None:
    m = 6000
    points, _ = sample_surface(FLAT_BOX.mesh(), m, seed=5)
    counts = _face_counts(points, FLAT_BOX.size)
    x, y, z = FLAT_BOX.size
    area = {0: y * z, 1: x * z, 2: x * y}
    total = 2 * sum(area.values())
    assert len(counts) == 6
    for face, n in counts.items():
        p = area[int(np.flatnonzero(face)[0])] / total
        sigma = math.sqrt(m * p * (1 - p))
        assert abs(n - m * p) < 5 * sigma, (face, n, m * p)
    # The large faces must clearly beat the small ones, not just sit inside a loose band.
    assert counts[(0, 0, 1)] > 3 * counts[(1, 0, 0)]


# ----------------------------------------------------------------------------- FPS


def test_fps_returns_distinct_indices_starting_at_start() -> None:
    points = np.random.default_rng(0).normal(size=(500, 3))
    idx = farthest_point_sampling(points, 64, start=17)
    assert idx.shape == (64,)
    assert idx.dtype == np.int64
    assert idx[0] == 17
    assert len(set(idx.tolist())) == 64


def test_fps_stays_distinct_with_duplicate_points() -> None:
    points = np.repeat(np.eye(3), 4, axis=0)  # 3 unique points, each 4 times
    idx = farthest_point_sampling(points, 12)
    assert sorted(idx.tolist()) == list(range(12))
    assert {tuple(p) for p in points[idx[:3]]} == {(1, 0, 0), (0, 1, 0), (0, 0, 1)}


def test_fps_on_a_line_picks_the_ends() -> None:
    rng = np.random.default_rng(1)
    x = rng.permutation(np.linspace(-1.0, 3.0, 101))
    points = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    lo, hi = int(np.argmin(x)), int(np.argmax(x))
    assert farthest_point_sampling(points, 2, start=lo).tolist() == [lo, hi]
    middle = int(np.argmin(np.abs(x - 1.2)))
    assert set(farthest_point_sampling(points, 3, start=middle)[1:].tolist()) == {lo, hi}


def test_fps_covers_better_than_random_subsets() -> None:
    points, _ = sample_surface(BOOK.mesh(), 1500, seed=0)
    k = 32

    def covering_radius(idx: np.ndarray) -> float:
        d = np.linalg.norm(points[:, None, :] - points[None, idx, :], axis=-1)
        return float(d.min(axis=1).max())

    fps_radius = covering_radius(farthest_point_sampling(points, k))
    rng = np.random.default_rng(0)
    for _ in range(20):
        random_idx = rng.choice(len(points), size=k, replace=False)
        assert fps_radius <= covering_radius(random_idx)


def test_fps_rejects_bad_arguments() -> None:
    points = np.zeros((5, 3))
    with pytest.raises(ValueError):
        farthest_point_sampling(points, 6)
    with pytest.raises(ValueError):
        farthest_point_sampling(points, 2, start=5)
    assert farthest_point_sampling(points, 0).shape == (0,)


# ----------------------------------------------------------------------------- regions


def _region_stats(surface: SurfaceModel) -> tuple[float, float, float]:
    """(min normal agreement, max radius, mean radius) over regions."""
    min_dot, max_r, mean_r = 1.0, 0.0, []
    for k in range(surface.num_regions):
        mask = surface.regions == k
        min_dot = min(min_dot, float((surface.normals[mask] @ surface.center_normals[k]).min()))
        r = np.linalg.norm(surface.points[mask] - surface.centers[k], axis=1)
        max_r = max(max_r, float(r.max()))
        mean_r.append(float(r.mean()))
    return min_dot, max_r, float(np.mean(mean_r))


def test_build_surface_counts_dtypes_and_readonly() -> None:
    s = build_surface(CYLINDER, num_points=700, num_regions=20, seed=1)
    assert (s.num_points, s.num_regions) == (700, 20)
    assert s.points.shape == (700, 3) and s.points.dtype == np.float32
    assert s.normals.shape == (700, 3) and s.normals.dtype == np.float32
    assert s.regions.shape == (700,) and s.regions.dtype == np.int64
    assert s.centers.shape == (20, 3) and s.centers.dtype == np.float32
    assert s.center_normals.shape == (20, 3) and s.center_normals.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(s.center_normals, axis=1), 1.0, atol=1e-6)
    for arr in (s.points, s.normals, s.regions, s.centers, s.center_normals):
        assert not arr.flags.writeable
        with pytest.raises(ValueError):
            arr[0] = 0


def test_build_surface_is_cached_and_deterministic() -> None:
    a = build_surface(BOOK, 512, 16, 0.5, 7)
    assert build_surface(BOOK, num_points=512, num_regions=16, seed=7) is a
    # A fresh computation (different cache key, same numbers) must agree exactly.
    points, normals = sample_surface(BOOK.mesh(), 512, seed=7)
    labels, _, _ = surface_regions(points, normals, 16, 0.5, seed=7)
    np.testing.assert_array_equal(a.points, points.astype(np.float32))
    np.testing.assert_array_equal(a.regions, labels)
    b = build_surface(BOOK, 512, 16, 0.5, 8)
    assert not np.allclose(a.points, b.points)


@pytest.mark.parametrize("shape", ALL_SHAPES, ids=lambda s: s.kind)
def test_regions_partition_the_points(shape: ObjectShape) -> None:
    s = build_surface(shape, num_points=1024, num_regions=32, seed=0)
    assert s.regions.min() >= 0 and s.regions.max() < 32
    assert np.all(np.bincount(s.regions, minlength=32) > 0)
    for k in range(32):
        np.testing.assert_allclose(
            s.centers[k], s.points[s.regions == k].mean(axis=0), atol=1e-6, rtol=0
        )


@pytest.mark.parametrize("shape", [CUBE, BOOK, CYLINDER, SPHERE], ids=lambda s: s.kind)
@pytest.mark.parametrize("weight", [0.0, 0.5])
def test_regions_are_a_kmeans_fixed_point(shape: ObjectShape, weight: float) -> None:
    points, normals = sample_surface(shape.mesh(), 1024, seed=0)
    labels, centers, center_normals = surface_regions(points, normals, 32, weight)
    longer, _, _ = surface_regions(points, normals, 32, weight, iters=500)
    np.testing.assert_array_equal(labels, longer)  # converged within the default 50 iterations
    # Every point is nearest, under the paper's weighted distance, to the region it is in.
    scale = np.linalg.norm(points.max(axis=0) - points.min(axis=0))
    dist = (1 - weight) * np.linalg.norm(points[:, None] - centers[None], axis=-1) / scale
    dist += weight * (1 - normals @ center_normals.T)
    np.testing.assert_array_equal(np.argmin(dist, axis=1), labels)


def test_cube_regions_are_compact_and_single_faced() -> None:
    s = build_surface(CUBE)
    min_dot, max_r, mean_r = _region_stats(s)
    assert min_dot > 0.99  # no region wraps an edge
    assert max_r < 0.6 * EDGE
    cloud_spread = float(np.linalg.norm(s.points - s.points.mean(axis=0), axis=1).mean())
    assert mean_r < 0.35 * cloud_spread
    faces, per_face = np.unique(np.round(s.center_normals).astype(int), axis=0, return_counts=True)
    assert len(faces) == 6
    assert per_face.min() >= 5  # 32 regions spread evenly: 5 or 6 per face, none starved


def test_empty_clusters_are_reseeded() -> None:
    # Only 4 distinct locations for 6 regions: coincident centres leave clusters empty, which
    # must be refilled rather than returned empty.
    rng = np.random.default_rng(0)
    base = rng.normal(size=(4, 3))
    points = np.repeat(base, 3, axis=0)
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    labels, centers, _ = surface_regions(points, normals, num_regions=6)
    assert np.all(np.bincount(labels, minlength=6) > 0)
    for k in range(6):
        np.testing.assert_allclose(centers[k], points[labels == k].mean(axis=0), atol=1e-12)
    # K == M: every point is its own region.
    labels, _, _ = surface_regions(points, normals, num_regions=len(points))
    assert sorted(labels.tolist()) == list(range(len(points)))


def test_zero_normal_weight_ignores_normals() -> None:
    points, normals = sample_surface(BOOK.mesh(), 1024, seed=0)
    scrambled = np.random.default_rng(0).normal(size=normals.shape)
    a, ca, _ = surface_regions(points, normals, normal_weight=0.0)
    b, cb, _ = surface_regions(points, scrambled, normal_weight=0.0)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ca, cb)


def test_normal_weight_changes_regions_on_a_thin_book() -> None:
    by_position = build_surface(BOOK, normal_weight=0.0)
    with_normals = build_surface(BOOK, normal_weight=0.5)
    assert not np.array_equal(by_position.regions, with_normals.regions)
    # On a 3 cm thick book, position-only regions wrap the spine and mix opposing normals;
    # the normal term keeps each region on one face.
    assert _region_stats(by_position)[0] < 0.0
    assert _region_stats(with_normals)[0] > 0.99


def test_normalized_positions_make_regions_scale_invariant() -> None:
    small = build_surface(ObjectShape("box", (0.05, 0.05, 0.05)), seed=3)
    large = build_surface(ObjectShape("box", (2.0, 2.0, 2.0)), seed=3)
    np.testing.assert_allclose(large.points, small.points * 40.0, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(small.regions, large.regions)
    np.testing.assert_allclose(large.centers, small.centers * 40.0, rtol=1e-4, atol=1e-6)


def test_raw_positions_follow_the_paper_and_depend_on_scale() -> None:
    points, normals = sample_surface(FLAT_BOX.mesh(), 1024, seed=0)
    # With a unit bounding-box diagonal the normalised and raw forms are the same distance.
    unit = points / np.linalg.norm(points.max(axis=0) - points.min(axis=0))
    raw, _, _ = surface_regions(unit, normals, normalize_positions=False)
    normalised, _, _ = surface_regions(unit, normals, normalize_positions=True)
    np.testing.assert_array_equal(raw, normalised)
    # Raw form on a 100x larger object: positions dominate the normal term, regions change.
    big, _, _ = surface_regions(unit * 100.0, normals, normalize_positions=False)
    assert not np.array_equal(big, raw)


def test_region_argument_errors() -> None:
    with pytest.raises(ValueError, match="num_regions"):
        build_surface(CUBE, num_points=16, num_regions=17)
    with pytest.raises(ValueError, match="num_regions"):
        build_surface(CUBE, num_points=16, num_regions=0)
    points, normals = sample_surface(CUBE.mesh(), 16, seed=0)
    with pytest.raises(ValueError, match="num_regions"):
        surface_regions(points, normals, num_regions=17)
    with pytest.raises(ValueError, match="normal_weight"):
        surface_regions(points, normals, num_regions=4, normal_weight=1.5)
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        surface_regions(points, normals[:5], num_regions=4)
