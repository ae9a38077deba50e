"""The simulated robot is the real one: the LEAP hand and xArm7 against their published models.

Reference values live here and in `leap_reference_fk.json` beside this file, not in the builder's
tables: the fingertip positions and joint axes were computed once by forward kinematics of the
published LEAP right-hand model (MuJoCo Menagerie `leap_hand/right_hand.xml`, the official
URDF's conversion; body chain as in `shared/reference/robot_parameters.md`) at the zero pose and
at 20 random configurations (seed 14, uniform in the LEAP API's joint limits). Masses, gains and
damping are the figures of `robot_parameters.md`.
"""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from pipeline.sim.robot import HandConfig, RobotIndex, add_robot, base_spec, build_hand

REF = json.loads((Path(__file__).with_name("leap_reference_fk.json")).read_text())

# Reference joint name -> ours (the real hand's motor order is the same in both).
_FINGER = {"if": "index", "mf": "middle", "rf": "ring", "th": "thumb"}
_JOINT = {"rot": "mcp_side", "mcp": "mcp_flex", "pip": "pip", "dip": "dip"}
_THUMB = {"cmc": "rot", "axl": "twist", "mcp": "mcp", "ipl": "ip"}

# robot_parameters.md: LEAP body masses (kg) and the total.
LEAP_BODY_MASS = {
    "palm": 0.237,
    **{f"{p}_{b}": m for p in ("if", "mf", "rf") for b, m in
       (("bs", 0.044), ("px", 0.032), ("md", 0.037), ("ds", 0.016))},
    "th_mp": 0.032, "th_bs": 0.003, "th_px": 0.038, "th_ds": 0.049,
}  # fmt: skip
LEAP_TOTAL_MASS = 0.746
# robot_parameters.md: xArm7 masses, base to link 7 (kg); servos kp / kv, force range (N m),
# joint damping.
XARM_MASS = (0.886, 2.382, 1.869, 1.638, 1.727, 1.320, 1.325, 0.170)
XARM_KP = (1500, 1500, 1000, 1000, 1000, 800, 800)
XARM_KV = (150, 150, 100, 100, 100, 80, 80)
XARM_FORCE = (50, 50, 30, 30, 30, 20, 20)
XARM_DAMPING = (10, 10, 5, 5, 5, 2, 2)


def _ours(ref_joint: str, prefix: str = "rh_") -> str:
    p, j = ref_joint.split("_")
    return f"{prefix}{_FINGER[p]}_{(_THUMB if p == 'th' else _JOINT)[j]}"


@pytest.fixture(scope="module")
def robot():
    spec = base_spec()
    arm, hand = add_robot(spec)
    model = spec.compile()
    return model, RobotIndex.build(model, arm, hand), arm, hand


def _palm_frame(model, data, hand):
    b = model.body(hand.root_body).id
    return data.xmat[b].reshape(3, 3), data.xpos[b]


def test_joint_order_is_the_real_hands_motor_order(robot):
    _, _, _, hand = robot
    assert hand.joints == [_ours(j) for j in REF["motor_order"]]


def test_fingertips_and_axes_match_the_reference_at_zero_and_random_poses(robot):
    model, idx, _, hand = robot
    data = mujoco.MjData(model)
    tip_err, axis_err = [], []
    for q, tips, axes in zip(REF["configs"], REF["tips"], REF["axes"], strict=True):
        data.qpos[:] = 0
        data.qpos[idx.hand_qpos] = q  # hand.joints is the reference's motor order (test above)
        mujoco.mj_forward(model, data)
        rot, origin = _palm_frame(model, data, hand)
        for site, ref in zip(hand.fingertip_sites, tips, strict=True):
            ours = rot.T @ (data.site_xpos[model.site(site).id] - origin)
            tip_err.append(np.linalg.norm(ours - ref))
        for jname, ref in zip(hand.joints, axes, strict=True):
            ours = rot.T @ data.xaxis[model.joint(jname).id]
            cos = np.clip(ours @ np.asarray(ref) / np.linalg.norm(ref), -1, 1)
            axis_err.append(np.degrees(np.arccos(cos)))
    assert len(tip_err) == 21 * 4
    assert max(tip_err) < 2e-3, f"worst fingertip error {max(tip_err) * 1e3:.2f} mm"
    assert max(axis_err) < 1.0, f"worst joint axis error {max(axis_err):.2f} deg"


def test_side_joint_rides_on_the_flexing_link(robot):
    # The real hand flexes first: at 1.5 rad of MCP flexion its side axis has turned with the
    # finger, so a side command swings the tip a long way (49 mm for 0.5 rad in the issue).
    model, _, _, hand = robot
    data = mujoco.MjData(model)
    side, flex = (model.joint(f"rh_index_{j}").qposadr[0] for j in ("mcp_side", "mcp_flex"))
    tip = model.site(hand.fingertip_sites[0]).id
    moved = []
    for s in (0.0, 0.5):
        data.qpos[:] = 0
        data.qpos[flex], data.qpos[side] = 1.5, s
        mujoco.mj_forward(model, data)
        moved.append(data.site_xpos[tip].copy())
    assert np.linalg.norm(moved[1] - moved[0]) > 0.04


def test_masses_match_the_reference(robot):
    model, _, arm, hand = robot
    for ref, ours in hand.ref_bodies.items():
        m = model.body_mass[model.body(ours).id]
        assert m == pytest.approx(LEAP_BODY_MASS[ref], rel=0.01), ref
    total = sum(model.body_mass[model.body(b).id] for b in hand.link_bodies)
    assert total == pytest.approx(LEAP_TOTAL_MASS, rel=0.01)
    arm_bodies = [arm.base_body, *arm.links]
    for b, ref in zip(arm_bodies, XARM_MASS, strict=True):
        assert model.body_mass[model.body(b).id] == pytest.approx(ref, rel=0.01), b


def test_servo_gains_and_damping_match_the_reference(robot):
    model, idx, _, _ = robot
    kp, kv = model.actuator_gainprm[:, 0], -model.actuator_biasprm[:, 2]
    assert np.allclose(kp[idx.arm_act], XARM_KP) and np.allclose(kv[idx.arm_act], XARM_KV)
    assert np.allclose(model.actuator_forcerange[idx.arm_act, 1], XARM_FORCE)
    assert np.allclose(model.dof_damping[idx.arm_dof], XARM_DAMPING)
    assert np.allclose(model.dof_frictionloss[idx.arm_dof], 1.0)
    assert np.allclose(kp[idx.hand_act], 3.0) and np.allclose(kv[idx.hand_act], 0.01)
    assert np.allclose(model.dof_damping[idx.hand_dof], 0.03)
    assert np.allclose(model.dof_frictionloss[idx.hand_dof], 0.001)


def test_hand_servos_hold_and_track_a_pose():
    # The reference's light servos on the real link inertias stay stable at our 5 ms step and
    # settle on their targets within a few control steps when nothing touches the fingers.
    spec = base_spec()
    hand = build_hand(spec, spec.worldbody, HandConfig())
    model = spec.compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    rngs = model.jnt_range[[model.joint(j).id for j in hand.joints]]
    target = rng.uniform(rngs[:, 0], rngs[:, 1]) * 0.6
    data.ctrl[:] = target
    mujoco.mj_step(model, data, nstep=200)  # 1 s
    q = data.qpos[[model.joint(j).qposadr[0] for j in hand.joints]]
    assert np.all(np.isfinite(q))
    assert np.max(np.abs(q - target)) < 0.05


def test_left_hand_is_the_mirror_of_the_right():
    spec = base_spec()
    r = build_hand(spec, spec.worldbody.add_body(name="r"), HandConfig(), "right", "r_")
    lh = build_hand(spec, spec.worldbody.add_body(name="l"), HandConfig(), "left", "l_")
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[:] = np.random.default_rng(1).uniform(-0.3, 1.0, model.nq)
    data.qpos[16:] = data.qpos[:16]
    mujoco.mj_forward(model, data)
    right, left = r.fingertip_sites + r.keypoint_sites, lh.fingertip_sites + lh.keypoint_sites
    for a, b in zip(right, left, strict=True):
        pa, pb = data.site_xpos[model.site(a).id], data.site_xpos[model.site(b).id]
        assert np.allclose(pa * [1, -1, 1], pb, atol=1e-9)
    assert model.body_subtreemass[model.body("l").id] == pytest.approx(LEAP_TOTAL_MASS, rel=0.01)


@pytest.mark.parametrize("self_collision", [False, True])
def test_self_collision_option_touches_only_the_hands_own_links(self_collision):
    spec = base_spec()
    arm, hand = add_robot(spec, hand_cfg=HandConfig(self_collision=self_collision))
    model = spec.compile()
    data = mujoco.MjData(model)
    idx = RobotIndex.build(model, arm, hand)
    hand_bodies = set(idx.link_bodies.tolist())
    excluded = {
        frozenset((model.body(hand.ref_bodies[a]).id, model.body(hand.ref_bodies[b]).id))
        for a, b in (("palm", "if_bs"), ("palm", "th_px"), ("if_bs", "mf_bs"))
    }
    rng = np.random.default_rng(3)
    self_contacts = 0
    for _ in range(60):
        data.qpos[:] = 0
        data.qpos[idx.hand_qpos] = rng.uniform(idx.hand_range[:, 0], idx.hand_range[:, 1])
        mujoco.mj_forward(model, data)
        for c in data.contact[: data.ncon]:
            b1, b2 = model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]
            if b1 in hand_bodies or b2 in hand_bodies:
                assert b1 in hand_bodies and b2 in hand_bodies, "hand against the arm"
                assert frozenset((b1, b2)) not in excluded
                self_contacts += 1
    assert (self_contacts > 0) == self_collision
