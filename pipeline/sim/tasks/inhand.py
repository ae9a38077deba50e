"""In-hand reorientation: turn an object held in the LEAP hand to a random goal orientation.

Appendix (In-Hand Reorientation) and the published task (`InhandManipulationLeap`):
    r = w_p ||p - p*|| + w_q / (|theta| + eps) + w_a ||a||^2 + w_s [|theta| <= tau],
theta the geodesic angle between the object's and the goal's orientation, w_p = -10, w_q = 1,
w_a = -2e-4, w_s = 250, tau = 0.3 rad, eps = 0.1; the episode is reset when the object falls
0.24 m. There is no reach term and no contact gate in this reward.

Ours:
- hand-only: the xArm holds one pose (its joint targets never change) and the action is the 16
  hand joint-target deltas (`HandOnlyController` in delta mode), so the real rig runs it with
  the arm standing still; proprioception is still the 23 joints;
- `facing="up"`: the palm faces up, the object rests in it (fingers slightly cupped);
  `facing="down"`: the palm faces down and the object starts grasped, held against gravity;
- the start is one settled state per task build: the object is put on (up) or under (down)
  the palm and simulated until it rests (down: without gravity while the fingers close to the
  grasp, then with gravity); a start that does not hold raises at build;
- objects: a 7 cm cube, a slender 16 x 3 x 3 cm cuboid (the paper's down-facing "Cube
  (16x3x3)"), and two composites standing in for the paper's elephant and teapot;
- the goal: a uniformly random orientation (`goal="random"`), or a random turn about the
  vertical (`goal="z"`, easier); its position is the start position;
- success: theta <= tau held for `success_hold_steps` steps (the episode then ends); failed:
  the object 0.24 m below its start;
- 10 Hz control (the published 15 Hz is not a whole number of our 5 ms physics steps), 400
  steps (the published 40 s); the hand's links collide with each other (a finger gait needs
  it).
ContactExplorer: the hand's keypoints against the object's surface; no obstacle boxes (the
palm is the hand's own); the gate read for diagnostics is any keypoint or palm contact.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch

from pipeline.sim.ik import HandOnlyController
from pipeline.sim.objects import CompositeShape, ObjectShape, ShapePart
from pipeline.sim.robot import HandConfig
from pipeline.sim.tasks.base import RewardState
from pipeline.sim.tasks.hand_arm import HandArmConfig, HandArmTask, add_target_body

# Flange orientations (columns: the flange axes in the world). The palmar side faces the
# flange's +x and the fingers point along its +z (`robot.py`): here the fingers point along +x.
PALM_UP = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
PALM_DOWN = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])

_C45, _C22, _S22 = np.cos(np.pi / 4), np.cos(np.pi / 8), np.sin(np.pi / 8)
_C67, _S67 = np.cos(3 * np.pi / 8), np.sin(3 * np.pi / 8)


def _part(kind: str, size, pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0)) -> ShapePart:
    return ShapePart(ObjectShape(kind, tuple(size)), pos, quat)


# name -> (shape, mass kg); every frame's origin near the object's middle.
OBJECTS: dict[str, tuple[ObjectShape | CompositeShape, float]] = {
    "cube": (ObjectShape("box", (0.07, 0.07, 0.07)), 0.10),
    "slender": (ObjectShape("box", (0.16, 0.03, 0.03)), 0.06),
    # An elephant about 10 x 6 x 8 cm: body, head, trunk pointing down, ears, four legs.
    "elephant": (
        CompositeShape(
            "elephant",
            (
                _part("capsule", (0.026, 0.04), (0.0, 0.0, 0.0), (_C45, 0.0, _C45, 0.0)),
                _part("sphere", (0.021,), (0.045, 0.0, 0.016)),
                _part("capsule", (0.008, 0.03), (0.068, 0.0, -0.008), (_C67, 0.0, _S67, 0.0)),
                _part("box", (0.006, 0.055, 0.03), (0.04, 0.0, 0.022)),
                *(
                    _part("cylinder", (0.01, 0.03), (x, y, -0.033))
                    for x in (-0.022, 0.022)
                    for y in (-0.014, 0.014)
                ),
            ),
        ),
        0.10,
    ),
    # A teapot about 12 x 7 x 8 cm: a round body, a spout, a handle of three bars, a lid knob.
    "teapot": (
        CompositeShape(
            "teapot",
            (
                _part("sphere", (0.034,)),
                _part("capsule", (0.007, 0.035), (0.045, 0.0, 0.008), (_C22, 0.0, _S22, 0.0)),
                _part("box", (0.008, 0.014, 0.045), (-0.05, 0.0, 0.0)),
                _part("box", (0.024, 0.014, 0.008), (-0.04, 0.0, 0.019)),
                _part("box", (0.024, 0.014, 0.008), (-0.04, 0.0, -0.019)),
                _part("cylinder", (0.01, 0.014), (0.0, 0.0, 0.038)),
            ),
        ),
        0.12,
    ),
}

# Hand joint targets (LEAP motor order) of the starts, per facing: a shallow cup (palm up) and
# a grasp that holds the object under the palm (palm down).
START_HAND: dict[str, tuple[float, ...]] = {
    "up": (0.0, 0.3, 0.3, 0.3) * 3 + (0.5, 0.3, 0.3, 0.3),
    "down": (0.0, 1.5, 1.2, 0.8) * 3 + (1.5, 0.3, 1.0, 1.0),
}


@dataclass(frozen=True)
class InHandConfig(HandArmConfig):
    """Hand pose, object, goal and the in-hand reward (our frame, metres, radians)."""

    facing: str = "up"  # "up" (palm up) or "down" (palm down, the object held against gravity)
    object: str = "cube"  # one of OBJECTS
    goal: str = "random"  # "random" (uniform over orientations) or "z" (about the vertical)
    control_hz: float = 10.0
    episode_steps: int = 400  # 40 s, as published (600 steps at 15 Hz)
    start_pos: tuple[float, float, float] = (0.30, 0.0, 0.35)  # the flange, held there (m)
    hand: HandConfig = field(default_factory=lambda: HandConfig(self_collision=True))
    hand_scale: float = 0.1  # rad of hand joint-target change per unit action per step
    object_friction: float = 1.0
    # The appendix's in-hand reward.
    w_pos: float = -10.0
    w_rot: float = 1.0
    w_action: float = -2e-4
    w_at_goal: float = 250.0
    rot_tolerance: float = 0.3  # tau (rad)
    rot_epsilon: float = 0.1
    success_hold_steps: int = 5  # steps within tau before success ends the episode
    drop_distance: float = 0.24  # m below the start: failed
    # The settled start: physics steps of the fingers closing (without gravity, palm down) and
    # of resting under gravity; the object must stay within `settle_tolerance` of the palm.
    close_steps: int = 200
    rest_steps: int = 300
    settle_tolerance: float = 0.08
    # The object's start: this far (m) from the middle of the palm towards the fingertips.
    start_shift: float = 0.025
    # rad, the object's start turned about the vertical: the long objects lie across the palm
    start_yaw: float = float(np.pi / 2)
    # Hand joint targets of the start (LEAP motor order); None: the facing's (`START_HAND`).
    start_hand: tuple[float, ...] | None = None
    start_noise: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.facing not in ("up", "down"):
            raise ValueError(f"in-hand facing must be 'up' or 'down', got {self.facing!r}")
        if self.object not in OBJECTS:
            raise ValueError(
                f"in-hand object {self.object!r} is not one of {', '.join(sorted(OBJECTS))}"
            )
        if self.goal not in ("random", "z"):
            raise ValueError(f"in-hand goal must be 'random' or 'z', got {self.goal!r}")
        if self.start_hand is not None and len(self.start_hand) != 16:
            raise ValueError(f"in-hand start_hand needs 16 joint targets, got {self.start_hand}")
        if not self.rot_tolerance > 0 or not self.rot_epsilon > 0:
            raise ValueError("rot_tolerance and rot_epsilon must be > 0")


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz Hamilton products a * b."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def rotation_angle(q: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """(N,) geodesic angle (rad, in [0, pi]) between unit quaternions: 2 asin |(q g^-1)_xyz|."""
    rel = quat_mul(q, quat_conj(goal))
    return 2.0 * torch.asin(torch.linalg.vector_norm(rel[..., 1:], dim=-1).clamp(max=1.0))


def random_quat(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random unit quaternion (wxyz), Shoemake's method."""
    u1, u2, u3 = rng.random(3)
    a, b = np.sqrt(1 - u1), np.sqrt(u1)
    x, y = a * np.sin(2 * np.pi * u2), a * np.cos(2 * np.pi * u2)
    z, w = b * np.sin(2 * np.pi * u3), b * np.cos(2 * np.pi * u3)
    return np.array([w, x, y, z])


def _quat_mul_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return quat_mul(torch.from_numpy(a), torch.from_numpy(b)).numpy()


class InHandReorientation(HandArmTask):
    """Turn a cube, a slender cuboid, an elephant or a teapot in the hand to a goal orientation."""

    name = "inhand"
    description = (
        "In-hand reorientation: turn an object in the hand (palm up or down) to a random goal "
        "orientation; hand-only, the arm holds still"
    )
    Config = InHandConfig
    cfg: InHandConfig
    action_dim = HandOnlyController.action_dim

    def __init__(self, cfg: InHandConfig | None = None):
        super().__init__(cfg)
        self._start_state = self._settle()

    # ----- scene --------------------------------------------------------------------------
    def build_scene(self, spec: mujoco.MjSpec) -> None:
        cfg = self.cfg
        shape, mass = OBJECTS[cfg.object]
        self.target_shape = shape
        add_target_body(
            spec,
            shape,
            mass,
            pos=(0.45, 0.0, 0.6),  # placed on the hand by `_settle`
            friction=cfg.object_friction,
            rgba=(0.9, 0.9, 0.9, 1),
        )

    def start_pose(self, model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
        rot = PALM_UP if self.cfg.facing == "up" else PALM_DOWN
        return np.array(self.cfg.start_pos, dtype=float), rot

    def contact_group_geoms(self, model: mujoco.MjModel) -> dict[str, list[str]]:
        palm = self.robot.palm_body
        geoms = np.flatnonzero(model.geom_bodyid == palm)
        names = [model.geom(int(g)).name for g in geoms if model.geom(int(g)).name]
        if not names:
            raise ValueError(f"{self.name}: the palm has no named collision geoms")
        return {"palm": names}

    def obstacle_geoms(self) -> list[str]:
        return []

    def make_controller(self, model: mujoco.MjModel, n: int) -> HandOnlyController:
        return HandOnlyController(
            model, self.robot, n, mode="delta", hand_scale=self.cfg.hand_scale
        )

    # ----- the settled start ----------------------------------------------------------------
    def _palm_point(self, data: mujoco.MjData) -> np.ndarray:
        """Where the object starts: over (up) or under (down) the middle of the palm, clear of
        the hand by 3 mm along the palm normal (rays along the normal over the object's
        footprint find the hand's highest point there)."""
        idx, m = self.robot, self.model
        frame = data.site_xmat[idx.flange_site].reshape(3, 3)
        normal, along = frame[:, 0], frame[:, 2]  # the palmar side; towards the fingertips
        side = np.cross(normal, along)
        centre = data.site_xpos[self.model.site(f"{self.hand_names.prefix}palm_center").id].copy()
        centre = centre + along * self.cfg.start_shift
        reach = 0.3
        top = None
        geom = np.zeros(1, dtype=np.int32)
        for u in np.linspace(-1.0, 1.0, 5):
            for v in np.linspace(-1.0, 1.0, 5):
                p = centre + normal * reach
                p = p + side * u * self._extent_along(side) + along * v * self._extent_along(along)
                dist = mujoco.mj_ray(m, data, p, -normal, None, 1, self.target_body, geom)
                if dist >= 0:
                    top = reach - dist if top is None else max(top, reach - dist)
        if top is None:
            raise ValueError(f"{self.name}: no hand surface under the object's start")
        return centre + normal * (top + self._extent_along(normal) + 0.003)

    def _extent_along(self, direction: np.ndarray) -> float:
        pts = np.asarray(self.surface.points)
        c, s = np.cos(self.cfg.start_yaw), np.sin(self.cfg.start_yaw)
        pts = pts @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T  # the start's turn
        return float(np.abs(pts @ direction).max())

    def _settle(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Simulate the start once: (qpos, qvel, ctrl) with the object at rest in the hand."""
        cfg, m = self.cfg, self.model
        d = mujoco.MjData(m)
        idx = self.robot
        d.qpos[idx.arm_qpos] = self._start_q
        d.ctrl[idx.arm_act] = self._start_q
        final = np.array(START_HAND[cfg.facing] if cfg.start_hand is None else cfg.start_hand)
        if final.shape != (16,):
            raise ValueError(f"{self.name}: start_hand needs 16 joint targets, got {final.shape}")
        first = final if cfg.facing == "up" else np.zeros(16)
        d.qpos[idx.hand_qpos] = first
        d.ctrl[idx.hand_act] = first
        mujoco.mj_forward(m, d)
        q = self.target_qpos
        d.qpos[q : q + 3] = self._palm_point(d)
        yaw = cfg.start_yaw
        d.qpos[q + 3 : q + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        mujoco.mj_forward(m, d)
        start = d.qpos[q : q + 3].copy()
        gravity = m.opt.gravity.copy()
        try:
            if cfg.facing == "down":
                m.opt.gravity[:] = 0.0
                for t in range(cfg.close_steps):
                    d.ctrl[idx.hand_act] = first + min(1.0, 2 * (t + 1) / cfg.close_steps) * (
                        final - first
                    )
                    mujoco.mj_step(m, d)
        finally:
            m.opt.gravity[:] = gravity
        d.ctrl[idx.hand_act] = final
        mujoco.mj_step(m, d, nstep=cfg.rest_steps)
        moved = float(np.linalg.norm(d.qpos[q : q + 3] - start))
        speed = float(np.linalg.norm(d.qvel[self.target_dof : self.target_dof + 6]))
        if not moved <= cfg.settle_tolerance or not speed < 0.05:
            raise ValueError(
                f"{self.name}: the {cfg.object} does not rest in the palm-{cfg.facing} hand "
                f"(moved {moved:.3f} m, speed {speed:.3f} after settling); adjust the start"
            )
        return d.qpos.copy(), d.qvel.copy() * 0.0, d.ctrl.copy()

    def reset_copy(self, model, data, rng) -> np.ndarray:
        qpos, qvel, ctrl = self._start_state
        mujoco.mj_resetData(model, data)
        data.qpos[:] = qpos
        data.qvel[:] = qvel
        data.ctrl[:] = ctrl
        mujoco.mj_forward(model, data)
        q = self.target_qpos
        start = qpos[q : q + 7]
        if self.cfg.goal == "random":
            quat = random_quat(rng)
        else:
            yaw = rng.uniform(-np.pi, np.pi)
            quat = _quat_mul_np(np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]), start[3:])
        return np.concatenate([start[:3], quat])

    @property
    def start_object_pose(self) -> np.ndarray:
        """(7,) the object's settled start pose (position, wxyz)."""
        q = self.target_qpos
        return self._start_state[0][q : q + 7].copy()

    # ----- observation, gate, reward ------------------------------------------------------------
    def privileged_layout(self) -> dict[str, int]:
        layout = super().privileged_layout()
        prev = layout.pop("prev_action")
        return layout | {"goal_quat": 4, "rel_rot_goal": 4, "prev_action": prev}

    def privileged(self, r: dict[str, torch.Tensor], prev_action: torch.Tensor) -> torch.Tensor:
        base = super().privileged(r, prev_action)[:, : -self.action_dim]
        goal = r["goal_pose"][:, 3:]
        rel = quat_mul(r["obj_pose"][:, 3:], quat_conj(goal))
        rel = rel * torch.where(rel[:, :1] < 0, -1.0, 1.0)  # one of the two signs: w >= 0
        return torch.cat([base, goal, rel, prev_action], dim=1)

    def contact_gate(self, r: dict[str, torch.Tensor], tip: torch.Tensor) -> torch.Tensor:
        """The hand holds the object: a keypoint (any finger link) or the palm touches it."""
        touch = (r["kp_force"] > self.cfg.contact_force).any(dim=1)
        return tip | touch | (r["target_contact"][:, 0] > 0)

    def failed(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        drop = r["goal_pose"][:, 2] - r["obj_pose"][:, 2] > self.cfg.drop_distance
        return drop | super().failed(r)

    def reward(
        self,
        r: dict[str, torch.Tensor],
        kp_dist: torch.Tensor,
        gate: torch.Tensor,
        action: torch.Tensor,
        state: RewardState,
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The appendix's in-hand terms; success once theta <= tau has held for the hold steps."""
        cfg = self.cfg
        pose, goal = r["obj_pose"], r["goal_pose"]
        d_pos = torch.linalg.vector_norm(pose[:, :3] - goal[:, :3], dim=1)
        theta = rotation_angle(pose[:, 3:], goal[:, 3:])
        at_goal = theta <= cfg.rot_tolerance
        state.hold = (state.hold + 1) * at_goal
        success = state.hold >= cfg.success_hold_steps
        terms = {
            "position": d_pos,
            "rotation": 1.0 / (theta + cfg.rot_epsilon),
            "action": (action * action).sum(dim=1),
            "at_goal": at_goal.float(),
            "success": success.float(),
            "rotation_error": theta,
            "goal_distance": d_pos,
        }
        return terms, success

    def weighted_reward(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        cfg = self.cfg
        return (
            cfg.w_pos * terms["position"]
            + cfg.w_rot * terms["rotation"]
            + cfg.w_action * terms["action"]
            + cfg.w_at_goal * terms["at_goal"]
        )
