"""Two xArm7 + LEAP robots: the bimanual task base, Bimanual Board Lifting and Bimanual Object
Opening (a box with a hinged lid: `BoxOpening`; a waffle iron: `WaffleOpening`; their own
docstrings).

Robots: a right hand on one arm and a mirrored left hand on another, the bases 0.60 m apart and
0.50 m behind the object along the arms' forward axis (+x), as in the published bimanual tasks.
Element names say which robot: the arms' start with "r_" / "l_", the hands' with "rh_" /
"lh_"; per-robot sensor reads are keyed "r_..." / "l_...".

The action is both arms' delta flange poses and both hands' delta joint targets (2 x 22 = 44,
right first), each half through the single-arm `ArmHandController`; proprioception is both
robots' 23 joints (46). ContactExplorer sees both hands' keypoints: the right hand's fingers
are fingers 0-3 of its counter, the left hand's 4-7.

Reward (appendix, bimanual): r = w_r/2 (Delta^r + Delta^l) + w_t c_t max(phi_t - phibar_{t-1}, 0)
+ maintain + success, the per-hand reach deltas of the template (both hands have 12 keypoints,
so their average is the mean over all 24), phibar the running maximum of the progress phi under
the gate (it starts at the episode's first reading), success once the goal indicator has held
for `success_hold_steps` steps.

Bimanual Board Lifting: a board 0.50 x 0.30 x 0.06 m of density 20 (0.18 kg), its long side
between the hands, on a table whose top is at z 0.20 (the published frame's); phi = the lowest
z of the board, the goal indicator |phi - h*| < 0.05 m with h* = 0.50 m (the paper's) under
the gate; gate: a keypoint contact from each hand, or the board on the table (the published
code's); w_r = 5, w_t = 300, w_s = 4000; 120 steps (the published 360 at 30 Hz), success held
for 17 steps (their 50 at 30 Hz). The hands start above the board's ends, fingers down, palms
facing each other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import mujoco
import numpy as np
import torch

from pipeline.sim.ik import ArmHandActionConfig, ArmHandController, DiffIK, IKConfig
from pipeline.sim.objects import CompositeShape, ObjectShape, ShapePart, shape_area
from pipeline.sim.robot import (
    ROBOT_BIT,
    SCENE_BIT,
    XARM7_HOME,
    ArmConfig,
    HandConfig,
    RobotIndex,
    add_robot,
    base_spec,
)
from pipeline.sim.tasks.base import (
    DomainRandomization,
    Range,
    RewardState,
    TargetPart,
    Task,
    TaskConfig,
    quat_to_mat,
)
from pipeline.sim.tasks.hand_arm import robot_sensor_groups, shape_volume

SIDES = ("r", "l")  # right robot first, everywhere (actions, proprio, keypoints)
# Flange orientations (columns: flange axes in the world): fingers down (flange z = -z), the
# palmar side (flange +x) facing the other hand.
PALM_TO_LEFT = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # right hand
PALM_TO_RIGHT = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # left hand


class BimanualController:
    """Batched: (N, 44) actions -> ctrl, one `ArmHandController` per robot (right, then left)."""

    action_dim = 2 * ArmHandController.action_dim

    def __init__(
        self,
        model: mujoco.MjModel,
        robots: tuple[RobotIndex, RobotIndex],
        n: int,
        cfg: ArmHandActionConfig | None = None,
    ):
        self.parts = [ArmHandController(model, idx, n, cfg) for idx in robots]
        self.sensor_keys = tuple(f"{s}_{k}" for s in SIDES for k in ArmHandController.sensor_keys)
        self.ctrl = np.zeros((n, model.nu))

    def reset_copy(self, i: int, data: mujoco.MjData) -> None:
        for p in self.parts:
            p.reset_copy(i, data)
        self.ctrl[i] = data.ctrl

    def compute(self, reads: dict, action: np.ndarray) -> np.ndarray:
        a = ArmHandController.action_dim
        for k, (side, part) in enumerate(zip(SIDES, self.parts, strict=True)):
            sub = {key: reads[f"{side}_{key}"] for key in ArmHandController.sensor_keys}
            c = part.compute(sub, action[:, k * a : (k + 1) * a])
            idx = part.index
            self.ctrl[:, idx.arm_act] = c[:, idx.arm_act]
            self.ctrl[:, idx.hand_act] = c[:, idx.hand_act]
        return self.ctrl


class ArmView:
    """One robot of a two-robot task with what the deploy action path reads from a single-arm
    task: the model, the robot's index and names, and its own `ArmHandController`."""

    def __init__(self, task: BimanualTask, side: str):
        self.model = task.model
        self.robot = task.robots[side]
        self.arm_names, self.hand_names = task.names[side]
        self.action_cfg = task.cfg.action

    def make_controller(self, model: mujoco.MjModel, n: int) -> ArmHandController:
        return ArmHandController(model, self.robot, n, self.action_cfg)


@dataclass(frozen=True)
class BimanualConfig(TaskConfig):
    """Two robots (our frame: the bases at y = -/+ base_offset, facing +x)."""

    arm: ArmConfig = field(default_factory=ArmConfig)
    hand: HandConfig = field(default_factory=HandConfig)
    action: ArmHandActionConfig = field(default_factory=ArmHandActionConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    base_offset: float = 0.30  # m: the bases 0.60 m apart
    object_x: float = 0.50  # m in front of the bases
    start_joint_noise: float = 0.02  # rad, uniform on every start joint (clipped to range)
    w_reach: float = 5.0
    w_target: float = 300.0
    w_success: float = 4000.0
    success_hold_steps: int = 17


class BimanualTask(Task):
    """Base class of the two-robot tasks: scene, reads, controller, observation, reward."""

    cfg: BimanualConfig
    Config = BimanualConfig
    action_dim = BimanualController.action_dim
    proprio_dim = 46

    # ----- scene ----------------------------------------------------------------------------
    def build_spec(self) -> mujoco.MjSpec:
        cfg = self.cfg
        spec = base_spec(**cfg.physics())
        spec.worldbody.add_geom(
            name="floor",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[2, 2, 0.05],
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | 2,
            rgba=[0.55, 0.6, 0.65, 1],
        )
        self.names = {}
        for side, y in (("r", -cfg.base_offset), ("l", cfg.base_offset)):
            arm, hand = add_robot(
                spec,
                cfg.arm,
                cfg.hand,
                side="right" if side == "r" else "left",
                base_pos=(0.0, y, 0.0),
                arm_prefix=f"{side}_",
            )
            self.names[side] = (arm, hand)
        self.build_scene(spec)
        return spec

    def build_scene(self, spec: mujoco.MjSpec) -> None:
        """Add the task's objects; the movable object is a body named 'target'."""
        raise NotImplementedError

    def start_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per robot ("r", "l"): the flange's start position (3,) and orientation (3, 3)."""
        raise NotImplementedError

    def _resolve(self, model: mujoco.MjModel) -> None:
        self.robots = {s: RobotIndex.build(model, *self.names[s]) for s in SIDES}
        super()._resolve(model)
        self._right_kp = torch.as_tensor(self.keypoint_hand() == 0)
        self._start_q = {}
        for s, (pos, rot) in self.start_poses().items():
            ik = DiffIK(model, self.robots[s], self.cfg.ik)
            q, err = ik.solve(np.array(XARM7_HOME), pos, rot)
            if np.linalg.norm(err[:3]) > 1e-3 or np.linalg.norm(err[3:]) > 1e-2:
                raise ValueError(f"{self.name}: the {s} start {pos} is not reachable")
            self._start_q[s] = q

    def keypoint_site_names(self) -> list[str]:
        return [k for s in SIDES for k in self.names[s][1].keypoint_sites]

    def keypoint_fingers(self) -> list[int]:
        return [f + 4 * i for i, s in enumerate(SIDES) for f in self.names[s][1].keypoint_finger]

    def keypoint_is_tip(self) -> list[bool]:
        out = []
        for s in SIDES:
            hand = self.names[s][1]
            tips = set(hand.fingertip_bodies)
            out += [k.removesuffix("_kp") in tips for k in hand.keypoint_sites]
        return out

    def keypoint_hand(self) -> np.ndarray:
        """(L,) 0 for the right hand's keypoints, 1 for the left's."""
        return np.asarray(self.keypoint_fingers()) // 4

    def arm_view(self, side: str) -> ArmView:
        """Robot `side` ("r" or "l") seen as a single-arm task by the deploy action path."""
        return ArmView(self, side)

    def make_controller(self, model: mujoco.MjModel, n: int) -> BimanualController:
        return BimanualController(model, (self.robots["r"], self.robots["l"]), n, self.cfg.action)

    def reset_robots(self, model, data, rng) -> None:
        """Both robots at their start joints (with noise), hands open, at rest."""
        jn = self.cfg.start_joint_noise
        for s in SIDES:
            idx = self.robots[s]
            q = self._start_q[s] + rng.uniform(-jn, jn, 7)
            q = np.clip(q, idx.arm_range[:, 0], idx.arm_range[:, 1])
            data.qpos[idx.arm_qpos] = q
            data.ctrl[idx.arm_act] = q
            hand = np.clip(rng.uniform(-jn, jn, 16), idx.hand_range[:, 0], idx.hand_range[:, 1])
            data.qpos[idx.hand_qpos] = hand
            data.ctrl[idx.hand_act] = hand

    # ----- reads ------------------------------------------------------------------------------
    def sensor_groups(self) -> dict[str, list[tuple[str, str, str]]]:
        groups = super().sensor_groups()
        for s in SIDES:
            groups |= robot_sensor_groups(*self.names[s], prefix=f"{s}_")
        return groups

    def extra_read_shapes(self) -> dict[str, tuple[int, ...]]:
        return {"tactile": (sum(len(self.robots[s].link_bodies) for s in SIDES),)}

    def tactile_geom_links(self, model: mujoco.MjModel) -> np.ndarray:
        right, left = self.robots["r"].geom_link, self.robots["l"].geom_link
        n_right = len(self.robots["r"].link_bodies)
        return np.where(left >= 0, left + n_right, right)

    # ----- batch ------------------------------------------------------------------------------
    def privileged_layout(self) -> dict[str, int]:
        per = {
            "hand_root_pose": 7,
            "hand_root_vel": 6,
            "fingertip_pose": 28,
            "fingertip_vel": 24,
            "joint_pos": 23,
            "rel_hand_target": 3,
            "rel_tips_target": 12,
            "tactile": len(self.robots["r"].link_bodies),
        }
        out = {f"{s}_{k}": v for s in SIDES for k, v in per.items()}
        return out | {
            "target_pose": 7,
            "target_vel": 6,
            "goal_pos": 3,
            "rel_hands": 3,
            "prev_action": self.action_dim,
        }

    def privileged(self, r: dict[str, torch.Tensor], prev_action: torch.Tensor) -> torch.Tensor:
        n = prev_action.shape[0]
        obj = r["obj_pos"]
        n_link = len(self.robots["r"].link_bodies)
        parts = []
        for k, s in enumerate(SIDES):
            parts += [
                r[f"{s}_palm_pos"],
                r[f"{s}_palm_quat"],
                r[f"{s}_palm_linvel"],
                r[f"{s}_palm_angvel"],
                torch.cat([r[f"{s}_tip_pos"], r[f"{s}_tip_quat"]], dim=2).reshape(n, -1),
                torch.cat([r[f"{s}_tip_linvel"], r[f"{s}_tip_angvel"]], dim=2).reshape(n, -1),
                r[f"{s}_arm_q"],
                r[f"{s}_hand_q"],
                r[f"{s}_palm_pos"] - obj,
                (r[f"{s}_tip_pos"] - obj[:, None]).reshape(n, -1),
                r["tactile"][:, k * n_link : (k + 1) * n_link],
            ]
        parts += [
            r["obj_pose"],
            r["obj_vel"],
            r["goal_pose"][:, :3],
            r["l_palm_pos"] - r["r_palm_pos"],
            prev_action,
        ]
        return torch.cat(parts, dim=1)

    def proprio(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.cat([r[f"{s}_{k}"] for s in SIDES for k in ("arm_q", "hand_q")], dim=1)

    def hands_touch(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N,) bool: a keypoint of each hand touches the object."""
        touch = r["kp_force"] > self.cfg.contact_force  # (N, L)
        right = self._right_kp  # (L,) bool, made once in `_resolve`
        return touch[:, right].any(dim=1) & touch[:, ~right].any(dim=1)

    def progress(self, r: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(N,) progress phi and (N,) its distance to the goal (the indicator's quantity)."""
        raise NotImplementedError

    def goal_tolerance(self) -> float:
        raise NotImplementedError

    def reward(
        self,
        r: dict[str, torch.Tensor],
        kp_dist: torch.Tensor,
        gate: torch.Tensor,
        action: torch.Tensor,
        state: RewardState,
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The appendix's bimanual terms (see the module docstring); updates `state`."""
        cfg = self.cfg
        reach = (state.reach_min - kp_dist).clamp(min=0.0).mean(dim=1)  # = the hands' average
        state.reach_min = torch.minimum(state.reach_min, kp_dist)
        phi, miss = self.progress(r)
        best = torch.where(torch.isnan(state.progress_max), phi, state.progress_max)
        target = ((phi - best) * gate).clamp(min=0.0)
        state.progress_max = torch.where(gate & (phi > best), phi, best)
        at_goal = gate & (miss < self.goal_tolerance())
        state.hold = (state.hold + 1) * at_goal
        success = state.hold >= cfg.success_hold_steps
        terms = {
            "reach": reach,
            "target": target,
            "maintain": at_goal.float(),
            "success": success.float(),
            "progress": phi,
            "goal_distance": miss,
        }
        return terms, success


@dataclass(frozen=True)
class BoardLiftConfig(BimanualConfig):
    """Board, table and goal (our frame, metres)."""

    table_top: float = 0.20
    board_size: tuple[float, float, float] = (0.30, 0.50, 0.06)  # x, y (between the hands), z
    board_density: float = 20.0
    board_friction: float = 0.8
    target_height: float = 0.50  # h*: the board's lowest point this high (world z)
    height_tolerance: float = 0.05  # delta_h
    xy_noise: float = 0.01  # m, uniform per axis per episode
    yaw_noise: float = 0.05  # rad
    episode_steps: int = 120
    # The flanges start this far outside the board's ends and this high (fingers down).
    start_gap: float = 0.12
    start_height: float = 0.50
    fall_height: float = 0.10  # the board's centre below this: it fell off the table


class BoardLifting(BimanualTask):
    """Lift a wide, light board 0.3 m off a table with two hands."""

    name = "board_lifting"
    description = (
        "Bimanual Board Lifting: two xArm + LEAP robots lift a 50 x 30 x 6 cm board until its "
        "lowest point is 0.5 m high"
    )
    Config = BoardLiftConfig
    cfg: BoardLiftConfig

    def build_scene(self, spec: mujoco.MjSpec) -> None:
        cfg = self.cfg
        sx, sy, sz = cfg.board_size
        self.target_shape = ObjectShape("box", (sx, sy, sz))
        x = cfg.object_x
        spec.worldbody.add_geom(
            name="table",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.25, 0.40, 0.01],
            pos=[x, 0.0, cfg.table_top - 0.01],
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[0.6, 0.005, 0.0001],
            rgba=[0.6, 0.45, 0.3, 1],
        )
        body = spec.worldbody.add_body(name="target", pos=[x, 0.0, cfg.table_top + sz / 2])
        body.add_freejoint(name="target_joint")
        body.add_geom(
            name="target_geom",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[sx / 2, sy / 2, sz / 2],
            mass=cfg.board_density * sx * sy * sz,
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[cfg.board_friction, 0.005, 0.0001],
            rgba=[0.85, 0.75, 0.55, 1],
        )

    def start_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        cfg = self.cfg
        y = cfg.board_size[1] / 2 + cfg.start_gap
        return {
            "r": (np.array([cfg.object_x, -y, cfg.start_height]), PALM_TO_LEFT),
            "l": (np.array([cfg.object_x, y, cfg.start_height]), PALM_TO_RIGHT),
        }

    def contact_group_geoms(self, model: mujoco.MjModel) -> dict[str, list[str]]:
        return {"table": ["table"]}

    def obstacle_geoms(self) -> list[str]:
        return ["table"]

    def reset_copy(self, model, data, rng) -> np.ndarray:
        cfg = self.cfg
        mujoco.mj_resetData(model, data)
        self.reset_robots(model, data, rng)
        xy = np.array([cfg.object_x, 0.0]) + rng.uniform(-1, 1, 2) * cfg.xy_noise
        yaw = rng.uniform(-1, 1) * cfg.yaw_noise
        q = self.target_qpos
        data.qpos[q : q + 3] = [xy[0], xy[1], cfg.table_top + cfg.board_size[2] / 2 + 1e-4]
        data.qpos[q + 3 : q + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        mujoco.mj_forward(model, data)
        lift = cfg.target_height + cfg.board_size[2] / 2
        return np.array([xy[0], xy[1], lift, 1.0, 0.0, 0.0, 0.0])

    def lowest_z(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N,) the lowest world z of the board (its box's lowest corner)."""
        half = torch.tensor(self.cfg.board_size, dtype=r["obj_pos"].dtype) / 2
        half = half * r["scale"][:, 0, :1]  # domain-randomised size
        return r["obj_pos"][:, 2] - (r["obj_axes"][:, :, 2].abs() * half).sum(dim=1)

    def progress(self, r: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.lowest_z(r)
        return z, (z - self.cfg.target_height).abs()

    def goal_tolerance(self) -> float:
        return self.cfg.height_tolerance

    def contact_gate(self, r: dict[str, torch.Tensor], tip: torch.Tensor) -> torch.Tensor:
        return self.hands_touch(r) | (r["target_contact"][:, 0] > 0)

    def failed(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        return r["obj_pose"][:, 2] < self.cfg.fall_height


# ----- Bimanual Object Opening ------------------------------------------------------------------
# The lid turns about its hinge axis, the base's top edge at +y, pointing -x (so a positive
# angle raises the lid's free edge at -y, the right hand's side).
HINGE_AXIS = np.array([-1.0, 0.0, 0.0])
# The right hand's start: palm up (flange +x = +z), fingers towards the box (flange z = +y).
PALM_UP_FINGERS_LEFT = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class BoxOpeningConfig(BimanualConfig):
    """A box with a hinged lid on a table (our frame, metres)."""

    table_top: float = 0.10
    object_x: float = 0.45
    base_size: tuple[float, float, float] = (0.36, 0.10, 0.08)  # x, y, z
    base_mass: float = 0.30  # kg
    lid_size: tuple[float, float, float] = (0.14, 0.13, 0.015)  # its -y edge overhangs by 3 cm
    lid_mass: float = 0.12
    # The hinge's damping (N m s/rad) and dry friction (N m), on the lid's free joint: the
    # base barely turns, so they act on the lid's turn about the hinge.
    hinge_damping: float = 0.02
    hinge_friction: float = 0.03
    friction: float = 0.8
    target_angle: float = 1.57  # theta*: the lid a quarter turn open
    stop_angle: float = 1.62  # the lid rests on the base's stops this far open
    angle_tolerance: float = 0.10  # delta_theta
    max_tilt: float = 0.20  # rad: the gate's bound on the base's orientation change
    on_table: float = 0.01  # m: the base's lowest point at most this far above the table
    xy_noise: float = 0.01
    yaw_noise: float = 0.05
    episode_steps: int = 120
    w_target: float = 100.0  # the appendix's (w_t, w_s) for object opening
    w_success: float = 200.0
    # The base's surface points and regions per square metre (ContactExplorer's second target
    # part, `target_parts`) relative to the lid's: at 1 a touch on the base lies within
    # `contact_distance` of a sampled point as often as one on the lid; less costs less energy
    # work (its (rows, M) products grow with the points).
    base_surface_density: float = 1.0
    # The lid is articulated: its size stays as built (the hinge does not scale with it).
    dr: DomainRandomization = field(
        default_factory=lambda: DomainRandomization(size_scale=Range(1.0, 1.0))
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.base_surface_density < float("inf"):
            raise ValueError(f"base_surface_density must be > 0, got {self.base_surface_density}")


class BoxOpening(BimanualTask):
    """Open a box's hinged lid a quarter turn while the base stays on the table, upright.

    The paper's Bimanual Object Opening (its ARCTIC box; a primitive box here). The lid is the
    task's target (the teacher's `target_pose`, the reward's object), a free body held to the
    base on its hinge axis by two MuJoCo `connect` constraints, so the target is a free body in
    every stage (the deploy rig and replay read its 7 qpos as for the other tasks). The base is
    a second free body (`box_base`). Both are ContactExplorer's target parts (`target_parts`:
    the lid's surface points and regions, then the base's; contacts, energy and the object
    state cover both; the base's goal in the state hash is its start pose). The right hand's
    reach term is measured to the lid, the left's to the base (the appendix: each hand against
    its part).

    phi = theta / theta* (theta the lid's angle about the hinge, from the two bodies'
    orientations); goal indicator |theta - theta*| < 0.10 under the gate; the gate (the
    appendix's for opening): the base on the table, its orientation within 0.20 rad of its
    start; w_r 5, w_t 100, w_s 200; 120 steps, success held 17. The base's top is wider than
    the lid (ledges at both x ends) for a hand that holds it down. The hinge has some damping
    and dry friction (the lid stays where it is put), and two stops on the base catch the lid
    at 1.62 rad, inside the goal's tolerance: a lid pushed fully open is a success. Both hands
    start 20 cm above their part, fingers down (the right above the lid's free edge, the left
    above the +x ledge): from a start under the lid, a few PPO iterations flipped it open.
    """

    name = "box_opening"
    description = (
        "Bimanual Object Opening: two xArm + LEAP robots open a box's hinged lid a quarter turn "
        "while its base stays on the table"
    )
    Config = BoxOpeningConfig
    cfg: BoxOpeningConfig
    base_body = "box_base"  # the base's free body (the lid is 'target')
    lift_lid: ClassVar[dict] = {}  # the scripted `LiftLid`'s settings for this object
    rgba = ((0.35, 0.5, 0.75, 1.0), (0.85, 0.75, 0.55, 1.0))  # the base's, the lid's

    # ----- geometry -----
    def base_centre(self) -> np.ndarray:
        cfg = self.cfg
        return np.array([cfg.object_x, 0.0, cfg.table_top + cfg.base_size[2] / 2])

    def lid_offset(self) -> np.ndarray:
        """The lid's centre relative to the base's when closed (base frame)."""
        _, by, bz = self.cfg.base_size
        _, ly, lz = self.cfg.lid_size
        return np.array([0.0, by / 2 - ly / 2, bz / 2 + lz / 2])

    def hinge_offset(self) -> np.ndarray:
        """The hinge axis' midpoint relative to the base's centre (base frame)."""
        _, by, bz = self.cfg.base_size
        return np.array([0.0, by / 2, bz / 2])

    def lid_shape(self) -> ObjectShape | CompositeShape:
        """The lid in its own frame (the closed lid's centre): the task's target shape."""
        return ObjectShape("box", self.cfg.lid_size)

    def base_parts(self) -> tuple[ShapePart, ...]:
        """The base's primitives in its frame (the first: the box whose bottom is on the table)."""
        return (ShapePart(ObjectShape("box", self.cfg.base_size)),)

    def base_shape(self) -> ObjectShape | CompositeShape:
        """The base in its own frame: its one primitive, or their composite."""
        parts = self.base_parts()
        if len(parts) == 1 and parts[0] == ShapePart(parts[0].shape):
            return parts[0].shape
        return CompositeShape(self.base_body, parts)

    def target_parts(self) -> tuple[TargetPart, ...]:
        """The lid (the target), then the base, its points and regions per square metre the
        lid's times `base_surface_density`."""
        cfg = self.cfg
        lid, base = self.target_shape, self.base_shape()
        ratio = cfg.base_surface_density * shape_area(base) / shape_area(lid)
        points = max(1, round(cfg.surface_points * ratio))
        regions = min(points, max(1, round(cfg.surface_regions * ratio)))
        return (
            TargetPart("target", lid, "obj"),
            TargetPart(self.base_body, base, "base", points, regions),
        )

    def stop_xs(self) -> tuple[float, ...]:
        """The lid stops' x in the base frame (along the hinge)."""
        return (-0.05, 0.05)

    def lift_offset(self) -> tuple[float, float]:
        """Where a hand lifts the lid, relative to the hinge in the base frame: the y of the
        base's free-side face and the z of the lid's underside there (its overhang's)."""
        return -self.cfg.base_size[1], 0.0

    def hold_point(self) -> np.ndarray:
        """The left hand's pads' target above the part of the base it holds down (base frame):
        1 cm above the +x ledge, the ring finger clear of the lid, the index over the end."""
        bx, _, bz = self.cfg.base_size
        return np.array([bx / 2 - 0.05, 0.0, bz / 2 + 0.01])

    def build_scene(self, spec: mujoco.MjSpec) -> None:
        cfg = self.cfg
        self.target_shape = self.lid_shape()
        c = self.base_centre()
        spec.worldbody.add_geom(
            name="table",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.30, 0.40, 0.01],
            pos=[c[0], 0.0, cfg.table_top - 0.01],
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[cfg.friction, 0.005, 0.0001],
            rgba=[0.6, 0.45, 0.3, 1],
        )
        base = spec.worldbody.add_body(name=self.base_body, pos=c.tolist())
        base.add_freejoint(name=f"{self.base_body}_joint")
        self._add_parts(base, f"{self.base_body}_geom", self.base_parts(), cfg.base_mass, 0)
        lid = spec.worldbody.add_body(name="target", pos=(c + self.lid_offset()).tolist())
        joint = lid.add_freejoint(name="target_joint")
        joint.damping = [cfg.hinge_damping, 0.0, 0.0]  # linear only (the rest: polynomial terms)
        joint.frictionloss = cfg.hinge_friction
        shape = self.target_shape
        parts = shape.parts if isinstance(shape, CompositeShape) else (ShapePart(shape),)
        self._add_parts(lid, "target_geom", parts, cfg.lid_mass, 1)
        # Stops behind the hinge: the open lid's top face rests on them at `stop_angle`.
        h, lz = self.hinge_offset(), cfg.lid_size[2]
        over = cfg.stop_angle - np.pi / 2
        up = 0.04  # the stops' height above the hinge
        for x in self.stop_xs():
            base.add_geom(
                name=f"lid_stop{'ab'[x > 0]}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[0.01, 0.005, 0.01],
                pos=[x, h[1] + lz + up * np.sin(over) + 0.005, h[2] + up],
                contype=SCENE_BIT,
                conaffinity=SCENE_BIT | ROBOT_BIT,
                rgba=[0.3, 0.3, 0.35, 1],
            )
        # The hinge: two points of the lid's +y bottom edge held on the base's top edge.
        hinge_in_lid = self.hinge_offset() - self.lid_offset()
        half = cfg.lid_size[0] / 2
        for x in (-half, half):
            eq = spec.add_equality(name=f"hinge{'ab'[x > 0]}")
            eq.type = mujoco.mjtEq.mjEQ_CONNECT
            eq.objtype = mujoco.mjtObj.mjOBJ_BODY
            eq.name1, eq.name2 = "target", self.base_body
            eq.data[:3] = hinge_in_lid + np.array([x, 0.0, 0.0])
            eq.solref = [0.005, 1.0]

    def _add_parts(
        self, body: mujoco.MjsBody, name: str, parts: tuple[ShapePart, ...], mass: float, k: int
    ) -> None:
        """One geom per part (`name`, then `name1`, ...), `mass` spread by volume, coloured
        as `rgba[k]` (0: the base, 1: the lid)."""
        volumes = [shape_volume(p.shape) for p in parts]
        for j, (part, vol) in enumerate(zip(parts, volumes, strict=True)):
            gtype, gsize = part.shape.mujoco_geom()
            body.add_geom(
                name=f"{name}{j}" if j else name,
                type=getattr(mujoco.mjtGeom, f"mjGEOM_{gtype.upper()}"),
                size=gsize,
                pos=list(part.pos),
                quat=list(part.quat),
                mass=mass * (vol / sum(volumes)),
                contype=SCENE_BIT,
                conaffinity=SCENE_BIT | ROBOT_BIT,
                friction=[self.cfg.friction, 0.005, 0.0001],
                rgba=list(self.rgba[k]),
            )

    def start_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        cfg = self.cfg
        c = self.base_centre()
        top = c[2] + cfg.base_size[2] / 2
        lid_edge = c[1] + cfg.base_size[1] / 2 - cfg.lid_size[1]
        return {  # fingers down, the palms facing +y / -y: the right hand above the lid's free
            # edge, the left one above the base's +x ledge
            "r": (np.array([c[0], lid_edge - 0.08, top + 0.20]), PALM_TO_LEFT),
            "l": (np.array([c[0] + 0.13, c[1] + 0.12, top + 0.20]), PALM_TO_RIGHT),
        }

    def contact_group_geoms(self, model: mujoco.MjModel) -> dict[str, list[str]]:
        return {"table": ["table"]}

    def obstacle_geoms(self) -> list[str]:
        return ["table"]

    def sensor_groups(self) -> dict[str, list[tuple[str, str, str]]]:
        base = ("XBODY", self.base_body)
        return super().sensor_groups() | {
            "base_pos": [("FRAMEPOS", *base)],
            "base_quat": [("FRAMEQUAT", *base)],
            "base_axes": [(f"FRAME{a}AXIS", *base) for a in "XYZ"],
            "base_linvel": [("FRAMELINVEL", *base)],
            "base_angvel": [("FRAMEANGVEL", *base)],
        }

    def _resolve(self, model: mujoco.MjModel) -> None:
        super()._resolve(model)
        # turn(hinge, theta*)^T: from the goal lid's orientation back to the start's (in the
        # base frame the hinge axis is HINGE_AXIS whatever the base's yaw).
        untarget = _rot_axis(HINGE_AXIS, self.cfg.target_angle).T
        self._untarget = torch.as_tensor(untarget, dtype=torch.float32)
        self._base_half = torch.tensor(self.cfg.base_size, dtype=torch.float32) / 2
        # The base's boxes (centre, half extents; base frame) for the left hand's reach.
        self._base_boxes = [
            (torch.tensor(p.pos, dtype=torch.float32), torch.tensor(p.shape.size) / 2)
            for p in self.base_parts()
        ]
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, self.base_body)
        self.base_qpos = int(model.jnt_qposadr[model.body_jntadr[body]])

    # ----- reset -----
    def reset_copy(self, model, data, rng) -> np.ndarray:
        cfg = self.cfg
        mujoco.mj_resetData(model, data)
        self.reset_robots(model, data, rng)
        c = self.base_centre()
        xy_noise, yaw_noise = cfg.xy_noise, cfg.yaw_noise
        if cfg.dr.enabled:  # collection's randomisation: the box's placement varies more
            xy_noise, yaw_noise = (
                xy_noise + cfg.dr.pose_noise_pos,
                yaw_noise + cfg.dr.pose_noise_yaw,
            )
        c[:2] += rng.uniform(-1, 1, 2) * xy_noise
        c[2] += 1e-4
        yaw = rng.uniform(-1, 1) * yaw_noise
        rot = _rot_axis(np.array([0.0, 0.0, 1.0]), yaw)
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        data.qpos[self.base_qpos : self.base_qpos + 7] = [*c, *quat]
        q = self.target_qpos
        data.qpos[q : q + 7] = [*(c + rot @ self.lid_offset()), *quat]
        mujoco.mj_forward(model, data)
        # The goal: the lid turned theta* about the hinge.
        hinge = c + rot @ self.hinge_offset()
        turn = _rot_axis(rot @ HINGE_AXIS, cfg.target_angle)
        centre = hinge + turn @ (rot @ (self.lid_offset() - self.hinge_offset()))
        goal_rot = turn @ rot
        goal_quat = np.zeros(4)
        mujoco.mju_mat2Quat(goal_quat, goal_rot.reshape(-1))
        return np.concatenate([centre, goal_quat])

    # ----- reads -----
    def lid_angle(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N,) theta: the lid's turn about the hinge relative to the base."""
        base, lid = r["base_axes"], r["obj_axes"]  # rows: the frames' axes in the world
        rel = base @ lid.transpose(1, 2)  # R_base^T R_lid
        # A turn by theta about -x: rel[1, 1] = cos, rel[2, 1] = -sin.
        return torch.atan2(-rel[:, 2, 1], rel[:, 1, 1])

    def base_tilt(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N,) the base's orientation displacement from its start (rad). The start is not
        stored: it is the goal's lid orientation turned back by theta* about the hinge (the
        goal is the lid turned theta* from the closed lid, which sits as the base does)."""
        goal = quat_to_mat(r["goal_pose"][:, 3:7].to(r["base_axes"].dtype))  # R_goal
        start = goal @ self._untarget.to(goal.dtype)  # R_start = R_goal turn(a, theta*)^T
        # rel = R_start^T R_base; `base_axes` rows are the base's axes: R_base^T.
        rel = start.transpose(1, 2) @ r["base_axes"].transpose(1, 2)
        trace = rel.diagonal(dim1=1, dim2=2).sum(-1)
        return torch.arccos(((trace - 1.0) / 2.0).clamp(-1.0, 1.0))

    def base_distance(self, r: dict[str, torch.Tensor], points: torch.Tensor) -> torch.Tensor:
        """(N, P) distance of world points (N, P, 3) to the base (the nearest of its boxes)."""
        local = (points - r["base_pos"][:, None]) @ r["base_axes"].transpose(1, 2)
        out = None
        for centre, half in self._base_boxes:  # made once in `_resolve`
            off = local - centre.to(local.dtype)
            d = (off.abs() - half.to(local.dtype)).clamp(min=0.0).norm(dim=-1)
            out = d if out is None else torch.minimum(out, d)
        return out

    def privileged_layout(self) -> dict[str, int]:
        return super().privileged_layout() | {"base_pose": 7, "base_vel": 6, "lid_angle": 1}

    def privileged(self, r: dict[str, torch.Tensor], prev_action: torch.Tensor) -> torch.Tensor:
        extra = [
            r["base_pos"],
            r["base_quat"],
            r["base_linvel"],
            r["base_angvel"],
            self.lid_angle(r)[:, None],
        ]
        return torch.cat([super().privileged(r, prev_action), *extra], dim=1)

    # ----- reward -----
    def progress(self, r: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        theta = self.lid_angle(r)
        return theta / self.cfg.target_angle, (theta - self.cfg.target_angle).abs()

    def goal_tolerance(self) -> float:
        return self.cfg.angle_tolerance

    def contact_gate(self, r: dict[str, torch.Tensor], tip: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        half = self._base_half.to(r["base_pos"].dtype)  # made once in `_resolve`
        lowest = r["base_pos"][:, 2] - (r["base_axes"][:, :, 2].abs() * half).sum(dim=1)
        on_table = lowest < cfg.table_top + cfg.on_table
        return on_table & (self.base_tilt(r) < cfg.max_tilt)

    def reward(self, r, kp_dist, gate, action, state):
        # Each hand's reach against its part: the right hand's to the lid (the simulation's
        # keypoint distances), the left hand's to the base.
        left = ~self._right_kp
        kp_dist = kp_dist.clone()
        kp_dist[:, left] = self.base_distance(r, r["kp_pos"][:, left])
        return super().reward(r, kp_dist, gate, action, state)

    def failed(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        return r["base_pos"][:, 2] < self.cfg.table_top - 0.05


# The left hand over the waffle iron's base handle: fingers down, the palmar side towards the
# robots (flange +x = -x), so that its fingers line up along the handle (y); pressing bends
# them and moves the palm away from the lid (+x).
PALM_TO_ROBOTS = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class WaffleOpeningConfig(BoxOpeningConfig):
    """A waffle iron on the table (our frame, metres): a base plate and a lid plate hinged
    behind its +y edge, each with a handle bar (`WaffleOpening`)."""

    base_size: tuple[float, float, float] = (0.26, 0.22, 0.07)  # x (along the hinge), y, z
    base_mass: float = 1.0  # kg, plate, handle and foot (spread by volume)
    lid_size: tuple[float, float, float] = (0.22, 0.20, 0.04)  # the plate: its -y edge 2 cm in
    lid_mass: float = 0.35  # plate and handle
    # The lid's handle: x, y (out from the lid's free edge: 3 cm past the base's face), z; its
    # centre this far above the lid plate's mid-plane (its underside 1 cm above the base).
    lid_handle: tuple[float, float, float] = (0.14, 0.05, 0.02)
    lid_handle_z: float = 0.0
    # The base's handle: x (out from its +x face), y, z; its top flush with the base's top.
    base_handle: tuple[float, float, float] = (0.07, 0.14, 0.02)
    base_foot: float = 0.02  # m (x) of the foot under the base handle's end
    stop_x: float = 0.08  # the lid stops at x = +/- this (base frame)
    # The hinge axis this far behind the base's (and the closed lid's) +y edge, at the base's
    # top: the thick lid's edge swings clear of the base's (on the edge itself, the two grind
    # and hold a lid pushed onto its stops short of them).
    hinge_gap: float = 0.01
    object_x: float = 0.40  # 5 cm nearer than the box: the base's handle within the left's reach


class WaffleOpening(BoxOpening):
    """Open a waffle iron's hinged lid a quarter turn while its heavy base stays on the table.

    The paper's second Bimanual Object Opening object (ARCTIC's waffle iron), built from
    primitives at the paper's scale (the LEAP hand is about 1.5 times a human hand). All but
    the geometry is `BoxOpening`'s: the lid (the target) a free body held on its hinge by two
    `connect` constraints, the hinge's damping and friction, the stops at 1.62 rad, phi =
    theta / 1.57, success |theta - 1.57| < 0.10 held 17 steps, the gate (the base on the table
    and within 0.20 rad of its start orientation), w_r 5, w_t 100, w_s 200, 120 steps, the
    right hand's reach measured to the lid and the left's to the base (its plate, handle and
    foot); ContactExplorer's target parts are the lid (with its handle) and the base (plate,
    handle and foot).

    Sizes (x along the hinge, as the box's): the base plate 26 x 22 x 7 cm on the table (top
    at 0.10 m, 0.40 m in front of the robots, 5 cm nearer than the box), 1.0 kg with a handle
    bar 7 x 14 x 2 cm out of its +x face (top flush with the base's top) whose end stands on a
    2 cm foot; the lid plate 22 x 20 x 4 cm on the base, its back flush with the base's back
    (+y) edge and its free (-y) edge 2 cm in from the base's front face, 0.35 kg with a handle
    bar 14 x 5 x 2 cm out of that edge (3 cm past the base's face, its underside 1 cm above
    the base: fingertips get under it). The hinge axis runs 1 cm behind the base's top back
    edge (on the edge, the thick lid grinds on it); the stops catch the lid at 1.62 rad, and
    its balance is near 1.4 rad: a lid pushed past that falls onto the stops, inside the
    goal. The target shape is the lid with its handle (a `CompositeShape`: ContactExplorer's
    surface points and regions cover both). The right hand starts 20 cm above the handle's
    free edge, fingers down (as the box's); the left one 24 cm above the base's handle,
    fingers down along it, its palmar side towards the robots.

    Solvable: `LiftLid` with this task's `lift_lid` (the left hand presses the base's handle;
    the right hand's pads go under the lid's handle, turn with the lid and slide 4 cm along
    it towards the hinge, so that the right arm still reaches it near a quarter turn) opens
    it in 48 of 48 seeded copies (24 each on seeds 1 and 2; 16 of 16 on seed 0, 47 of 48 on
    seeds 3-5), in about 88 of the 120 steps.

    Unlike ARCTIC's waffle iron: boxes instead of its rounded plates and moulded handles (no
    grid pattern, no cord), a plain hinge without a spring or latch, masses guessed for a
    household iron at this scale, and the base's handle on its +x side where the left hand
    reaches it clear of the lid's sweep (the real one's is at the front, under the lid's,
    the right hand's side); its foot is ours: pressed beyond the base's footprint, the bar
    levered the base over its edge.
    """

    name = "waffle_opening"
    description = (
        "Bimanual Object Opening: two xArm + LEAP robots open a waffle iron's hinged lid a "
        "quarter turn while its base stays on the table"
    )
    Config = WaffleOpeningConfig
    cfg: WaffleOpeningConfig
    base_body = "waffle_base"
    lift_lid: ClassVar[dict] = {"inward": 0.04, "hold_left": True}
    rgba = ((0.22, 0.22, 0.24, 1.0), (0.72, 0.72, 0.75, 1.0))

    def lid_shape(self) -> CompositeShape:
        cfg = self.cfg
        ly, hy = cfg.lid_size[1], cfg.lid_handle[1]
        handle = ShapePart(
            ObjectShape("box", cfg.lid_handle), (0.0, -(ly + hy) / 2, cfg.lid_handle_z)
        )
        return CompositeShape("waffle_lid", (ShapePart(ObjectShape("box", cfg.lid_size)), handle))

    def base_parts(self) -> tuple[ShapePart, ...]:
        cfg = self.cfg
        bx, _, bz = cfg.base_size
        hx, _, hz = cfg.base_handle
        handle = ShapePart(ObjectShape("box", cfg.base_handle), ((bx + hx) / 2, 0.0, (bz - hz) / 2))
        # A foot under the handle's end, on the table: pressed, the handle does not lever the
        # base over its +x edge.
        fx = cfg.base_foot
        foot = ShapePart(
            ObjectShape("box", (fx, cfg.base_handle[1], bz - hz)),
            (bx / 2 + hx - fx / 2, 0.0, -hz / 2),
        )
        return (ShapePart(ObjectShape("box", cfg.base_size)), handle, foot)

    def stop_xs(self) -> tuple[float, ...]:
        return (-self.cfg.stop_x, self.cfg.stop_x)

    def hinge_offset(self) -> np.ndarray:
        _, by, bz = self.cfg.base_size
        return np.array([0.0, by / 2 + self.cfg.hinge_gap, bz / 2])

    def lift_offset(self) -> tuple[float, float]:
        """The base's -y face and the underside of the lid's handle (relative to the hinge)."""
        cfg = self.cfg
        under = cfg.lid_size[2] / 2 + cfg.lid_handle_z - cfg.lid_handle[2] / 2
        return -cfg.base_size[1] - cfg.hinge_gap, under

    def hold_point(self) -> np.ndarray:
        """1 cm above the base's handle, 2.5 cm in from its end (base frame)."""
        bx, _, bz = self.cfg.base_size
        return np.array([bx / 2 + self.cfg.base_handle[0] - 0.025, 0.0, bz / 2 + 0.01])

    def start_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        cfg = self.cfg
        c = self.base_centre()
        top = c[2] + cfg.base_size[2] / 2
        edge = c[1] + cfg.base_size[1] / 2 - cfg.lid_size[1] - cfg.lid_handle[1]
        hold = c + self.hold_point()
        return {  # the right hand above the lid handle's free edge, the left above the base's
            "r": (np.array([c[0], edge - 0.08, top + 0.20]), PALM_TO_LEFT),
            "l": (np.array([hold[0] + 0.02, hold[1], top + 0.24]), PALM_TO_ROBOTS),
        }


def _rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, axis, angle)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)
