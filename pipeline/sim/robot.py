"""LEAP-like hand on an xArm7-like arm, built with MjSpec from primitive geoms.

Frames. Arm: the vendor's modified D-H table (xArm 7 user manual), one body per joint, hinge
about the body's z axis. Hand: the palm frame has fingers pointing along +z and the palmar
(grasping) side facing +x; flexion joints turn about +y so positive angles curl a finger
towards the palm. A left hand is the mirror image of the right one through the x-z plane.

Every number here is an approximation from public specifications (FACTS.md): LEAP link lengths
about 1.5x a human hand, XL330-like servos (kp about 3, torque limit about 0.22 N m), the arm's
home configuration used by public models.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import mujoco
import numpy as np

Side = Literal["right", "left"]

FINGERS: tuple[str, ...] = ("index", "middle", "ring", "thumb")
# LEAP layout: three long fingers with (MCP side, MCP flexion, PIP, DIP) and a 4-joint thumb.
FINGER_JOINTS: tuple[str, ...] = ("mcp_side", "mcp_flex", "pip", "dip")
THUMB_JOINTS: tuple[str, ...] = ("rot", "twist", "mcp", "ip")

# Joint ranges (rad) of the public LEAP description, rounded.
FINGER_RANGES: dict[str, tuple[float, float]] = {
    "mcp_side": (-1.05, 1.05),
    "mcp_flex": (-0.31, 2.23),
    "pip": (-0.51, 1.89),
    "dip": (-0.37, 2.04),
}
THUMB_RANGES: dict[str, tuple[float, float]] = {
    "rot": (-0.35, 2.09),
    "twist": (-0.47, 2.44),
    "mcp": (-1.20, 1.90),
    "ip": (-1.34, 1.88),
}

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
XARM7_MASSES: tuple[float, ...] = (2.4, 1.9, 1.6, 1.3, 1.4, 1.2, 0.4)

# Collision bits: the scene collides with everything; hand links do not collide with each
# other's neighbours through the exclude list; visual-only arm links use contype 0.
SCENE_BIT = 1
ROBOT_BIT = 2


@dataclass(frozen=True)
class HandConfig:
    """Physical parameters of the LEAP-like hand."""

    kp: float = 3.0  # XL330 position gain as used by public LEAP models (N m / rad)
    torque_limit: float = 0.22  # XL330 current-limited torque (N m)
    joint_damping: float = 0.2  # N m s / rad, public LEAP models
    armature: float = 0.0015  # reflected rotor inertia, public LEAP models
    friction: float = 1.0  # finger pads are rubbery
    link_width: float = 0.022  # finger width across (y), LEAP is about 2.2 cm
    link_thickness: float = 0.02  # finger depth (x)
    finger_spacing: float = 0.038  # distance between neighbouring finger roots
    proximal: float = 0.050  # MCP -> PIP
    middle: float = 0.036  # PIP -> DIP
    distal: float = 0.042  # DIP -> tip
    palm_half: tuple[float, float, float] = (0.015, 0.055, 0.05)  # half extents (x, y, z)
    link_mass: float = 0.03  # kg per finger link (servo + bracket)
    palm_mass: float = 0.4


@dataclass(frozen=True)
class ArmConfig:
    """Physical parameters of the xArm7-like arm."""

    kp: tuple[float, ...] = (1500.0, 1500.0, 1000.0, 1000.0, 500.0, 500.0, 300.0)
    damping: tuple[float, ...] = (60.0, 60.0, 40.0, 40.0, 15.0, 15.0, 8.0)
    torque_limit: tuple[float, ...] = (50.0, 50.0, 32.0, 32.0, 32.0, 20.0, 20.0)
    armature: float = 0.1
    link_radius: float = 0.045
    collide_from_link: int = 5  # links before this one cannot reach the workspace: no contacts


@dataclass
class HandNames:
    """Names of one hand's elements inside the compiled model (prefix included)."""

    prefix: str
    side: Side
    root_body: str
    joints: list[str] = field(default_factory=list)  # 16, LEAP order
    actuators: list[str] = field(default_factory=list)  # 16, same order as joints
    link_bodies: list[str] = field(default_factory=list)  # palm + every finger link
    fingertip_bodies: list[str] = field(default_factory=list)  # 4 distal links, FINGERS order
    keypoint_sites: list[str] = field(default_factory=list)  # L palmar keypoints
    keypoint_finger: list[int] = field(default_factory=list)  # (L,) finger index per keypoint
    keypoint_normals: list[tuple[float, float, float]] = field(default_factory=list)  # site frame


@dataclass
class ArmNames:
    """Names of the arm's elements inside the compiled model."""

    joints: list[str] = field(default_factory=list)
    # Each joint's body; the joint sits at the body's origin and turns about its z axis, so the
    # body frame gives the joint's anchor and axis (the flange Jacobian is read from them).
    links: list[str] = field(default_factory=list)
    actuators: list[str] = field(default_factory=list)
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


def build_arm(spec: mujoco.MjSpec, cfg: ArmConfig, base_pos=(0.0, 0.0, 0.0)) -> ArmNames:
    """Add the xArm7-like arm to `spec.worldbody`; returns its element names."""
    if spec.compiler.degree:
        raise ValueError("build_arm expects a spec in radians: set spec.compiler.degree = False")
    names = ArmNames()
    parent = spec.worldbody.add_body(name="xarm_base", pos=list(base_pos))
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
        body = parent.add_body(
            name=f"xarm_link{i + 1}", pos=pos, quat=_quat_x(alpha), mass=XARM7_MASSES[i]
        )
        body.gravcomp = 1.0  # the vendor controller compensates gravity
        joint = body.add_joint(
            name=f"xarm_joint{i + 1}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0, 0, 1],
            range=list(XARM7_LIMITS[i]),
            damping=cfg.damping[i],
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
        act = spec.add_actuator(name=f"xarm_act{i + 1}", target=joint.name)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=cfg.kp[i])
        act.ctrlrange = list(XARM7_LIMITS[i])
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-cfg.torque_limit[i], cfg.torque_limit[i]]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        names.actuators.append(act.name)
        parent = body
    parent.add_site(name=names.flange_site, pos=[0, 0, 0], size=[0.01, 0, 0], group=3)
    return names


def build_hand(
    spec: mujoco.MjSpec,
    parent: mujoco.MjsBody,
    cfg: HandConfig,
    side: Side = "right",
    prefix: str = "rh_",
    pos=(0.0, 0.0, 0.0),
    quat=(1.0, 0.0, 0.0, 0.0),
) -> HandNames:
    """Add a LEAP-like hand under `parent` (e.g. the arm flange); returns its element names."""
    # Mirror for the left hand: points and normals flip y; rotation axes are pseudovectors.
    m = np.diag([1.0, -1.0, 1.0]) if side == "left" else np.eye(3)

    def P(*xyz: float) -> list[float]:
        return (m @ np.asarray(xyz, dtype=float)).tolist()

    def A(*xyz: float) -> list[float]:
        v = np.asarray(xyz, dtype=float)
        return (np.linalg.det(m) * (m @ v)).tolist()

    names = HandNames(prefix=prefix, side=side, root_body=f"{prefix}palm")
    w, t = cfg.link_width / 2, cfg.link_thickness / 2
    palm = parent.add_body(name=names.root_body, pos=list(pos), quat=list(quat))
    palm.gravcomp = 1.0  # the arm controller carries the hand's weight too
    ph = cfg.palm_half
    palm.add_geom(
        name=f"{prefix}palm_geom",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(ph),
        pos=[0, 0, ph[2]],
        mass=cfg.palm_mass,
        contype=ROBOT_BIT,
        conaffinity=SCENE_BIT,
        friction=[cfg.friction, 0.005, 0.0001],
        rgba=[0.2, 0.2, 0.22, 1],
    )
    palm.add_site(name=f"{prefix}palm_center", pos=P(ph[0], 0, ph[2]), size=[0.005, 0, 0])
    names.link_bodies.append(palm.name)

    def add_joint(body, jname: str, axis, rng) -> None:
        j = body.add_joint(
            name=f"{prefix}{jname}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=axis,
            range=list(rng),
            damping=cfg.joint_damping,
            armature=cfg.armature,
        )
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        names.joints.append(j.name)

    def add_link(body, length: float, along: str, color, finger_idx: int, keypoint: bool) -> None:
        # A box from the joint to the next joint; `along` is the axis the link extends on.
        half = [t, w, length / 2] if along == "z" else [t, length / 2, w]
        center = [0, 0, length / 2] if along == "z" else [0, length / 2, 0]
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=half,
            pos=P(*center),
            mass=cfg.link_mass,
            contype=ROBOT_BIT,
            conaffinity=SCENE_BIT,
            friction=[cfg.friction, 0.005, 0.0001],
            rgba=color,
        )
        names.link_bodies.append(body.name)
        if keypoint:
            # On the palmar face (+x), 60% along the link: where the pad meets an object.
            kp_pos = [t, 0, 0.6 * length] if along == "z" else [t, 0.6 * length, 0]
            normal = m @ np.array([1.0, 0.0, 0.0])
            site = body.add_site(
                name=f"{body.name}_kp",
                pos=P(*kp_pos),
                quat=_quat_z_to(normal),
                size=[0.004, 0, 0],
                rgba=[1, 0.1, 0.1, 1],
                group=2,
            )
            names.keypoint_sites.append(site.name)
            names.keypoint_finger.append(finger_idx)
            names.keypoint_normals.append((0.0, 0.0, 1.0))

    # Three long fingers on the top edge of the palm; index next to the thumb (+y on a right hand).
    for fi, finger in enumerate(FINGERS[:3]):
        y = cfg.finger_spacing * (1 - fi)
        color = [0.95, 0.95, 0.95, 1]
        base = palm.add_body(name=f"{prefix}{finger}_base", pos=P(0, y, 2 * ph[2]))
        add_joint(base, f"{finger}_mcp_side", A(1, 0, 0), FINGER_RANGES["mcp_side"])
        base.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[t, w, 0.006],
            pos=[0, 0, 0.006],
            mass=cfg.link_mass,
            contype=ROBOT_BIT,
            conaffinity=SCENE_BIT,
            rgba=[0.3, 0.3, 0.3, 1],
        )
        names.link_bodies.append(base.name)
        prox = base.add_body(name=f"{prefix}{finger}_proximal", pos=[0, 0, 0.012])
        add_joint(prox, f"{finger}_mcp_flex", A(0, 1, 0), FINGER_RANGES["mcp_flex"])
        add_link(prox, cfg.proximal, "z", color, fi, keypoint=True)
        mid = prox.add_body(name=f"{prefix}{finger}_middle", pos=[0, 0, cfg.proximal])
        add_joint(mid, f"{finger}_pip", A(0, 1, 0), FINGER_RANGES["pip"])
        add_link(mid, cfg.middle, "z", color, fi, keypoint=True)
        dist = mid.add_body(name=f"{prefix}{finger}_distal", pos=[0, 0, cfg.middle])
        add_joint(dist, f"{finger}_dip", A(0, 1, 0), FINGER_RANGES["dip"])
        add_link(dist, cfg.distal, "z", color, fi, keypoint=True)
        dist.add_site(name=f"{prefix}{finger}_tip", pos=[0, 0, cfg.distal], size=[0.004, 0, 0])
        names.fingertip_bodies.append(dist.name)

    # Thumb: rooted low on the palm's thumb side, extending along +y, opposing the fingers.
    fi = 3
    color = [0.95, 0.9, 0.85, 1]
    tb = palm.add_body(name=f"{prefix}thumb_base", pos=P(t, ph[1], 0.35 * ph[2]))
    add_joint(tb, "thumb_rot", A(0, 0, -1), THUMB_RANGES["rot"])
    tb.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[t, 0.006, w],
        pos=P(0, 0.006, 0),
        mass=cfg.link_mass,
        contype=ROBOT_BIT,
        conaffinity=SCENE_BIT,
        rgba=[0.3, 0.3, 0.3, 1],
    )
    names.link_bodies.append(tb.name)
    tp = tb.add_body(name=f"{prefix}thumb_proximal", pos=P(0, 0.012, 0))
    add_joint(tp, "thumb_twist", A(0, 1, 0), THUMB_RANGES["twist"])
    add_link(tp, cfg.proximal * 0.8, "y", color, fi, keypoint=True)
    tm = tp.add_body(name=f"{prefix}thumb_middle", pos=P(0, cfg.proximal * 0.8, 0))
    add_joint(tm, "thumb_mcp", A(0, 0, -1), THUMB_RANGES["mcp"])
    add_link(tm, cfg.middle, "y", color, fi, keypoint=True)
    td = tm.add_body(name=f"{prefix}thumb_distal", pos=P(0, cfg.middle, 0))
    add_joint(td, "thumb_ip", A(0, 0, -1), THUMB_RANGES["ip"])
    add_link(td, cfg.distal * 1.1, "y", color, fi, keypoint=True)
    td.add_site(name=f"{prefix}thumb_tip", pos=P(0, cfg.distal * 1.1, 0), size=[0.004, 0, 0])
    names.fingertip_bodies.append(td.name)

    for jname in names.joints:
        act = spec.add_actuator(name=f"{jname}_act", target=jname)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=cfg.kp)
        rng = (FINGER_RANGES | THUMB_RANGES)[jname.split("_", 2)[-1]]
        act.ctrlrange = list(rng)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-cfg.torque_limit, cfg.torque_limit]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        names.actuators.append(act.name)

    # Neighbouring links touch at their joints; the palm touches every finger root.
    for body_name in names.link_bodies[1:]:
        b = spec.body(body_name)
        parent_name = b.parent.name
        spec.add_exclude(bodyname1=parent_name, bodyname2=body_name)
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


def base_spec(timestep: float = 0.005) -> mujoco.MjSpec:
    """An empty scene with the solver options every task shares."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False  # every angle in this package is in radians
    spec.option.timestep = timestep
    # implicitfast integrates joint damping implicitly: stiff position servos stay stable at 5 ms.
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC  # no pyramid bias in sliding contacts
    spec.option.impratio = 5.0  # stiffer friction: less creep of grasped objects
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    spec.worldbody.add_light(pos=[0.5, -0.5, 1.5], dir=[-0.3, 0.3, -1], diffuse=[0.8, 0.8, 0.8])
    spec.worldbody.add_light(pos=[-0.5, 0.5, 2.0], dir=[0.2, -0.2, -1], diffuse=[0.4, 0.4, 0.4])
    return spec


def add_robot(
    spec: mujoco.MjSpec,
    arm_cfg: ArmConfig | None = None,
    hand_cfg: HandConfig | None = None,
    side: Side = "right",
    base_pos=(0.0, 0.0, 0.0),
) -> tuple[ArmNames, HandNames]:
    """Add the arm with a hand on its flange to `spec`."""
    arm = build_arm(spec, arm_cfg or ArmConfig(), base_pos=base_pos)
    flange = spec.body(arm.flange_body)
    prefix = "rh_" if side == "right" else "lh_"
    hand = build_hand(spec, flange, hand_cfg or HandConfig(), side=side, prefix=prefix)
    # The wrist capsule sits inside the palm's root: they never collide.
    spec.add_exclude(bodyname1=arm.flange_body, bodyname2=hand.root_body)
    spec.add_exclude(bodyname1="xarm_link6", bodyname2=hand.root_body)
    return arm, hand
