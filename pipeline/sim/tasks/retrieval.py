"""Constrained Object Retrieval: get a cube out of a top-open box it fits too snugly to grasp.

Appendix: the cube is lower than the box's rim and the gap between cube and walls is narrower
than a LEAP finger, so the hand must slide the cube along the interior walls to bring it out.
Contact gate: c_t = tip_t or floor_t or (wall+y_t and not wall_other_t), +y being the exit wall.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from pipeline.sim.objects import ObjectShape
from pipeline.sim.robot import ROBOT_BIT, SCENE_BIT
from pipeline.sim.tasks.hand_arm import HandArmConfig, HandArmTask

WALLS = ("wall_py", "wall_ny", "wall_px", "wall_nx")


@dataclass(frozen=True)
class RetrievalConfig(HandArmConfig):
    """Box, cube and goal of the retrieval task."""

    cube_size: float = 0.07  # m edge; the box's inner width leaves 1 cm on each side
    inner: float = 0.09  # m inner width of the box (x and y)
    wall_height: float = 0.10  # m above the box floor: the cube's top stays below the rim
    wall_thickness: float = 0.01
    box_center: tuple[float, float] = (0.50, 0.0)
    cube_mass: float = 0.1  # kg
    place_noise: float = 0.004  # m, the cube's initial offset inside the box
    yaw_noise: float = 0.1  # rad
    goal_offset: tuple[float, float, float] = (0.0, 0.10, 0.17)  # goal above the +y (exit) wall
    start_pos: tuple[float, float, float] = (0.42, 0.0, 0.40)


class Retrieval(HandArmTask):
    """Slide a snug cube out of a top-open box along its walls."""

    name = "retrieval"
    description = "Constrained Object Retrieval: slide a snug cube up and out of a top-open box"
    Config = RetrievalConfig
    cfg: RetrievalConfig

    def build_scene(self, spec: mujoco.MjSpec) -> None:
        cfg = self.cfg
        self.target_shape = ObjectShape("box", (cfg.cube_size,) * 3)
        cx, cy = cfg.box_center
        t, h, w = cfg.wall_thickness, cfg.wall_height, cfg.inner
        kw = dict(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            rgba=[0.55, 0.5, 0.45, 1],
            friction=[0.6, 0.005, 0.0001],
        )
        outer = w / 2 + t
        spec.worldbody.add_geom(
            name="bin_floor", size=[outer, outer, t / 2], pos=[cx, cy, t / 2], **kw
        )
        zc = t + h / 2
        spec.worldbody.add_geom(
            name="wall_py", size=[outer, t / 2, h / 2], pos=[cx, cy + w / 2 + t / 2, zc], **kw
        )
        spec.worldbody.add_geom(
            name="wall_ny", size=[outer, t / 2, h / 2], pos=[cx, cy - w / 2 - t / 2, zc], **kw
        )
        spec.worldbody.add_geom(
            name="wall_px", size=[t / 2, w / 2, h / 2], pos=[cx + w / 2 + t / 2, cy, zc], **kw
        )
        spec.worldbody.add_geom(
            name="wall_nx", size=[t / 2, w / 2, h / 2], pos=[cx - w / 2 - t / 2, cy, zc], **kw
        )
        gtype, gsize = self.target_shape.mujoco_geom()
        target = spec.worldbody.add_body(name="target", pos=[cx, cy, t + cfg.cube_size / 2])
        target.add_freejoint(name="target_joint")
        target.add_geom(
            name="target_geom",
            type=getattr(mujoco.mjtGeom, f"mjGEOM_{gtype.upper()}"),
            size=gsize,
            mass=cfg.cube_mass,
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[0.8, 0.005, 0.0001],
            rgba=[0.9, 0.2, 0.2, 1],
        )

    def contact_group_geoms(self, model: mujoco.MjModel) -> dict[str, list[str]]:
        return {"floor": ["bin_floor"], "wall_py": ["wall_py"], "wall_other": list(WALLS[1:])}

    def obstacle_geoms(self) -> list[str]:
        return ["bin_floor", *WALLS]

    def reset_copy(self, model, data, rng) -> np.ndarray:
        cfg = self.cfg
        mujoco.mj_resetData(model, data)
        self.reset_robot(model, data, rng)
        cx, cy = cfg.box_center
        noise = cfg.place_noise + (cfg.dr.pose_noise_pos * 0.2 if cfg.dr.enabled else 0.0)
        xy = np.array([cx, cy]) + rng.uniform(-noise, noise, 2)
        yaw = rng.uniform(-cfg.yaw_noise, cfg.yaw_noise)
        # Half height from the (possibly randomised) geom, so the cube rests on the floor.
        z = cfg.wall_thickness + model.geom_size[self.target_geoms[0], 2]
        q = self.target_qpos
        data.qpos[q : q + 3] = [xy[0], xy[1], z + 1e-4]
        data.qpos[q + 3 : q + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        mujoco.mj_forward(model, data)
        goal_pos = np.array([cx, cy, cfg.wall_thickness]) + np.array(cfg.goal_offset)
        return np.array([*goal_pos, 1.0, 0.0, 0.0, 0.0])

    def contact_gate(self, r: dict[str, torch.Tensor], tip: torch.Tensor) -> torch.Tensor:
        floor, wall_py, wall_other = (r["target_contact"][:, k] > 0 for k in range(3))
        return tip | floor | (wall_py & ~wall_other)
