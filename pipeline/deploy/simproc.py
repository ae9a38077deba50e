"""The simulated rig in a process of its own: to the control loop, a rig like the real one.

A real rig is other machines: the xArm's controller, the hand's servos and the cameras run
beside the loop, not inside its Python interpreter. `SimRig`'s physics, camera and success
threads, run inside the loop's process, held its interpreter lock for a good part of each tick
(the loop's work took 16-18 ms in the dry run against 10-11 ms for the same computations
alone). `RemoteSimRig` runs the same `SimRig` in a child process and gives the loop the same
interfaces a hardware rig gives:

- the robot is the same `ArmHandRobot` (training controller, safety layer) in the loop's
  process, on a `RemoteJointDriver`: joint readings come from shared memory, which the child's
  physics thread refreshes after every catch-up (every `physics_wake_s`, 5 ms: a real servo
  bus's rate), and commands go down a pipe without waiting, as on hardware: the student's
  targets act on readings up to a few milliseconds old. A replay must reproduce its recording
  to the last bit, so after `prepare_replay` each command's read-compute-write
  (`JointDriver.atomic`) pauses the child's world instead: the controller then sees the state
  its targets act on, as in `SimRig`, at the cost of one round trip per command;
- each camera's frames come through a pipe of their own at their delivery time, into a
  `RemoteCamera` whose `latest()` the loop polls as it polls a D435;
- the episode's outcome, replay set-up and replay report are calls answered by the child.

The child is started with `spawn` (a fresh interpreter; a fork of a process that runs torch
and OpenMP threads is unsafe), ignores Ctrl-C (the loop stops it after holding the robot) and
exits when its parent's end of the command pipe closes, so it never outlives a crashed loop.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Iterator
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from pipeline.deploy.robot import (
    JOINT_DIM,
    EpisodeOutcome,
    JointDriver,
    JointState,
    Robot,
    SimJointDriver,
    SimRig,
    SimRigConfig,
    rig_robot,
    rig_task,
)
from pipeline.deploy.safety import SafetyConfig
from pipeline.perception.calibration import CameraCalibration, RigCalibration, default_rig
from pipeline.perception.cameras import Camera, Frame
from pipeline.sim.tasks import DEFAULT_TASK, Task, make_task
from pipeline.sim.tasks.bimanual import BimanualTask


class RigProcessError(RuntimeError):
    """The simulated rig's process failed (its error and traceback are in the message)."""


# Shared joint readings, double-buffered: [sequence, slot 0, slot 1], a slot holding per robot
# its stamp and 23 positions. The child writes the slot the sequence does not point at, then
# advances the sequence (one store): a reading is always whole in the slot `sequence % 2`, so a
# reader never waits for a writer (whose thread may lose the child's interpreter lock to a
# render for tens of ms in the middle of a write). A reader retries only when the sequence
# moved while it copied (the next write, to the slot it read, may have begun).
def _slot_size(robots: int) -> int:
    return robots * (1 + JOINT_DIM)


def _state_size(robots: int) -> int:
    return 1 + 2 * _slot_size(robots)


# ----- the child ------------------------------------------------------------------------------


def _child_main(
    task_name: str,
    task_cfg: Any,
    cfg: SimRigConfig,
    shared: Any,
    cmd: Connection,
    frames: list[Connection],
    priority: int | None,
) -> None:  # pragma: no cover (runs in the child; tests cover it through RemoteSimRig)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us after holding the robot
    try:
        import torch  # (unpickling this function imported `pipeline` first: its OpenMP set-up)

        torch.set_num_threads(1)
        rig = SimRig(make_task(task_name, task_cfg), cfg)
        server = _Server(rig, shared, cmd, frames)
    except BaseException:
        cmd.send(("error", traceback.format_exc()))
        return
    server.serve(priority)
    # The rig is stopped and owns no file: skip the interpreter's teardown of torch & co.
    # (seconds on the 2-core machine) that a normal exit would spend.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


NO_REPLY = ("write", "resume")  # requests the parent does not wait for


class _Server:
    """The child's side: the rig's threads run; one thread answers the parent's requests."""

    def __init__(self, rig: SimRig, shared: Any, cmd: Connection, frames: list[Connection]):
        self.rig = rig
        self.cmd = cmd
        self.state = np.frombuffer(shared, dtype=np.float64)
        self.drivers = [SimJointDriver(rig, k) for k in range(len(rig._indices))]
        self.paused = False
        self.failed: str | None = None  # traceback of a failed request without a reply
        for cam, conn in zip(rig.cameras, frames, strict=True):
            cam.on_deliver = self._sender(conn)
        rig.after_advance = self.publish

    @staticmethod
    def _sender(conn: Connection):
        lock = threading.Lock()

        def send(frame: Frame) -> None:
            with lock, contextlib.suppress(OSError, ValueError):  # parent gone: the run ends
                conn.send(frame)

        return send

    def publish(self) -> None:
        """Write every robot's joint reading to shared memory (under the rig's lock)."""
        rig, s = self.rig, self.state
        with rig.lock:
            readings = [d.read() for d in self.drivers]
            seq = int(s[0])
            size = _slot_size(len(readings))
            j = (seq + 1) % 2  # the slot readers are not taking
            slot = s[1 + j * size : 1 + (j + 1) * size]
            for k, r in enumerate(readings):
                base = k * (1 + JOINT_DIM)
                slot[base] = r.timestamp
                slot[base + 1 : base + 1 + JOINT_DIM] = r.positions
            s[0] = seq + 1  # published: readers now take this slot

    def serve(self, priority: int | None) -> None:
        rig = self.rig
        rig.start(connect_robot=False)
        # The rig's threads hand the interpreter lock on within 0.5 ms (Python's 5 ms would
        # keep a request waiting), and the thread that answers requests runs before them
        # (SCHED_FIFO, set after the rig's threads started so that they do not inherit it;
        # where not permitted, normal scheduling).
        sys.setswitchinterval(0.0005)
        if priority is not None:
            with contextlib.suppress(AttributeError, OSError):
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        self.publish()
        self.cmd.send(("ready", [c.calibration for c in rig.cameras]))
        try:
            while True:
                try:
                    msg = self.cmd.recv()
                except (EOFError, OSError):
                    return  # the parent is gone
                op, args = msg[0], msg[1:]
                if op == "stop":
                    return
                try:
                    reply = self.handle(op, args)
                except BaseException:
                    reply = ("error", traceback.format_exc())
                    if op in NO_REPLY:  # nobody waits for this one: the next request says it
                        self.failed, reply = reply[1], None
                if reply is not None:
                    if self.failed is not None:  # a fire-and-forget request failed before
                        reply, self.failed = ("error", self.failed), None
                    self.cmd.send(reply)
        finally:
            if self.paused:
                self.paused = False
                rig.lock.release()
            rig.stop()

    def handle(self, op: str, args: tuple) -> tuple | None:
        rig = self.rig
        if op == "pause":  # hold the world still until "resume"; reply with fresh readings
            if not self.paused:
                rig.lock.acquire()
                self.paused = True
            rig.advance()
            return ("ok", [d.read() for d in self.drivers])
        if op == "write":  # no reply: a command is fire-and-forget, as on a servo bus
            k, targets = args
            if self.paused:  # the world waits: the command acts on the state it was read at
                self.drivers[k].apply(targets)
            else:
                self.drivers[k].write(targets)
            return None
        if op == "resume":
            if self.paused:
                self.paused = False
                rig.lock.release()
            self.publish()
            return None
        if op == "outcome":
            return ("ok", rig.outcome())
        if op == "object_pose":
            return ("ok", rig.object_pose())
        if op == "prepare_replay":
            rig.prepare_replay(args[0])
            self.publish()
            return ("ok", [d.read() for d in self.drivers])
        if op == "replay_report":
            return ("ok", rig.replay_report(args[0]))
        raise ValueError(f"unknown request {op!r}")


# ----- the loop's side ------------------------------------------------------------------------


class RemoteCamera(Camera):
    """A camera of the rig's process: its frames arrive through a pipe, read by a thread."""

    def __init__(self, calibration: CameraCalibration, conn: Connection):
        self._calibration = calibration
        self._conn = conn
        self._latest: Frame | None = None
        self.frames_received = 0
        self._thread: threading.Thread | None = None

    @property
    def calibration(self) -> CameraCalibration:
        return self._calibration

    def latest(self) -> Frame | None:
        """The newest frame delivered."""
        return self._latest

    def start(self) -> None:
        self._thread = threading.Thread(
            target=self._receive, name=f"rig-camera-{self.name}", daemon=True
        )
        self._thread.start()

    def _receive(self) -> None:
        while True:
            try:
                frame = self._conn.recv()  # blocks without the interpreter lock
            except (EOFError, OSError):
                return
            self._latest = frame
            self.frames_received += 1
            self._announce()

    def join(self, timeout: float) -> None:
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None


class RemoteJointDriver(JointDriver):
    """One robot of the rig's process: readings from shared memory, commands through the pipe."""

    def __init__(self, rig: RemoteSimRig, robot: int):
        self.rig = rig
        self.robot = robot

    def connect(self) -> None:
        """Nothing to open: the rig's process runs already."""

    def disconnect(self) -> None:
        """Nothing to close."""

    def read(self) -> JointState:
        paused = self.rig._paused_readings()
        if paused is not None:
            return paused[self.robot]
        return self.rig._shared_reading(self.robot)

    def write(self, targets: np.ndarray) -> None:
        self.rig._send("write", self.robot, np.asarray(targets, dtype=np.float64).copy())

    def atomic(self) -> contextlib.AbstractContextManager[Any]:
        """A replay's commands pause the rig's world; a student's do not (as on hardware)."""
        return self.rig._paused() if self.rig.exact_commands else contextlib.nullcontext()


class RemoteSimRig:
    """`SimRig` in a child process, behind the same attributes the deploy command uses:
    `task`, `model`, `calibration`, `robot`, `cameras`, `outcome()`, `object_pose()`,
    `prepare_replay(episode)`, `replay_report(episode)`; a context manager."""

    def __init__(
        self,
        task: str | Task = DEFAULT_TASK,
        cfg: SimRigConfig | None = None,
        safety: SafetyConfig | None = None,
        start_timeout_s: float = 120.0,
        realtime_priority: int | None = None,
    ):
        """realtime_priority: SCHED_FIFO priority of the rig process's request thread (the
        control tick's, `LoopTuning.realtime_priority`), None: normal scheduling."""
        self.cfg = cfg or SimRigConfig()
        self.realtime_priority = realtime_priority
        self.task = rig_task(task)
        self.model = self.task.model  # the scene's geometry: target masks, kinematics
        self.calibration: RigCalibration = default_rig()
        self.start_timeout_s = start_timeout_s
        n = 2 if isinstance(self.task, BimanualTask) else 1
        self.num_robots = n
        self._ctx = mp.get_context("spawn")
        self._shared = self._ctx.RawArray("d", _state_size(n))
        self._state = np.frombuffer(self._shared, dtype=np.float64)
        self._cmd: Connection | None = None
        self._frame_ends: list[tuple[Connection, Connection]] = []
        self._proc: Any = None
        self._rpc = threading.RLock()  # one request (or one pause) at a time
        # Commands read and write with the world paused (set by `prepare_replay`).
        self.exact_commands = False
        self._pause_owner: int | None = None
        self._pause_readings: list[JointState] | None = None
        self.cameras: list[RemoteCamera] = []
        self.robot: Robot = rig_robot(
            self.task, [RemoteJointDriver(self, k) for k in range(n)], safety
        )
        self._running = False

    # ----- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        """Start the rig's process, wait until it runs, connect the robot."""
        if self._running:
            return
        parent, child = self._ctx.Pipe(duplex=True)
        self._frame_ends = [self._ctx.Pipe(duplex=False) for _ in self.calibration.cameras]
        self._proc = self._ctx.Process(
            target=_child_main,
            args=(
                self.task.name,
                self.task.cfg,
                self.cfg,
                self._shared,
                child,
                [send for _, send in self._frame_ends],
                self.realtime_priority,
            ),
            name="sim-rig",
            daemon=True,
        )
        self._proc.start()
        child.close()
        for _, send in self._frame_ends:
            send.close()  # the child holds its copies; EOF reaches us when it exits
        self._cmd = parent
        try:
            calibrations = self._reply(self._wait_ready(parent))
            self.cameras = [
                RemoteCamera(cal, recv)
                for cal, (recv, _) in zip(calibrations, self._frame_ends, strict=True)
            ]
            for cam in self.cameras:
                cam.start()
            self._running = True
            self.robot.connect()
        except BaseException:
            self._shutdown()
            raise

    def _wait_ready(self, conn: Connection) -> tuple:
        begin = time.monotonic()
        while not conn.poll(0.05):
            if not self._proc.is_alive():
                break
            if time.monotonic() - begin > self.start_timeout_s:
                raise RigProcessError(
                    f"the simulated rig's process did not start within {self.start_timeout_s:g} s"
                )
        try:
            return conn.recv()
        except (EOFError, OSError):
            self._proc.join(1.0)
            raise RigProcessError(
                f"the simulated rig's process exited (code {self._proc.exitcode}) before it was "
                "ready; its error is printed above. A script that starts the rig must do so "
                "under `if __name__ == '__main__':` (multiprocessing's spawn imports the script "
                "again in the child)"
            ) from None

    def stop(self) -> None:
        """Hold the robot, stop the rig's process (idempotent)."""
        if not self._running:
            return
        try:
            self.robot.disconnect()
        finally:
            self._running = False
            self._shutdown()

    def _shutdown(self) -> None:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            self._cmd.send(("stop",))
        if self._proc is not None:
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(2.0)
        with contextlib.suppress(OSError, AttributeError):
            self._cmd.close()
        for cam in self.cameras:
            cam.join(2.0)
        for recv, _ in self._frame_ends:
            recv.close()
        self._proc = None

    def __enter__(self) -> RemoteSimRig:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----- requests ---------------------------------------------------------------------------
    def _reply(self, msg: tuple) -> Any:
        status, value = msg
        if status == "error":
            raise RigProcessError(f"the simulated rig's process failed:\n{value}")
        return value

    def _send(self, *msg: Any) -> None:
        if self._cmd is None:
            raise RigProcessError("the simulated rig's process is not running (use `with rig:`)")
        try:
            self._cmd.send(msg)
        except (OSError, ValueError) as e:
            raise RigProcessError(f"the simulated rig's process is gone ({e})") from e

    def _call(self, *msg: Any) -> Any:
        with self._rpc:
            self._send(*msg)
            try:
                reply = self._cmd.recv()  # type: ignore[union-attr]
            except (EOFError, OSError) as e:
                raise RigProcessError(
                    f"the simulated rig's process died (exit code "
                    f"{None if self._proc is None else self._proc.exitcode})"
                ) from e
            return self._reply(reply)

    @contextlib.contextmanager
    def _paused(self) -> Iterator[None]:
        """The child's world stands still; reads in this thread see the state it stopped at."""
        with self._rpc:
            readings = self._call("pause")
            self._pause_owner, self._pause_readings = threading.get_ident(), readings
            try:
                yield
            finally:
                self._pause_owner = self._pause_readings = None
                self._send("resume")

    def _paused_readings(self) -> list[JointState] | None:
        return self._pause_readings if self._pause_owner == threading.get_ident() else None

    def _shared_reading(self, robot: int) -> JointState:
        s = self._state
        size = _slot_size(self.num_robots)
        for _ in range(1000):
            seq = int(s[0])
            base = 1 + (seq % 2) * size + robot * (1 + JOINT_DIM)
            stamp = float(s[base])
            q = s[base + 1 : base + 1 + JOINT_DIM].copy()
            if int(s[0]) == seq:  # no publish meanwhile: the slot was not being rewritten
                return JointState(q, stamp)
            time.sleep(0)
        # A publish in every one of a thousand copies of microseconds: not a rig that works.
        alive = self._proc is not None and self._proc.is_alive()
        raise RigProcessError(
            "the rig's joint readings changed during every read "
            + ("(its process is alive: its publishing runs wild)" if alive else "(no process)")
        )

    def outcome(self) -> EpisodeOutcome:
        """The episode so far (the child's `SimRig.outcome()`)."""
        return self._call("outcome")

    def object_pose(self) -> np.ndarray:
        """(7,) the target object's position (m) and wxyz quaternion now."""
        return self._call("object_pose")

    def prepare_replay(self, episode: Any) -> None:
        """Put the rig in the episode's first state, frozen until the first command."""
        from pipeline.deploy.replay import check_replayable

        check_replayable(episode, self.robot.action_dim, self.task.name)  # before the round trip
        self._call("prepare_replay", episode)
        self.exact_commands = True
        self.robot.reanchor()  # the controller starts from the recorded joints

    def replay_report(self, episode: Any) -> dict[str, Any]:
        """How far the rig's object ended (and strayed) from the recording."""
        return self._call("replay_report", episode)
