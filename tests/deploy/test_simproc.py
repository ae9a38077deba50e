"""The simulated rig in its own process: joints, frames, commands and outcome cross over; a
failing or dead rig process is a clear error, never a hang."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import contextlib
import os
import signal
import time

import numpy as np
import pytest

from pipeline.deploy.robot import SimRigConfig
from pipeline.deploy.simproc import RemoteSimRig, RigProcessError


def wait_for(cond, timeout_s: float = 20.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return False


def test_the_rig_process_serves_joints_frames_commands_and_the_outcome():
    rig = RemoteSimRig("singulation", SimRigConfig(camera_noise=False))
    with rig:
        pid = rig._proc.pid
        assert pid != os.getpid()
        # Joint readings from shared memory: the physics thread refreshes them every 5 ms.
        s = rig.robot.joint_state()
        assert s.positions.shape == (23,) and np.isfinite(s.positions).all()
        assert wait_for(lambda: time.monotonic() - rig.robot.joint_state().timestamp < 0.1)
        # Frames of both cameras arrive, sized and stamped as the rig renders them.
        assert wait_for(lambda: all(c.frames_received >= 2 for c in rig.cameras))
        for cam in rig.cameras:
            f = cam.latest()
            assert f.camera == cam.name and f.depth.shape == (120, 160)
            assert f.geom_ids is not None and (f.depth > 0).mean() > 0.5
            assert time.monotonic() - f.timestamp < 1.0
        # Commands move the robot: lift the flange (+z) for half a second.
        z0 = rig.robot.joint_state().positions.copy()
        action = np.zeros(22)
        action[2] = 1.0
        for _ in range(5):
            rig.robot.send_action(action)
            time.sleep(0.1)
        cmd = rig.robot.last_command
        assert cmd is not None and np.isfinite(cmd.targets).all()
        assert wait_for(lambda: np.abs(rig.robot.joint_state().positions - z0)[:7].max() > 1e-3)
        out = rig.outcome()
        assert out.control_steps >= 5 and not out.unstable
        assert rig.object_pose().shape == (7,)
    assert rig._proc is None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # gone, not a zombie left behind


def test_a_failed_command_and_a_dead_rig_process_are_named_and_nothing_hangs():
    rig = RemoteSimRig("singulation", SimRigConfig(camera_noise=False))
    rig.start()
    # A command is not answered; its failure in the rig's process comes with the next answer.
    rig.robot.driver.write(np.zeros(5))
    with pytest.raises(RigProcessError, match="broadcast"):
        rig.outcome()
    assert rig.outcome().control_steps >= 0  # and the rig serves on
    os.kill(rig._proc.pid, signal.SIGKILL)
    rig._proc.join(5.0)
    with pytest.raises(RigProcessError, match=r"died|gone"):
        rig.outcome()
    begin = time.monotonic()
    with pytest.raises(RigProcessError):
        rig.stop()  # the robot cannot be held: said, and the rest still shuts down
    assert time.monotonic() - begin < 10.0 and rig._proc is None


def test_a_rig_process_that_fails_to_start_says_why():
    rig = RemoteSimRig("singulation", SimRigConfig())
    rig.task.name = "no_such_task"  # the child cannot build it
    with pytest.raises(RigProcessError, match="no_such_task"):
        rig.start()
    assert rig._proc is None


def test_a_joint_read_never_waits_for_a_write_in_progress():
    from pipeline.deploy.simproc import JOINT_DIM, _Server

    rig = RemoteSimRig("singulation", SimRigConfig(camera_noise=False))  # not started
    readings = [np.full(JOINT_DIM, 0.25)]

    class Driver:
        def read(self):
            return type("R", (), {"timestamp": 12.5, "positions": readings[0]})()

    server = _Server.__new__(_Server)  # the child's publisher on this process's shared memory
    server.rig = type("Rig", (), {"lock": contextlib.nullcontext()})()
    server.state = rig._state
    server.drivers = [Driver()]
    server.publish()
    r = rig._shared_reading(0)
    assert r.timestamp == 12.5 and (r.positions == 0.25).all()
    # A writer stalled half-way through its next write (its thread lost the interpreter lock
    # to a render): the reader takes the last whole reading at once, not a torn mix.
    size = JOINT_DIM + 1
    seq = int(rig._state[0])
    other = rig._state[1 + ((seq + 1) % 2) * size :][:size]
    other[0], other[1] = 99.0, 7.0  # half of a new reading, not published
    begin = time.monotonic()
    r = rig._shared_reading(0)
    assert time.monotonic() - begin < 0.01
    assert r.timestamp == 12.5 and (r.positions == 0.25).all()
    # Published: the next read has the new reading, whole.
    readings[0] = np.full(JOINT_DIM, 0.5)
    server.publish()
    r = rig._shared_reading(0)
    assert (r.positions == 0.5).all() and int(rig._state[0]) == seq + 1
    server.publish()  # and back in the first slot
    assert (rig._shared_reading(0).positions == 0.5).all()
