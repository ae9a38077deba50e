"""The robot behind the deploy loop: a small interface, the action path, and the simulated rig.

- `Robot`: connect/disconnect as a context manager, `joint_state()`, `send_action(action)`
  (returns the action actually sent after clipping) and `hold()`; joint names and the action
  size can be queried while disconnected.
- `ArmHandRobot`: the xArm + LEAP robot for any `JointDriver` (simulated or hardware). Its
  `send_action` runs the 22-d action (6 flange deltas + 16 hand deltas) through the same
  differential-IK controller the teacher was trained with (`ActionConverter`), then through the
  `SafetyLayer`, and writes the 23 joint targets to the driver.
- `SimRig`: the `--dry-run` world. One copy of the task's MuJoCo scene advances in real time
  (a physics thread, `mj_step` paced by `time.monotonic`), the robot drives it through
  `SimJointDriver`, and `SimRigCamera`s (one thread each, 30 Hz) ray-cast depth frames stamped
  with the time of the state they show and delivered after a simulated transport delay. The
  episode's success is evaluated like `BatchedSim.step` evaluates it, once per control period
  of simulated time.

Clock: every timestamp in this package is `time.monotonic()` seconds.
"""

from __future__ import annotations

import collections
import contextlib
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np
import torch

from pipeline.deploy.safety import ARM_DIM, SafetyConfig, SafetyLayer
from pipeline.perception.calibration import CameraCalibration, RigCalibration, default_rig
from pipeline.perception.cameras import Camera, DepthNoise, Frame, SimDepthCamera
from pipeline.sim.batch import BatchedSim
from pipeline.sim.ik import ArmHandController, HandOnlyController
from pipeline.sim.tasks import DEFAULT_TASK, Task, make_task
from pipeline.sim.tasks.base import RewardState
from pipeline.sim.tasks.bimanual import SIDES, BimanualTask
from pipeline.sim.tasks.hand_arm import HandArmTask

JOINT_DIM = 23  # 7 arm + 16 hand joint positions, the student's proprio
ACTION_DIM = 22  # 6 flange deltas + 16 hand joint deltas (a hand-only task's: 16 hand deltas)
HAND_ONLY_ACTION_DIM = HandOnlyController.action_dim


# ----- the interface --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class JointState:
    """Measured joint positions of the robot at one instant."""

    # (23,) rad: 7 arm joints, then 16 hand joints (LEAP order); a two-robot rig: (46,), the
    # right robot's 23, then the left's.
    positions: np.ndarray
    timestamp: float  # monotonic seconds of the measurement

    def __post_init__(self) -> None:
        p = np.asarray(self.positions, dtype=np.float64)
        if p.shape not in ((JOINT_DIM,), (2 * JOINT_DIM,)):
            raise ValueError(
                f"JointState.positions must be ({JOINT_DIM},) (one robot) or "
                f"({2 * JOINT_DIM},) (two), got {p.shape}"
            )
        object.__setattr__(self, "positions", p)


@dataclass(frozen=True, eq=False)
class Command:
    """What one `send_action` (or `hold`) wrote to the motors."""

    action: np.ndarray  # (22,) the action after clipping to [-1, 1] (zeros for a hold)
    targets: np.ndarray  # (23,) rad joint targets after the safety layer
    limited: tuple[str, ...]  # safety limits that changed the targets (see SafetyLayer)
    state: JointState  # the joint state the targets were computed from
    hold: bool = False


class Robot(ABC):
    """A robot the deploy loop can drive; features are known before `connect`."""

    @property
    @abstractmethod
    def joint_names(self) -> tuple[str, ...]:
        """Names of the (23,) joint positions, in order."""

    @property
    def action_dim(self) -> int:
        """Size of the actions `send_action` takes."""
        return ACTION_DIM

    @property
    @abstractmethod
    def is_connected(self) -> bool:
        """Whether `connect` succeeded and `disconnect` has not been called."""

    @abstractmethod
    def connect(self) -> None:
        """Open the connection and make the robot ready to take commands."""

    @abstractmethod
    def disconnect(self) -> None:
        """Stop the robot safely and close the connection (idempotent)."""

    @abstractmethod
    def joint_state(self) -> JointState:
        """The newest measured joint positions."""

    @abstractmethod
    def send_action(self, action: np.ndarray) -> np.ndarray:
        """Command one (22,) action in [-1, 1]; returns the (22,) action actually sent."""

    @abstractmethod
    def hold(self) -> None:
        """Stop where the robot is: arm targets at the measured joints, hand keeps its grip."""

    @property
    def last_command(self) -> Command | None:
        """The last command written to the motors, if the robot keeps it."""
        return None

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()


class JointDriver(ABC):
    """Joint-level access to the motors of the arm and hand (simulated or hardware)."""

    @abstractmethod
    def connect(self) -> None:
        """Open the devices and enable position control."""

    @abstractmethod
    def disconnect(self) -> None:
        """Stop and close the devices (idempotent)."""

    @abstractmethod
    def read(self) -> JointState:
        """The newest (23,) joint positions."""

    @abstractmethod
    def write(self, targets: np.ndarray) -> None:
        """Command (23,) joint position targets (rad), already checked by the safety layer."""

    def atomic(self) -> contextlib.AbstractContextManager[Any]:
        """A context in which a read and the write that follows see no other motion.

        The simulated rig pauses its physics; hardware cannot, so the default does nothing.
        """
        return contextlib.nullcontext()


# ----- the action path (the training controller on measured joints) ---------------------------


class ActionConverter:
    """Task actions -> 23 joint targets with the task's own controller: the 22-d action of the
    `ArmHandController`, or a hand-only task's 16-d one (`HandOnlyController`: the arm holds).

    The controller reads the flange pose, the arm joints and their world anchors and axes (its
    Jacobian); here they come from forward kinematics of the measured joint positions on a
    scratch `MjData` (on the simulated rig, from the same sensor readings the batched
    simulation feeds it, so the targets match training to rounding). The controller's own state
    (the integrated commanded flange pose and the hand targets) lives in it, as during training.
    """

    def __init__(self, task: HandArmTask):
        self.model = task.model
        self.index = task.robot
        self.controller: ArmHandController | HandOnlyController = task.make_controller(
            task.model, 1
        )
        # The arm base's frame in the world (a child of the world body): the safety layer's
        # workspace box is in it. The single-arm scenes put the base at the origin.
        base = task.model.body(task.arm_names.base_body)
        self._base_pos = base.pos.copy()
        self._base_rot = np.zeros(9)
        mujoco.mju_quat2Mat(self._base_rot, base.quat)
        self._base_rot = self._base_rot.reshape(3, 3)
        self.action_dim = int(self.controller.action_dim)
        self.scratch = mujoco.MjData(task.model)
        self.joint_low = np.concatenate([self.index.arm_range[:, 0], self.index.hand_range[:, 0]])
        self.joint_high = np.concatenate([self.index.arm_range[:, 1], self.index.hand_range[:, 1]])

    def _kinematics(self, q: np.ndarray) -> None:
        d, idx = self.scratch, self.index
        d.qpos[idx.arm_qpos] = q[:ARM_DIM]
        if len(q) > ARM_DIM:
            d.qpos[idx.hand_qpos] = q[ARM_DIM:]
        mujoco.mj_kinematics(self.model, d)

    def flange_position(self, q_arm: np.ndarray) -> np.ndarray:
        """(3,) flange position (m, the arm base's frame) for arm joints (7,)."""
        self._kinematics(np.asarray(q_arm, dtype=np.float64))
        world = self.scratch.site_xpos[self.index.flange_site]
        return self._base_rot.T @ (world - self._base_pos)

    def flange_pose(self, q_arm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(3,) flange position and (3, 3) rotation for arm joints (7,)."""
        self._kinematics(np.asarray(q_arm, dtype=np.float64))
        s = self.index.flange_site
        return self.scratch.site_xpos[s].copy(), self.scratch.site_xmat[s].reshape(3, 3).copy()

    def reads(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """The controller's batch reads (leading dim 1) for measured joints q (23,)."""
        self._kinematics(q)
        s, j = self.index.flange_site, self.index.arm_joints
        return {
            "flange_pos": self.scratch.site_xpos[s][None].copy(),
            # Rows are the flange frame's axes, as the FRAME?AXIS sensors give them.
            "flange_axes": self.scratch.site_xmat[s].reshape(1, 3, 3).transpose(0, 2, 1).copy(),
            "arm_joint_pos": self.scratch.xanchor[j][None].copy(),
            "arm_joint_axis": self.scratch.xaxis[j][None].copy(),
            "arm_q": q[None, :ARM_DIM].copy(),
        }

    def reset(self, q: np.ndarray, targets: np.ndarray | None = None) -> None:
        """Anchor the commanded flange pose at q's and the joint targets at `targets` (or q)."""
        q = np.asarray(q, dtype=np.float64)
        targets = q if targets is None else np.asarray(targets, dtype=np.float64)
        self._kinematics(q)
        self.scratch.ctrl[self.index.arm_act] = targets[:ARM_DIM]
        self.scratch.ctrl[self.index.hand_act] = targets[ARM_DIM:]
        self.controller.reset_copy(0, self.scratch)

    def compute(self, action: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(23,) joint targets for a (22,) action in [-1, 1] from measured joints q (23,)."""
        ctrl = self.controller.compute(self.reads(q), action[None].astype(np.float64))
        return np.concatenate([ctrl[0, self.index.arm_act], ctrl[0, self.index.hand_act]])

    def sync(self, targets: np.ndarray, arm_changed: bool) -> None:
        """Adopt targets (23,) the safety layer changed, so the controller does not wind up."""
        c, idx = self.controller, self.index
        c.ctrl[0, idx.arm_act] = targets[:ARM_DIM]
        c.ctrl[0, idx.hand_act] = targets[ARM_DIM:]
        if arm_changed and isinstance(c, ArmHandController):
            pos, mat = self.flange_pose(targets[:ARM_DIM])
            c.target_pos[0], c.target_mat[0] = pos, mat


def joint_names(task: HandArmTask) -> tuple[str, ...]:
    """The 23 joint names of the task's robot: arm first, then the hand in LEAP order."""
    return (*task.arm_names.joints, *task.hand_names.joints)


class ArmHandRobot(Robot):
    """xArm + LEAP hand: action -> training controller -> safety layer -> joint driver."""

    def __init__(self, driver: JointDriver, task: HandArmTask, safety: SafetyConfig | None = None):
        self.driver = driver
        self.converter = ActionConverter(task)
        self.safety = SafetyLayer(
            safety or SafetyConfig(),
            self.converter.joint_low,
            self.converter.joint_high,
            # Its own kinematics scratch: the converter's holds the controller's reads.
            ActionConverter(task).flange_position,
        )
        self._names = joint_names(task)
        self._connected = False
        self._last: Command | None = None
        self._lock = threading.Lock()  # one command at a time (loop, hold from a handler)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def action_dim(self) -> int:
        return self.converter.action_dim

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def last_command(self) -> Command | None:
        return self._last

    def connect(self) -> None:
        """Connect the driver and anchor the controller at the measured joints."""
        if self._connected:
            return
        self.driver.connect()
        self._connected = True
        self.reanchor()

    def disconnect(self) -> None:
        if not self._connected:
            return
        try:
            self.hold()
        finally:
            self._connected = False
            self.driver.disconnect()

    def reanchor(self, targets: np.ndarray | None = None) -> None:
        """Restart the controller and the safety layer from the measured joints."""
        state = self.driver.read()
        self.converter.reset(state.positions, targets)
        self.safety.reset()

    def joint_state(self) -> JointState:
        self._require_connected()
        return self.driver.read()

    def send_action(self, action: np.ndarray) -> np.ndarray:
        """Clip the (A,) action to [-1, 1] (NaN -> 0), convert, check, write; returns it."""
        self._require_connected()
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {a.shape}")
        a = np.clip(np.nan_to_num(a, nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
        with self._lock, self.driver.atomic():
            state = self.driver.read()
            safe = self.safety(self.converter.compute(a, state.positions), state.positions)
            self.driver.write(safe.targets)
        if safe.limited:
            arm = any(k in safe.limited for k in ("workspace", "arm_step", "joint_limit"))
            self.converter.sync(safe.targets, arm_changed=arm)
        self._last = Command(a, safe.targets, safe.limited, state)
        return a

    def hold(self) -> None:
        """Arm targets := measured arm joints; hand keeps its last targets; both made safe."""
        if not self._connected:
            return
        with self._lock, self.driver.atomic():
            state = self.driver.read()
            q = state.positions
            last = self._last.targets if self._last is not None else q
            self.safety.reset()  # step from where the robot is, not from the old target
            safe = self.safety(np.concatenate([q[:ARM_DIM], last[ARM_DIM:]]), q)
            self.driver.write(safe.targets)
        self.converter.reset(q, safe.targets)
        self._last = Command(
            np.zeros(self.action_dim), safe.targets, safe.limited, state, hold=True
        )

    def _require_connected(self) -> None:
        if not self._connected:
            raise RuntimeError("robot is not connected: use `with robot:` or call connect()")


class BimanualRobot(Robot):
    """Two xArm + LEAP robots as one: the (44,) action is the right robot's 22 then the left's,
    the (46,) joint state the right's 23 then the left's. Each half runs through its own
    `ArmHandRobot` (controller, safety layer per arm, driver)."""

    def __init__(self, right: ArmHandRobot, left: ArmHandRobot):
        self.parts = (right, left)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return (*self.parts[0].joint_names, *self.parts[1].joint_names)

    @property
    def action_dim(self) -> int:
        return sum(p.action_dim for p in self.parts)

    @property
    def is_connected(self) -> bool:
        return all(p.is_connected for p in self.parts)

    def connect(self) -> None:
        for p in self.parts:
            p.connect()

    def disconnect(self) -> None:
        try:
            self.parts[0].disconnect()
        finally:
            self.parts[1].disconnect()

    def reanchor(self, targets: np.ndarray | None = None) -> None:
        for k, p in enumerate(self.parts):
            p.reanchor(None if targets is None else targets[k * JOINT_DIM : (k + 1) * JOINT_DIM])

    def joint_state(self) -> JointState:
        states = [p.joint_state() for p in self.parts]
        return JointState(
            np.concatenate([s.positions for s in states]), min(s.timestamp for s in states)
        )

    def send_action(self, action: np.ndarray) -> np.ndarray:
        """Clip, split and send the (44,) action; returns it as sent."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {a.shape}")
        half = self.parts[0].action_dim
        return np.concatenate(
            [self.parts[0].send_action(a[:half]), self.parts[1].send_action(a[half:])]
        )

    def hold(self) -> None:
        for p in self.parts:
            p.hold()

    @property
    def last_command(self) -> Command | None:
        cmds = [p.last_command for p in self.parts]
        if any(c is None for c in cmds):
            return None
        r, left = cmds
        return Command(
            np.concatenate([r.action, left.action]),
            np.concatenate([r.targets, left.targets]),
            tuple(dict.fromkeys((*r.limited, *left.limited))),
            JointState(
                np.concatenate([r.state.positions, left.state.positions]),
                min(r.state.timestamp, left.state.timestamp),
            ),
            hold=r.hold and left.hold,
        )


# ----- the simulated rig ----------------------------------------------------------------------


@dataclass(frozen=True)
class CameraTiming:
    """When simulated cameras capture and when their frames arrive."""

    rate_hz: float = 30.0  # the D435's depth rate at 640x480
    # s from capture to delivery, uniform: exposure, USB transfer and driver queues.
    delay_min_s: float = 0.015
    delay_max_s: float = 0.035
    # s offset of each camera's capture grid; None: a random phase per camera (free-running).
    phase_s: float | None = None

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"camera rate_hz must be > 0, got {self.rate_hz}")
        if not 0 <= self.delay_min_s <= self.delay_max_s:
            raise ValueError(
                f"camera delays need 0 <= min <= max, got {self.delay_min_s}, {self.delay_max_s}"
            )


@dataclass(frozen=True)
class SimRigConfig:
    """The simulated rig of `pipeline deploy --dry-run`."""

    seed: int = 0  # initial scene (the task's reset) and camera noise
    domain_randomization: bool = False  # physics randomisation of the scene at its reset
    camera_noise: bool = True  # depth noise and extrinsic jitter, as during collection
    camera: CameraTiming = field(default_factory=CameraTiming)
    resolution: tuple[int, int] | None = None  # render size; None: 160x120 as in collection
    physics_wake_s: float = 0.005  # the physics thread catches up at least this often
    max_catchup_s: float = 0.25  # a longer stall is skipped (counted) rather than replayed
    # Run the rig (physics, cameras, success) in a process of its own, as a real rig is its own
    # machine: its threads then never hold the control loop's interpreter lock (`simproc.py`).
    # False: threads of the loop's process (starts in no time; for tests and library use).
    separate_process: bool = True

    def __post_init__(self) -> None:
        if not self.physics_wake_s > 0 or not self.max_catchup_s > 0:
            raise ValueError("physics_wake_s and max_catchup_s must be > 0")


@dataclass(frozen=True)
class EpisodeOutcome:
    """How the rig's episode went, evaluated once per control period of simulated time."""

    control_steps: int  # control periods of simulated time since the episode began
    success: bool  # the task's success condition was met at some control step
    success_step: int | None  # the first such step
    failed: bool  # the task's failure condition (e.g. object fell) was met
    unstable: bool  # MuJoCo flagged bad accelerations (the physics blew up)
    physics_stalls: int  # catch-ups longer than max_catchup_s that were skipped


class EpisodeMonitor:
    """Success of the rig's single copy, computed as `BatchedSim.step` computes it.

    Uses the batched simulation's read helpers on copy 0 (there is no public per-copy
    evaluation yet), then the same reward template: keypoint distances, contact gate, the
    goal-hold counter.
    """

    def __init__(self, sim: BatchedSim):
        self.sim = sim
        self.reset()

    def reset(self) -> None:
        """A new episode: fresh running minima and hold counter."""
        t = self.sim.task
        self.state = RewardState.create(1, t.num_keypoints, t.cfg)
        self.steps = 0
        self.success_step: int | None = None
        self.failed = False
        self.qpos: list[np.ndarray] = []  # (nq,) at each control step, index = step

    @property
    def object_poses(self) -> list[np.ndarray]:
        """(7,) target object pose (position, wxyz) at each control step."""
        a = self.sim.task.target_qpos
        return [q[a : a + 7] for q in self.qpos]

    def observe(self) -> None:
        """Record the initial state (control step 0)."""
        self.qpos.append(self.sim.datas[0].qpos.copy())

    def evaluate(self) -> None:
        """One control period of simulated time has passed: update success and failure."""
        sim, task, cfg = self.sim, self.sim.task, self.sim.task.cfg
        sim._read(0)
        sim.task.contact_reads(sim.buf)
        sim._observe()
        r, dist = sim._obs["reads"], sim._obs["kp_dist"]
        tip = ((r["kp_force"] > cfg.contact_force) & sim.keypoint_is_tip).any(dim=1)
        gate = task.contact_gate(r, tip)
        # The action only enters reward terms (the in-hand action penalty), never success.
        _, success = task.reward(r, dist, gate, torch.zeros(1, task.action_dim), self.state)
        self.steps += 1
        if bool(success[0]) and self.success_step is None:
            self.success_step = self.steps
        self.failed |= bool(task.failed(r)[0])
        self.qpos.append(sim.datas[0].qpos.copy())


def rig_task(task: str | Task) -> Task:
    """The task a simulated rig can run (an xArm + LEAP task, one or two robots), built."""
    task = make_task(task) if isinstance(task, str) else task
    if not isinstance(task, BimanualTask) and (
        not isinstance(task, HandArmTask)
        or task.action_dim not in (ACTION_DIM, HAND_ONLY_ACTION_DIM)
    ):
        raise ValueError(
            f"the simulated rig needs an xArm + LEAP task with {ACTION_DIM}-d (arm and hand) "
            f"or {HAND_ONLY_ACTION_DIM}-d (hand-only) actions; {task.name!r} has "
            f"{task.action_dim}-d actions"
        )
    return task


def rig_robot(task: Task, drivers: list[JointDriver], safety: SafetyConfig | None) -> Robot:
    """The rig's robot on its joint drivers: one xArm + LEAP, or a right and a left one."""
    if isinstance(task, BimanualTask):
        right, left = (
            ArmHandRobot(d, task.arm_view(s), safety) for d, s in zip(drivers, SIDES, strict=True)
        )
        return BimanualRobot(right, left)
    return ArmHandRobot(drivers[0], task, safety)


class SimRig:
    """One real-time copy of a task: robot, cameras, success, behind the deploy interfaces."""

    def __init__(
        self,
        task: str | Task = DEFAULT_TASK,
        cfg: SimRigConfig | None = None,
        safety: SafetyConfig | None = None,
    ):
        self.cfg = cfg = cfg or SimRigConfig()
        self.task = task = rig_task(task)
        two = isinstance(task, BimanualTask)
        self.sim = BatchedSim(
            task, 1, cfg.seed, threads=1, domain_randomization=cfg.domain_randomization
        )
        self.model, self.data = self.sim.models[0], self.sim.datas[0]
        self.dt = float(self.model.opt.timestep)
        self.substeps = task.cfg.substeps
        self.lock = threading.RLock()  # guards data (physics, reads, writes, state copies)
        self.monitor = EpisodeMonitor(self.sim)
        self._anchor = 0.0  # monotonic time of physics step 0
        self._steps = 0  # physics steps since the anchor
        self._frozen = False  # a replay start waits for the first command
        self._unstable = False
        self._stalls = 0
        self.command_steps: list[int] = []  # physics step at which each command took effect
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._running = False
        # Per robot (one, or right then left): its joints' sensors and its index.
        sides = [f"{s}_" for s in SIDES] if two else [""]
        self._joint_sensors = [
            (task.sensor_index[f"{s}arm_q"][0], task.sensor_index[f"{s}hand_q"][0]) for s in sides
        ]
        self._indices = [task.robots[s] for s in SIDES] if two else [task.robot]
        self.calibration: RigCalibration = default_rig()
        rng = np.random.default_rng([cfg.seed, 7])
        noise = DepthNoise() if cfg.camera_noise else None
        self.cameras: list[SimRigCamera] = [
            SimRigCamera(self, cal, cfg.camera, cfg.resolution, noise, rng.spawn(1)[0])
            for cal in self.calibration.cameras
        ]
        self.robot: Robot = rig_robot(
            task, [SimJointDriver(self, k) for k in range(len(self._indices))], safety
        )
        # Called by the physics thread after each catch-up (the separate process publishes the
        # joint readings from it).
        self.after_advance: Callable[[], None] | None = None

    # ----- lifecycle --------------------------------------------------------------------------
    def start(self, connect_robot: bool = True) -> None:
        """Reset the scene (the task's seeded reset) and start physics and camera threads."""
        if self._running:
            return
        self.sim.reset()
        with self.lock:
            self._begin_episode(freeze=False)
        self._stop.clear()
        self._threads = [threading.Thread(target=self._physics, name="sim-physics", daemon=True)]
        self._threads += [
            threading.Thread(target=c._run, name=f"sim-camera-{c.name}", daemon=True)
            for c in self.cameras
        ]
        for th in self._threads:
            th.start()
        self._running = True
        if connect_robot:
            self.robot.connect()

    def stop(self) -> None:
        """Hold the robot and stop the threads (idempotent)."""
        if not self._running:
            return
        self.robot.disconnect()
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads = []
        self._running = False

    def __enter__(self) -> SimRig:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----- state ------------------------------------------------------------------------------
    def _begin_episode(self, freeze: bool) -> None:
        self._anchor = time.monotonic()
        self._steps = 0
        self._frozen = freeze
        self._unstable = False
        self.command_steps = []
        self.monitor.reset()
        self.monitor.observe()
        for cam in self.cameras:
            cam.new_episode()

    def reset_to(
        self,
        qpos: np.ndarray,
        qvel: np.ndarray,
        goal: np.ndarray | None = None,
        mocap_pos: np.ndarray | None = None,
        freeze: bool = True,
    ) -> None:
        """Put the scene in a recorded state; with `freeze` the world waits for a command.

        qpos (nq,), qvel (nv,); goal (7,) position + wxyz quaternion (None: keep); mocap_pos
        (nmocap, 3) fixed bodies such as singulation's other books (None: the model's).
        Actuator targets start at the joint positions (as the tasks' resets set them).
        """
        m, d = self.model, self.data
        qpos, qvel = np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64)
        if qpos.shape != (m.nq,) or qvel.shape != (m.nv,):
            raise ValueError(
                f"recorded state has qpos {qpos.shape} and qvel {qvel.shape}; this scene needs "
                f"({m.nq},) and ({m.nv},) (a dataset of another task?)"
            )
        with self.lock:
            mujoco.mj_resetData(m, d)
            if mocap_pos is not None:
                d.mocap_pos[:] = np.asarray(mocap_pos, dtype=np.float64).reshape(m.nmocap, 3)
            d.qpos[:], d.qvel[:] = qpos, qvel
            for idx in self._indices:
                d.ctrl[idx.arm_act] = qpos[idx.arm_qpos]
                d.ctrl[idx.hand_act] = qpos[idx.hand_qpos]
            mujoco.mj_forward(m, d)
            if goal is not None:
                self.sim.goal[0] = np.asarray(goal, dtype=np.float64)
            self.sim.refresh_static(0)  # the clutter may have moved, the goal changed
            self._begin_episode(freeze)
            if self.robot.is_connected:
                q = self._joint_positions()
                self.robot.reanchor(q)

    def _joint_positions(self, robot: int | None = None) -> np.ndarray:
        """(23,) joints of robot `robot` (0: the only or the right one, 1: the left), or every
        robot's (23 or 46,) with None."""
        s = self.data.sensordata
        pairs = self._joint_sensors if robot is None else [self._joint_sensors[robot]]
        return np.concatenate([s[j] for pair in pairs for j in pair])

    @property
    def state_time(self) -> float:
        """Monotonic time of the simulated state (now while frozen)."""
        if self._frozen:
            return time.monotonic()
        return self._anchor + self._steps * self.dt

    def advance(self, now: float | None = None) -> None:
        """Step the physics up to `now` (monotonic s), evaluating each control period."""
        now = time.monotonic() if now is None else now
        with self.lock:
            if self._frozen or self._unstable:
                return
            due = math.floor((now - self._anchor) / self.dt)
            if (due - self._steps) * self.dt > self.cfg.max_catchup_s:
                self._stalls += 1  # a stall (e.g. the machine swapped): skip, don't replay
                self._anchor = now - self._steps * self.dt
                return
            m, d, sub = self.model, self.data, self.substeps
            while self._steps < due:
                n = min(due - self._steps, sub - self._steps % sub)
                mujoco.mj_step(m, d, nstep=n)
                self._steps += n
                w = d.warning.number
                if w[mujoco.mjtWarning.mjWARN_BADQACC] or not np.isfinite(d.qacc).all():
                    self._unstable = True
                    return
                if self._steps % sub == 0:
                    self.monitor.evaluate()

    def _unfreeze(self) -> None:
        # Control boundaries fall half a physics step before each expected command, so a
        # command a few milliseconds early or late still lands on the same physics step.
        if self._frozen:
            self._anchor = time.monotonic() - 0.5 * self.dt
            self._frozen = False

    def _physics(self) -> None:
        while not self._stop.wait(self.cfg.physics_wake_s):
            self.advance()
            if self.after_advance is not None:
                self.after_advance()

    # ----- replays (methods so that the separate-process rig can offer the same) -------------
    def prepare_replay(self, episode: Any) -> None:
        """Put the rig in a recorded episode's first state, frozen until the first command."""
        from pipeline.deploy.replay import prepare_rig

        prepare_rig(self, episode)

    def replay_report(self, episode: Any) -> dict[str, Any]:
        """How far the replay's object strayed from the recording (`replay.replay_report`)."""
        from pipeline.deploy.replay import replay_report

        return replay_report(self, episode)

    def object_pose(self) -> np.ndarray:
        """(7,) the target object's position (m) and wxyz quaternion now."""
        with self.lock:
            self.advance()
            t = self.task
            return self.data.qpos[t.target_qpos : t.target_qpos + 7].copy()

    def outcome(self) -> EpisodeOutcome:
        """The episode so far."""
        with self.lock:
            mon = self.monitor
            return EpisodeOutcome(
                control_steps=mon.steps,
                success=mon.success_step is not None,
                success_step=mon.success_step,
                failed=mon.failed,
                unstable=self._unstable,
                physics_stalls=self._stalls,
            )

    def snapshot(self, scratch: mujoco.MjData) -> float:
        """Copy the current positions into `scratch` (for rendering); returns their time."""
        with self.lock:
            self.advance()
            d = self.data
            scratch.qpos[:] = d.qpos
            scratch.mocap_pos[:] = d.mocap_pos
            scratch.mocap_quat[:] = d.mocap_quat
            return self.state_time


class SimJointDriver(JointDriver):
    """The rig's actuators and joint sensors: targets go to `ctrl`, readings from sensors."""

    def __init__(self, rig: SimRig, robot: int = 0):
        self.rig = rig
        self.robot = robot  # which of the rig's robots (a two-robot rig: 0 right, 1 left)
        idx = rig._indices[robot]
        self._act = np.concatenate([idx.arm_act, idx.hand_act])

    def connect(self) -> None:
        """Nothing to open: the rig runs already."""

    def disconnect(self) -> None:
        """Nothing to close."""

    def read(self) -> JointState:
        """Joint positions as the sensors report them (the batched simulation's proprio)."""
        rig = self.rig
        with rig.lock:
            rig.advance()
            # Sensors are computed in the forward pass, one physics step before the state.
            t = rig.state_time - (rig.dt if rig._steps and not rig._frozen else 0.0)
            return JointState(rig._joint_positions(self.robot), t)

    def write(self, targets: np.ndarray) -> None:
        rig = self.rig
        with rig.lock:
            # Step the physics up to now first: the physics thread may be a few ms behind, and
            # the steps it owes happened before the command arrived.
            rig.advance()
            self.apply(targets)

    def apply(self, targets: np.ndarray) -> None:
        """Set the targets at the current physics step, without stepping up to now first."""
        rig = self.rig
        with rig.lock:
            rig._unfreeze()
            rig.command_steps.append(rig._steps)
            rig.data.ctrl[self._act] = targets

    def atomic(self) -> contextlib.AbstractContextManager[Any]:
        return self.rig.lock


class SimRigCamera(Camera):
    """A simulated depth camera of the rig, capturing in its own thread at a fixed rate.

    Each capture copies the scene's positions (under the rig's lock) into the camera's own
    `MjData`, ray-casts it outside the lock (`mj_multiRay` releases the GIL), stamps the frame
    with the simulated state's time and delivers it `delay` seconds after that.
    """

    def __init__(
        self,
        rig: SimRig,
        calibration: CameraCalibration,
        timing: CameraTiming,
        resolution: tuple[int, int] | None,
        noise: DepthNoise | None,
        rng: np.random.Generator,
    ):
        self.rig = rig
        self.timing = timing
        self.renderer = SimDepthCamera(calibration, resolution, noise)
        self.rng = rng
        self.scratch = mujoco.MjData(rig.model)
        period = 1.0 / timing.rate_hz
        self.phase = float(rng.uniform(0, period)) if timing.phase_s is None else timing.phase_s
        self._latest: Frame | None = None
        self.on_deliver: Callable[[Frame], None] | None = None  # called with each delivered frame
        self.frames_captured = 0
        self.frames_delivered = 0
        self.frames_skipped = 0  # grid slots not captured because the thread was late

    @property
    def calibration(self) -> CameraCalibration:
        return self.renderer.calibration

    def latest(self) -> Frame | None:
        """The newest delivered frame."""
        return self._latest

    def new_episode(self) -> None:
        """Fresh extrinsic jitter (with a noise model), as each collected episode had."""
        self.renderer.randomize_pose(self.rng)

    def capture(self) -> Frame:
        """Render the scene as it is now; the frame's timestamp is the state's time."""
        stamp = self.rig.snapshot(self.scratch)
        mujoco.mj_kinematics(self.rig.model, self.scratch)
        depth, ids = self.renderer.cast(self.rig.model, self.scratch)
        if self.renderer.noise is not None:
            depth = self.renderer.noise.apply(depth, self.rng)
            ids = np.where(depth > 0, ids, -1).astype(np.int32)
        self.frames_captured += 1
        return Frame(depth=depth, timestamp=stamp, camera=self.name, geom_ids=ids)

    def _run(self) -> None:
        t = self.timing
        period = 1.0 / t.rate_hz
        start = time.monotonic()
        k = 0
        pending: collections.deque[tuple[float, Frame]] = collections.deque()  # (due, frame)
        last_due = -math.inf
        stop = self.rig._stop
        while not stop.is_set():
            next_capture = start + self.phase + k * period
            wake = min(next_capture, pending[0][0]) if pending else next_capture
            if stop.wait(max(0.0, wake - time.monotonic())):
                break
            now = time.monotonic()
            while pending and pending[0][0] <= now:
                self._latest = pending.popleft()[1]
                self.frames_delivered += 1
                if self.on_deliver is not None:
                    self.on_deliver(self._latest)
                self._announce()
            if now >= next_capture:
                frame = self.capture()
                # Frames arrive in capture order (one USB stream): none overtakes another.
                last_due = max(
                    last_due, frame.timestamp + self.rng.uniform(t.delay_min_s, t.delay_max_s)
                )
                pending.append((last_due, frame))
                # A late thread skips the captures it missed instead of bunching them: the next
                # capture is the first grid slot after this one ended and at least half a
                # period after it began.
                after = max(time.monotonic(), now + 0.5 * period) - start - self.phase
                j = max(k + 1, math.floor(after / period) + 1)
                self.frames_skipped += j - k - 1
                k = j
