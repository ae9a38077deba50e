"""The LEAP hand on an xArm7, built with MjSpec from their published parameters.

Both robots are data (`pipeline.sim.robot_params`, from the reference models in
`robot_parameters.md`); the builders here turn the tables into bodies, joints, collision geoms,
inertials and actuators, and `tests/sim/test_robot_fidelity.py` holds the result to reference
figures (fingertip positions, joint axes, masses).

Frames. Arm: the vendor's modified D-H table (xArm 7 user manual), one body per joint, hinge
about the body's z axis. Hand: every body keeps the reference's frame, every joint turns about
its body's -z axis, so the tables apply unchanged. The palm body is placed on the flange by
`HandConfig.mount_*`; the default mount puts the wrist end of the palm on the flange with the
fingers along the flange's +z and the palmar (grasping) side facing the flange's +x (index on
+y for a right hand). A left hand is the mirror image of the right one through the flange's
x-z plane.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import mujoco
import numpy as np

from pipeline.sim.robot_params import (
    LEAP_EXCLUDES,
    LEAP_FINGER_JOINTS,
    LEAP_FINGERS,
    LEAP_LINKS,
    LEAP_PALM_INERTIAL,
    LEAP_RANGES,
    LEAP_THUMB_JOINTS,
    LEAP_THUMB_TIP_HULL_MM,
    LEAP_TIP_HULL_MM,
    LEAP_TIP_SITE,
    XARM7_DAMPING,
    XARM7_FORCE,
    XARM7_FRICTIONLOSS,
    XARM7_INERTIALS,
    XARM7_KP,
    XARM7_KV,
    leap_boxes,
)

Side = Literal["right", "left"]

FINGERS: tuple[str, ...] = LEAP_FINGERS
FINGER_JOINTS: tuple[str, ...] = LEAP_FINGER_JOINTS
THUMB_JOINTS: tuple[str, ...] = LEAP_THUMB_JOINTS
FINGER_RANGES: dict[str, tuple[float, float]] = {j: LEAP_RANGES[j] for j in FINGER_JOINTS}
THUMB_RANGES: dict[str, tuple[float, float]] = {j: LEAP_RANGES[j] for j in THUMB_JOINTS}
# Links that carry a palmar keypoint, per finger: the authors' 12 (LEAP URDF "pip", "dip",
# "fingertip" links of each finger, i.e. our proximal, middle and distal links).
KEYPOINT_LINKS: tuple[str, ...] = ("proximal", "middle", "distal")

# xArm 7 modified D-H rows (alpha_{i-1} rad, a_{i-1} m, d_i m), from the vendor's manual.
XARM7_MDH: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.0, 0.267),
    (-np.pi / 2, 0.0, 0.0),
    (np.pi / 2, 0.0, 0.293),
    (np.pi / 2, 0.0525, 0.0),
    (np.pi / 2, 0.0775, 0.3425),
    (np.pi / 2, 0.0, 0.0),
    (-np.pi / 2, 0.076, 0.097),
)
XARM7_LIMITS: tuple[tuple[float, float], ...] = (
    (-2 * np.pi, 2 * np.pi),
    (-2.059, 2.0944),
    (-2 * np.pi, 2 * np.pi),
    (-0.19198, 3.927),
    (-2 * np.pi, 2 * np.pi),
    (-1.69297, np.pi),
    (-2 * np.pi, 2 * np.pi),
)
XARM7_HOME: tuple[float, ...] = (0.0, -0.247, 0.0, 0.909, 0.0, 1.156, 0.0)

# Collision bits: the scene collides with everything; the robot's geoms collide with the scene
# but not with each other; with HandConfig.self_collision the hand's links also carry HAND_BIT
# and touch each other (never the arm). Visual-only arm links use contype 0.
# MuJoCo integrators by the names task configs use (`TaskConfig.integrator`).
INTEGRATORS = {
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
}

SCENE_BIT = 1
ROBOT_BIT = 2
HAND_BIT = 4

# Default mount: the reference palm frame has the fingers along +x and the palmar side at -z;
# turned -90 deg about y, the fingers point along the flange's +z and the palm faces +x. The
# offset puts the centre of the palm's wrist-end face (reference palm frame (-0.100, -0.0224,
# -0.0115): the wrist edge, the middle finger's line, mid-thickness) on the flange.
_MOUNT_QUAT = (float(np.sqrt(0.5)), 0.0, -float(np.sqrt(0.5)), 0.0)
_MOUNT_POS = (-0.0115, 0.0224, 0.100)


@dataclass(frozen=True)
class HandConfig:
    """Physical parameters of the LEAP hand: the reference's unless a comment says otherwise."""

    kp: float = 3.0  # position gain of the reference model (N m / rad)
    kv: float = 0.01  # actuator velocity gain of the reference model (N m s / rad)
    torque_limit: float = 0.95  # URDF effort limit (N m); the servos' current limit is lower
    joint_damping: float = 0.03  # N m s / rad, reference
    frictionloss: float = 0.001  # N m, reference
    # Not in the reference (URDFs carry none): the XL330's reflected rotor inertia through its
    # 288:1 gearbox, as public MuJoCo LEAP models use. Without it a distal link (16 g) under
    # kp 3 oscillates at ~450 rad/s, beyond what a 5 ms step integrates stably.
    armature: float = 0.0015
    # Sliding friction of every hand geom. The reference uses 0.2 (0.5 on the tips) with its
    # very stiff contacts; our tasks' contact model (soft default solref, elliptic cones) was
    # tuned with rubbery pads at 1.0.
    friction: float = 1.0
    # The palm body's frame in the flange frame (see the module docstring).
    mount_pos: tuple[float, float, float] = _MOUNT_POS
    mount_quat: tuple[float, float, float, float] = _MOUNT_QUAT
    # Contacts between the hand's own links (with the reference's exclusions). Off by default:
    # the tasks were built and timed without them.
    self_collision: bool = False


@dataclass(frozen=True)
class ArmConfig:
    """Physical parameters of the xArm7: the reference's gains, damping and inertials."""

    kp: tuple[float, ...] = XARM7_KP
    kv: tuple[float, ...] = XARM7_KV
    torque_limit: tuple[float, ...] = XARM7_FORCE
    damping: tuple[float, ...] = XARM7_DAMPING
    frictionloss: float = XARM7_FRICTIONLOSS
    # Not published: harmonic-drive reflected rotor inertia, order of magnitude. It keeps the
    # wrist servos (kp 800 on the hand's small inertia) stable at a 5 ms step.
    armature: float = 0.1
    link_radius: float = 0.045  # collision capsules along the D-H segments
    collide_from_link: int = 5  # links before this one cannot reach the workspace: no contacts


@dataclass
class HandNames:
    """Names of one hand's elements inside the compiled model (prefix included)."""

    prefix: str
    side: Side
    root_body: str
    joints: list[str] = field(default_factory=list)  # 16, LEAP motor order
    actuators: list[str] = field(default_factory=list)  # 16, same order as joints
    link_bodies: list[str] = field(default_factory=list)  # palm + every finger link
    fingertip_bodies: list[str] = field(default_factory=list)  # 4 distal links, FINGERS order
    fingertip_sites: list[str] = field(default_factory=list)  # 4 tip points, FINGERS order
    keypoint_sites: list[str] = field(default_factory=list)  # L palmar keypoints
    keypoint_finger: list[int] = field(default_factory=list)  # (L,) finger index per keypoint
    keypoint_normals: list[tuple[float, float, float]] = field(default_factory=list)  # site frame
    ref_bodies: dict[str, str] = field(default_factory=dict)  # reference body name -> ours


@dataclass
class ArmNames:
    """Names of the arm's elements inside the compiled model."""

    joints: list[str] = field(default_factory=list)
    # Each joint's body; the joint sits at the body's origin and turns about its z axis, so the
    # body frame gives the joint's anchor and axis (the flange Jacobian is read from them).
    links: list[str] = field(default_factory=list)
    actuators: list[str] = field(default_factory=list)
    base_body: str = "xarm_base"
    flange_body: str = "xarm_link7"
    flange_site: str = "flange"


def _quat_x(angle: float) -> list[float]:
    return [float(np.cos(angle / 2)), float(np.sin(angle / 2)), 0.0, 0.0]


def _quat_z_to(direction: np.ndarray) -> list[float]:
    """Quaternion rotating +z onto `direction` (so a site's z axis is its normal)."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, d))
    if c > 1 - 1e-9:
        return [1.0, 0.0, 0.0, 0.0]
    if c < -1 + 1e-9:
        return [0.0, 1.0, 0.0, 0.0]
    axis = np.cross(z, d)
    axis /= np.linalg.norm(axis)
    half = np.arccos(c) / 2
    return [float(np.cos(half)), *(axis * np.sin(half)).tolist()]


def _set_inertial(body: mujoco.MjsBody, mass: float, com, inertia, iquat) -> None:
    body.mass = mass
    body.ipos = list(com)
    body.inertia = list(inertia)
    body.iquat = list(iquat)
    body.explicitinertial = True  # the geoms only collide; they add no mass


def build_arm(
    spec: mujoco.MjSpec,
    cfg: ArmConfig,
    base_pos=(0.0, 0.0, 0.0),
    prefix: str = "",
    base_quat=(1.0, 0.0, 0.0, 0.0),
) -> ArmNames:
    """Add the xArm7 to `spec.worldbody`; returns its element names (each with `prefix`: two
    arms in one scene need different ones)."""
    if spec.compiler.degree:
        raise ValueError("build_arm expects a spec in radians: set spec.compiler.degree = False")
    names = ArmNames(
        base_body=f"{prefix}xarm_base",
        flange_body=f"{prefix}xarm_link7",
        flange_site=f"{prefix}flange",
    )
    parent = spec.worldbody.add_body(name=names.base_body, pos=list(base_pos), quat=list(base_quat))
    _set_inertial(parent, *XARM7_INERTIALS[0])
    parent.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.06, 0.06, 0],
        pos=[0, 0, 0.06],
        contype=0,
        conaffinity=0,
        rgba=[0.85, 0.85, 0.85, 1],
        group=1,
    )
    rows = list(XARM7_MDH)
    for i, (alpha, a, d) in enumerate(rows):
        # Modified D-H: T = RotX(alpha) TransX(a) RotZ(q) TransZ(d); RotZ(q) is the joint.
        pos = [a, -d * np.sin(alpha), d * np.cos(alpha)]
        body = parent.add_body(name=f"{prefix}xarm_link{i + 1}", pos=pos, quat=_quat_x(alpha))
        _set_inertial(body, *XARM7_INERTIALS[i + 1])
        body.gravcomp = 1.0  # the vendor controller compensates gravity
        joint = body.add_joint(
            name=f"{prefix}xarm_joint{i + 1}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0, 0, 1],
            range=list(XARM7_LIMITS[i]),
            damping=cfg.damping[i],
            frictionloss=cfg.frictionloss,
            armature=cfg.armature,
        )
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        names.joints.append(joint.name)
        names.links.append(body.name)
        # A capsule from this joint's origin to the next one's draws the link.
        if i + 1 < len(rows):
            na, naa, nd = rows[i + 1]
            end = np.array([naa, -nd * np.sin(na), nd * np.cos(na)])
        else:
            end = np.array([0.0, 0.0, 0.0])
        collide = i + 1 >= cfg.collide_from_link
        geom_kw = dict(
            contype=ROBOT_BIT if collide else 0,
            conaffinity=SCENE_BIT if collide else 0,
            rgba=[0.9, 0.9, 0.92, 1],
            group=1 if not collide else 0,
        )
        if np.linalg.norm(end) > 1e-6:
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                fromto=[0, 0, 0, *end.tolist()],
                size=[cfg.link_radius, 0, 0],
                **geom_kw,
            )
        else:
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[cfg.link_radius, 0, 0], **geom_kw
            )
        act = spec.add_actuator(name=f"{prefix}xarm_act{i + 1}", target=joint.name)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=cfg.kp[i], kv=cfg.kv[i])
        act.ctrlrange = list(XARM7_LIMITS[i])
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-cfg.torque_limit[i], cfg.torque_limit[i]]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        names.actuators.append(act.name)
        parent = body
    parent.add_site(name=names.flange_site, pos=[0, 0, 0], size=[0.01, 0, 0], group=3)
    return names


class _Mirror:
    """Maps the right hand's local coordinates to the left hand's (reflection of y)."""

    def __init__(self, side: Side):
        self.left = side == "left"

    def p(self, v) -> list[float]:  # points and polar vectors
        x, y, z = (float(c) for c in v)
        return [x, -y, z] if self.left else [x, y, z]

    def axis(self, v) -> list[float]:  # rotation axes (pseudovectors): det(M) M v
        x, y, z = (float(c) for c in v)
        return [-x, y, -z] if self.left else [x, y, z]

    def q(self, quat) -> list[float]:  # rotations R -> M R M
        w, x, y, z = (float(c) for c in quat)
        return [w, -x, y, -z] if self.left else [w, x, y, z]


def _add_leap_links(
    spec: mujoco.MjSpec,
    parent: mujoco.MjsBody,
    cfg: HandConfig,
    side: Side,
    prefix: str,
    names: HandNames,
) -> dict[str, mujoco.MjsBody]:
    """Palm and finger bodies, joints, inertials and collision geoms; returns bodies by ref name."""
    mir = _Mirror(side)
    hand_bit = HAND_BIT if cfg.self_collision else 0
    geom_kw = dict(
        contype=ROBOT_BIT | hand_bit,
        conaffinity=SCENE_BIT | hand_bit,
        friction=[cfg.friction, 0.005, 0.0001],
    )

    def add_boxes(body, boxes, rgba, name: str = "") -> None:
        for k, box in enumerate(boxes):
            half, pos = box[0], box[1]
            quat = box[2] if len(box) > 2 else (1.0, 0.0, 0.0, 0.0)
            body.add_geom(
                name=f"{name}{k}" if name else "",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=list(half),
                pos=mir.p(pos),
                quat=mir.q(quat),
                rgba=rgba,
                **geom_kw,
            )

    palm = parent.add_body(
        name=names.root_body, pos=mir.p(cfg.mount_pos), quat=mir.q(cfg.mount_quat)
    )
    mass, com, inertia, iquat = LEAP_PALM_INERTIAL
    _set_inertial(palm, mass, mir.p(com), inertia, mir.q(iquat))
    palm.gravcomp = 1.0  # the arm controller carries the hand (told its payload on the real arm)
    # Named: tasks read the object's contact with the palm (in-hand's gate).
    add_boxes(palm, leap_boxes(None, "palm"), [0.2, 0.2, 0.22, 1], name=f"{prefix}palm_box")
    # The middle of the palmar face, for users and pictures.
    palm.add_site(name=f"{prefix}palm_center", pos=mir.p((-0.05, -0.0224, -0.035)), size=[0.005])
    names.link_bodies.append(palm.name)
    bodies = {"palm": palm}
    names.ref_bodies["palm"] = palm.name
    for finger in FINGERS:
        for lp in LEAP_LINKS[finger]:
            body = bodies[lp.parent].add_body(
                name=f"{prefix}{finger}_{lp.link}", pos=mir.p(lp.pos), quat=mir.q(lp.quat)
            )
            _set_inertial(body, lp.mass, mir.p(lp.com), lp.inertia, mir.q(lp.iquat))
            j = body.add_joint(
                name=f"{prefix}{finger}_{lp.joint}",
                type=mujoco.mjtJoint.mjJNT_HINGE,
                axis=mir.axis((0.0, 0.0, -1.0)),
                range=list(LEAP_RANGES[lp.joint]),
                damping=cfg.joint_damping,
                frictionloss=cfg.frictionloss,
                armature=cfg.armature,
            )
            j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            bodies[lp.ref] = body
            names.ref_bodies[lp.ref] = body.name
            names.link_bodies.append(body.name)
            dark = lp.link == "base" or (finger == "thumb" and lp.link == "proximal")
            rgba = [0.25, 0.25, 0.27, 1] if dark else [0.92, 0.92, 0.92, 1]
            add_boxes(body, leap_boxes(finger, lp.link), rgba)
        distal = bodies[LEAP_LINKS[finger][-1].ref]
        hull = LEAP_THUMB_TIP_HULL_MM if finger == "thumb" else LEAP_TIP_HULL_MM
        mesh = spec.add_mesh(
            name=f"{prefix}{finger}_pad",
            uservert=np.array([mir.p(v) for v in hull], dtype=float).ravel() * 1e-3,
        )
        distal.add_geom(
            name=f"{prefix}{finger}_pad",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=mesh.name,
            rgba=[1.0, 1.0, 1.0, 1],
            **geom_kw,
        )
        tip = distal.add_site(
            name=f"{prefix}{finger}_tip", pos=mir.p(LEAP_TIP_SITE[finger]), size=[0.004]
        )
        names.fingertip_bodies.append(distal.name)
        names.fingertip_sites.append(tip.name)
    for finger in FINGERS:
        joints = THUMB_JOINTS if finger == "thumb" else FINGER_JOINTS
        names.joints.extend(f"{prefix}{finger}_{j}" for j in joints)  # motor order
    for a, b in LEAP_EXCLUDES:
        spec.add_exclude(bodyname1=bodies[a].name, bodyname2=bodies[b].name)
    return bodies


def _ray_to_body(model, data, geoms, start, direction) -> np.ndarray | None:
    """First point where a ray meets any of `geoms`, or None."""
    best = np.inf
    for g in geoms:
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            dist = mujoco.mj_rayMesh(model, data, g, start, direction)
        else:
            dist = mujoco.mju_rayGeom(
                data.geom_xpos[g],
                data.geom_xmat[g],
                model.geom_size[g],
                start,
                direction,
                int(model.geom_type[g]),
            )
        if 0 <= dist < best:
            best = dist
    return None if not np.isfinite(best) else start + best * direction


@lru_cache(maxsize=1)
def _keypoint_frames() -> tuple[tuple[str, str, tuple[float, ...], tuple[float, ...]], ...]:
    """Right-hand palmar keypoints: (finger, link, position, outward normal) in the link frame.

    Derived from the link geometry once: a finger's palmar direction is where its last joint's
    flexion moves the fingertip (at the zero pose); each keypoint is where a ray along minus
    that direction, aimed at the centre of the link's geoms, first meets the link's surface.
    """
    spec = base_spec()
    names = HandNames(prefix="", side="right", root_body="palm")
    _add_leap_links(spec, spec.worldbody, HandConfig(mount_pos=(0, 0, 0)), "right", "", names)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    out = []
    for fi, finger in enumerate(FINGERS):
        distal = model.body(names.fingertip_bodies[fi]).id
        joint = model.body_jntadr[distal]
        tip = data.site_xpos[model.site(names.fingertip_sites[fi]).id]
        normal = np.cross(data.xaxis[joint], tip - data.xanchor[joint])
        normal /= np.linalg.norm(normal)
        for link in KEYPOINT_LINKS:
            b = model.body(f"{finger}_{link}").id
            geoms = np.flatnonzero(model.geom_bodyid == b)
            # Aim at the pad mesh's centre on the distal link; elsewhere at each geom's centre,
            # keeping the most palmar surface point found.
            mesh = [g for g in geoms if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
            aims = data.geom_xpos[mesh[:1] if mesh else geoms]
            hits = [_ray_to_body(model, data, geoms, a + 0.05 * normal, -normal) for a in aims]
            hits = [h for h in hits if h is not None]
            if not hits:
                raise RuntimeError(f"no palmar surface found on the {finger} {link} link")
            point = max(hits, key=lambda h: float(h @ normal))
            rot = data.xmat[b].reshape(3, 3)
            local = rot.T @ (point - data.xpos[b])
            out.append((finger, link, tuple(local.tolist()), tuple((rot.T @ normal).tolist())))
    return tuple(out)


def build_hand(
    spec: mujoco.MjSpec,
    parent: mujoco.MjsBody,
    cfg: HandConfig,
    side: Side = "right",
    prefix: str = "rh_",
) -> HandNames:
    """Add a LEAP hand under `parent` (e.g. the arm flange); returns its element names."""
    if spec.compiler.degree:
        raise ValueError("build_hand expects a spec in radians: set spec.compiler.degree = False")
    names = HandNames(prefix=prefix, side=side, root_body=f"{prefix}palm")
    _add_leap_links(spec, parent, cfg, side, prefix, names)
    mir = _Mirror(side)
    for finger, link, pos, normal in _keypoint_frames():
        body = spec.body(f"{prefix}{finger}_{link}")
        site = body.add_site(
            name=f"{body.name}_kp",
            pos=mir.p(pos),
            quat=_quat_z_to(np.array(mir.p(normal))),
            size=[0.004, 0, 0],
            rgba=[1, 0.1, 0.1, 1],
            group=2,
        )
        names.keypoint_sites.append(site.name)
        names.keypoint_finger.append(FINGERS.index(finger))
        names.keypoint_normals.append((0.0, 0.0, 1.0))
    for jname in names.joints:
        act = spec.add_actuator(name=f"{jname}_act", target=jname)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=cfg.kp, kv=cfg.kv)
        act.ctrlrange = list(LEAP_RANGES[jname.removeprefix(prefix).split("_", 1)[1]])
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-cfg.torque_limit, cfg.torque_limit]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        names.actuators.append(act.name)
    return names


@dataclass
class RobotIndex:
    """Compiled-model addresses of the robot, for fast numpy reads of MjData."""

    arm_joints: np.ndarray  # (7,) joint ids
    arm_qpos: np.ndarray  # (7,) qpos addresses
    arm_dof: np.ndarray  # (7,) dof addresses
    arm_act: np.ndarray  # (7,) actuator ids
    hand_qpos: np.ndarray  # (16,)
    hand_dof: np.ndarray  # (16,)
    hand_act: np.ndarray  # (16,)
    arm_range: np.ndarray  # (7, 2)
    hand_range: np.ndarray  # (16, 2)
    flange_site: int
    palm_body: int
    fingertip_bodies: np.ndarray  # (4,)
    link_bodies: np.ndarray  # (B,) palm + finger links, for binary tactile
    keypoint_sites: np.ndarray  # (L,)
    keypoint_bodies: np.ndarray  # (L,) body carrying each keypoint
    keypoint_finger: np.ndarray  # (L,) finger index per keypoint
    hand_geoms: np.ndarray  # geoms belonging to the hand
    geom_link: np.ndarray  # (ngeom,) index into link_bodies of each geom, -1 if not a hand link

    @staticmethod
    def build(model: mujoco.MjModel, arm: ArmNames, hand: HandNames) -> RobotIndex:
        """Resolve names to ids once, after compiling."""

        def jid(n: str) -> int:
            return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)

        def aid(n: str) -> int:
            return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n)

        def bid(n: str) -> int:
            return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)

        def sid(n: str) -> int:
            return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n)

        arm_j = np.array([jid(n) for n in arm.joints])
        hand_j = np.array([jid(n) for n in hand.joints])
        link_bodies = np.array([bid(n) for n in hand.link_bodies])
        kp_sites = np.array([sid(n) for n in hand.keypoint_sites])
        geom_link = np.full(model.ngeom, -1, dtype=np.int64)
        for li, b in enumerate(link_bodies):
            geom_link[model.geom_bodyid == b] = li
        return RobotIndex(
            arm_joints=arm_j,
            arm_qpos=model.jnt_qposadr[arm_j].copy(),
            arm_dof=model.jnt_dofadr[arm_j].copy(),
            arm_act=np.array([aid(n) for n in arm.actuators]),
            hand_qpos=model.jnt_qposadr[hand_j].copy(),
            hand_dof=model.jnt_dofadr[hand_j].copy(),
            hand_act=np.array([aid(n) for n in hand.actuators]),
            arm_range=model.jnt_range[arm_j].copy(),
            hand_range=model.jnt_range[hand_j].copy(),
            flange_site=sid(arm.flange_site),
            palm_body=bid(hand.root_body),
            fingertip_bodies=np.array([bid(n) for n in hand.fingertip_bodies]),
            link_bodies=link_bodies,
            keypoint_sites=kp_sites,
            keypoint_bodies=model.site_bodyid[kp_sites].copy(),
            keypoint_finger=np.array(hand.keypoint_finger),
            hand_geoms=np.flatnonzero(geom_link >= 0),
            geom_link=geom_link,
        )

    @property
    def num_keypoints(self) -> int:
        return len(self.keypoint_sites)

    @property
    def num_fingers(self) -> int:
        return int(self.keypoint_finger.max()) + 1


def base_spec(
    timestep: float = 0.005,
    cone: str = "elliptic",
    impratio: float = 5.0,
    iterations: int = 100,
    integrator: str = "implicitfast",
    ls_iterations: int = 50,
    tolerance: float = 1e-8,
) -> mujoco.MjSpec:
    """An empty scene with the solver options every task shares (`TaskConfig.physics`)."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False  # every angle in this package is in radians
    spec.option.timestep = timestep
    # implicitfast integrates joint damping implicitly: stiff position servos stay stable at 5 ms;
    # implicit also takes the Coriolis terms' derivative (a light object set spinning stays
    # stable: issue 15's retrieval measurements).
    spec.option.integrator = INTEGRATORS[integrator]
    # Elliptic: no pyramid bias in sliding contacts.
    spec.option.cone = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC,
                        "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}[cone]  # fmt: skip
    spec.option.impratio = impratio  # 5: stiffer friction, less creep of grasped objects
    spec.option.iterations = iterations
    spec.option.ls_iterations = ls_iterations
    spec.option.tolerance = tolerance
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    spec.worldbody.add_light(pos=[0.5, -0.5, 1.5], dir=[-0.3, 0.3, -1], diffuse=[0.8, 0.8, 0.8])
    spec.worldbody.add_light(pos=[-0.5, 0.5, 2.0], dir=[0.2, -0.2, -1], diffuse=[0.4, 0.4, 0.4])
    return spec


def hand_payload(cfg: HandConfig | None = None, side: Side = "right") -> tuple[float, np.ndarray]:
    """The mounted hand as the arm's payload: mass (kg) and centre of mass (m, flange frame).

    At the hand's zero pose, from the same model the tasks simulate: what the real arm must be
    told (xArm `set_tcp_load`) so that its gravity compensation carries the hand.
    """
    spec = base_spec()
    flange = spec.worldbody.add_body(name="flange")
    build_hand(spec, flange, cfg or HandConfig(), side=side, prefix="")
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    b = model.body("flange").id
    return float(model.body_subtreemass[b]), data.subtree_com[b].copy()


def add_robot(
    spec: mujoco.MjSpec,
    arm_cfg: ArmConfig | None = None,
    hand_cfg: HandConfig | None = None,
    side: Side = "right",
    base_pos=(0.0, 0.0, 0.0),
    arm_prefix: str = "",
    base_quat=(1.0, 0.0, 0.0, 0.0),
) -> tuple[ArmNames, HandNames]:
    """Add the arm with a hand on its flange to `spec` (a right hand's names start with
    "rh_", a left one's with "lh_"; the arm's with `arm_prefix`)."""
    arm = build_arm(spec, arm_cfg or ArmConfig(), base_pos=base_pos, prefix=arm_prefix,
                    base_quat=base_quat)  # fmt: skip
    flange = spec.body(arm.flange_body)
    prefix = "rh_" if side == "right" else "lh_"
    hand = build_hand(spec, flange, hand_cfg or HandConfig(), side=side, prefix=prefix)
    # The wrist capsule sits inside the palm's root: they never collide.
    spec.add_exclude(bodyname1=arm.flange_body, bodyname2=hand.root_body)
    spec.add_exclude(bodyname1=f"{arm_prefix}xarm_link6", bodyname2=hand.root_body)
    return arm, hand
