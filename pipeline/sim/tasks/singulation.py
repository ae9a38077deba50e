"""Cluttered Object Singulation: pull one book out of a tightly packed row on a shelf.

Appendix: five upright objects of the same size in a single row; the whole row is placed at a
random position along the shelf edge and the target is chosen at random; non-targets stay fixed
(here: mocap bodies, so they never move however hard they are pushed), only the target moves.
Contact gate: c_t = (tip_t or table_t) and not env_t.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from pipeline.sim.objects import ObjectShape
from pipeline.sim.robot import ROBOT_BIT, SCENE_BIT
from pipeline.sim.tasks.hand_arm import HandArmConfig, HandArmTask


@dataclass(frozen=True)
class SingulationConfig(HandArmConfig):
    """Shelf, books and goal of the singulation task."""

    book_size: tuple[float, float, float] = (0.11, 0.03, 0.15)  # depth x, thickness y, height z
    book_gap: float = 0.001  # m between neighbouring books: packed, but not in contact
    num_books: int = 5
    shelf_height: float = 0.10  # shelf top surface z (m)
    # Front and back edge of the shelf board: close enough that the downward-pointing hand can
    # reach over the books (at x 0.46-0.78 the top of the row was out of the arm's reach).
    shelf_x: tuple[float, float] = (0.36, 0.68)
    shelf_friction: float = 1.0  # sliding friction of the shelf (MuJoCo takes the pair's max)
    row_y_range: float = 0.10  # the row's centre is uniform in [-r, r] along the shelf edge
    pull_distance: float = 0.15  # goal: target moved this far towards the robot (-x)
    book_mass: float = 0.2  # kg
    start_pos: tuple[float, float, float] = (0.42, 0.0, 0.45)


class Singulation(HandArmTask):
    """Pull a randomly chosen book out of a row of five on a shelf."""

    name = "singulation"
    description = "Cluttered Object Singulation: pull the target book out of a packed row"
    Config = SingulationConfig
    cfg: SingulationConfig

    @property
    def num_non_targets(self) -> int:  # type: ignore[override]
        return self.cfg.num_books - 1

    def build_scene(self, spec: mujoco.MjSpec) -> None:
        cfg = self.cfg
        self.target_shape = ObjectShape("book", cfg.book_size)
        x0, x1 = cfg.shelf_x
        shelf_kw = dict(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            rgba=[0.6, 0.45, 0.3, 1],
            friction=[cfg.shelf_friction, 0.005, 0.0001],
        )
        spec.worldbody.add_geom(
            name="shelf",
            size=[(x1 - x0) / 2, 0.32, cfg.shelf_height / 2],
            pos=[(x0 + x1) / 2, 0, cfg.shelf_height / 2],
            **shelf_kw,
        )
        spec.worldbody.add_geom(
            name="shelf_back",
            size=[0.01, 0.32, 0.12],
            pos=[x1 + 0.01, 0, cfg.shelf_height + 0.12],
            **shelf_kw,
        )
        gtype, gsize = self.target_shape.mujoco_geom()
        book_kw = dict(
            type=getattr(mujoco.mjtGeom, f"mjGEOM_{gtype.upper()}"),
            size=gsize,
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[0.6, 0.005, 0.0001],
        )
        target = spec.worldbody.add_body(name="target", pos=[0.7, 0, 0.3])
        target.add_freejoint(name="target_joint")
        target.add_geom(name="target_geom", mass=cfg.book_mass, rgba=[0.9, 0.2, 0.2, 1], **book_kw)
        for k in range(self.num_non_targets):
            b = spec.worldbody.add_body(name=f"book{k}", pos=[0.7, 0.1 * k, 0.3], mocap=True)
            b.add_geom(name=f"book{k}_geom", rgba=[0.3, 0.4, 0.8, 1], **book_kw)

    def _resolve(self, model: mujoco.MjModel) -> None:
        super()._resolve(model)
        self._mocap = np.array(
            [model.body_mocapid[model.body(f"book{k}").id] for k in range(self.num_non_targets)],
            dtype=int,  # an index array even when there are no other books
        )

    def contact_group_geoms(self, model: mujoco.MjModel) -> dict[str, list[str]]:
        return {
            "table": ["shelf", "shelf_back"],
            "env": [f"book{k}_geom" for k in range(self.num_non_targets)],
        }

    def obstacle_geoms(self) -> list[str]:
        return ["shelf", "shelf_back", *[f"book{k}_geom" for k in range(self.num_non_targets)]]

    def slots(self, row_y: float) -> np.ndarray:
        """(num_books, 3) book centres for a row centred at y = row_y, against the back wall."""
        cfg = self.cfg
        depth, thick, height = cfg.book_size
        pitch = thick + cfg.book_gap
        ys = row_y + pitch * (np.arange(cfg.num_books) - (cfg.num_books - 1) / 2)
        x = cfg.shelf_x[1] - depth / 2 - 0.002
        z = cfg.shelf_height + height / 2
        return np.stack([np.full_like(ys, x), ys, np.full_like(ys, z)], axis=1)

    def reset_copy(self, model, data, rng) -> np.ndarray:
        cfg = self.cfg
        mujoco.mj_resetData(model, data)
        self.reset_robot(model, data, rng)
        slots = self.slots(float(rng.uniform(-cfg.row_y_range, cfg.row_y_range)))
        k = int(rng.integers(cfg.num_books))
        others = np.delete(slots, k, axis=0)
        data.mocap_pos[self._mocap] = others
        pos = slots[k].copy()
        if cfg.dr.enabled:
            pos[:2] += rng.uniform(-1, 1, 2) * np.array([cfg.dr.pose_noise_pos, 0.0])
        data.qpos[self.target_qpos : self.target_qpos + 3] = pos
        data.qpos[self.target_qpos + 3 : self.target_qpos + 7] = [1, 0, 0, 0]
        mujoco.mj_forward(model, data)
        goal = np.array([*(pos + np.array([-cfg.pull_distance, 0.0, 0.0])), 1.0, 0.0, 0.0, 0.0])
        return goal

    def read_non_targets(self, model, data, buf, i) -> None:
        buf["non_target"][i] = data.mocap_pos[self._mocap]

    def contact_gate(self, r: dict[str, torch.Tensor], tip: torch.Tensor) -> torch.Tensor:
        table, env = r["target_contact"][:, 0] > 0, r["target_contact"][:, 1] > 0
        return (tip | table) & ~env
