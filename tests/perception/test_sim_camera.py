"""The ray-cast depth camera on the project's scenes: agreement with mj_ray, z-depth, target
visibility from the default rig, and the target's share of the fused cloud."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import mujoco
import numpy as np
import pytest

from pipeline.perception import (
    DEFAULT_SIM_RESOLUTION,
    CameraCalibration,
    ColorMask,
    DepthNoise,
    Extrinsics,
    Intrinsics,
    PointCloudBuilder,
    SimDepthCamera,
    SimMask,
    target_geom_ids,
)
from pipeline.sim.batch import BatchedSim


@pytest.mark.parametrize("task", ["singulation", "retrieval"])
def test_multiray_depth_agrees_with_mj_ray_per_pixel(hand_scenes, rig, task):
    scene = hand_scenes[task]
    model, data = scene.model, scene.datas[0]
    rng = np.random.default_rng(0)
    for cal in rig.cameras:
        cam = SimDepthCamera(cal)
        depth, ids = cam.cast(model, data)
        w, h = cam.resolution
        rays = cam.calibration.intrinsics.pixel_rays()
        unit = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        np.testing.assert_allclose(cam.ray_directions, unit @ cam.pose.rotation.T, atol=1e-12)
        # Every target pixel (those matter most) and 300 anywhere, cast with the very same
        # direction vectors: where two geoms meet at equal distance (link capsules at a joint)
        # a 1e-16 change of direction can pick the other one.
        on_target = np.flatnonzero(np.isin(ids, scene.target_geoms))
        assert len(on_target) > 0
        pixels = np.concatenate([on_target, rng.choice(w * h, 300, replace=False)])
        eye = cam.pose.translation.copy()
        geom = np.zeros(1, np.int32)
        for p in pixels:
            direction = cam.ray_directions[p].copy()
            dist = mujoco.mj_ray(model, data, eye, direction, cam._groups, 1, -1, geom)
            v, u = divmod(int(p), w)
            if dist < 0:
                assert ids[v, u] == -1 and depth[v, u] == 0
            else:
                assert ids[v, u] == geom[0], f"pixel {u},{v}: {ids[v, u]} vs mj_ray {geom[0]}"
                # z-depth = ray length times the cosine to the optical axis (1 / |ray|).
                assert depth[v, u] == pytest.approx(dist / np.linalg.norm(rays[p]), rel=1e-6)


def test_depth_is_z_depth_not_ray_length():
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="plane" size="5 5 0.1"/></worldbody></mujoco>'
    )
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    down = Extrinsics.look_at((0.2, -0.1, 1.5), (0.2, -0.1, 0.0), up=(1.0, 0.0, 0.0))
    cam = SimDepthCamera(CameraCalibration("down", Intrinsics.d435(), down))
    frame = cam.capture(model, data, timestamp=2.5)
    assert frame.depth.shape == (120, 160) and frame.timestamp == 2.5
    np.testing.assert_allclose(frame.depth, 1.5, rtol=1e-6)  # flat, although corner rays are longer
    assert np.all(frame.geom_ids == 0)
    assert cam.latest() is frame


def test_both_default_cameras_see_the_target_in_every_hand_task(hand_scenes, rig):
    for name, scene in hand_scenes.items():
        for data in scene.datas:
            for cal in rig.cameras:
                _, ids = SimDepthCamera(cal).cast(scene.model, data)
                seen = int(np.isin(ids, scene.target_geoms).sum())
                # At 160x120 the book spine or cube top is 30-250 pixels; 20 is a clear view.
                assert seen >= 20, f"{cal.name} sees {seen} target pixels in {name}"


def test_cloud_mask_fraction_matches_segmentation(hand_scenes, rig):
    """The target's share of the cloud follows its share of the cropped pixels.

    Not equal: voxelisation weighs surfaces by area, pixels weigh them by solid angle (the arm,
    nearer the cameras, has more pixels per cm^2 than the target), measured 0.9-1.5x here.
    """
    builder = PointCloudBuilder(rig)
    for name, scene in hand_scenes.items():
        mask = SimMask(scene.target_geoms)
        for data in scene.datas:
            frames = [SimDepthCamera(c).capture(scene.model, data) for c in rig.cameras]
            masks = [mask(f) for f in frames]
            built = builder.build(frames, masks)
            _, cropped_mask = builder.crop_points(frames, masks)
            pixel_fraction = cropped_mask.mean()
            cloud_fraction = built.points[:, 3].mean()
            assert 0.6 * pixel_fraction <= cloud_fraction <= 1.6 * pixel_fraction, (
                name,
                pixel_fraction,
                cloud_fraction,
            )
            # Masked points lie on the target: within its bounding box (+ 1 cm) in its frame.
            _check_masked_points_on_target(scene.model, data, scene.target_geoms, built.points)


def _check_masked_points_on_target(model, data, geoms, cloud) -> None:
    masked = cloud[cloud[:, 3] == 1, :3].astype(float)
    assert len(masked) > 0
    g = int(geoms[0])
    local = (masked - data.geom_xpos[g]) @ data.geom_xmat[g].reshape(3, 3)
    half = (
        model.geom_size[g]
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
        else model.geom_rbound[g]
    )
    assert np.all(np.abs(local) <= np.asarray(half) + 0.01)


def test_noise_needs_an_rng_and_drops_geom_ids_with_depth(hand_scenes, rig):
    scene = hand_scenes["singulation"]
    cam = SimDepthCamera(rig.cameras[0], noise=DepthNoise(edge_drop_prob=1.0))
    with pytest.raises(ValueError, match="rng"):
        cam.capture(scene.model, scene.datas[0])
    frame = cam.capture(scene.model, scene.datas[0], rng=np.random.default_rng(0))
    np.testing.assert_array_equal(frame.geom_ids == -1, frame.depth == 0)
    clean, _ = SimDepthCamera(rig.cameras[0]).cast(scene.model, scene.datas[0])
    assert (frame.depth == 0).sum() > (clean == 0).sum()  # edges dropped


def test_pose_jitter_moves_the_rendering_camera_not_the_calibration(rig):
    cal = rig.cameras[0]
    cam = SimDepthCamera(cal, noise=DepthNoise())
    pose = cam.randomize_pose(np.random.default_rng(0))
    offset = np.linalg.norm(pose.translation - cal.extrinsics.translation)
    assert 0 < offset < 0.05
    assert cam.calibration.extrinsics.allclose(cal.extrinsics)
    cam.reset_pose()
    assert cam.pose.allclose(cal.extrinsics)
    assert SimDepthCamera(cal).randomize_pose(np.random.default_rng(0)).allclose(cal.extrinsics)


def test_flat_colours_let_a_colour_mask_find_the_red_target(hand_scenes, rig):
    scene = hand_scenes["retrieval"]
    frame = SimDepthCamera(rig.cameras[1]).capture(scene.model, scene.datas[0])
    truth = SimMask(scene.target_geoms)(frame)
    # The target is the only red geom (rgba 0.9, 0.2, 0.2): hue wraps around 0.
    found = ColorMask((170, 150, 150), (8, 255, 255), open_kernel=0)(frame)
    np.testing.assert_array_equal(found, truth)


def test_sim_camera_rejects_bad_settings(rig):
    with pytest.raises(ValueError, match="aspect ratio"):
        SimDepthCamera(rig.cameras[0], resolution=(100, 100))
    with pytest.raises(ValueError, match="min_depth"):
        SimDepthCamera(rig.cameras[0], min_depth=2.0, max_depth=1.0)
    cam = SimDepthCamera(rig.cameras[0])
    assert cam.resolution == DEFAULT_SIM_RESOLUTION
    assert cam.calibration.intrinsics == rig.cameras[0].intrinsics.scaled(160, 120)


def test_default_sim_resolution_gives_nearly_the_640x480_cloud(hand_scenes, rig):
    """Why 160x120 suffices: the fused cloud barely changes against 640x480 frames."""
    builder = PointCloudBuilder(rig)
    for name, scene in hand_scenes.items():
        mask = SimMask(scene.target_geoms)
        clouds = []
        for res in (DEFAULT_SIM_RESOLUTION, (640, 480)):
            cams = [SimDepthCamera(c, res) for c in rig.cameras]
            frames = [cam.capture(scene.model, scene.datas[0]) for cam in cams]
            clouds.append(builder(frames, [mask(f) for f in frames]))
        small, full = clouds
        d = np.linalg.norm(small[:, None, :3] - full[None, :, :3], axis=2)
        chamfer = 0.5 * (d.min(1).mean() + d.min(0).mean())
        assert chamfer < 0.015, (name, chamfer)  # metres; the points are ~1-2 cm apart
        # The target's share of the cloud. At retrieval's start only its 6 x 8 cm top face
        # shows (5-6% of the points at 640x480); 160x120 frames keep two thirds of them.
        share, full_share = small[:, 3].mean(), full[:, 3].mean()
        assert abs(share - full_share) < max(0.015, 0.4 * full_share), (name, share, full_share)


def test_clouds_from_every_copy_of_a_batched_sim(rig):
    """The collection setting: one model per copy (randomised), cameras shared across copies."""
    sim = BatchedSim("retrieval", num_envs=2, seed=0, threads=1)
    try:
        sim.reset()
        cams = [SimDepthCamera(c, noise=DepthNoise()) for c in rig.cameras]
        builder = PointCloudBuilder(rig)
        rng = np.random.default_rng(0)
        for model, data in zip(sim.models, sim.datas, strict=True):
            for cam in cams:
                cam.randomize_pose(rng)
            frames = [cam.capture(model, data, rng=rng) for cam in cams]
            mask = SimMask(target_geom_ids(model))
            cloud = builder(frames, [mask(f) for f in frames])
            assert cloud.shape == (1024, 4) and np.isfinite(cloud).all()
            assert 0 < cloud[:, 3].mean() < 0.2
    finally:
        sim.close()
