"""Constrained Object Retrieval, as the authors built it (`XArm7LeapHandCubeInBox`).

Appendix: the object stands in a top-open box too snugly to grasp (the gaps are narrower than a
LEAP finger), so the hand must slide it along the interior walls to bring it out. The published
task, mapped into our frame (their box centre at the origin with the arm base 0.40 m away along
+y becomes our box centre at x = 0.40 in front of the base at the origin; their +y, towards the
robot, is our -x):
- table top at z 0.11; a box 0.10 (x) x 0.09 (y) m inside, walls 0.16 m high and 12 mm thick on
  a 12 mm floor, rim at z 0.282; walls and floor slippery (friction 0.01);
- a cuboid 0.06 (x) x 0.08 (y) x 0.16 (z) m, density 250 (0.19 kg), friction 0.9, upright in the
  middle, top flush with the rim: 20 mm clearance on the near and far sides, 5 mm on the others;
  its mass is scaled by U(0.01, 0.5) at every reset (their set-up randomisation), so 2-96 g;
- goal 0.30 m from the box centre towards the robot, at z 0.70: out over the robot-side ("exit",
  -x) wall and up;
- gate c_t = (keypoint contact or floor or exit wall) and not (any other wall); success once
  the object has been within 0.075 m of the goal under the gate for 2 s (their 60 steps at
  30 Hz, our 20 at 10 Hz); 10 s episodes; the episode ends when the object falls off or the
  arm (not the hand) presses on anything with more than 1 N.

Start (`start="default"`): their arm joints (0, -1.0, 0, 0.5, 0, 0, 0) with the last joint turned
by half a turn, and their hand joints, all with 0.2 rad of uniform noise. With their joints as
given our hand would face palm up: our LEAP mount (`HandConfig.mount_quat`) is turned half a turn
about the flange axis from theirs, so the seventh joint makes up for it and the hand starts as
theirs does, palm down above the near half of the box, fingers curled, 0.2 m over the rim.
`start="pre_contact"` is the paper's TR-PrePose start (a hand-designed pre-contact pose): the
hand as in the default start (palm down, fingers towards the far wall), shaped for the scripted
solution (`pipeline.sim.scripted.HookAndLift`: index and ring tucked in, the middle finger
pointing straight down from its knuckle, the thumb held ready), with the middle fingertip's pad
3.5 cm above the top face at its far edge (its tip then clear of it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from pipeline.sim.objects import ObjectShape
from pipeline.sim.robot import ROBOT_BIT, SCENE_BIT
from pipeline.sim.tasks.base import Range
from pipeline.sim.tasks.hand_arm import HandArmConfig, HandArmTask, add_open_box

WALLS = ("wall_exit", "wall_far", "wall_left", "wall_right")
STARTS = ("default", "pre_contact")
# Their start joints (xArm7 convention), the seventh turned half a turn for our mount.
DEFAULT_ARM_Q = (0.0, -1.0, 0.0, 0.5, 0.0, 0.0, np.pi)
# Their hand joints in the real hand's motor order: index, middle, ring (MCP side, MCP flexion,
# PIP, DIP), then the thumb (CMC, axial, MCP, IP).
DEFAULT_HAND_Q = (0.0, 0.95, 0.66, 0.80) * 3 + (0.85, 0.95, 0.30, 0.24)
# The hook: index and ring tucked in (a flat hand spans 11 cm, the box 9), the middle finger
# straight down from its knuckle with its pad towards the robot, the thumb ready above the exit
# wall (pre_contact start and the scripted solution).
HOOK_HAND = (0.0, 1.6, 1.6, 0.0, 0.0, 1.5, 0.0, 0.1, 0.0, 1.6, 1.6, 0.0, 1.92, 0.15, -0.98, 1.24)
HOOK_KEYPOINT = "rh_middle_distal_kp"


@dataclass(frozen=True)
class RetrievalConfig(HandArmConfig):
    """Table, box, object and goal of the retrieval task (our frame, metres)."""

    episode_steps: int = 100  # 10 s at 10 Hz (theirs: 300 steps at 30 Hz)
    success_hold_steps: int = 20  # 2 s (theirs: 60 steps at 30 Hz)
    contact_distance: float = 0.01  # theirs: keypoint within 10 mm of the object's points
    object_size: tuple[float, float, float] = (0.06, 0.08, 0.16)  # x (exit axis), y, z
    object_density: float = 250.0  # kg/m^3
    object_friction: float = 0.9
    # Contact impedance of the object (MuJoCo's solimp). MuJoCo scales a contact's stiffness
    # with the effective mass of what it touches: with the default (0.9, 0.95) a 0.1 kg object
    # pressed by the arm sank 16 mm into a finger and left at hundreds of m/s; a stiffer
    # impedance holds it to about 2 mm (see the tests).
    object_solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    # The light cuboid (2-96 g, its principal inertias 1 : 2.9 : 3.2), pressed against the exit
    # wall by the fingers, spun up under `implicitfast` (which takes the Coriolis forces
    # explicitly) from a few to hundreds of rad/s within ten physics steps and was thrown out:
    # 49 unstable resets in 100k scripted copy-steps, and a fifth to a third of a
    # ContactExplorer teacher's episodes. `implicit` also integrates their derivative: none,
    # the same scripted success (37% against 36.5%), penetration max 10 mm instead of 69; it
    # costs 0.86x / 0.80x teacher steps/s at N = 64 / 256 (README, "Physics settings").
    integrator: str = "implicit"
    mass_scale: Range = Range(0.01, 0.5)  # their set-up randomisation of the object's mass
    inner: tuple[float, float] = (0.10, 0.09)  # box inside, x and y
    wall_height: float = 0.16  # above the box floor
    wall_thickness: float = 0.012
    box_friction: float = 0.01  # walls and floor (they win the pair's friction: priority)
    table_top: float = 0.11
    table_size: tuple[float, float] = (0.26, 0.344)
    box_center: tuple[float, float] = (0.40, 0.0)
    goal: tuple[float, float, float] = (0.10, 0.0, 0.70)
    fall_height: float = 0.05  # object centre below this (under the table top): failed
    arm_contact_limit: float | None = 1.0  # N on an arm link (not the hand): failed (theirs)
    start: str = "default"  # or "pre_contact" (TR-PrePose)
    start_arm_q: tuple[float, ...] | None = DEFAULT_ARM_Q
    hand_open: tuple[float, ...] = DEFAULT_HAND_Q
    start_joint_noise: float = 0.2
    # pre_contact: the middle fingertip this far above the top face, this far in from its edge.
    pre_contact_height: float = 0.035
    pre_contact_inset: float = 0.01
    pre_contact_noise: float = 0.005  # m on the flange position, rad on the hand joints

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.start not in STARTS:
            raise ValueError(f"retrieval start {self.start!r} is not one of {', '.join(STARTS)}")

    @property
    def floor_top(self) -> float:
        return self.table_top + self.wall_thickness

    @property
    def rim(self) -> float:
        return self.floor_top + self.wall_height


class Retrieval(HandArmTask):
    """Slide a snug cuboid up the exit wall of a top-open box, out, and up to the goal."""

    name = "retrieval"
    description = "Constrained Object Retrieval: slide a snug box up and out of a top-open box"
    Config = RetrievalConfig
    cfg: RetrievalConfig

    def __init__(self, cfg: RetrievalConfig | None = None):
        cfg = cfg if cfg is not None else RetrievalConfig()
        if cfg.start == "pre_contact":
            # HandArmTask's IK start, onto the pose `start_pose` works out.
            cfg = dataclasses.replace(
                cfg,
                start_arm_q=None,
                start_noise=cfg.pre_contact_noise,
                hand_open=HOOK_HAND,
                start_joint_noise=cfg.pre_contact_noise,
            )
        super().__init__(cfg)

    def start_seed(self) -> np.ndarray:
        return np.array(DEFAULT_ARM_Q)

    def hook_frame(self, model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
        """The default start's flange orientation (3, 3) and, with the hand in `HOOK_HAND`, the
        hook's middle-fingertip pad in the flange frame (3,) (the pre_contact start and the
        scripted solution place the hand by it)."""
        data = mujoco.MjData(model)
        data.qpos[self.robot.arm_qpos] = DEFAULT_ARM_Q
        data.qpos[self.robot.hand_qpos] = HOOK_HAND
        mujoco.mj_kinematics(model, data)
        s = self.robot.flange_site
        rot = data.site_xmat[s].reshape(3, 3).copy()
        pad = data.site_xpos[model.site(HOOK_KEYPOINT).id] - data.site_xpos[s]
        return rot, rot.T @ pad

    def start_pose(self, model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
        """pre_contact: the default start's flange orientation, placed so that the hook's middle
        fingertip is `pre_contact_height` above the top face, `pre_contact_inset` in from its
        far edge."""
        cfg = self.cfg
        rot, pad = self.hook_frame(model)
        far = cfg.box_center[0] + cfg.object_size[0] / 2
        tip = np.array([far - cfg.pre_contact_inset, cfg.box_center[1], cfg.rim])
        tip[2] += cfg.pre_contact_height
        return tip - rot @ pad, rot

    def build_scene(self, spec: mujoco.MjSpec) -> None:
        cfg = self.cfg
        self.target_shape = ObjectShape("box", tuple(cfg.object_size))
        cx, cy = cfg.box_center
        t, h = cfg.wall_thickness, cfg.wall_height
        ix, iy = cfg.inner
        kw = dict(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            rgba=[0.55, 0.5, 0.45, 1],
            friction=[cfg.box_friction, 0.005, 0.0001],
            priority=1,  # the box's friction is the pair's (MuJoCo otherwise takes the max)
        )
        tx, ty = cfg.table_size
        spec.worldbody.add_geom(
            name="table",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[tx / 2, ty / 2, 0.01],
            pos=[cx, cy, cfg.table_top - 0.01],
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            rgba=[0.6, 0.45, 0.3, 1],
        )
        add_open_box(spec, ("bin_floor", *WALLS), (cx, cy), (ix, iy), h, t, cfg.table_top, kw)
        gtype, gsize = self.target_shape.mujoco_geom()
        half_z = cfg.object_size[2] / 2
        target = spec.worldbody.add_body(name="target", pos=[cx, cy, cfg.floor_top + half_z])
        target.add_freejoint(name="target_joint")
        target.add_geom(
            name="target_geom",
            type=getattr(mujoco.mjtGeom, f"mjGEOM_{gtype.upper()}"),
            size=gsize,
            density=cfg.object_density,
            contype=SCENE_BIT,
            conaffinity=SCENE_BIT | ROBOT_BIT,
            friction=[cfg.object_friction, 0.005, 0.0001],
            solimp=[*cfg.object_solimp, 0.5, 2.0],
            rgba=[0.9, 0.2, 0.2, 1],
        )

    def contact_group_geoms(self, model: mujoco.MjModel) -> dict[str, list[str]]:
        return {"floor": ["bin_floor"], "wall_exit": ["wall_exit"], "wall_other": list(WALLS[1:])}

    def obstacle_geoms(self) -> list[str]:
        return ["bin_floor", *WALLS]

    def reset_copy(self, model, data, rng) -> np.ndarray:
        cfg = self.cfg
        mujoco.mj_resetData(model, data)
        self.reset_robot(model, data, rng)
        cx, cy = cfg.box_center
        noise = cfg.dr.pose_noise_pos * 0.2 if cfg.dr.enabled else 0.0
        xy = np.array([cx, cy]) + rng.uniform(-noise, noise, 2)
        # Half height from the (possibly randomised) geom, so the object stands on the floor.
        z = cfg.floor_top + model.geom_size[self.target_geoms[0], 2]
        q = self.target_qpos
        data.qpos[q : q + 3] = [xy[0], xy[1], z + 1e-4]
        data.qpos[q + 3 : q + 7] = [1.0, 0.0, 0.0, 0.0]
        mujoco.mj_forward(model, data)
        return np.array([*cfg.goal, 1.0, 0.0, 0.0, 0.0])

    def setup_copy(self, base, model, rng, randomized: bool) -> None:
        """Their set-up randomisation: the object's mass (and inertia) times U(0.01, 0.5)."""
        tb = self.target_body
        s = float(self.cfg.mass_scale.sample(rng))
        src = model if randomized else base  # randomised: already the base times its draw
        model.body_mass[tb] = src.body_mass[tb] * s
        model.body_inertia[tb] = src.body_inertia[tb] * s

    def contact_gate(self, r: dict[str, torch.Tensor], tip: torch.Tensor) -> torch.Tensor:
        # Their gate reads any hand keypoint's contact with the object, not the tips' only.
        touch = (r["kp_force"] > self.cfg.contact_force).any(dim=1)
        floor, wall_exit, wall_other = (r["target_contact"][:, k] > 0 for k in range(3))
        return (touch | floor | wall_exit) & ~wall_other
