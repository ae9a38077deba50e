"""Grasping: pick an everyday object up off a table and lift it to its goal height.

Appendix: OakInk objects (a camera, a mug, a drill) on a table; contact gate c_t = tip_t or
table_t; success once the object is lifted to its goal height. The paper uses it to show that
exploration does not hurt a task that needs little of it. No task file of the authors' is
published; ours:
- the three objects built from primitives (`OBJECTS`), in the OakInk shapes' proportions and
  scaled to the LEAP hand (about 1.5 times a human hand): a compact camera with its lens, a mug
  with a handle one can hook a finger through, a pistol drill standing on its battery;
- `object` picks one (the simulation has one target shape per run: ContactExplorer's surface
  regions and counters are the object's); sweeps over objects are one run per object;
- the object stands on a table at z 0.10, 0.42 m in front of the arm, its position jittered by
  2 cm and its yaw by 0.5 rad per episode; the goal is 0.20 m above its start (the template's
  0.075 m tolerance, held 5 steps, under the gate);
- the hand starts above it, pointing down, as in singulation (higher over the drill).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from pipeline.sim.objects import CompositeShape, ObjectShape, ShapePart
from pipeline.sim.robot import ROBOT_BIT, SCENE_BIT
from pipeline.sim.tasks.hand_arm import HandArmConfig, HandArmTask, add_target_body

_Y_AXIS = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # a part's z axis turned onto -y
_X_AXIS = (np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0)  # ... onto +x


def _box(x, y, z, pos=(0.0, 0.0, 0.0)) -> ShapePart:
    return ShapePart(ObjectShape("box", (x, y, z)), pos)


# Object frames: the origin at the middle of the bottom face's footprint, z up; sizes in metres.
OBJECTS: dict[str, tuple[CompositeShape, float]] = {
    # A compact camera: body 13 x 5.5 x 8 cm, a lens 6 cm across standing 4 cm off its front.
    "camera": (
        CompositeShape(
            "camera",
            (
                _box(0.13, 0.055, 0.08, (0.0, 0.0, 0.04)),
                ShapePart(ObjectShape("cylinder", (0.03, 0.04)), (0.015, -0.0475, 0.04), _Y_AXIS),
                _box(0.03, 0.03, 0.015, (-0.04, 0.0, 0.0875)),  # the grip-side dial and flash
            ),
        ),
        0.35,
    ),
    # A mug: 9 cm across, 10.5 cm high; a C handle of three bars with a 2.6 cm hole.
    "mug": (
        CompositeShape(
            "mug",
            (
                ShapePart(ObjectShape("cylinder", (0.045, 0.105)), (0.0, 0.0, 0.0525)),
                _box(0.014, 0.02, 0.075, (0.079, 0.0, 0.0525)),
                _box(0.04, 0.02, 0.014, (0.06, 0.0, 0.083)),
                _box(0.04, 0.02, 0.014, (0.06, 0.0, 0.022)),
            ),
        ),
        0.3,
    ),
    # A pistol drill standing on its battery: battery 9 x 7 x 4.5 cm, a 4.5 x 5 x 12 cm grip,
    # a 19 x 6 x 7.5 cm housing on top and a chuck 3.6 cm across in front.
    "drill": (
        CompositeShape(
            "drill",
            (
                _box(0.09, 0.07, 0.045, (0.0, 0.0, 0.0225)),
                _box(0.045, 0.05, 0.12, (0.0, 0.0, 0.105)),
                _box(0.19, 0.06, 0.075, (0.04, 0.0, 0.2025)),
                ShapePart(ObjectShape("cylinder", (0.018, 0.05)), (0.16, 0.0, 0.2025), _X_AXIS),
            ),
        ),
        0.6,
    ),
}


# The middle of the mug handle's bar, in the mug's frame (the scripted handle pinch aims there).
HANDLE_BAR = (0.079, 0.0, 0.05)


@dataclass(frozen=True)
class GraspingConfig(HandArmConfig):
    """Table, object and goal of the grasping task (our frame, metres)."""

    object: str = "mug"  # one of OBJECTS
    table_top: float = 0.10
    object_xy: tuple[float, float] = (0.42, 0.0)
    object_xy_noise: float = 0.02  # m, uniform per axis per episode
    object_yaw_noise: float = 0.5  # rad, uniform per episode
    object_friction: float = 0.8
    lift_height: float = 0.20  # goal: the object's origin this far above its start
    start_pos: tuple[float, float, float] = (0.40, 0.0, 0.45)
    start_clearance: float = 0.27  # the flange at least this far above the object's top
    fall_height: float = 0.03  # object below this (under the table top): failed

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.object not in OBJECTS:
            raise ValueError(
                f"grasping object {self.object!r} is not one of {', '.join(sorted(OBJECTS))}"
            )


class Grasping(HandArmTask):
    """Lift a camera, mug or drill 0.2 m off a table."""

    name = "grasping"
    description = "Grasping: lift a camera, mug or drill (an OakInk shape) 0.2 m off a table"
    Config = GraspingConfig
    cfg: GraspingConfig

    def build_scene(self, spec: mujoco.MjSpec) -> None:
        cfg = self.cfg
        shape, mass = OBJECTS[cfg.object]
        self.target_shape = shape
        x, y = cfg.object_xy
        spec.worldbody.add_geom(
            name="table",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.25, 0.35, 0.01],
            pos=[x, y, cfg.table_top - 0.01],
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[0.6, 0.005, 0.0001],
            rgba=[0.6, 0.45, 0.3, 1],
        )
        add_target_body(
            spec,
            shape,
            mass,
            pos=(x, y, cfg.table_top + 0.1),
            friction=cfg.object_friction,
            rgba=(0.85, 0.85, 0.8, 1) if cfg.object == "mug" else (0.2, 0.2, 0.22, 1),
        )

    def start_pose(self, model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
        """`start_pos`, raised where the object is tall (the drill) so that the fingertips
        start about 7 cm above its top."""
        pos, rot = super().start_pose(model)
        top = self.cfg.table_top + self.target_shape.size[2]
        pos[2] = max(pos[2], top + self.cfg.start_clearance)
        return pos, rot

    def contact_group_geoms(self, model: mujoco.MjModel) -> dict[str, list[str]]:
        return {"table": ["table"]}

    def obstacle_geoms(self) -> list[str]:
        return ["table"]

    def reset_copy(self, model, data, rng) -> np.ndarray:
        cfg = self.cfg
        mujoco.mj_resetData(model, data)
        self.reset_robot(model, data, rng)
        xy = np.array(cfg.object_xy) + rng.uniform(-1, 1, 2) * cfg.object_xy_noise
        yaw = rng.uniform(-1, 1) * cfg.object_yaw_noise
        q = self.target_qpos
        data.qpos[q : q + 3] = [xy[0], xy[1], cfg.table_top + 1e-4]
        data.qpos[q + 3 : q + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        mujoco.mj_forward(model, data)
        return np.array([xy[0], xy[1], cfg.table_top + cfg.lift_height, 1.0, 0.0, 0.0, 0.0])

    def contact_gate(self, r: dict[str, torch.Tensor], tip: torch.Tensor) -> torch.Tensor:
        return tip | (r["target_contact"][:, 0] > 0)
