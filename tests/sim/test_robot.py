from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from pipeline.sim.ik import ArmHandController, DiffIK, HandOnlyController, flange_jacobian
from pipeline.sim.robot import (
    FINGERS,
    XARM7_HOME,
    ArmConfig,
    HandConfig,
    RobotIndex,
    add_robot,
    base_spec,
    build_arm,
    build_hand,
)


@pytest.fixture(scope="module")
def robot():
    spec = base_spec()
    arm, hand = add_robot(spec)
    model = spec.compile()
    return model, RobotIndex.build(model, arm, hand), hand


def test_layout_matches_leap(robot):
    model, idx, hand = robot
    assert len(idx.arm_qpos) == 7 and len(idx.hand_qpos) == 16 and model.nu == 23
    assert idx.num_keypoints >= 12 and idx.num_fingers == len(FINGERS) == 4
    # Every finger has keypoints on its proximal, middle and distal links.
    for f in range(4):
        names = [
            s for s, k in zip(hand.keypoint_sites, hand.keypoint_finger, strict=True) if k == f
        ]
        assert {n.split("_")[2] for n in names} == {"proximal", "middle", "distal"}
    # The reference's position servos: torque limited at the URDF effort.
    assert np.allclose(np.abs(model.actuator_forcerange[idx.hand_act]), 0.95)


def _inside(model, data, geoms, p) -> bool:
    """Whether world point p lies inside any of the (box or convex mesh) geoms."""
    for g in geoms:
        rot, center = data.geom_xmat[g].reshape(3, 3), data.geom_xpos[g]
        local = rot.T @ (p - center)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            if np.all(np.abs(local) <= model.geom_size[g] + 1e-9):
                return True
        else:  # a convex mesh: inside every face plane of its hull
            m = model.mesh(model.geom_dataid[g])
            verts = model.mesh_vert[m.vertadr[0] : m.vertadr[0] + m.vertnum[0]]
            faces = model.mesh_face[m.faceadr[0] : m.faceadr[0] + m.facenum[0]]
            a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
            n = np.cross(b - a, c - a)
            n *= np.sign(np.einsum("ij,ij->i", n, a - verts.mean(0)))[:, None]
            if np.all(np.einsum("ij,ij->i", n, local - a) <= 1e-12):
                return True
    return False


def test_keypoint_normals_point_out_of_the_palmar_surface(robot):
    model, idx, hand = robot
    data = mujoco.MjData(model)
    data.qpos[idx.arm_qpos] = XARM7_HOME
    mujoco.mj_forward(model, data)
    palm_normal = data.xmat[idx.palm_body].reshape(3, 3) @ [0, 0, -1]  # reference palm: -z
    flange_x = data.site_xmat[idx.flange_site].reshape(3, 3)[:, 0]
    assert palm_normal @ flange_x > 0.999  # the default mount: the palm faces the flange's +x
    thumb_tip = data.site_xpos[model.site(hand.fingertip_sites[3]).id]
    for s, f in zip(idx.keypoint_sites, idx.keypoint_finger, strict=True):
        n = data.site_xmat[s].reshape(3, 3)[:, 2]
        p = data.site_xpos[s]
        if f < 3:  # the long fingers are straight at zero: their pads face the palm's way
            assert n @ palm_normal > 0.99
        else:  # the real thumb's pads face the fingers at zero (its flexion moves it there)
            assert n @ (data.site_xpos[model.site(hand.fingertip_sites[1]).id] - thumb_tip) > 0
        # On the link's surface: just inside along the normal is inside, just outside is not.
        geoms = np.flatnonzero(model.geom_bodyid == model.site_bodyid[s])
        assert _inside(model, data, geoms, p - 1e-3 * n)
        assert not _inside(model, data, geoms, p + 1e-3 * n)
        # Nothing else of the hand covers it.
        others = np.setdiff1d(idx.hand_geoms, geoms)
        assert not _inside(model, data, others, p + 1e-3 * n)


def test_left_hand_mirrors_right():
    spec = base_spec()
    world = spec.worldbody
    rbody = world.add_body(name="rmount")
    lbody = world.add_body(name="lmount")
    r = build_hand(spec, rbody, HandConfig(), side="right", prefix="r_")
    lh = build_hand(spec, lbody, HandConfig(), side="left", prefix="l_")
    model = spec.compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    q = rng.uniform(-0.3, 0.8, 16)
    for names, qq in ((r, q), (lh, q)):
        for j, v in zip(names.joints, qq, strict=True):
            data.qpos[model.joint(j).qposadr] = v
    mujoco.mj_forward(model, data)
    for a, b in zip(r.keypoint_sites, lh.keypoint_sites, strict=True):
        pa, pb = data.site_xpos[model.site(a).id], data.site_xpos[model.site(b).id]
        assert np.allclose(pa * [1, -1, 1], pb, atol=1e-9)


def test_ik_reaches_random_reachable_targets(robot):
    model, idx, _ = robot
    ik = DiffIK(model, idx)
    rng = np.random.default_rng(0)
    home = np.array(XARM7_HOME)
    for _ in range(40):
        q_goal = np.clip(home + rng.uniform(-0.5, 0.5, 7), idx.arm_range[:, 0], idx.arm_range[:, 1])
        pos, mat = ik.flange_pose(q_goal)
        q, _ = ik.solve(home, pos, mat)
        p2, m2 = ik.flange_pose(q)
        assert np.linalg.norm(p2 - pos) < 2e-3
        cos = np.clip((np.trace(m2.T @ mat) - 1) / 2, -1, 1)
        assert np.degrees(np.arccos(cos)) < 1.0
        assert np.all(q >= idx.arm_range[:, 0]) and np.all(q <= idx.arm_range[:, 1])


def test_ik_respects_joint_limits_for_unreachable_targets(robot):
    model, idx, _ = robot
    ik = DiffIK(model, idx)
    q, err = ik.solve(np.array(XARM7_HOME), np.array([3.0, 0.0, 0.3]), np.eye(3), iters=100)
    assert np.all(q >= idx.arm_range[:, 0]) and np.all(q <= idx.arm_range[:, 1])
    assert np.linalg.norm(err[:3]) > 1.0  # it reports that it did not get there


def _reads(data, idx) -> dict[str, np.ndarray]:
    """What the controller reads from the task's sensors, taken straight from MjData."""
    return {
        "flange_pos": data.site_xpos[idx.flange_site][None].copy(),
        "flange_axes": data.site_xmat[idx.flange_site].reshape(3, 3).T[None].copy(),
        "arm_q": data.qpos[idx.arm_qpos][None].copy(),
        "arm_joint_pos": data.xanchor[idx.arm_joints][None].copy(),
        "arm_joint_axis": data.xaxis[idx.arm_joints][None].copy(),
    }


def test_flange_jacobian_matches_mujoco(robot):
    model, idx, _ = robot
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        data.qpos[idx.arm_qpos] = rng.uniform(idx.arm_range[:, 0], idx.arm_range[:, 1])
        mujoco.mj_forward(model, data)
        jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jp, jr, idx.flange_site)
        r = _reads(data, idx)
        jac = flange_jacobian(r["flange_pos"], r["arm_joint_pos"], r["arm_joint_axis"])
        assert np.allclose(jac[0], np.vstack([jp, jr])[:, idx.arm_dof], atol=1e-10)


def test_simulated_jacobian_sensors_match_mujoco():
    from pipeline.sim.batch import BatchedSim

    sim = BatchedSim("retrieval", num_envs=2, seed=0, threads=1)
    sim.reset()
    sim.step(torch.rand(2, sim.task.action_dim) * 2 - 1)
    reads = sim.task.sensors(sim.buf["sensors"], sim.controller.sensor_keys)
    idx = sim.task.robot
    for i, d in enumerate(sim.datas):
        # Sensors hold the last forward pass (before its integration), like MjData's frames;
        # qpos has moved on since, so arm_q is not compared here.
        expect = _reads(d, idx)
        for k in ("flange_pos", "flange_axes", "arm_joint_pos", "arm_joint_axis"):
            assert np.allclose(reads[k][i], expect[k][0], atol=1e-9), k
    sim.close()


def _step(model, data, ctrl, action, substeps=20):
    buf = _reads(data, ctrl.index)
    data.ctrl[:] = ctrl.compute(buf, action[None])[0]
    mujoco.mj_step(model, data, nstep=substeps)


def test_delta_pose_action_moves_the_flange(robot):
    model, idx, _ = robot
    data = mujoco.MjData(model)
    data.qpos[idx.arm_qpos] = XARM7_HOME
    data.ctrl[idx.arm_act] = XARM7_HOME
    mujoco.mj_forward(model, data)
    ctrl = ArmHandController(model, idx, 1)
    ctrl.reset_copy(0, data)
    start = data.site_xpos[idx.flange_site].copy()
    start_mat = data.site_xmat[idx.flange_site].reshape(3, 3).copy()
    action = np.zeros(22)
    action[0] = 1.0  # +x at full scale for 10 control steps
    for k in range(15):
        if k == 10:
            action[:] = 0.0  # then hold: the servos settle on the commanded pose
        _step(model, data, ctrl, action)
    moved = data.site_xpos[idx.flange_site] - start
    expected = 10 * ctrl.cfg.pos_scale
    assert moved[0] == pytest.approx(expected, abs=0.02)
    assert abs(moved[1]) < 0.01 and abs(moved[2]) < 0.015
    assert np.linalg.norm(data.site_xpos[idx.flange_site] - ctrl.target_pos[0]) < 0.005
    # Orientation held while translating.
    rot = data.site_xmat[idx.flange_site].reshape(3, 3)
    assert np.degrees(np.arccos(np.clip((np.trace(rot.T @ start_mat) - 1) / 2, -1, 1))) < 2.0
    # Hand deltas accumulate on the targets and stay inside the joint range.
    action[:] = 0
    action[6:] = 1.0
    for _ in range(40):
        _step(model, data, ctrl, action, substeps=1)
    assert np.allclose(data.ctrl[idx.hand_act], idx.hand_range[:, 1])


def test_batched_rotation_helpers_match_the_single_ones():
    from pipeline.sim.ik import (
        mat_to_rotvec,
        mat_to_rotvec_batch,
        rotvec_to_mat,
        rotvec_to_mat_batch,
    )

    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 3))
    v[:5] *= 1e-9  # near zero
    v[5:10] *= (np.pi - 1e-7) / np.linalg.norm(v[5:10], axis=1, keepdims=True)  # near pi
    mats = rotvec_to_mat_batch(v)
    for k in range(50):
        assert np.allclose(mats[k], rotvec_to_mat(v[k]), atol=1e-9)
    back = mat_to_rotvec_batch(mats)
    assert np.allclose(rotvec_to_mat_batch(back), mats, atol=1e-6)
    for k in range(10, 50):
        assert np.allclose(back[k], mat_to_rotvec(mats[k]), atol=1e-6)


def test_hand_only_controller_maps_to_joint_range(robot):
    model, idx, _ = robot
    c = HandOnlyController(model, idx, 1)
    lo = c.compute({}, -np.ones((1, 16)))[0, idx.hand_act]
    assert np.allclose(lo, idx.hand_range[:, 0])
    hi = c.compute({}, np.ones((1, 16)))[0, idx.hand_act]
    assert np.allclose(hi, idx.hand_range[:, 1])
    # Out of range clips to the ends, NaN counts as 0 (the middle), the input is left alone.
    a = np.full((1, 16), 5.0)
    a[0, ::2] = np.nan
    mid = idx.hand_range.mean(axis=1)
    out = c.compute({}, a)[0, idx.hand_act]
    assert np.allclose(out[::2], mid[::2]) and np.allclose(out[1::2], idx.hand_range[1::2, 1])
    assert np.isnan(a[0, ::2]).all() and (a[0, 1::2] == 5.0).all()


def test_builders_refuse_degree_specs():
    spec = mujoco.MjSpec()
    with pytest.raises(ValueError, match="radians"):
        build_arm(spec, ArmConfig())
