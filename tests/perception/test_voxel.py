"""The dense-table voxel downsampling finds Open3D's voxels and means, bit for bit."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import numpy as np
import pytest

from pipeline.perception import voxel as voxel_mod
from pipeline.perception.voxel import voxel_means
from tests.perception.test_fps import open3d_voxels, sorted_rows


def clouds():
    rng = np.random.default_rng(0)
    box = rng.uniform([0.25, -0.45, 0.05], [0.95, 0.45, 0.55], (6000, 3))
    plane = np.c_[rng.uniform(-1, 1, (4000, 2)), rng.normal(0.1, 0.002, 4000)]
    # Points on voxel boundaries of the grid anchored at the lowest point: floor's edge cases.
    grid = np.stack(np.meshgrid(*[np.arange(0, 0.1, 0.005)] * 3), -1).reshape(-1, 3) - 0.3
    yield "box", box
    yield "plane", plane
    yield "grid", grid
    yield "one point", box[:1]


@pytest.mark.parametrize("voxel", [0.01, 0.0137, 0.05])
def test_voxels_and_means_are_open3d_s(voxel):
    rng = np.random.default_rng(1)
    for name, pts in clouds():
        values = (rng.uniform(size=len(pts)) < 0.3).astype(float)
        means, frac = voxel_means(pts, values, voxel)
        ref = open3d_voxels(pts, values, voxel)
        got = np.c_[means, frac]
        assert got.shape == ref.shape, name
        np.testing.assert_array_equal(sorted_rows(got), sorted_rows(ref), err_msg=name)


def test_voxels_come_in_the_order_of_their_first_points():
    pts = np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.51, 0.0, 0.0], [0.9, 0.0, 0.0]])
    means, frac = voxel_means(pts, np.array([1.0, 0.0, 0.0, 1.0]), 0.1)
    np.testing.assert_allclose(means[:, 0], [0.505, 0.0, 0.9])
    np.testing.assert_allclose(frac, [0.5, 0.0, 1.0])


def test_a_grid_too_large_for_the_table_gives_the_same_result(monkeypatch):
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.5, 0.5, (3000, 3))
    values = rng.uniform(size=3000)
    dense = voxel_means(pts, values, 0.02)
    monkeypatch.setattr(voxel_mod, "MAX_CELLS", 10)
    sorted_ = voxel_means(pts, values, 0.02)
    np.testing.assert_array_equal(dense[0], sorted_[0])
    np.testing.assert_array_equal(dense[1], sorted_[1])


def test_bad_input_is_named():
    pts = np.zeros((4, 3))
    with pytest.raises(ValueError, match=r"shape \(P, 3\)"):
        voxel_means(pts[:, :2], np.zeros(4), 0.01)
    with pytest.raises(ValueError, match="values must have shape"):
        voxel_means(pts, np.zeros(3), 0.01)
    with pytest.raises(ValueError, match="> 0"):
        voxel_means(pts, np.zeros(4), 0.0)
    bad = pts.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        voxel_means(bad, np.zeros(4), 0.01)
    bad[2, 1] = np.inf
    with pytest.raises(ValueError, match="finite"):
        voxel_means(bad, np.zeros(4), 0.01)
    means, frac = voxel_means(np.zeros((0, 3)), np.zeros(0), 0.01)
    assert means.shape == (0, 3) and frac.shape == (0,)
