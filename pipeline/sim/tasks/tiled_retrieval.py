"""Tiled Object Retrieval: lift one cube out of a bin of eight tightly tiled cubes.

Appendix: eight cubes are tightly tiled in a bin whose walls are higher than the cubes, the gaps
between neighbours narrower than a finger; a white target cube is chosen at random each episode
and must be lifted to 0.3 m above the table. Same observations, actions and control as
singulation; contact gate c_t = tip_t or table_t. No task file of the authors' is published, so
the sizes are ours:
- 5 cm cubes (0.1 kg, friction 0.8) in a 2 (x) x 4 (y) grid with 1 cm gaps between neighbours
  and to the walls: a LEAP fingertip (2.3 cm across its pad) does not fit into a gap, but the
  cubes are free bodies and the gaps add up to 3 cm along x and 5 cm along y, so dragging the
  target onto a wall opens room for a finger behind it;
- bin walls 6.5 cm above its floor (the cubes' tops 1.5 cm below the rim), smooth (friction
  0.01, as the authors' retrieval box) on a floor of friction 0.5, on a table at z 0.10; the bin
  where retrieval's box is, and retrieval's start (the authors' arm and hand joints);
- the target is a random slot of the eight each episode (`target_slot` picks one); the goal is
  0.3 m above the table over its start (the template's 0.075 m tolerance, held 5 steps under
  the gate);
- obstacles of ContactExplorer's occlusion: the bin's floor and walls and the seven other
  cubes, at their current poses every step (they move), as are their positions in the
  teacher's observation.
A scripted solution (`pipeline.sim.scripted.HookAndLift`, retrieval's, on the near row's
cubes) retrieves 17% of seeded copies within the 10 s episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from pipeline.sim.objects import ObjectShape
from pipeline.sim.robot import ROBOT_BIT, SCENE_BIT
from pipeline.sim.tasks.hand_arm import HandArmConfig, HandArmTask, add_open_box
from pipeline.sim.tasks.retrieval import DEFAULT_ARM_Q, DEFAULT_HAND_Q, Retrieval

WALLS = ("bin_wall_near", "bin_wall_far", "bin_wall_left", "bin_wall_right")


@dataclass(frozen=True)
class TiledRetrievalConfig(HandArmConfig):
    """Bin, cubes and goal of the tiled retrieval task (our frame, metres)."""

    cube_side: float = 0.05
    rows: int = 2  # cubes along x (away from the robot)
    columns: int = 4  # cubes along y
    gap: float = 0.01  # between neighbours and to the walls (narrower than a fingertip)
    cube_mass: float = 0.1  # kg
    cube_friction: float = 0.8
    floor_friction: float = 0.5
    wall_friction: float = 0.01  # smooth walls, as the authors' retrieval box (they win the pair)
    wall_height: float = 0.065  # above the bin floor: higher than the cubes
    wall_thickness: float = 0.012
    table_top: float = 0.10
    bin_center: tuple[float, float] = (0.40, 0.0)
    lift_height: float = 0.30  # goal: the target's centre this far above the table
    # The retrieval task's start (the authors' arm and hand joints, 0.2 rad of noise): the hand
    # palm down above the near half of the bin.
    start_arm_q: tuple[float, ...] | None = DEFAULT_ARM_Q
    hand_open: tuple[float, ...] = DEFAULT_HAND_Q
    start_joint_noise: float = 0.2
    fall_height: float = 0.03  # target centre below this (under the table top): failed
    target_slot: int = -1  # the target's slot (row-major from near-right, see `slots`); -1: random

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rows * self.columns < 2:
            raise ValueError("tiled retrieval needs at least two cubes (rows x columns >= 2)")
        if not self.wall_height > self.cube_side:
            raise ValueError("the bin's walls must be higher than the cubes")
        if not -1 <= self.target_slot < self.num_cubes:
            raise ValueError(f"target_slot must be -1 (random) or in [0, {self.num_cubes})")
        if not 0 < self.gap < 0.02:
            raise ValueError(f"gap {self.gap} m must be in (0, 0.02): narrower than a fingertip")

    @property
    def num_cubes(self) -> int:
        return self.rows * self.columns

    @property
    def inner(self) -> tuple[float, float]:
        """Inside of the bin along x and y: the grid with a gap around every cube."""
        pitch = self.cube_side + self.gap
        return self.rows * pitch + self.gap, self.columns * pitch + self.gap

    @property
    def floor_top(self) -> float:
        return self.table_top + self.wall_thickness

    @property
    def rim(self) -> float:
        return self.floor_top + self.wall_height


class TiledRetrieval(HandArmTask):
    """Lift the target cube, chosen at random among eight tiled in a bin, 0.3 m up."""

    name = "tiled_retrieval"
    description = "Tiled Object Retrieval: lift the target cube out of eight tiled in a bin"
    Config = TiledRetrievalConfig
    cfg: TiledRetrievalConfig

    @property
    def num_non_targets(self) -> int:  # type: ignore[override]
        return self.cfg.num_cubes - 1

    def cube_names(self) -> list[str]:
        return [f"cube{k}" for k in range(self.num_non_targets)]

    def build_scene(self, spec: mujoco.MjSpec) -> None:
        cfg = self.cfg
        side = cfg.cube_side
        self.target_shape = ObjectShape("box", (side, side, side))
        cx, cy = cfg.bin_center
        t, h = cfg.wall_thickness, cfg.wall_height
        ix, iy = cfg.inner
        ox, oy = ix / 2 + t, iy / 2 + t
        spec.worldbody.add_geom(
            name="table",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[ox + 0.08, oy + 0.08, 0.01],
            pos=[cx, cy, cfg.table_top - 0.01],
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            rgba=[0.6, 0.45, 0.3, 1],
        )
        kw = dict(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            rgba=[0.5, 0.55, 0.6, 1],
            friction=[cfg.wall_friction, 0.005, 0.0001],
            priority=1,  # the bin's friction is the pair's (MuJoCo otherwise takes the max)
        )
        floor_kw = kw | {"friction": [cfg.floor_friction, 0.005, 0.0001]}
        add_open_box(
            spec, ("bin_floor", *WALLS), (cx, cy), (ix, iy), h, t, cfg.table_top, kw, floor_kw
        )
        cube_kw = dict(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[side / 2] * 3,
            mass=cfg.cube_mass,
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[cfg.cube_friction, 0.005, 0.0001],
        )
        target = spec.worldbody.add_body(name="target", pos=[cx, cy, 0.5])
        target.add_freejoint(name="target_joint")
        target.add_geom(name="target_geom", rgba=[0.95, 0.95, 0.95, 1], **cube_kw)
        for k, name in enumerate(self.cube_names()):
            b = spec.worldbody.add_body(name=name, pos=[cx, cy, 0.6 + 0.1 * k])
            b.add_freejoint(name=f"{name}_joint")
            b.add_geom(name=f"{name}_geom", rgba=[0.25, 0.45, 0.8, 1], **cube_kw)

    def _resolve(self, model: mujoco.MjModel) -> None:
        super()._resolve(model)
        self._cube_qpos = np.array(
            [model.jnt_qposadr[model.body_jntadr[model.body(n).id]] for n in self.cube_names()],
            dtype=int,
        )

    def slots(self) -> np.ndarray:
        """(rows x columns, 3) cube centres of the tiling, row-major from the near-right one."""
        cfg = self.cfg
        pitch = cfg.cube_side + cfg.gap
        ix, iy = cfg.inner
        cx, cy = cfg.bin_center
        xs = cx - ix / 2 + cfg.gap + cfg.cube_side / 2 + pitch * np.arange(cfg.rows)
        ys = cy - iy / 2 + cfg.gap + cfg.cube_side / 2 + pitch * np.arange(cfg.columns)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        z = np.full(gx.size, cfg.floor_top + cfg.cube_side / 2 + 1e-4)
        return np.stack([gx.ravel(), gy.ravel(), z], axis=1)

    # The hook's frame of the scripted solution (`pipeline.sim.scripted.HookAndLift`): the
    # same start and hand as retrieval's.
    hook_frame = Retrieval.hook_frame

    def contact_group_geoms(self, model: mujoco.MjModel) -> dict[str, list[str]]:
        # table_t: the target resting on the bin's floor (or on the table, once out of it).
        return {"table": ["bin_floor", "table"]}

    def obstacle_geoms(self) -> list[str]:
        return ["bin_floor", *WALLS, *[f"{n}_geom" for n in self.cube_names()]]

    def moving_obstacle_geoms(self) -> list[str]:
        return [f"{n}_geom" for n in self.cube_names()]

    def reset_copy(self, model, data, rng) -> np.ndarray:
        cfg = self.cfg
        mujoco.mj_resetData(model, data)
        self.reset_robot(model, data, rng)
        slots = self.slots()
        k = cfg.target_slot if cfg.target_slot >= 0 else int(rng.integers(len(slots)))
        unit = [1.0, 0.0, 0.0, 0.0]
        q = self.target_qpos
        data.qpos[q : q + 7] = [*slots[k], *unit]
        for adr, pos in zip(self._cube_qpos, np.delete(slots, k, axis=0), strict=True):
            data.qpos[adr : adr + 7] = [*pos, *unit]
        mujoco.mj_forward(model, data)
        goal = slots[k].copy()
        goal[2] = cfg.table_top + cfg.lift_height
        return np.array([*goal, *unit])

    # The other cubes move: their positions are per-step sensor reads, not reset-time reads.
    def sensor_groups(self) -> dict[str, list[tuple[str, str, str]]]:
        cubes = [("FRAMEPOS", "XBODY", n) for n in self.cube_names()]
        return super().sensor_groups() | {"non_target": cubes}

    def extra_read_shapes(self) -> dict[str, tuple[int, ...]]:
        shapes = dict(super().extra_read_shapes())
        del shapes["non_target"]
        return shapes

    def static_reads(self) -> tuple[str, ...]:
        return tuple(k for k in super().static_reads() if k != "non_target")

    def contact_gate(self, r: dict[str, torch.Tensor], tip: torch.Tensor) -> torch.Tensor:
        return tip | (r["target_contact"][:, 0] > 0)
