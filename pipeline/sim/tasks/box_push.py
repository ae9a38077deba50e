"""Box Push, the paper's object-state diagnostic (appendix, "Object State Clustering Ablation").

An actuated ball pushes a box that starts at either end of a wall to a goal in the middle. The
two starts need opposite pushes, each with the box's outer face. The box on the +x side starts
turned by half a turn, so that the outer face is the same face of the box (the same surface
regions) on both sides: the paper's point is that one global contact counter then saturates
on the contact pattern of whichever side is learnt first and stops paying for it on the other
side, where it is still needed, while counters per object-state cluster keep it novel there.
With the box unturned on both sides the two pushes use opposite faces, whose counts do not
interfere, and the diagnostic cannot tell the two apart (`mirrored_start=False`: in 13 runs of
that layout, ContactExplorer and the single-state counter were within each other's seed spread).
Sizes follow the authors' published implementation: ball radius 0.15, box side 2, box centre
at x = -3 or 3, goal at the origin, ball starting at (0, -3), 200-step episodes, success within
0.5 of the goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from pipeline.sim.ik import clean_action
from pipeline.sim.objects import ObjectShape
from pipeline.sim.robot import ROBOT_BIT, SCENE_BIT, base_spec
from pipeline.sim.tasks.base import Task, TaskConfig

NUM_RING = 8  # keypoints around the ball's equator: the ball is one "finger"


@dataclass(frozen=True)
class BoxPushConfig(TaskConfig):
    """Box Push geometry and the reward template rescaled to its size."""

    episode_steps: int = 200
    ball_radius: float = 0.15
    box_side: float = 2.0
    box_start_x: float = 3.0  # the box starts at x = -3 or +3, half of the episodes each
    ball_start: tuple[float, float] = (0.0, -3.0)
    box_mass: float = 10.0  # kg
    ball_mass: float = 5.0
    ball_kp: float = 800.0  # N/m position servo on each planar axis
    ball_damping: float = 200.0
    step_scale: float = 0.3  # m of ball target motion per control step at |action| = 1
    success_threshold: float = 0.5
    # As in the authors' implementation: the box at the goal is a success, touching or not.
    success_needs_contact: bool = False
    success_hold_steps: int = 1
    reach_init: float = 4.0
    goal_init: float = 3.5
    contact_distance: float = 0.12  # surface points on a 2 m box are ~0.15 m apart
    kernel_scale: float = 0.6  # the hand tasks' 3 cm kernel scaled to the 2 m box
    start_noise: float = 0.1
    # The +x start turns the box by 180 deg about z: both starts push the same face (see above).
    mirrored_start: bool = True


class BallController:
    """Batched: action (N, 2) in [-1, 1] = delta of the ball's planar position target."""

    action_dim = 2
    sensor_keys = ("ball_q",)

    def __init__(self, nu: int, n: int, act: np.ndarray, scale: float, limit: float):
        self.ctrl = np.zeros((n, nu))
        self.act, self.scale, self.limit = act, scale, limit

    def reset_copy(self, i: int, data: mujoco.MjData) -> None:
        """Start from the copy's targets after its reset."""
        self.ctrl[i] = data.ctrl

    def compute(self, buf: dict, action: np.ndarray) -> np.ndarray:
        """Targets move from the ball's measured position, within the arena."""
        a = clean_action(action)
        self.ctrl[:, self.act] = np.clip(buf["ball_q"] + self.scale * a, -self.limit, self.limit)
        return self.ctrl


class BoxPush(Task):
    """Push a box from either end of a wall to the middle with a ball."""

    name = "box_push"
    description = "Box Push diagnostic: a ball pushes a box from either end of a wall to the goal"
    Config = BoxPushConfig
    cfg: BoxPushConfig
    action_dim = BallController.action_dim
    proprio_dim = 2  # the ball's position
    arena = 6.0
    # Without an entropy bonus the policy's std collapses (entropy 2.4 -> 0 by 2M steps) on
    # whichever start it solves first, and on some fresh seeds it never finds the other one.
    # 0.01 is the candidate (issue 22: it solved both starts on seeds 42 and 43, where 0.0
    # solved one), not yet the default: on seed 7 it delays learning past 0.55M steps.
    ppo_entropy_coef = 0.0

    def build_spec(self) -> mujoco.MjSpec:
        cfg = self.cfg
        self.target_shape = ObjectShape("box", (cfg.box_side,) * 3)
        spec = base_spec(**cfg.physics())
        spec.stat.extent = 8.0
        spec.stat.center = [0, 0, 0]
        spec.worldbody.add_geom(
            name="floor",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[self.arena + 1, self.arena + 1, 0.1],
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[0.3, 0.005, 0.0001],
            rgba=[0.55, 0.6, 0.65, 1],
        )
        half = cfg.box_side / 2
        spec.worldbody.add_geom(
            name="wall",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[cfg.box_start_x + half + 1.0, 0.15, 0.6],
            pos=[0, half + 0.2, 0.6],
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[0.1, 0.005, 0.0001],
            rgba=[0.4, 0.4, 0.45, 1],
        )
        spec.worldbody.add_site(
            name="goal",
            pos=[0, 0, 0.01],
            size=[0.3, 0.01, 0],
            rgba=[0, 1, 0, 0.5],
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        )
        box = spec.worldbody.add_body(name="target", pos=[cfg.box_start_x, 0, half])
        box.add_freejoint(name="target_joint")
        box.add_geom(
            name="target_geom",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[half] * 3,
            mass=cfg.box_mass,
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[0.3, 0.005, 0.0001],
            rgba=[0.9, 0.5, 0.2, 1],
        )
        ball = spec.worldbody.add_body(name="ball", pos=[0, 0, cfg.ball_radius])
        for axis, name in (([1, 0, 0], "ball_x"), ([0, 1, 0], "ball_y")):
            ball.add_joint(
                name=name,
                type=mujoco.mjtJoint.mjJNT_SLIDE,
                axis=axis,
                damping=cfg.ball_damping,
                range=[-self.arena, self.arena],
            )
            act = spec.add_actuator(name=f"{name}_act", target=name)
            act.trntype = mujoco.mjtTrn.mjTRN_JOINT
            act.set_to_position(kp=cfg.ball_kp)
        ball.add_geom(
            name="ball_geom",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[cfg.ball_radius, 0, 0],
            mass=cfg.ball_mass,
            contype=ROBOT_BIT,
            conaffinity=SCENE_BIT,
            friction=[0.3, 0.005, 0.0001],
            rgba=[0.2, 0.4, 0.9, 1],
        )
        # Keypoints on the ball's equator, normals pointing outwards (site z axis).
        for k in range(NUM_RING):
            ang = 2 * np.pi * k / NUM_RING
            c, s = np.cos(ang), np.sin(ang)
            # Rotate +z onto (c, s, 0): a quarter turn about the axis (-s, c, 0).
            quat = [np.cos(np.pi / 4), -s * np.sin(np.pi / 4), c * np.sin(np.pi / 4), 0.0]
            ball.add_site(
                name=f"ball_kp{k}",
                pos=[cfg.ball_radius * c, cfg.ball_radius * s, 0],
                quat=quat,
                size=[0.03, 0, 0],
            )
        return spec

    def _resolve(self, model: mujoco.MjModel) -> None:
        super()._resolve(model)
        joints = [model.joint(n).id for n in ("ball_x", "ball_y")]
        self.ball_qpos = model.jnt_qposadr[joints].copy()
        self.ball_dof = model.jnt_dofadr[joints].copy()
        self.ball_act = np.array([model.actuator(f"{n}_act").id for n in ("ball_x", "ball_y")])

    def keypoint_site_names(self) -> list[str]:
        return [f"ball_kp{k}" for k in range(NUM_RING)]

    def keypoint_fingers(self) -> list[int]:
        return [0] * NUM_RING

    def keypoint_is_tip(self) -> list[bool]:
        return [True] * NUM_RING

    def contact_group_geoms(self, model: mujoco.MjModel) -> dict[str, list[str]]:
        return {"ball": ["ball_geom"]}

    def obstacle_geoms(self) -> list[str]:
        return ["wall"]

    def make_controller(self, model: mujoco.MjModel, n: int) -> BallController:
        return BallController(model.nu, n, self.ball_act, self.cfg.step_scale, self.arena)

    def reset_copy(self, model, data, rng) -> np.ndarray:
        cfg = self.cfg
        mujoco.mj_resetData(model, data)
        side = 1.0 if rng.random() < 0.5 else -1.0
        noise = rng.uniform(-cfg.start_noise, cfg.start_noise, 2)
        ball = np.array(cfg.ball_start) + noise
        data.qpos[self.ball_qpos] = ball
        data.ctrl[self.ball_act] = ball
        q = self.target_qpos
        data.qpos[q : q + 3] = [side * cfg.box_start_x, 0.0, cfg.box_side / 2 + 1e-3]
        turned = side > 0 and cfg.mirrored_start  # half a turn about z: (w, x, y, z) = (0, 0, 0, 1)
        data.qpos[q + 3 : q + 7] = [0, 0, 0, 1] if turned else [1, 0, 0, 0]
        mujoco.mj_forward(model, data)
        return np.array([0.0, 0.0, cfg.box_side / 2, 1.0, 0.0, 0.0, 0.0])

    def sensor_groups(self) -> dict[str, list[tuple[str, str, str]]]:
        joints = ("ball_x", "ball_y")
        return super().sensor_groups() | {
            "ball_q": [("JOINTPOS", "JOINT", j) for j in joints],
            "ball_v": [("JOINTVEL", "JOINT", j) for j in joints],
        }

    def privileged_layout(self) -> dict[str, int]:
        return {
            "ball_pos": 2,
            "ball_vel": 2,
            "target_pose": 7,
            "target_vel": 6,
            "goal_pos": 3,
            "rel_ball_target": 2,
            "rel_target_goal": 3,
            "contact": 1,
            "prev_action": self.action_dim,
        }

    def privileged(self, r: dict[str, torch.Tensor], prev_action: torch.Tensor) -> torch.Tensor:
        obj = r["obj_pose"][:, :3]
        parts = [
            r["ball_q"],
            r["ball_v"],
            r["obj_pose"],
            r["obj_vel"],
            r["goal_pose"][:, :3],
            r["ball_q"] - obj[:, :2],
            r["goal_pose"][:, :3] - obj,
            r["target_contact"][:, :1],
            prev_action,
        ]
        return torch.cat(parts, dim=1)

    def proprio(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        return r["ball_q"]

    def contact_gate(self, r: dict[str, torch.Tensor], tip: torch.Tensor) -> torch.Tensor:
        return r["target_contact"][:, 0] > 0
