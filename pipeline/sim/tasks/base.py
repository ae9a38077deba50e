"""What every task shares: the config, the per-copy MuJoCo reads, and the paper's reward template.

A task is split along the line between MuJoCo and torch:
- per copy, in a worker thread (numpy on one MjData): `reset_copy`, `apply_action`, `read_copy`;
- for the whole batch, in torch: the observation groups, the reward terms and success.

The reward template is the appendix's "Task-Specific Rewards" for the single-hand tasks:
    r = w_r * Delta_t + w_t * c_t * max(dbar_goal_{t-1} - d_goal_t, 0) + r_succ,
with per-keypoint running minima for the reach delta, a running object-to-goal minimum updated
only under the task's contact gate c_t, a per-step maintain bonus while the goal indicator
n_t = c_t * [d_goal <= d_thres] holds, and the success bonus once it has held for
`success_hold_steps` steps (which also ends the episode).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import mujoco
import numpy as np
import torch

from pipeline.sim.objects import ObjectShape, SurfaceModel, build_surface


@dataclass(frozen=True)
class Range:
    """A closed interval sampled uniformly."""

    low: float
    high: float

    def __post_init__(self) -> None:
        if not self.low <= self.high:
            raise ValueError(f"Range needs low <= high, got ({self.low}, {self.high})")

    def sample(self, rng: np.random.Generator, size=None):
        """Uniform sample(s) in [low, high]."""
        return rng.uniform(self.low, self.high, size)


@dataclass(frozen=True)
class DomainRandomization:
    """Per-copy randomisation applied at every reset when enabled (collection switches it on)."""

    enabled: bool = False
    friction_scale: Range = Range(0.7, 1.3)  # all geoms' sliding friction
    mass_scale: Range = Range(0.8, 1.2)  # target object mass
    size_scale: Range = Range(0.95, 1.05)  # target object size (geom and surface points)
    actuator_gain_scale: Range = Range(0.85, 1.15)  # position-servo kp of every actuator
    pose_noise_pos: float = 0.01  # m, extra noise on the object's initial position
    pose_noise_yaw: float = 0.1  # rad, extra noise on the object's initial yaw


@dataclass(frozen=True)
class TaskConfig:
    """Settings every task shares; a task's own config subclasses this with its defaults."""

    control_hz: float = 10.0  # the paper trains and deploys at 10 Hz
    timestep: float = 0.005  # physics step (s); 20 substeps per control step at 10 Hz
    episode_steps: int = 100  # control steps before truncation (10 s at 10 Hz)
    # Reward template (appendix): weights, tolerance and initial running minima.
    w_reach: float = 20.0
    w_target: float = 60.0
    w_maintain: float = 10.0  # per-step bonus while the goal is held (not given in the paper)
    w_success: float = 4000.0
    success_threshold: float = 0.075  # d_thres (m)
    success_hold_steps: int = 5  # steps the goal must hold before the success bonus
    reach_init: float = 0.30  # initial per-keypoint running minimum (m)
    goal_init: float = 0.60  # initial object-to-goal running minimum (m)
    # Contact thresholds shared with ContactExplorer's ContactQuery.
    contact_force: float = 0.01  # N
    contact_distance: float = 0.005  # m, keypoint to nearest surface point
    # Object surface representation (paper: M points, K regions).
    surface_points: int = 1024
    surface_regions: int = 32
    region_normal_weight: float = 0.5
    # Physics health: a copy beyond these limits is reset and counted.
    max_qacc: float = 1e6
    dr: DomainRandomization = field(default_factory=DomainRandomization)

    def __post_init__(self) -> None:
        sub = round(1.0 / (self.control_hz * self.timestep))
        if sub < 1 or abs(sub * self.timestep * self.control_hz - 1.0) > 1e-6:
            raise ValueError(
                f"control period 1/{self.control_hz} s must be a whole number of timesteps "
                f"({self.timestep} s); pick e.g. timestep=0.005 with control_hz 10, 20 or 50"
            )
        if self.episode_steps < 1:
            raise ValueError("episode_steps must be >= 1")

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return round(1.0 / (self.control_hz * self.timestep))


@dataclass
class ReadLayout:
    """Shapes of the per-copy numpy reads; the batch allocates (N, *shape) buffers from it."""

    shapes: dict[str, tuple[int, ...]]
    dtypes: dict[str, np.dtype] = field(default_factory=dict)

    def alloc(self, n: int) -> dict[str, np.ndarray]:
        """Zeroed buffers for n copies."""
        return {
            k: np.zeros((n, *s), dtype=self.dtypes.get(k, np.float64))
            for k, s in self.shapes.items()
        }


def quat_to_mat(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz unit quaternions -> (..., 3, 3) rotation matrices."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(*q.shape[:-1], 3, 3)


class Task(ABC):
    """One task: scene, reset, per-copy reads, observation groups and reward terms."""

    name: ClassVar[str]
    description: ClassVar[str]
    Config: ClassVar[type[TaskConfig]] = TaskConfig

    # Filled by subclasses in `build`.
    target_shape: ObjectShape
    action_dim: int

    def __init__(self, cfg: TaskConfig | None = None):
        self.cfg = cfg if cfg is not None else self.Config()
        if not isinstance(self.cfg, self.Config):
            raise TypeError(f"{self.name} needs a {self.Config.__name__}, got {type(self.cfg)}")
        spec = self.build_spec()
        self.add_sensors(spec)
        self.spec = spec
        self.model = spec.compile()
        self._resolve(self.model)
        self.surface: SurfaceModel = build_surface(
            self.target_shape,
            num_points=self.cfg.surface_points,
            num_regions=self.cfg.surface_regions,
            normal_weight=self.cfg.region_normal_weight,
        )

    # ----- scene (once) -------------------------------------------------------------------
    @abstractmethod
    def build_spec(self) -> mujoco.MjSpec:
        """The task's scene as an MjSpec (robot, objects, obstacles)."""

    def velocity_bodies(self) -> list[str]:
        """Bodies whose frame velocities are read each step (MuJoCo sensors, computed in C)."""
        return ["target"]

    def add_sensors(self, spec: mujoco.MjSpec) -> None:
        """Linear and angular velocity sensors of `velocity_bodies`, in that order."""
        for b in self.velocity_bodies():
            for kind in ("FRAMELINVEL", "FRAMEANGVEL"):
                spec.add_sensor(
                    name=f"{b}_{kind.lower()}",
                    type=getattr(mujoco.mjtSensor, f"mjSENS_{kind}"),
                    objtype=mujoco.mjtObj.mjOBJ_XBODY,
                    objname=b,
                )

    def _resolve(self, model: mujoco.MjModel) -> None:
        """Look up ids of the target, keypoints and contact groups after compiling."""
        self.target_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "target")
        self.target_geoms = np.flatnonzero(model.geom_bodyid == self.target_body)
        jnt = model.body_jntadr[self.target_body]
        self.target_qpos = int(model.jnt_qposadr[jnt])
        self.target_dof = int(model.jnt_dofadr[jnt])
        kp = self.keypoint_site_names()
        self.kp_sites = np.array([model.site(n).id for n in kp])
        self.kp_bodies = model.site_bodyid[self.kp_sites].copy()
        self.kp_finger = np.asarray(self.keypoint_fingers())
        self.kp_tip = np.asarray(self.keypoint_is_tip(), dtype=bool)
        # body id -> keypoints on that body, for attributing contact forces.
        self._body_kps = {int(b): np.flatnonzero(self.kp_bodies == b) for b in set(self.kp_bodies)}
        self._is_kp_body = np.zeros(model.nbody, dtype=bool)
        self._is_kp_body[self.kp_bodies] = True
        self.contact_groups = {
            g: np.array(sorted({model.geom(n).id for n in names}), dtype=np.int64)
            for g, names in self.contact_group_geoms(model).items()
        }
        self._geom_group = np.full((len(self.contact_groups), model.ngeom), False)
        for gi, ids in enumerate(self.contact_groups.values()):
            self._geom_group[gi, ids] = True
        self._is_target_geom = np.zeros(model.ngeom, dtype=bool)
        self._is_target_geom[self.target_geoms] = True
        self.obstacle_geom_ids = np.array(
            [model.geom(n).id for n in self.obstacle_geoms()], dtype=np.int64
        )
        self.velocity_body_ids = np.array([model.body(b).id for b in self.velocity_bodies()])
        self.num_sensordata = model.nsensordata

    @abstractmethod
    def keypoint_site_names(self) -> list[str]:
        """Sites of the L agent keypoints (their z axes are the keypoint normals)."""

    @abstractmethod
    def keypoint_fingers(self) -> list[int]:
        """(L,) finger index of each keypoint."""

    @abstractmethod
    def keypoint_is_tip(self) -> list[bool]:
        """(L,) whether each keypoint is a fingertip keypoint (for the contact gate's tip_t)."""

    @abstractmethod
    def contact_group_geoms(self, model: mujoco.MjModel) -> dict[str, list[str]]:
        """Named geom groups whose contact with the target the gate reads (table, walls, ...)."""

    @abstractmethod
    def obstacle_geoms(self) -> list[str]:
        """Box geoms that block the approach line (ContactExplorer's occlusion mask)."""

    @property
    def num_fingers(self) -> int:
        return int(self.kp_finger.max()) + 1

    @property
    def num_keypoints(self) -> int:
        return len(self.kp_sites)

    # ----- per copy (worker threads, numpy) -----------------------------------------------
    @abstractmethod
    def reset_copy(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator):
        """Put one copy in a fresh initial state; returns the goal pose (7,) wxyz."""

    @abstractmethod
    def make_controller(self, model: mujoco.MjModel, n: int):
        """A batched controller for n copies: `read_shapes`, `read_copy(model, data, buf, i)`,
        `reset_copy(i, data)` and `compute(buf, actions (N, A)) -> ctrl (N, nu)`."""

    def read_layout(self) -> ReadLayout:
        """Shapes of everything `read_copy` writes."""
        L, G = self.num_keypoints, len(self.contact_groups)
        B = len(self.obstacle_geom_ids)
        shapes = {
            "kp_pos": (L, 3),
            "kp_xmat": (L, 9),
            "kp_force": (L,),
            "obj_pose": (7,),
            "sensors": (self.num_sensordata,),
            "target_contact": (G,),
            "obstacle_pos": (B, 3),
            "obstacle_mat": (B, 9),
            "obstacle_size": (B, 3),
        }
        shapes.update(self.extra_read_shapes())
        return ReadLayout(shapes)

    def extra_read_shapes(self) -> dict[str, tuple[int, ...]]:
        """Task-specific reads (robot joints, fingertips, ...)."""
        return {}

    def read_copy(self, model: mujoco.MjModel, data: mujoco.MjData, buf: dict, i: int) -> None:
        """Read copy i's state into row i of the batch buffers (slices only: the GIL is held)."""
        sites = self.kp_sites
        buf["kp_pos"][i] = data.site_xpos[sites]
        buf["kp_xmat"][i] = data.site_xmat[sites]
        buf["obj_pose"][i, :3] = data.xpos[self.target_body]
        buf["obj_pose"][i, 3:] = data.xquat[self.target_body]
        buf["sensors"][i] = data.sensordata
        ob = self.obstacle_geom_ids
        buf["obstacle_pos"][i] = data.geom_xpos[ob]
        buf["obstacle_mat"][i] = data.geom_xmat[ob]
        self._read_contacts(model, data, buf, i)
        self.read_extra(model, data, buf, i)

    def read_static(self, model: mujoco.MjModel, data: mujoco.MjData, buf: dict, i: int) -> None:
        """Reads that change only at a reset (sizes after domain randomisation)."""
        buf["obstacle_size"][i] = model.geom_size[self.obstacle_geom_ids]

    def _read_contacts(self, model, data, buf, i) -> None:
        # One vectorised pass over the active contacts, then mj_contactForce only for the few
        # keypoint-link/target pairs whose force the exploration bonus needs.
        kp_force = buf["kp_force"][i]
        kp_force[:] = 0.0
        tc = buf["target_contact"][i]
        tc[:] = 0.0
        self._contacts_extra_reset(buf, i)
        n = data.ncon
        if n == 0:
            return
        geom = data.contact.geom[:n]
        g1, g2 = geom[:, 0], geom[:, 1]
        t1, t2 = self._is_target_geom[g1], self._is_target_geom[g2]
        other = np.where(t1, g2, g1)
        with_target = t1 ^ t2
        if with_target.any():
            # Contacts of the target with each named group (table, walls, clutter, ...).
            tc[:] = self._geom_group[:, other[with_target]].any(axis=1)
            bodies = model.geom_bodyid[other]
            on_kp = with_target & self._is_kp_body[bodies]
            if on_kp.any():
                f6 = np.empty(6)
                pos = data.contact.pos[:n]
                for c in np.flatnonzero(on_kp):
                    mujoco.mj_contactForce(model, data, int(c), f6)
                    mag = float(np.linalg.norm(f6[:3]))
                    kps = self._body_kps[int(bodies[c])]
                    # The contact belongs to the link's keypoint nearest to the contact point.
                    near = kps[np.argmin(np.linalg.norm(buf["kp_pos"][i, kps] - pos[c], axis=1))]
                    kp_force[near] += mag
        self._contacts_extra(model, data, buf, i, g1, g2)

    def _contacts_extra_reset(self, buf, i) -> None:
        """Hook: clear task-specific contact reads before a copy's contact pass."""

    def _contacts_extra(self, model, data, buf, i, g1, g2) -> None:
        """Hook: task-specific contact reads (e.g. binary tactile per hand link)."""

    def read_extra(self, model: mujoco.MjModel, data: mujoco.MjData, buf: dict, i: int) -> None:
        """Hook: task-specific reads."""

    def randomize_copy(
        self, base: mujoco.MjModel, model: mujoco.MjModel, rng: np.random.Generator
    ) -> float:
        """Domain randomisation of one copy's model from the pristine `base`; returns size scale."""
        dr = self.cfg.dr
        model.geom_friction[:, 0] = base.geom_friction[:, 0] * dr.friction_scale.sample(rng)
        tb = self.target_body
        s = float(dr.size_scale.sample(rng))
        tg = self.target_geoms
        model.geom_size[tg] = base.geom_size[tg] * s
        model.geom_rbound[tg] = base.geom_rbound[tg] * s
        model.geom_aabb[tg] = base.geom_aabb[tg] * s
        model.geom_pos[tg] = base.geom_pos[tg] * s
        m_scale = float(dr.mass_scale.sample(rng))
        model.body_mass[tb] = base.body_mass[tb] * m_scale
        model.body_inertia[tb] = base.body_inertia[tb] * m_scale * s * s
        k = dr.actuator_gain_scale.sample(rng, model.nu)
        model.actuator_gainprm[:, 0] = base.actuator_gainprm[:, 0] * k
        model.actuator_biasprm[:, 1] = base.actuator_biasprm[:, 1] * k
        return s

    # ----- batch (torch) ------------------------------------------------------------------
    @abstractmethod
    def privileged_layout(self) -> dict[str, int]:
        """Names and widths of the privileged observation, in order (teachers check this)."""

    @abstractmethod
    def privileged(self, r: dict[str, torch.Tensor], prev_action: torch.Tensor) -> torch.Tensor:
        """(N, P) teacher observation from the batch reads."""

    @abstractmethod
    def proprio(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N, J) what a real robot reports: joint positions."""

    @abstractmethod
    def contact_gate(self, r: dict[str, torch.Tensor], tip: torch.Tensor) -> torch.Tensor:
        """(N,) bool c_t of the appendix's Eq. (contact gate); `tip` is any fingertip contact."""

    def failed(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N,) bool: the episode cannot succeed any more (e.g. object fell off the table)."""
        return torch.zeros(r["obj_pose"].shape[0], dtype=torch.bool)

    @property
    def privileged_dim(self) -> int:
        return sum(self.privileged_layout().values())

    def velocities(self, r: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N, V, 6) [linear, angular] world-frame velocities of `velocity_bodies`."""
        n = r["sensors"].shape[0]
        v = len(self.velocity_body_ids)
        return r["sensors"][:, : 6 * v].reshape(n, v, 6)


@dataclass
class RewardState:
    """Per-copy running quantities of the reward template, reset with the episode."""

    reach_min: torch.Tensor  # (N, L) running minimum keypoint-to-surface distance
    goal_min: torch.Tensor  # (N,) running minimum object-to-goal distance under contact
    hold: torch.Tensor  # (N,) consecutive steps with the goal indicator on

    @staticmethod
    def create(n: int, num_keypoints: int, cfg: TaskConfig) -> RewardState:
        """Initial state for n copies."""
        return RewardState(
            reach_min=torch.full((n, num_keypoints), cfg.reach_init),
            goal_min=torch.full((n,), cfg.goal_init),
            hold=torch.zeros(n, dtype=torch.long),
        )

    def reset(self, mask: torch.Tensor, cfg: TaskConfig) -> None:
        """Restart the episode quantities of the copies in `mask` (N,) bool."""
        self.reach_min[mask] = cfg.reach_init
        self.goal_min[mask] = cfg.goal_init
        self.hold[mask] = 0


def reward_terms(
    kp_dist: torch.Tensor,
    obj_pos: torch.Tensor,
    goal_pos: torch.Tensor,
    gate: torch.Tensor,
    state: RewardState,
    cfg: TaskConfig,
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Raw reward terms (N,) of the appendix template, updating `state`; also returns success.

    kp_dist: (N, L) keypoint to nearest target-surface point; obj_pos, goal_pos: (N, 3);
    gate: (N,) bool contact gate c_t.
    """
    # Reach delta: only net progress of each keypoint beyond its best distance so far.
    reach = torch.clamp(state.reach_min - kp_dist, min=0.0).mean(dim=1)
    state.reach_min = torch.minimum(state.reach_min, kp_dist)
    d_goal = torch.linalg.norm(obj_pos - goal_pos, dim=1)
    target = gate * torch.clamp(state.goal_min - d_goal, min=0.0)
    state.goal_min = torch.where(gate, torch.minimum(state.goal_min, d_goal), state.goal_min)
    at_goal = gate & (d_goal <= cfg.success_threshold)
    state.hold = torch.where(at_goal, state.hold + 1, torch.zeros_like(state.hold))
    success = state.hold >= cfg.success_hold_steps
    terms = {
        "reach": reach,
        "target": target,
        "maintain": at_goal.float(),
        "success": success.float(),
        "goal_distance": d_goal,
    }
    return terms, success


def weighted_reward(terms: dict[str, torch.Tensor], cfg: TaskConfig) -> torch.Tensor:
    """(N,) task reward from the raw terms and the configured weights."""
    return (
        cfg.w_reach * terms["reach"]
        + cfg.w_target * terms["target"]
        + cfg.w_maintain * terms["maintain"]
        + cfg.w_success * terms["success"]
    )
