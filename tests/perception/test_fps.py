"""The grid-pruned farthest point sampling selects exactly Open3D's point set."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import mujoco
import numpy as np
import open3d as o3d
import pytest

from pipeline.perception import (
    PointCloudBuilder,
    SimDepthCamera,
    SimMask,
    default_rig,
    target_geom_ids,
)
from pipeline.perception.fps import farthest_point_indices
from pipeline.perception.voxel import voxel_means
from pipeline.sim.tasks import make_task


def open3d_indices(points: np.ndarray, k: int) -> np.ndarray:
    """The indices Open3D's FPS keeps (its output rows, matched back to the input)."""
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    # The index rides along as a colour (exact for indices < 2^24 at this scale).
    index = np.arange(len(points), dtype=np.float64)[:, None].repeat(3, axis=1) / len(points)
    pc.colors = o3d.utility.Vector3dVector(index)
    out = pc.farthest_point_down_sample(k)
    return np.rint(np.asarray(out.colors)[:, 0] * len(points)).astype(np.int64)


def clouds() -> list[tuple[str, np.ndarray]]:
    rng = np.random.default_rng(0)
    out = [
        ("uniform box", rng.random((3000, 3)) * [0.5, 0.4, 0.2]),
        ("voxel-like", np.round(rng.random((4500, 3)), 2) + rng.normal(0, 1e-3, (4500, 3))),
        ("flat (zero z extent)", np.c_[rng.random((2500, 2)), np.zeros(2500)]),
        ("two far clusters", np.r_[rng.normal(0, 0.01, (1500, 3)), rng.normal(3, 0.01, (1500, 3))]),
        ("a line", np.c_[np.linspace(0, 1, 2100), np.zeros((2100, 2))]),
    ]  # fmt: skip
    return out


@pytest.mark.parametrize("name,points", clouds(), ids=[c[0] for c in clouds()])
@pytest.mark.parametrize("k", [1, 7, 1024])
def test_the_same_points_as_open3d(name, points, k):
    want = np.sort(open3d_indices(points, k))
    got = farthest_point_indices(points, k)
    assert got.dtype == np.int64 and np.array_equal(got, want), name


@pytest.mark.parametrize("cells", [1, 3, 8, 40])
def test_any_grid_gives_the_same_points(cells):
    points = np.random.default_rng(1).normal(size=(2000, 3))
    want = np.sort(open3d_indices(points, 300))
    assert np.array_equal(farthest_point_indices(points, 300, cells=cells), want)


def test_on_rendered_scenes_the_builder_is_open3d_voxels_then_open3d_fps():
    """The deploy and collection path on rendered singulation views: the builder's voxels are
    Open3D's (bit-identical means, in first-point order) and its rows are the ones Open3D's FPS
    keeps from them."""
    rig = default_rig()
    task = make_task("singulation")
    model = task.model
    mask_fn = SimMask(target_geom_ids(model))
    cams = [SimDepthCamera(c) for c in rig.cameras]
    builder = PointCloudBuilder(rig)
    for seed in range(2):
        data = mujoco.MjData(model)
        task.reset_copy(model, data, np.random.default_rng(seed))
        frames = [cam.capture(model, data) for cam in cams]
        masks = [mask_fn(f) for f in frames]
        built = builder.build(frames, masks)
        assert built.num_voxels > builder.num_points  # FPS did choose
        pts, m = builder.crop_points(frames, masks)
        mine, frac = voxel_means(pts.astype(np.float64), m.astype(np.float64), builder.voxel_size)
        ref = open3d_voxels(pts, m, builder.voxel_size)
        np.testing.assert_array_equal(sorted_rows(np.c_[mine, frac]), sorted_rows(ref))
        if built.voxel_size != builder.voxel_size:  # the builder's second, coarser pass
            mine, frac = voxel_means(mine, frac, built.voxel_size)
            ref = open3d_voxels(
                *voxel_means(pts.astype(float), m.astype(float), builder.voxel_size),
                built.voxel_size,
            )
            np.testing.assert_array_equal(sorted_rows(np.c_[mine, frac]), sorted_rows(ref))
        assert len(mine) == built.num_voxels
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(mine)
        pc.colors = o3d.utility.Vector3dVector(np.c_[frac, np.zeros((len(frac), 2))])
        out = pc.farthest_point_down_sample(builder.num_points)
        want = np.c_[np.asarray(out.points), np.asarray(out.colors)[:, 0] >= 0.5]
        np.testing.assert_array_equal(built.points, want.astype(np.float32))


def open3d_voxels(points: np.ndarray, values: np.ndarray, voxel: float) -> np.ndarray:
    """(V, 4) Open3D's voxel means and mean values (as colour channel 0), in its order."""
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    colours = np.zeros((len(points), 3))
    colours[:, 0] = values
    pc.colors = o3d.utility.Vector3dVector(colours)
    pc = pc.voxel_down_sample(voxel)
    return np.c_[np.asarray(pc.points), np.asarray(pc.colors)[:, 0]]


def sorted_rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(a.T[::-1])]


def test_few_points_are_all_kept_and_bad_input_is_named():
    points = np.random.default_rng(2).random((5, 3))
    assert farthest_point_indices(points, 8).tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match=r"shape \(P, 3\)"):
        farthest_point_indices(points[:, :2], 2)
    with pytest.raises(ValueError, match="k must be"):
        farthest_point_indices(points, 0)
    bad = points.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        farthest_point_indices(bad, 2)
