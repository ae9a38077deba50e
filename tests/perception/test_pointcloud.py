"""Back-projection, crop, voxel mask vote, farthest point sampling and the cloud builder."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import numpy as np
import pytest

from pipeline.perception import (
    CameraCalibration,
    EmptyPointCloudError,
    Extrinsics,
    Frame,
    Intrinsics,
    PointCloudBuilder,
    RigCalibration,
    backproject,
    crop_to_box,
    farthest_point_sample,
    pad_by_repetition,
    voxel_downsample,
)

INTR = Intrinsics(64, 48, 50.0, 45.0, 31.2, 24.7)


def plane_depth(intr: Intrinsics, normal, offset: float) -> np.ndarray:
    """(H, W) z-depth of the plane normal . p = offset seen by a camera at the origin."""
    rays = intr.pixel_rays()
    z = offset / (rays @ np.asarray(normal, dtype=float))
    return z.reshape(intr.height, intr.width).astype(np.float32)


def test_backproject_is_exact_on_a_fronto_parallel_plane():
    depth = np.full((INTR.height, INTR.width), 0.8, dtype=np.float32)
    depth[5, 7] = 0.0  # invalid pixels are dropped
    depth[6, 8] = np.nan
    points, index = backproject(depth, INTR)
    assert points.dtype == np.float32 and points.shape == (INTR.width * INTR.height - 2, 3)
    v, u = np.divmod(index, INTR.width)
    assert 5 * INTR.width + 7 not in index and 6 * INTR.width + 8 not in index
    np.testing.assert_allclose(points[:, 2], 0.8, rtol=1e-7)
    np.testing.assert_allclose(points[:, 0], (u - INTR.cx) / INTR.fx * 0.8, atol=1e-6)
    np.testing.assert_allclose(points[:, 1], (v - INTR.cy) / INTR.fy * 0.8, atol=1e-6)


def test_backproject_puts_every_pixel_of_a_tilted_plane_on_the_plane():
    normal = np.array([0.3, -0.2, 1.0])
    depth = plane_depth(INTR, normal, 1.1)
    points, index = backproject(depth, INTR)
    assert len(index) == INTR.width * INTR.height
    np.testing.assert_allclose(points @ normal, 1.1, rtol=1e-6)
    # And each point projects back onto its own pixel.
    uv = INTR.project(points.astype(float))
    v, u = np.divmod(index, INTR.width)
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-3)


def test_backproject_rejects_mismatched_or_integer_depth():
    with pytest.raises(ValueError, match="intrinsics are for"):
        backproject(np.ones((10, 10), np.float32), INTR)
    with pytest.raises(ValueError, match="float metres"):
        backproject(np.ones((48, 64), np.uint16), INTR)


def test_crop_removes_exactly_what_lies_outside():
    # Binary fractions: points on the box faces are exactly on them, and must stay.
    g = np.arange(-8, 9) * 0.125
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(0)
    points = np.concatenate([grid, rng.uniform(-1, 1, (2000, 3))])
    low, high = np.array([-0.5, -0.25, 0.0]), np.array([0.5, 0.375, 0.875])
    inside = crop_to_box(points, low, high)
    expected = np.array([all(low[k] <= p[k] <= high[k] for k in range(3)) for p in points])
    np.testing.assert_array_equal(inside, expected)
    assert inside[: len(grid)].sum() == 9 * 6 * 8


def test_builder_crop_equals_backproject_transform_crop():
    """The builder's fused dense path is the same maths as backproject + apply + crop."""
    rng = np.random.default_rng(0)
    ext = Extrinsics.look_at((0.2, 0.1, 1.0), (0.0, 0.0, 0.0))
    low, high = np.array([-0.3, -0.25, -0.05]), np.array([0.3, 0.25, 0.4])
    rig = RigCalibration((CameraCalibration("cam", INTR, ext),), low, high)
    depth = (0.7 + 0.6 * rng.random((INTR.height, INTR.width))).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    # float32 (builder) and float64 (here) may disagree on points within rounding of a face:
    # leave none there.
    all_pts = ext.apply(INTR.pixel_rays() * depth.reshape(-1, 1).astype(float))
    margin = np.minimum(all_pts - low, high - all_pts).min(1).reshape(depth.shape)
    depth[np.abs(margin) < 1e-4] = 0.0
    mask = rng.random(depth.shape) < 0.3

    got, got_mask = PointCloudBuilder(rig).crop_points([Frame(depth, 0.0, "cam")], [mask])
    cam_pts, index = backproject(depth, INTR)
    base = ext.apply(cam_pts.astype(float))
    keep = crop_to_box(base, low, high)
    assert 0 < keep.sum() < len(keep)
    np.testing.assert_allclose(got, base[keep], atol=1e-5)
    np.testing.assert_array_equal(got_mask, mask.reshape(-1)[index][keep])


def test_a_prepared_view_is_reused_by_build_for_the_same_frame_and_mask(monkeypatch):
    """`prepare` (the deploy loop calls it when a frame arrives) does the view's crop once;
    `build` reuses it for that frame and mask object only, with the same cloud."""
    rng = np.random.default_rng(3)
    ext = Extrinsics.look_at((0.2, 0.1, 1.0), (0.0, 0.0, 0.0))
    rig = RigCalibration(
        (CameraCalibration("cam", INTR, ext),), np.array([-0.3, -0.25, -0.05]),
        np.array([0.3, 0.25, 0.4]),
    )  # fmt: skip
    depth = (0.7 + 0.6 * rng.random((INTR.height, INTR.width))).astype(np.float32)
    frame, mask = Frame(depth, 0.0, "cam"), rng.random(depth.shape) < 0.3
    want = PointCloudBuilder(rig, num_points=256, max_fps_points=512).build([frame], [mask])
    builder = PointCloudBuilder(rig, num_points=256, max_fps_points=512)
    crops = []
    crop = builder._crop_view
    monkeypatch.setattr(builder, "_crop_view", lambda f, m: crops.append(f) or crop(f, m))
    builder.prepare(frame, mask)
    assert len(crops) == 1
    got = builder.build([frame], [mask])
    assert len(crops) == 1  # reused
    np.testing.assert_array_equal(got.points, want.points)
    builder.build([frame], [mask.copy()])  # another mask object: cropped again
    builder.build([Frame(depth.copy(), 0.1, "cam")], [mask])  # another frame: again
    assert len(crops) == 3


def test_voxel_mask_is_a_majority_vote():
    v = 0.1
    a = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.03, 0.01, 0.02], [0.04, 0.04, 0.04]])
    b = a + np.array([0.5, 0.0, 0.0])  # a second voxel
    points = np.concatenate([a, b])
    mask = np.array([1, 1, 1, 0, 1, 0, 0, 0], dtype=bool)  # 3 of 4, then 1 of 4
    out, out_mask = voxel_downsample(points, mask, v)
    order = np.argsort(out[:, 0])
    np.testing.assert_allclose(out[order], [a.mean(0), b.mean(0)], atol=1e-6)
    np.testing.assert_array_equal(out_mask[order], [True, False])


def test_fps_output_covers_the_cloud():
    rng = np.random.default_rng(0)
    # A clustered cloud: dense blob plus sparse spread, where a random subset covers badly.
    points = np.concatenate([rng.normal(0, 0.02, (4000, 3)), rng.uniform(-0.5, 0.5, (1000, 3))])
    mask = np.zeros(len(points), bool)
    k = 256
    sample, _ = farthest_point_sample(points, mask, k)
    assert sample.shape == (k, 3)

    def coverage(subset):
        d = np.linalg.norm(points[:, None, :] - subset[None, :, :], axis=2)
        return d.min(1).max()  # farthest any input point is from the subset

    covering = coverage(sample)
    pair = np.linalg.norm(sample[:, None] - sample[None], axis=2)
    np.fill_diagonal(pair, np.inf)
    # FPS invariant: every input point is within the smallest distance between two samples
    # (so FPS covers within twice the best possible radius for k points).
    assert covering <= pair.min() + 1e-6
    random_subset = points[rng.choice(len(points), k, replace=False)]
    assert covering < 0.6 * coverage(random_subset)
    assert covering < 0.2  # unit cube with 256 samples: spacing about 0.16


def test_padding_repeats_deterministically():
    cloud = np.arange(12, dtype=np.float32).reshape(3, 4)
    out = pad_by_repetition(cloud, 8)
    np.testing.assert_array_equal(out, cloud[[0, 1, 2, 0, 1, 2, 0, 1]])
    with pytest.raises(EmptyPointCloudError):
        pad_by_repetition(cloud[:0], 8)


def simple_rig(intr: Intrinsics = INTR, low=(-1, -1, -0.1), high=(1, 1, 0.5)) -> RigCalibration:
    """One camera 1 m above the origin looking down, crop box around the floor patch it sees."""
    ext = Extrinsics.look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), up=(1.0, 0.0, 0.0))
    return RigCalibration((CameraCalibration("down", intr, ext),), low, high)


def test_builder_outputs_1024_masked_points_inside_the_box():
    intr = Intrinsics.d435(160, 120)
    rig = simple_rig(intr)
    rng = np.random.default_rng(0)
    depth = plane_depth(intr, (0, 0, 1), 1.0) - 0.3 * rng.random((120, 160)).astype(np.float32)
    mask = np.zeros(depth.shape, bool)
    mask[40:80, 50:110] = True
    built = PointCloudBuilder(rig).build([Frame(depth, 0.0, "down")], [mask])
    cloud = built.points
    assert cloud.shape == (1024, 4) and cloud.dtype == np.float32
    assert set(np.unique(cloud[:, 3])) <= {0.0, 1.0}
    assert not built.padded and len(np.unique(cloud[:, :3], axis=0)) == 1024
    assert np.all(crop_to_box(cloud[:, :3].astype(float), rig.workspace_min, rig.workspace_max))
    assert 0.05 < cloud[:, 3].mean() < 0.5
    # Masked points are where the masked pixels look: |x|, |y| small in the base frame.
    masked = cloud[cloud[:, 3] == 1]
    assert np.abs(masked[:, :2]).max() < 0.5


def test_builder_pads_sparse_clouds_and_rejects_empty_ones():
    rig = simple_rig()
    depth = np.zeros((INTR.height, INTR.width), np.float32)
    depth[20:25, 30:35] = 0.9  # 25 points, a 2 cm patch: a few voxels
    built = PointCloudBuilder(rig, voxel_size=0.005).build([Frame(depth, 0.0, "down")])
    assert built.padded and built.points.shape == (1024, 4)
    n = built.num_distinct
    np.testing.assert_array_equal(built.points[n : 2 * n], built.points[:n])
    with pytest.raises(EmptyPointCloudError, match="down: 0 valid"):
        PointCloudBuilder(rig)([Frame(np.zeros_like(depth), 0.0, "down")])
    far = np.full_like(depth, 5.0)  # all below the box
    with pytest.raises(EmptyPointCloudError, match="workspace box"):
        PointCloudBuilder(rig)([Frame(far, 0.0, "down")])


def test_builder_scales_intrinsics_for_smaller_frames_and_strides():
    full = Intrinsics.d435(640, 480)
    rig = simple_rig(full, (-2, -2, -2), (2, 2, 2))
    small = full.scaled(160, 120)
    builder = PointCloudBuilder(rig)
    pts_full, _ = builder.crop_points([Frame(plane_depth(full, (0.1, 0, 1), 1.0), 0.0, "down")])
    pts_small, _ = builder.crop_points([Frame(plane_depth(small, (0.1, 0, 1), 1.0), 0.0, "down")])
    # Both images see the same plane: every point lies on it (in the base frame: z = 0).
    for pts in (pts_full, pts_small):
        n_base = (
            rig.cameras[0].extrinsics.rotation @ np.array([0.1, 0, 1]) / np.linalg.norm([0.1, 0, 1])
        )
        d = (pts - rig.cameras[0].extrinsics.translation) @ n_base
        np.testing.assert_allclose(d, 1.0 / np.linalg.norm([0.1, 0, 1]), atol=1e-5)
    assert len(pts_small) * 16 == len(pts_full)
    strided = PointCloudBuilder(rig, pixel_stride=4)
    pts_s, _ = strided.crop_points([Frame(plane_depth(full, (0.1, 0, 1), 1.0), 0.0, "down")])
    assert len(pts_s) == len(pts_small)
    with pytest.raises(ValueError, match="aspect ratio"):
        builder.crop_points([Frame(np.ones((100, 100), np.float32), 0.0, "down")])


def test_builder_input_errors_are_clear():
    rig = simple_rig()
    depth = np.ones((INTR.height, INTR.width), np.float32)
    b = PointCloudBuilder(rig)
    with pytest.raises(ValueError, match=r"unknown camera.*no camera 'side'"):
        b([Frame(depth, 0.0, "side")])
    with pytest.raises(ValueError, match="must be bool of shape"):
        b([Frame(depth, 0.0, "down")], [np.ones((3, 3), bool)])
    with pytest.raises(ValueError, match="1 frames but 2 masks"):
        b([Frame(depth, 0.0, "down")], [None, None])
    with pytest.raises(TypeError, match="sequence of Frame"):
        b(Frame(depth, 0.0, "down"))
    with pytest.raises(ValueError, match=r"float32 metres.*millimetres"):
        Frame(np.ones((4, 4), np.uint16), 0.0, "down")


def test_a_second_voxel_pass_caps_the_fps_input():
    intr = Intrinsics.d435(640, 480)
    rig = simple_rig(intr, (-2, -2, -0.5), (2, 2, 0.5))
    rng = np.random.default_rng(0)
    # A noisy floor 1 m away fills the view: ~20k one-centimetre voxels.
    depth = plane_depth(intr, (0, 0, 1), 1.0) + rng.normal(0, 0.01, (480, 640)).astype(np.float32)
    frames = [Frame(depth, 0.0, "down")]
    capped = PointCloudBuilder(rig, max_fps_points=4096).build(frames)
    assert capped.voxel_size > 0.01 and 1024 < capped.num_voxels <= 4096
    uncapped = PointCloudBuilder(rig, max_fps_points=10**9).build(frames)
    assert uncapped.voxel_size == 0.01 and uncapped.num_voxels > 4096
    # The cap changes the spacing, not what is covered.
    for built in (capped, uncapped):
        lo, hi = built.points[:, :2].min(0), built.points[:, :2].max(0)
        np.testing.assert_allclose(lo, capped.points[:, :2].min(0), atol=0.05)
        np.testing.assert_allclose(hi, capped.points[:, :2].max(0), atol=0.05)
