"""Shared parts of the single-hand xArm + LEAP tasks (singulation, retrieval, ...).

Teacher observation (appendix, Cluttered Object Singulation): hand root pose and velocity,
fingertip poses and velocities, target pose and velocity, non-target positions, relative
hand-object poses, binary tactile per hand link, previous action. We add the goal position and
the 23 joint positions: with delta joint targets a policy cannot act well without them.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch

from pipeline.sim.ik import ArmHandActionConfig, ArmHandController, DiffIK, IKConfig
from pipeline.sim.objects import CompositeShape, ObjectShape, ShapePart
from pipeline.sim.robot import (
    ROBOT_BIT,
    SCENE_BIT,
    XARM7_HOME,
    ArmConfig,
    ArmNames,
    HandConfig,
    HandNames,
    RobotIndex,
    add_robot,
    base_spec,
)
from pipeline.sim.tasks.base import _CON_FORCE, _REDUCE_MAXFORCE, Task, TaskConfig

DOWN = np.diag([1.0, -1.0, -1.0])  # flange z axis down, palm facing +x


@dataclass(frozen=True)
class HandArmConfig(TaskConfig):
    """Robot settings of the xArm + LEAP tasks."""

    arm: ArmConfig = field(default_factory=ArmConfig)
    hand: HandConfig = field(default_factory=HandConfig)
    action: ArmHandActionConfig = field(default_factory=ArmHandActionConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    # Initial flange pose: position (m, world) and a downward-pointing hand rotated by yaw.
    start_pos: tuple[float, float, float] = (0.40, 0.0, 0.40)
    start_noise: float = 0.02  # m, uniform noise on the start position per axis
    # Start from these arm joints instead (xArm7 convention, rad), with `start_joint_noise`.
    start_arm_q: tuple[float, ...] | None = None
    hand_open: tuple[float, ...] = (0.0,) * 16  # initial hand joint targets (motor order)
    start_joint_noise: float = 0.0  # rad, uniform noise on the start joints (hand, and arm
    # joints when `start_arm_q` is set), clipped to the joints' ranges
    fall_height: float = -0.05  # target below this z (m) ends the episode
    # The arm (not the hand) pressing on anything harder than this (N) ends the episode, as in
    # the authors' retrieval task; None: never.
    arm_contact_limit: float | None = None


def add_open_box(
    spec: mujoco.MjSpec,
    names: tuple[str, str, str, str, str],
    center: tuple[float, float],
    inner: tuple[float, float],
    wall_height: float,
    thickness: float,
    bottom: float,
    wall_kw: dict,
    floor_kw: dict | None = None,
) -> None:
    """A top-open box of box geoms standing at z `bottom`: its floor, then the walls on the
    -x, +x, +y and -y sides, named by `names` in that order (floor first). `inner` is the inside
    (x, y); the walls stand on the floor's outer edge. Geom keywords: `wall_kw` for the walls
    (and the floor unless `floor_kw` is given)."""
    cx, cy = center
    ix, iy = inner
    t, h = thickness, wall_height
    ox, oy = ix / 2 + t, iy / 2 + t  # outer half sizes
    floor, near, far, left, right = names
    spec.worldbody.add_geom(
        name=floor, size=[ox, oy, t / 2], pos=[cx, cy, bottom + t / 2], **(floor_kw or wall_kw)
    )
    zc = bottom + t + h / 2
    walls = {
        near: ([t / 2, oy, h / 2], [cx - ix / 2 - t / 2, cy, zc]),
        far: ([t / 2, oy, h / 2], [cx + ix / 2 + t / 2, cy, zc]),
        left: ([ix / 2, t / 2, h / 2], [cx, cy + iy / 2 + t / 2, zc]),
        right: ([ix / 2, t / 2, h / 2], [cx, cy - iy / 2 - t / 2, zc]),
    }
    for name, (size, pos) in walls.items():
        spec.worldbody.add_geom(name=name, size=size, pos=pos, **wall_kw)


def robot_sensor_groups(
    arm: ArmNames, hand: HandNames, prefix: str = ""
) -> dict[str, list[tuple[str, str, str]]]:
    """One robot's per-step sensor reads (`Task.sensor_groups` entries), keys with `prefix`:
    arm and hand joints, palm and fingertip poses and velocities, the flange pose, and the arm
    joints' world anchors and axes (the flange Jacobian: each joint sits at its body's origin,
    along its z axis, checked by the tasks)."""
    palm = [("XBODY", hand.root_body)]
    tips = [("XBODY", b) for b in hand.fingertip_bodies]
    flange = ("SITE", arm.flange_site)
    groups = {
        "arm_q": [("JOINTPOS", "JOINT", j) for j in arm.joints],
        "hand_q": [("JOINTPOS", "JOINT", j) for j in hand.joints],
        "palm_pos": [("FRAMEPOS", *o) for o in palm],
        "palm_quat": [("FRAMEQUAT", *o) for o in palm],
        "palm_linvel": [("FRAMELINVEL", *o) for o in palm],
        "palm_angvel": [("FRAMEANGVEL", *o) for o in palm],
        "tip_pos": [("FRAMEPOS", *o) for o in tips],
        "tip_quat": [("FRAMEQUAT", *o) for o in tips],
        "tip_linvel": [("FRAMELINVEL", *o) for o in tips],
        "tip_angvel": [("FRAMEANGVEL", *o) for o in tips],
        "flange_pos": [("FRAMEPOS", *flange)],
        "flange_axes": [(f"FRAME{a}AXIS", *flange) for a in "XYZ"],
        "arm_joint_pos": [("FRAMEPOS", "XBODY", b) for b in arm.links],
        "arm_joint_axis": [("FRAMEZAXIS", "XBODY", b) for b in arm.links],
    }
    return {f"{prefix}{k}": v for k, v in groups.items()}


def shape_volume(shape: ObjectShape) -> float:
    """Volume (m^3) of a primitive."""
    s = shape.size
    if shape.kind in ("box", "book"):
        return float(np.prod(s))
    if shape.kind == "sphere":
        return 4 / 3 * np.pi * s[0] ** 3
    if shape.kind == "cylinder":
        return np.pi * s[0] ** 2 * s[1]
    return np.pi * s[0] ** 2 * s[1] + 4 / 3 * np.pi * s[0] ** 3  # capsule


def add_target_body(
    spec: mujoco.MjSpec,
    shape: ObjectShape | CompositeShape,
    mass: float,
    pos: tuple[float, float, float],
    friction: float,
    rgba: tuple[float, float, float, float],
) -> mujoco.MjsBody:
    """The free body named 'target': one geom per primitive (a composite's parts placed in the
    body frame), `mass` spread over them by volume (one density), colliding with the scene and
    the robot. The first geom is 'target_geom', the others 'target_geom<k>'."""
    parts = shape.parts if isinstance(shape, CompositeShape) else (ShapePart(shape),)
    target = spec.worldbody.add_body(name="target", pos=list(pos))
    target.add_freejoint(name="target_joint")
    volumes = [shape_volume(p.shape) for p in parts]
    for k, (part, vol) in enumerate(zip(parts, volumes, strict=True)):
        gtype, gsize = part.shape.mujoco_geom()
        target.add_geom(
            name=f"target_geom{k}" if k else "target_geom",
            type=getattr(mujoco.mjtGeom, f"mjGEOM_{gtype.upper()}"),
            size=gsize,
            pos=list(part.pos),
            quat=list(part.quat),
            mass=mass * vol / sum(volumes),
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[friction, 0.005, 0.0001],
            rgba=list(rgba),
        )
    return target


class HandArmTask(Task):
    """Base class of tasks with the xArm + LEAP right hand."""

    cfg: HandArmConfig
    Config = HandArmConfig
    action_dim = ArmHandController.action_dim
    proprio_dim = 23  # 7 arm + 16 hand joint positions
    num_non_targets = 0

    def build_spec(self) -> mujoco.MjSpec:
        """Robot plus ground plane; subclasses add their scene in `build_scene`."""
        spec = base_spec(**self.cfg.physics())
        spec.worldbody.add_geom(
            name="floor",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[2, 2, 0.05],
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | 2,
            rgba=[0.55, 0.6, 0.65, 1],
        )
        self.arm_names, self.hand_names = add_robot(spec, self.cfg.arm, self.cfg.hand)
        self.build_scene(spec)
        return spec

    def build_scene(self, spec: mujoco.MjSpec) -> None:
        """Add the task's objects; the movable target is a body named 'target'."""
        raise NotImplementedError

    def _resolve(self, model: mujoco.MjModel) -> None:
        self.robot = RobotIndex.build(model, self.arm_names, self.hand_names)
        j = self.robot.arm_joints
        links = [model.body(b).id for b in self.arm_names.links]
        if not (
            list(model.jnt_bodyid[j]) == links
            and np.allclose(model.jnt_pos[j], 0.0)
            and np.allclose(model.jnt_axis[j], [0, 0, 1])
        ):
            raise ValueError(
                f"{self.name}: each arm joint must sit at the origin of its body in "
                "ArmNames.links, along its z axis (the flange Jacobian is read from those frames)"
            )
        self._ik_lock = threading.Lock()
        super()._resolve(model)
        self._start_q = self._solve_start(model)

    def start_pose(self, model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
        """Flange position (3,) and orientation (3, 3) of the IK start (once, at build):
        `start_pos`, pointing down with the palm facing +x. Tasks may override it."""
        return np.array(self.cfg.start_pos, dtype=float), DOWN

    def start_seed(self) -> np.ndarray:
        """Arm joints the start's IK begins from (it picks the arm's configuration)."""
        return np.array(XARM7_HOME)

    def _solve_start(self, model: mujoco.MjModel) -> np.ndarray:
        """Arm joints of the start: `start_arm_q`, or IK onto `start_pose` (solved once)."""
        self.ik = DiffIK(model, self.robot, self.cfg.ik)
        if self.cfg.start_arm_q is not None:
            q = np.array(self.cfg.start_arm_q, dtype=float)
            if q.shape != (len(self.robot.arm_joints),):
                raise ValueError(f"{self.name}: start_arm_q needs one value per arm joint")
            return q
        self._start_pos, self._start_rot = self.start_pose(model)
        q, err = self.ik.solve(self.start_seed(), self._start_pos, self._start_rot)
        if np.linalg.norm(err[:3]) > 1e-3:
            raise ValueError(f"{self.name}: start position {self._start_pos} is not reachable")
        return q

    def velocity_bodies(self) -> list[str]:
        return ["target", self.hand_names.root_body, *self.hand_names.fingertip_bodies]

    def keypoint_site_names(self) -> list[str]:
        return list(self.hand_names.keypoint_sites)

    def keypoint_fingers(self) -> list[int]:
        return list(self.hand_names.keypoint_finger)

    def keypoint_is_tip(self) -> list[bool]:
        tips = set(self.hand_names.fingertip_bodies)
        return [s.removesuffix("_kp") in tips for s in self.hand_names.keypoint_sites]

    def make_controller(self, model: mujoco.MjModel, n: int) -> ArmHandController:
        return ArmHandController(model, self.robot, n, self.cfg.action)

    def reset_robot(self, model: mujoco.MjModel, data: mujoco.MjData, rng) -> None:
        """Robot at the start pose (with position noise solved by IK), hand open, at rest.

        With `start_arm_q` the arm starts from those joints instead, each with uniform noise.
        """
        idx, cfg = self.robot, self.cfg
        jn = cfg.start_joint_noise
        if cfg.start_arm_q is not None:
            q = self._start_q + rng.uniform(-jn, jn, len(self._start_q))
            lo, hi = self.model.jnt_range[idx.arm_joints].T
            q = np.clip(q, lo, hi)
        else:
            noise = rng.uniform(-cfg.start_noise, cfg.start_noise, 3)
            target = self._start_pos + noise
            # The IK's scratch data is shared by the copies: solve under a lock.
            with self._ik_lock:
                q, _ = self.ik.solve(self._start_q, target, self._start_rot, iters=50)
        data.qpos[idx.arm_qpos] = q
        data.ctrl[idx.arm_act] = q
        hand = np.array(cfg.hand_open) + (rng.uniform(-jn, jn, 16) if jn > 0 else 0.0)
        hand = np.clip(hand, idx.hand_range[:, 0], idx.hand_range[:, 1])
        data.qpos[idx.hand_qpos] = hand
        data.ctrl[idx.hand_act] = hand

    # ----- reads ----------------------------------------------------------------------------
    def sensor_groups(self) -> dict[str, list[tuple[str, str, str]]]:
        return super().sensor_groups() | robot_sensor_groups(self.arm_names, self.hand_names)

    def extra_read_shapes(self) -> dict[str, tuple[int, ...]]:
        return {
            "tactile": (len(self.robot.link_bodies),),
            "non_target": (self.num_non_targets, 3),
            "arm_force": (1,),
        }

    def static_reads(self) -> tuple[str, ...]:
        return (*super().static_reads(), "non_target")

    def read_static(self, model, data, buf, i) -> None:
        super().read_static(model, data, buf, i)
        self.read_non_targets(model, data, buf, i)

    def read_non_targets(self, model, data, buf, i) -> None:
        """Hook: positions of the fixed clutter (singulation's other books), set at reset."""

    def tactile_geom_links(self, model: mujoco.MjModel) -> np.ndarray:
        return self.robot.geom_link

    # ----- the arm's contacts (`arm_contact_limit`) ------------------------------------------
    def _plan_contact_sensors(self, model: mujoco.MjModel) -> list[dict]:
        """The base plan, plus one sensor per colliding arm link: its strongest contact's force
        against anything (the hand is other bodies: its contacts are not the arm's)."""
        plan = super()._plan_contact_sensors(model)
        if self.cfg.arm_contact_limit is None:
            return plan
        for j, name in enumerate(self.arm_names.links):
            body = model.body(name).id
            geoms = np.flatnonzero(model.geom_bodyid == body)
            if not (model.geom_contype[geoms] | model.geom_conaffinity[geoms]).any():
                continue  # a link that cannot touch anything
            plan.append(
                dict(
                    name=f"contact_arm/{j}",
                    objtype="BODY",
                    objname=name,
                    refname=None,
                    data=_CON_FORCE,
                    num=1,
                    reduce=_REDUCE_MAXFORCE,
                    arm=j,
                )
            )
        return plan

    def _resolve_contact_sensors(self, model: mujoco.MjModel) -> None:
        super()._resolve_contact_sensors(model)
        rows = [
            int(model.sensor_adr[model.sensor(s["name"]).id]) + np.arange(3)
            for s in self._contact_plan
            if "arm" in s
        ]
        self._arm_force_idx = np.array(rows, dtype=np.int64).reshape(-1, 3)

    def contact_reads(self, buf: dict, rows: np.ndarray | None = None) -> None:
        """The base reads, and `arm_force` (N,): the strongest contact force on an arm link."""
        super().contact_reads(buf, rows)
        if len(self._arm_force_idx):
            sel = slice(None) if rows is None else rows
            fv = buf["sensors"][sel][:, self._arm_force_idx]  # (n, links, 3)
            buf["arm_force"][sel] = np.sqrt((fv * fv).sum(-1)).max(-1, keepdims=True)

    # ----- batch ----------------------------------------------------------------------------
    def privileged_layout(self) -> dict[str, int]:
        return {
            "hand_root_pose": 7,
            "hand_root_vel": 6,
            "fingertip_pose": 28,
            "fingertip_vel": 24,
            "target_pose": 7,
            "target_vel": 6,
            "goal_pos": 3,
            "non_target_pos": 3 * self.num_non_targets,
            "rel_hand_target": 3,
            "rel_target_goal": 3,
            "rel_tips_target": 12,
            "tactile": len(self.robot.link_bodies),
            "joint_pos": 23,
            "prev_action": self.action_dim,
        }

    def privileged(self, r: dict[str, torch.Tensor], prev_action: torch.Tensor) -> torch.Tensor:
        n = prev_action.shape[0]
        obj = r["obj_pos"]
        parts = [
            r["palm_pos"],
            r["palm_quat"],
            r["palm_linvel"],
            r["palm_angvel"],
            torch.cat([r["tip_pos"], r["tip_quat"]], dim=2).reshape(n, -1),
            torch.cat([r["tip_linvel"], r["tip_angvel"]], dim=2).reshape(n, -1),
            r["obj_pose"],
            r["obj_vel"],
            r["goal_pose"][:, :3],
            r["non_target"].reshape(n, -1),
            r["palm_pos"] - obj,
            r["goal_pose"][:, :3] - obj,
            (r["tip_pos"] - obj[:, None]).reshape(n, -1),
            r["tactile"],
            r["arm_q"],
            r["hand_q"],
            prev_action,
        ]
        return torch.cat(parts, dim=1)

    def proprio(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.cat([r["arm_q"], r["hand_q"]], dim=1)

    def failed(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        out = r["obj_pose"][:, 2] < self.cfg.fall_height
        if self.cfg.arm_contact_limit is not None:
            out = out | (r["arm_force"][:, 0] > self.cfg.arm_contact_limit)
        return out
