"""The action path matches training; the simulated rig runs in real time behind the interfaces."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import math
import time

import numpy as np
import pytest
import torch

from pipeline.deploy.robot import ActionConverter, CameraTiming, SimRig, SimRigConfig
from pipeline.perception.cameras import Camera
from pipeline.sim.batch import BatchedSim


def sensor_joints(sim: BatchedSim) -> np.ndarray:
    """(23,) joint positions as the batched simulation's proprio reads them."""
    t, s = sim.task, sim.datas[0].sensordata
    return np.concatenate([s[t.sensor_index["arm_q"][0]], s[t.sensor_index["hand_q"][0]]])


def test_the_converter_computes_the_training_controllers_targets():
    """From measured joints only, the deploy action path reproduces BatchedSim's actuator
    targets step for step (the same ArmHandController, fed by forward kinematics)."""
    sim = BatchedSim("singulation", 1, seed=2, threads=1)
    sim.reset()
    conv = ActionConverter(sim.task)
    q0 = sensor_joints(sim)
    conv.reset(q0, q0)  # a reset puts actuator targets at the joint positions
    idx = sim.task.robot
    gen = torch.Generator().manual_seed(0)
    for _ in range(12):
        a = torch.rand(1, 22, generator=gen) * 2 - 1
        targets = conv.compute(a[0].double().numpy(), sensor_joints(sim))
        sim.step(a)
        ctrl = sim.datas[0].ctrl
        np.testing.assert_allclose(
            targets, np.concatenate([ctrl[idx.arm_act], ctrl[idx.hand_act]]), atol=1e-12
        )
    sim.close()


@pytest.fixture(scope="module")
def rig():
    cfg = SimRigConfig(
        camera_noise=False, camera=CameraTiming(delay_min_s=0.015, delay_max_s=0.035)
    )
    with SimRig("singulation", cfg) as r:
        yield r


def test_the_rig_world_moves_in_real_time(rig):
    t0, s0 = time.monotonic(), rig.outcome().control_steps
    time.sleep(0.6)
    rig.advance()
    steps = rig.outcome().control_steps - s0
    elapsed = time.monotonic() - t0
    assert abs(steps - elapsed * 10) <= 1.5  # 10 control periods of simulated time per second
    before = time.monotonic()
    rig.advance()
    # Caught up to the call, to within one physics step (the physics thread may be ahead).
    assert before - rig.dt <= rig.state_time <= time.monotonic()


def test_rig_cameras_deliver_30hz_frames_stamped_with_capture_time(rig):
    """Each camera captures on its own 30 Hz grid and delivers every frame after its delay, in
    order. A starved thread (a loaded machine) drops grid slots and counts them: it never
    captures faster than 30 Hz to catch up, and never delivers a frame early or out of order."""
    cams = rig.cameras
    assert len(cams) == 2 and all(isinstance(c, Camera) for c in cams)
    seen = {c.name: [] for c in cams}
    slots0 = {c.name: c.frames_captured + c.frames_skipped for c in cams}
    t0 = time.monotonic()
    t_end = t0 + 0.6
    while time.monotonic() < t_end:
        for c in cams:
            f = c.latest()
            if f is not None and (not seen[c.name] or seen[c.name][-1][0] != f.timestamp):
                seen[c.name].append((f.timestamp, time.monotonic()))
        time.sleep(0.001)
    elapsed = time.monotonic() - t0
    timing = CameraTiming(delay_min_s=0.015, delay_max_s=0.035)
    for c in cams:
        frames = seen[c.name]
        # Never more captures than the 30 Hz grid has slots (dropping is tested below).
        slots = c.frames_captured + c.frames_skipped - slots0[c.name]
        assert slots <= 30 * elapsed + 2, (c.name, slots, elapsed)
        assert 3 <= len(frames) <= 30 * elapsed + 2, c.name
        # Stamps are the rig's state time at capture (its 5 ms physics steps): strictly
        # increasing and at least half a period apart, less one physics step.
        gaps = np.diff([s for s, _ in frames])
        assert np.all(gaps >= 0.5 / 30 - rig.dt - 1e-9), (c.name, gaps)
        delay = np.array([r - s for s, r in frames])
        assert delay.min() >= timing.delay_min_s, (c.name, delay)
    f = cams[0].latest()
    assert f.depth.shape == (120, 160) and f.geom_ids is not None and (f.depth > 0).any()


def test_a_camera_slower_than_its_rate_drops_grid_slots_and_counts_them():
    """A capture that takes 50 ms (a starved thread) cannot keep 30 Hz: the camera skips the
    slots it missed and counts them, and its frames stay at least half a period apart."""
    cfg = SimRigConfig(camera_noise=False, camera=CameraTiming(delay_min_s=0.0, delay_max_s=0.0))
    rig = SimRig("singulation", cfg)
    longest = [0.0]  # the slowest capture: how far a counter can lag the grid
    for c in rig.cameras:
        real = c.capture

        def slow(real=real):
            t = time.monotonic()
            frame = real()
            time.sleep(0.05)
            longest[0] = max(longest[0], time.monotonic() - t)
            return frame

        c.capture = slow
    with rig:
        time.sleep(0.2)
        before = {c.name: (c.frames_captured, c.frames_skipped) for c in rig.cameras}
        t0 = time.monotonic()
        time.sleep(0.6)
        elapsed = time.monotonic() - t0
        after = {c.name: (c.frames_captured, c.frames_skipped) for c in rig.cameras}
    for c in rig.cameras:
        captured = after[c.name][0] - before[c.name][0]
        skipped = after[c.name][1] - before[c.name][1]
        assert 1 <= captured <= 0.6 / 0.05 + 1, (c.name, captured)
        assert skipped >= captured - 1, (c.name, captured, skipped)  # one slot in two, or fewer
        # Every slot accounted for, up to the capture in flight at either end.
        lag = 2 + 30 * longest[0]
        assert abs(captured + skipped - 30 * elapsed) <= lag, (c.name, captured, skipped, lag)


def test_send_action_clips_and_moves_the_arm(rig):
    robot = rig.robot
    before = robot.joint_state()
    sent = robot.send_action(np.array([5.0, 0, -5.0, *([0.0] * 19)]))
    assert sent[0] == 1.0 and sent[2] == -1.0
    for _ in range(5):
        time.sleep(0.1)
        robot.send_action(np.array([1.0, *([0.0] * 21)]))
    after = robot.joint_state()
    assert after.timestamp > before.timestamp
    assert np.abs(after.positions[:7] - before.positions[:7]).max() > 0.01
    cmd = robot.last_command
    assert cmd is not None and cmd.targets.shape == (23,) and not cmd.hold
    with pytest.raises(ValueError, match=r"\(22,\)"):
        robot.send_action(np.zeros(23))


def test_hold_stops_the_arm_where_it_is(rig):
    robot = rig.robot
    for _ in range(3):
        robot.send_action(np.array([0.0, 1.0, *([0.0] * 20)]))
        time.sleep(0.05)
    robot.hold()
    cmd = robot.last_command
    assert cmd is not None and cmd.hold
    np.testing.assert_allclose(cmd.targets[:7], cmd.state.positions[:7], atol=1e-9)
    time.sleep(0.3)
    q1 = robot.joint_state().positions
    time.sleep(0.2)
    q2 = robot.joint_state().positions
    assert np.abs(q2[:7] - q1[:7]).max() < 2e-3  # at rest


def test_bad_rig_inputs_are_refused(rig):
    with pytest.raises(ValueError, match="qpos"):
        rig.reset_to(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match=r"22-d \(arm and hand\) or 16-d \(hand-only\) actions"):
        SimRig("box_push")
    with pytest.raises(ValueError, match="delays"):
        CameraTiming(delay_min_s=0.05, delay_max_s=0.01)


def test_a_replayed_state_brings_its_goal_and_clutter(rig):
    task = rig.sim.task
    goal = np.array([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0])
    mocap = rig.data.mocap_pos.copy() + 0.01
    with rig.lock:
        rig.reset_to(rig.data.qpos.copy(), np.zeros(rig.model.nv), goal, mocap, freeze=True)
        rig.monitor.evaluate()
        reads = rig.sim._obs["reads"]
    np.testing.assert_allclose(reads["goal_pose"][0].numpy(), goal, atol=1e-6)
    clutter = mocap[task._mocap]  # the other books
    np.testing.assert_allclose(reads["non_target"][0].numpy(), clutter, atol=1e-6)


def test_a_command_takes_effect_on_the_physics_step_it_arrives_at(rig):
    """The rig steps the physics up to the arrival before applying a command (never onto steps
    that were already in the past) and records the step, which replay reports compare with
    the schedule."""
    with rig.lock:
        rig.reset_to(rig.data.qpos.copy(), np.zeros(rig.model.nv), freeze=True)
    robot, sub, dt = rig.robot, rig.substeps, rig.dt
    frozen_q = robot.joint_state().positions
    time.sleep(0.05)
    np.testing.assert_array_equal(robot.joint_state().positions, frozen_q)  # waits, frozen
    bounds = []
    for k, late_s in enumerate([0.0, 0.0, 0.06]):
        if k:  # command k is due k periods after the first (0.1 s), plus a deliberate delay
            time.sleep(max(0.0, rig._anchor + 0.5 * dt + 0.1 * k + late_s - time.monotonic()))
        before = time.monotonic()
        robot.send_action(np.zeros(22))
        after = time.monotonic()
        bounds.append(
            (math.floor((before - rig._anchor) / dt), math.floor((after - rig._anchor) / dt))
        )
    assert rig.command_steps[0] == 0  # the first command starts the world
    for k, (lo, hi) in enumerate(bounds[1:], start=1):
        assert lo <= rig.command_steps[k] <= hi, (k, rig.command_steps, bounds)
    assert rig.command_steps[2] - 2 * sub >= 12  # 60 ms late = 12 physics steps of 5 ms
