"""What every task shares: the config, the per-copy MuJoCo reads, and the paper's reward template.

A task is split along the line between MuJoCo and torch:
- per copy, in a worker thread (numpy on one MjData): `reset_copy`; a step's only per-copy read
  is one copy of the sensordata into the batch buffer, made by `BatchedSim` (MuJoCo's sensors,
  contact sensors included, do the reading in C: a task that needs more adds sensors);
- for the whole batch, in numpy: `contact_reads` (keypoint forces, contact and tactile bits);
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

from pipeline.sim.objects import CompositeShape, ObjectShape, SurfaceModel, build_surface
from pipeline.sim.robot import INTEGRATORS

# Contacts each keypoint-carrying link reports per step: its strongest ones (a fingertip on a
# face has 1-2, a capsule lying on an edge up to 4; weaker ones beyond these are dropped).
CONTACT_SLOTS = 4
_CON_FOUND = 1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND)
_CON_FORCE = 1 << int(mujoco.mjtConDataField.mjCONDATA_FORCE)
_CON_POS = 1 << int(mujoco.mjtConDataField.mjCONDATA_POS)
_REDUCE_MAXFORCE = 2  # contact sensor `reduce="maxforce"`: the slots hold the strongest contacts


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
    # MuJoCo solver options (issue 16 measured the alternatives: `benchmarks/physics_settings.py`;
    # a larger timestep breaks retrieval, see the README's physics section).
    cone: str = "elliptic"  # friction cones: "elliptic" (no pyramid bias) or "pyramidal"
    impratio: float = 5.0  # friction-to-normal impedance ratio: stiffer friction, less creep
    solver_iterations: int = 100  # MuJoCo's default cap (Newton uses 2-4 on our scenes)
    ls_iterations: int = 50  # line-search cap (MuJoCo's default)
    solver_tolerance: float = 1e-8  # MuJoCo's default
    # "implicitfast" (MuJoCo's recommended default: damping implicit, Coriolis terms explicit),
    # "implicit" (their derivative too: free bodies spinning fast stay stable) or "euler".
    integrator: str = "implicitfast"
    episode_steps: int = 100  # control steps before truncation (10 s at 10 Hz)
    # Reward template (appendix): weights, tolerance and initial running minima.
    w_reach: float = 20.0
    w_target: float = 60.0
    w_maintain: float = 10.0  # per-step bonus while the goal is held (not given in the paper)
    w_success: float = 4000.0
    success_threshold: float = 0.075  # d_thres (m)
    success_hold_steps: int = 5  # steps the goal must hold before the success bonus
    success_needs_contact: bool = True  # the goal only counts while the hand touches the object
    reach_init: float = 0.30  # initial per-keypoint running minimum (m)
    goal_init: float = 0.60  # initial object-to-goal running minimum (m)
    # Contact thresholds shared with ContactExplorer's ContactQuery.
    contact_force: float = 0.01  # N
    contact_distance: float = 0.005  # m, keypoint to nearest surface point
    kernel_scale: float = 0.03  # m, ContactExplorer's energy kernel delta at this task's scale
    # ContactExplorer's hash length H (at most 2^H object-state clusters) for this task, used
    # unless the explorer's config sets one; the paper's default is 5.
    state_hash_bits: int = 5
    # Object surface representation (paper: M points, K regions).
    surface_points: int = 1024
    surface_regions: int = 32
    region_normal_weight: float = 0.5
    # Physics health: a copy whose joint accelerations (norm of qacc) exceed this is reset and
    # counted, as is one where MuJoCo flagged (and reset) a NaN or huge qpos, qvel or qacc.
    max_qacc: float = 1e6
    # ... or whose velocities (norm of qvel) exceed this: an object squeezed between a stiff arm
    # and a wall can leave at hundreds of m/s within one physics step and then fly on with
    # ordinary accelerations (scripted and random rollouts stay below 40).
    max_qvel: float = 500.0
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
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"cone must be 'elliptic' or 'pyramidal', got {self.cone!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(
                f"integrator must be one of {', '.join(INTEGRATORS)}, got {self.integrator!r}"
            )
        if self.solver_iterations < 1 or self.ls_iterations < 1 or self.solver_tolerance < 0:
            raise ValueError("solver_iterations, ls_iterations >= 1 and solver_tolerance >= 0")

    def physics(self) -> dict:
        """The keyword arguments of `robot.base_spec` this config sets."""
        return {
            "timestep": self.timestep,
            "cone": self.cone,
            "integrator": self.integrator,
            "impratio": self.impratio,
            "iterations": self.solver_iterations,
            "ls_iterations": self.ls_iterations,
            "tolerance": self.solver_tolerance,
        }

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return round(1.0 / (self.control_hz * self.timestep))


@dataclass
class ReadLayout:
    """Shapes of the per-copy numpy reads; the batch allocates (N, *shape) buffers from it.

    `static` names the reads that change only at a reset (`Task.read_static`); the others are
    rewritten every step and share one (N, D) float64 block, so that the step turns them into
    torch with one conversion (each buffer is a view into the block).
    """

    shapes: dict[str, tuple[int, ...]]
    static: tuple[str, ...] = ()

    def spans(self) -> dict[str, tuple[int, int]]:
        """Per-step key -> its columns [start, stop) in the block."""
        out, col = {}, 0
        for k, s in self.shapes.items():
            if k not in self.static:
                width = int(np.prod(s))
                out[k] = (col, col + width)
                col += width
        return out

    def alloc(self, n: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Zeroed buffers for n copies, and the (n, D) block behind the per-step ones."""
        spans = self.spans()
        width = max((b for _, b in spans.values()), default=0)
        block = np.zeros((n, width))
        buf = {}
        for k, s in self.shapes.items():
            if k in spans:
                a, b = spans[k]
                buf[k] = block[:, a:b].reshape(n, *s)  # a view: splits the column axis only
                assert np.shares_memory(buf[k], block)
            else:
                buf[k] = np.zeros((n, *s))
        return buf, block


@dataclass(frozen=True)
class TargetPart:
    """One rigid body of the task's object as ContactExplorer sees it: surface points and
    regions in the body's own frame, its pose read every step, contacts with it counted.

    Every task's first part is the body named `target` (the object the reward moves); an
    articulated object (the opening tasks' base and lid) lists its other bodies after it.
    """

    body: str  # MuJoCo body name
    shape: ObjectShape | CompositeShape  # in the body's frame
    # Prefix of the part's pose sensors `<reads>_pos`, `_quat` and `_axes` (`sensor_groups`;
    # the target's are "obj").
    reads: str
    num_points: int | None = None  # its M; None: the task's `surface_points`
    num_regions: int | None = None  # its K; None: the task's `surface_regions`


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
    # The teacher's PPO entropy bonus on this task, when `--ppo.entropy-coef` is not given.
    ppo_entropy_coef: ClassVar[float] = 0.0
    # ... and its policy std, when `--ppo.std` is not given: "shared" or "state" (`PPOConfig`).
    ppo_std: ClassVar[str] = "shared"
    # ... and its advantage normalisation, when `--ppo.adv-norm` is not given (`PPOConfig`).
    ppo_adv_norm: ClassVar[str] = "batch"
    # ... and the correlation of its exploration noise between steps (`PPOConfig`; 0: white).
    ppo_noise_correlation: ClassVar[float] = 0.0

    # Filled by subclasses in `build`.
    target_shape: ObjectShape
    action_dim: int
    proprio_dim: int  # width of `proprio`: the joint positions a real robot reports

    def __init__(self, cfg: TaskConfig | None = None):
        self.cfg = cfg if cfg is not None else self.Config()
        if not isinstance(self.cfg, self.Config):
            raise TypeError(f"{self.name} needs a {self.Config.__name__}, got {type(self.cfg)}")
        spec = self.build_spec()
        self.add_sensors(spec)
        # A first compile resolves names to ids, which say what the contact sensors watch.
        self._resolve(spec.compile())
        self.add_contact_sensors(spec)
        self.spec = spec
        self.model = spec.compile()
        self._resolve(self.model)
        self._resolve_contact_sensors(self.model)
        # One surface per target part, each in its body's frame; `surface` is the target's.
        cfg = self.cfg
        self.part_surfaces: tuple[SurfaceModel, ...] = tuple(
            build_surface(
                p.shape,
                num_points=cfg.surface_points if p.num_points is None else p.num_points,
                num_regions=cfg.surface_regions if p.num_regions is None else p.num_regions,
                normal_weight=cfg.region_normal_weight,
            )
            for p in self.object_parts
        )
        self.surface: SurfaceModel = self.part_surfaces[0]

    def target_parts(self) -> tuple[TargetPart, ...]:
        """The object's rigid bodies, the target first (called after `build_spec`): by default
        the target alone. Domain randomisation scales the target's geoms only, so a task with
        several parts keeps `dr.size_scale` at 1 (checked)."""
        return (TargetPart("target", self.target_shape, "obj"),)

    def part_goals(self, data: mujoco.MjData, goal: np.ndarray) -> np.ndarray:
        """(P, 7) each part's goal pose (position, wxyz) for ContactExplorer's state hash, read
        after `reset_copy` (which leaves `data` forward-computed): the target's is the task's
        goal, another part's its pose at the reset (the opening tasks' base is to stay put)."""
        out = np.empty((len(self.object_parts), 7))
        out[0] = goal
        for p, b in enumerate(self.part_body_ids[1:], start=1):
            out[p, :3], out[p, 3:] = data.xpos[b], data.xquat[b]
        return out

    # ----- scene (once) -------------------------------------------------------------------
    @abstractmethod
    def build_spec(self) -> mujoco.MjSpec:
        """The task's scene as an MjSpec (robot, objects, obstacles)."""

    def sensor_groups(self) -> dict[str, list[tuple[str, str, str]]]:
        """Per-step reads done by MuJoCo sensors (computed in C inside mj_step).

        key -> [(sensor type, object type, object name), ...]; a key's sensors are stacked, so
        `kp_pos` is (N, L, 3). Subclasses extend this dict.
        """
        kp = self.keypoint_site_names()
        target = ("XBODY", "target")
        groups = {
            "kp_pos": [("FRAMEPOS", "SITE", s) for s in kp],
            "kp_normal": [("FRAMEZAXIS", "SITE", s) for s in kp],
            "obj_pos": [("FRAMEPOS", *target)],
            "obj_quat": [("FRAMEQUAT", *target)],
            "obj_axes": [(f"FRAME{a}AXIS", *target) for a in "XYZ"],  # rows: the frame's axes
            "obj_linvel": [("FRAMELINVEL", *target)],
            "obj_angvel": [("FRAMEANGVEL", *target)],
        }
        moving = self.moving_obstacle_geoms()
        if moving:  # their boxes every step: (B_m, 3) centres and (3 B_m, 3) axes (rows)
            groups["moving_obstacle_pos"] = [("FRAMEPOS", "GEOM", g) for g in moving]
            groups["moving_obstacle_axes"] = [
                (f"FRAME{a}AXIS", "GEOM", g) for g in moving for a in "XYZ"
            ]
        return groups

    def add_sensors(self, spec: mujoco.MjSpec) -> None:
        """Add the sensors of `sensor_groups` to the scene, named `<key>/<j>`."""
        for key, items in self.sensor_groups().items():
            for j, (stype, otype, oname) in enumerate(items):
                spec.add_sensor(
                    name=f"{key}/{j}",
                    type=getattr(mujoco.mjtSensor, f"mjSENS_{stype}"),
                    objtype=getattr(mujoco.mjtObj, f"mjOBJ_{otype}"),
                    objname=oname,
                )

    def _resolve_sensors(self, model: mujoco.MjModel) -> None:
        """key -> (indices into sensordata, per-copy shape)."""
        self.sensor_index: dict[str, tuple[np.ndarray | slice, tuple[int, ...]]] = {}
        for key, items in self.sensor_groups().items():
            ids = [model.sensor(f"{key}/{j}").id for j in range(len(items))]
            (dim,) = {int(model.sensor_dim[k]) for k in ids}
            idx = np.concatenate([np.arange(dim) + model.sensor_adr[k] for k in ids])
            if np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
                idx = slice(int(idx[0]), int(idx[0]) + len(idx))  # a view, no gather
            if len(ids) == 1:
                shape: tuple[int, ...] = (dim,)
            elif dim == 1:
                shape = (len(ids),)
            else:
                shape = (len(ids), dim)
            self.sensor_index[key] = (idx, shape)

    def sensor_span(self, keys: tuple[str, ...]) -> slice | None:
        """The sensordata columns of these sensor keys, if they are one contiguous run."""
        cols = []
        for k in keys:
            idx, _ = self.sensor_index[k]
            cols.extend(range(self.num_sensordata)[idx] if isinstance(idx, slice) else idx)
        if cols and list(cols) == list(range(cols[0], cols[0] + len(cols))):
            return slice(int(cols[0]), int(cols[0]) + len(cols))
        return None

    def sensors(self, data, keys=None) -> dict:
        """Split (N, nsensordata) readings (numpy or torch) into named (N, ...) arrays."""
        n = data.shape[0]
        out = {}
        for key in self.sensor_index if keys is None else keys:
            idx, shape = self.sensor_index[key]
            out[key] = data[:, idx].reshape(n, *shape)
        return out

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
        self.contact_groups = {
            g: np.array(sorted({model.geom(n).id for n in names}), dtype=np.int64)
            for g, names in self.contact_group_geoms(model).items()
        }
        names = self.obstacle_geoms()
        self.obstacle_geom_ids = np.array([model.geom(n).id for n in names], dtype=np.int64)
        moving = self.moving_obstacle_geoms()
        if not set(moving) <= set(names):
            raise ValueError(f"{self.name}: moving obstacles {moving} must be obstacle geoms")
        self.moving_obstacle_index = np.array([names.index(g) for g in moving], dtype=np.int64)
        self._resolve_sensors(model)
        self._resolve_parts(model)
        self.num_sensordata = model.nsensordata
        self._contact_plan = self._plan_contact_sensors(model)

    def _resolve_parts(self, model: mujoco.MjModel) -> None:
        """The target parts, their body ids and a check of their pose sensors."""
        self.object_parts = self.target_parts()
        first = self.object_parts[0]
        if first.body != "target" or first.reads != "obj":
            raise ValueError(f"{self.name}: the first target part must be the body 'target'")
        ids = []
        for p in self.object_parts:
            b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, p.body)
            missing = [
                k for k in ("pos", "quat", "axes") if f"{p.reads}_{k}" not in self.sensor_index
            ]
            if b < 0 or missing:
                raise ValueError(
                    f"{self.name}: target part {p.body!r} needs a body and pose sensors"
                )
            ids.append(b)
        if len(set(ids)) != len(ids):
            raise ValueError(f"{self.name}: target parts must be distinct bodies")
        if len(ids) > 1 and (self.cfg.dr.size_scale.low, self.cfg.dr.size_scale.high) != (1, 1):
            raise ValueError(f"{self.name}: several target parts need dr.size_scale fixed at 1")
        self.part_body_ids = np.array(ids, dtype=np.int64)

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

    def moving_obstacle_geoms(self) -> list[str]:
        """The obstacle geoms that move during an episode (free bodies): their boxes are read
        every step (sensors); the other obstacles only at a reset."""
        return []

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
        """A batched controller for n copies: `sensor_keys` (the sensors `compute` reads),
        `reset_copy(i, data)` and `compute(buf, actions (N, A)) -> ctrl (N, nu)`."""

    def read_layout(self) -> ReadLayout:
        """Shapes of the batch read buffers: the sensordata and what `contact_reads` fills."""
        L, G = self.num_keypoints, len(self.contact_groups)
        B = len(self.obstacle_geom_ids)
        shapes = {
            "kp_force": (L,),
            "sensors": (self.num_sensordata,),
            "target_contact": (G,),
            "obstacle_pos": (B, 3),
            "obstacle_mat": (B, 9),
            "obstacle_size": (B, 3),
        }
        shapes.update(self.extra_read_shapes())
        return ReadLayout(shapes, static=self.static_reads())

    def static_reads(self) -> tuple[str, ...]:
        """The reads `read_static` writes (they change only at a reset)."""
        return ("obstacle_pos", "obstacle_mat", "obstacle_size")

    def extra_read_shapes(self) -> dict[str, tuple[int, ...]]:
        """Task-specific reads (robot joints, fingertips, ...)."""
        return {}

    def read_static(self, model: mujoco.MjModel, data: mujoco.MjData, buf: dict, i: int) -> None:
        """Reads that change only at a reset: obstacle boxes (the clutter is placed at reset)."""
        ob = self.obstacle_geom_ids
        buf["obstacle_pos"][i] = data.geom_xpos[ob]
        buf["obstacle_mat"][i] = data.geom_xmat[ob]
        buf["obstacle_size"][i] = model.geom_size[ob]

    def tactile_geom_links(self, model: mujoco.MjModel) -> np.ndarray | None:
        """(ngeom,) tactile link index of each geom (-1: none), or None without tactile reads."""
        return None

    # ----- contacts, read by MuJoCo's contact sensors ------------------------------------
    def _plan_contact_sensors(self, model: mujoco.MjModel) -> list[dict]:
        """The contact sensors behind `kp_force`, `target_contact` and `tactile`.

        MuJoCo matches contacts and computes their forces in C inside `mj_step` (the sensors
        see the same contacts and constraint forces as `data.contact` after the step), so a
        copy's per-step read is one copy of `sensordata` and the rest is batched numpy
        (`contact_reads`). Three kinds, all against the body named `target` unless noted:
        - `contact_kp/<j>`: each keypoint-carrying body; the force (contact frame) of its
          `CONTACT_SLOTS` strongest contacts, plus their positions when the body carries several
          keypoints (the force goes to the keypoint nearest to each contact point); the same
          against each other target part p as `contact_kp_part<p>/<j>`;
        - `contact_group/<k>/<j>`: each geom of contact group k; whether it touches the target;
        - `contact_tactile/<l>/<j>`: each body of tactile link l; whether it touches anything.
        """
        target = model.body(self.target_body).name
        plan = []

        def add(name, objtype, objname, refname, data, num=1, **tag) -> None:
            plan.append(
                dict(
                    name=name,
                    objtype=objtype,
                    objname=objname,
                    refname=refname,
                    data=data,
                    num=num,
                    **tag,
                )
            )

        for j, b in enumerate(sorted(self._body_kps)):
            data = _CON_FORCE | (_CON_POS if len(self._body_kps[b]) > 1 else 0)
            add(f"contact_kp/{j}", "BODY", model.body(b).name, target, data, CONTACT_SLOTS, body=b)
        for k, ids in enumerate(self.contact_groups.values()):
            for j, g in enumerate(ids):
                add(
                    f"contact_group/{k}/{j}",
                    "GEOM",
                    model.geom(int(g)).name,
                    target,
                    _CON_FOUND,
                    group=k,
                )
        links = self.tactile_geom_links(model)
        self._num_tactile = 0 if links is None else int(links.max()) + 1
        for li in range(self._num_tactile):
            bodies = sorted({int(b) for b in model.geom_bodyid[links == li]})
            for j, b in enumerate(bodies):
                add(
                    f"contact_tactile/{li}/{j}",
                    "BODY",
                    model.body(b).name,
                    None,
                    _CON_FOUND,
                    link=li,
                )
        # The object's other parts (`target_parts`): each keypoint body's force sensor against
        # each of them too, after all the others (a one-part task's sensors stay as they were);
        # `kp_force` sums a keypoint's forces over the parts.
        for p, part in enumerate(self.object_parts[1:], start=1):
            for j, b in enumerate(sorted(self._body_kps)):
                data = _CON_FORCE | (_CON_POS if len(self._body_kps[b]) > 1 else 0)
                name = model.body(b).name
                add(f"contact_kp_part{p}/{j}", "BODY", name, part.body, data, CONTACT_SLOTS, body=b)
        for s in plan:
            if not s["objname"]:
                raise ValueError(f"{self.name}: contact sensor {s['name']} needs a named body/geom")
        return plan

    def add_contact_sensors(self, spec: mujoco.MjSpec) -> None:
        """Add the planned contact sensors (`_plan_contact_sensors`) to the scene."""
        for s in self._contact_plan:
            sensor = spec.add_sensor(
                name=s["name"],
                type=mujoco.mjtSensor.mjSENS_CONTACT,
                objtype=getattr(mujoco.mjtObj, f"mjOBJ_{s['objtype']}"),
                objname=s["objname"],
            )
            if s["refname"] is not None:
                sensor.reftype = mujoco.mjtObj.mjOBJ_BODY
                sensor.refname = s["refname"]
            reduce = s.get("reduce", _REDUCE_MAXFORCE if s["num"] > 1 else 0)
            sensor.intprm = [s["data"], reduce, s["num"]]

    def _resolve_contact_sensors(self, model: mujoco.MjModel) -> None:
        """Sensordata indices and the small matrices that turn them into the contact reads."""
        plan = self._contact_plan
        adr = {s["name"]: int(model.sensor_adr[model.sensor(s["name"]).id]) for s in plan}
        L = self.num_keypoints
        # Keypoint forces: (B, S, 3) indices of each kp body's slot forces.
        kp = [s for s in plan if "body" in s]
        slots = np.arange(CONTACT_SLOTS)[:, None]
        rows = []
        for s in kp:
            width = 6 if s["data"] & _CON_POS else 3  # per slot: force (3), then pos (3)
            rows.append(adr[s["name"]] + width * slots + np.arange(3))
        self._kpf_idx = np.stack(rows)
        single = [i for i, s in enumerate(kp) if len(self._body_kps[s["body"]]) == 1]
        self._kpf_single = np.array(single, dtype=np.int64)
        self._kpf_single_to_kp = np.zeros((len(single), L))
        for r, i in enumerate(single):
            self._kpf_single_to_kp[r, self._body_kps[kp[i]["body"]][0]] = 1.0
        # Bodies with several keypoints: slot positions and the keypoints to choose from.
        self._kpf_multi = [
            (i, adr[s["name"]] + 6 * slots + 3 + np.arange(3), self._body_kps[s["body"]])
            for i, s in enumerate(kp)
            if len(self._body_kps[s["body"]]) > 1
        ]

        # Group and tactile bits: a "found" count per sensor, OR-ed per group / link.
        def found(key: str, n_out: int) -> tuple[np.ndarray, np.ndarray]:
            rows = [s for s in plan if key in s]
            idx = np.array([adr[s["name"]] for s in rows], dtype=np.int64)
            onehot = np.zeros((len(rows), n_out))
            onehot[np.arange(len(rows)), [s[key] for s in rows]] = 1.0
            return idx, onehot

        self._group_found = found("group", len(self.contact_groups))
        self._tactile_found = found("link", self._num_tactile)
        kp_pos_idx, _ = self.sensor_index["kp_pos"]
        self._kp_pos_idx = np.arange(model.nsensordata)[kp_pos_idx].reshape(L, 3)

    def contact_reads(self, buf: dict, rows: np.ndarray | None = None) -> None:
        """Fill `kp_force` (N, L), `target_contact` (N, G) and `tactile` from the sensor rows.

        `kp_force` is a keypoint's contact force with the object (summed over its target
        parts); `target_contact` the groups' contacts with the body `target` alone.

        Batched numpy over the copies in `rows` (all by default), from their sensordata rows.
        """
        sel = slice(None) if rows is None else rows
        sens = buf["sensors"][sel]
        n = sens.shape[0]
        fv = sens[:, self._kpf_idx]  # (n, B, S, 3) slot force vectors
        f = np.sqrt(np.einsum("nbsk,nbsk->nbs", fv, fv))  # (n, B, S) slot force magnitudes
        if len(self._kpf_single):
            kp_force = f[:, self._kpf_single].sum(-1) @ self._kpf_single_to_kp  # (n, L)
        else:
            kp_force = np.zeros((n, self.num_keypoints))
        for i, pos_idx, kps in self._kpf_multi:
            pos = sens[:, pos_idx]  # (n, S, 3) contact points
            kp_pos = sens[:, self._kp_pos_idx[kps]]  # (n, K, 3)
            d2 = ((pos[:, :, None, :] - kp_pos[:, None, :, :]) ** 2).sum(-1)  # (n, S, K)
            nearest = d2.argmin(-1, keepdims=True) == np.arange(len(kps))  # (n, S, K) one-hot
            kp_force[:, kps] += np.einsum("nsk,ns->nk", nearest, f[:, i])
        buf["kp_force"][sel] = kp_force
        idx, onehot = self._group_found
        buf["target_contact"][sel] = ((sens[:, idx] > 0) @ onehot) > 0
        if self._num_tactile:
            idx, onehot = self._tactile_found
            buf["tactile"][sel] = ((sens[:, idx] > 0) @ onehot) > 0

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

    def _randomized_fields(self) -> list[tuple[str, np.ndarray, int | None]]:
        """(model array, rows, column or None) that `randomize_copy` and `setup_copy` write."""
        tg, tb = self.target_geoms, np.array([self.target_body])
        allg, allu = np.arange(self.model.ngeom), np.arange(self.model.nu)
        return [
            ("geom_friction", allg, 0), ("geom_size", tg, None), ("geom_rbound", tg, None),
            ("geom_aabb", tg, None), ("geom_pos", tg, None), ("body_mass", tb, None),
            ("body_inertia", tb, None), ("actuator_gainprm", allu, 0),
            ("actuator_biasprm", allu, 1),
        ]  # fmt: skip

    def randomized_params(self, model: mujoco.MjModel) -> np.ndarray:
        """One copy's randomised physics, flat (float64): every value domain randomisation and
        `setup_copy` set. Datasets record it so that a replay rebuilds the episode's physics."""
        parts = []
        for name, rows, col in self._randomized_fields():
            arr = getattr(model, name)[rows]
            parts.append((arr if col is None else arr[:, col]).ravel())
        return np.concatenate(parts).astype(np.float64)

    def apply_randomized_params(self, model: mujoco.MjModel, values: np.ndarray) -> None:
        """Write `randomized_params`' values (of a copy of this task) into `model`."""
        values = np.asarray(values, dtype=np.float64).ravel()
        want = self.randomized_params(model).size
        if values.size != want:
            raise ValueError(
                f"recorded physics has {values.size} values; this scene needs {want} "
                "(a dataset of another task or robot model?)"
            )
        k = 0
        for name, rows, col in self._randomized_fields():
            arr = getattr(model, name)
            shape = arr[rows].shape if col is None else arr[rows, col].shape
            n = int(np.prod(shape))
            chunk = values[k : k + n].reshape(shape)
            if col is None:
                arr[rows] = chunk
            else:
                arr[rows, col] = chunk
            k += n

    def setup_copy(
        self,
        base: mujoco.MjModel,
        model: mujoco.MjModel,
        rng: np.random.Generator,
        randomized: bool,
    ) -> None:
        """Hook, run at every reset after any domain randomisation: changes to one copy's model
        that belong to the task itself (retrieval's object mass). `randomized`: whether
        `randomize_copy` just rewrote the copy's model from `base`."""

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

    def reward(
        self,
        r: dict[str, torch.Tensor],
        kp_dist: torch.Tensor,
        gate: torch.Tensor,
        action: torch.Tensor,
        state: RewardState,
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Raw reward terms (N,) and success (N,) bool of one step, updating `state`.

        The appendix's template by default (`reward_terms`); a task with its own equation (the
        in-hand one) overrides this and `weighted_reward`. `action` (N, A) is the clipped action.
        """
        return reward_terms(
            kp_dist, r["obj_pose"][:, :3], r["goal_pose"][:, :3], gate, state, self.cfg
        )

    def weighted_reward(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N,) task reward from `reward`'s raw terms and the config's weights."""
        return weighted_reward(terms, self.cfg)

    @property
    def privileged_dim(self) -> int:
        return sum(self.privileged_layout().values())


@dataclass
class RewardState:
    """Per-copy running quantities of the reward template, reset with the episode."""

    reach_min: torch.Tensor  # (N, L) running minimum keypoint-to-surface distance
    goal_min: torch.Tensor  # (N,) running minimum object-to-goal distance under contact
    hold: torch.Tensor  # (N,) consecutive steps with the goal indicator on
    # (N,) running maximum of a task's progress under contact (the bimanual reward); NaN until
    # the episode's first reading starts it.
    progress_max: torch.Tensor

    @staticmethod
    def create(n: int, num_keypoints: int, cfg: TaskConfig) -> RewardState:
        """Initial state for n copies."""
        return RewardState(
            reach_min=torch.full((n, num_keypoints), cfg.reach_init),
            goal_min=torch.full((n,), cfg.goal_init),
            hold=torch.zeros(n, dtype=torch.long),
            progress_max=torch.full((n,), float("nan")),
        )

    def reset(self, mask: torch.Tensor, cfg: TaskConfig) -> None:
        """Restart the episode quantities of the copies in `mask` (N,) bool."""
        self.reach_min[mask] = cfg.reach_init
        self.goal_min[mask] = cfg.goal_init
        self.hold[mask] = 0
        self.progress_max[mask] = float("nan")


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
    reach = (state.reach_min - kp_dist).clamp_(min=0.0).mean(dim=1)
    state.reach_min = torch.minimum(state.reach_min, kp_dist)
    d_goal = torch.linalg.vector_norm(obj_pos - goal_pos, dim=1)
    progress = state.goal_min - d_goal  # > 0: nearer to the goal than ever under contact
    target = (progress * gate).clamp_(min=0.0)
    state.goal_min = torch.where(gate & (progress > 0), d_goal, state.goal_min)
    at_goal = d_goal <= cfg.success_threshold
    if cfg.success_needs_contact:
        at_goal = at_goal & gate
    state.hold = (state.hold + 1) * at_goal  # consecutive steps at the goal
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
