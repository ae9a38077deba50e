"""The control loop's parts: tick scheduler, newest-before-tick selection, stale holds, signals."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.deploy.loop import (
    ActionSource,
    ControlLoop,
    LoopConfig,
    LoopTuning,
    SensorBuffer,
    SensorWarmupError,
    TickScheduler,
    handle_signals,
    phase_locked_start,
    realtime_settings,
)
from pipeline.deploy.robot import JointState, Robot
from pipeline.perception.calibration import CameraCalibration, Extrinsics, Intrinsics
from pipeline.perception.cameras import Camera, Frame

# ----- tick scheduler -------------------------------------------------------------------------


@pytest.fixture
def cpu_load():
    """A core's worth of busy work in another process, plus a GIL-hogging thread here."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])]
    stop = threading.Event()

    def spin() -> None:
        x = 0
        while not stop.is_set():
            x += 1

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    yield
    stop.set()
    th.join()
    for p in hogs:
        p.kill()
        p.wait()


def test_scheduler_keeps_its_period_under_cpu_load(cpu_load):
    rate, n = 50.0, 50
    period = 1.0 / rate
    sched = TickScheduler(rate, spin_s=0.0015)
    with realtime_settings(LoopTuning()):
        sched.start()
        ticks = [sched.wait() for _ in range(n)]
        # The naive loop for comparison: sleep one period after each tick.
        t, naive = time.monotonic(), []
        for _ in range(n):
            time.sleep(period)
            naive.append(time.monotonic())
    assert all(t is not None for t in ticks)
    starts = np.array([t.start for t in ticks])
    index = np.array([t.index for t in ticks])
    # Absolute deadlines: tick k is due at t0 + k * period whatever happened before.
    np.testing.assert_allclose([t.deadline for t in ticks], sched.t0 + index * period)
    late = starts - (sched.t0 + index * period)
    assert late.min() >= 0  # never early
    # Typical ticks are on time; under the hogs (plus whatever else the machine runs) a few
    # wait out a scheduler slice, which must stay well inside the period.
    assert np.median(late) < 0.002 and np.percentile(late, 90) < 0.75 * period
    # No drift: the mean period is the nominal one, where sleeping a period drifts.
    drift = starts[-1] - sched.t0 - index[-1] * period
    naive_drift = naive[-1] - t - n * period
    assert drift < 0.01 and drift < naive_drift
    assert (starts[-1] - starts[0]) / (index[-1] - index[0]) == pytest.approx(period, abs=3e-4)


def test_scheduler_skips_missed_ticks_instead_of_bunching():
    sched = TickScheduler(20.0, spin_s=0.001)
    sched.start()
    first = sched.wait()
    time.sleep(0.18)  # the work of tick 0 overran three and a half periods
    late = sched.wait()
    after = sched.wait()
    assert first is not None and late is not None and after is not None
    assert late.skipped >= 2 and late.index == first.index + 1 + late.skipped
    assert late.deadline == pytest.approx(sched.t0 + late.index * 0.05)
    assert after.index == late.index + 1 and after.skipped == 0


def test_scheduler_returns_none_when_stopped():
    stop = threading.Event()
    sched = TickScheduler(1.0, stop=stop)
    sched.start()
    threading.Timer(0.05, stop.set).start()
    t = time.monotonic()
    assert sched.wait() is None
    assert time.monotonic() - t < 0.5


def test_bad_rates_are_refused():
    with pytest.raises(ValueError, match="rate"):
        TickScheduler(0.0)
    with pytest.raises(ValueError, match="spin_s"):
        TickScheduler(10.0, spin_s=0.2)
    with pytest.raises(ValueError, match="max_sensor_age_s"):
        LoopConfig(max_sensor_age_s=0.0)


# ----- newest-before-tick selection -----------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(0.0, 10.0, allow_nan=False), min_size=1, max_size=40),
    st.lists(st.floats(-1.0, 11.0, allow_nan=False), min_size=1, max_size=10),
    st.integers(1, 16),
)
def test_newest_before_matches_brute_force(stamps, queries, capacity):
    """Pushed in arbitrary order (late, duplicate), the buffer keeps the newest `capacity`."""
    buf: SensorBuffer[int] = SensorBuffer("cam", capacity)
    for i, s in enumerate(stamps):
        buf.push(s, i)
    kept = sorted(set(stamps))
    # Eviction happens as samples arrive; what survives is at most `capacity` samples, all
    # at least as new as the newest `capacity` distinct stamps seen when they arrived.
    assert len(buf) <= capacity
    for q in queries:
        got = buf.newest_before(q)
        held = [s for s in buf._stamps if s <= q]
        if got is None:
            assert not held
        else:
            assert got.timestamp == max(held) and got.timestamp <= q
    assert buf.latest() is not None and buf.latest().timestamp == kept[-1]


def test_selection_on_a_jittered_30hz_stream():
    """Frames captured at 30 Hz, delivered 15-35 ms later: a tick gets the newest stamped
    before it, even when a newer frame (captured after the tick) has already arrived."""
    rng = np.random.default_rng(0)
    capture = 0.005 + np.arange(60) / 30.0
    arrival = capture + rng.uniform(0.015, 0.035, len(capture))
    buf: SensorBuffer[int] = SensorBuffer("cam", 16)
    for tick in np.arange(0.1, 1.9, 0.1):
        poll = tick + 0.04  # the loop looks late: frames stamped after the tick are in
        for i in np.flatnonzero(arrival <= poll):
            buf.push(float(capture[i]), int(i), received=float(arrival[i]))
        got = buf.newest_before(float(tick))
        want = int(np.flatnonzero(capture <= tick)[-1])
        assert got is not None and got.value == want


def test_duplicate_and_old_samples_are_ignored():
    buf: SensorBuffer[str] = SensorBuffer("joints", 2)
    assert buf.push(1.0, "a") and buf.push(2.0, "b")
    assert not buf.push(2.0, "again")  # same stamp: a poll that found nothing new
    assert not buf.push(0.5, "too old")  # older than everything kept
    assert buf.push(1.5, "late")
    assert [s.value for s in buf._samples] == ["late", "b"]
    with pytest.raises(ValueError, match="finite"):
        buf.push(float("nan"), "x")


# ----- the loop with fakes --------------------------------------------------------------------

CAL = CameraCalibration("cam0", Intrinsics.d435(64, 48), Extrinsics.identity())


class FakeCamera(Camera):
    """30 Hz frames stamped at read time; `freeze()` stops new ones (a stalled camera)."""

    def __init__(self, name: str = "cam0"):
        self._cal = CameraCalibration(name, CAL.intrinsics, CAL.extrinsics)
        self.frozen: Frame | None = None
        self.silent = False

    @property
    def calibration(self) -> CameraCalibration:
        return self._cal

    def latest(self) -> Frame | None:
        if self.silent:
            return None
        if self.frozen is not None:
            return self.frozen
        now = time.monotonic()
        stamp = np.floor(now * 30.0) / 30.0 - 0.02  # captured 20-53 ms ago
        return Frame(np.ones((48, 64), np.float32), float(stamp), self.name)

    def freeze(self) -> None:
        self.frozen = self.latest()


class FakeRobot(Robot):
    """Counts what the loop asks of it."""

    def __init__(self):
        self.sent: list[np.ndarray] = []
        self.events: list[str] = []
        self._connected = True

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(f"j{i}" for i in range(23))

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def joint_state(self) -> JointState:
        return JointState(np.zeros(23), time.monotonic())

    def send_action(self, action: np.ndarray) -> np.ndarray:
        self.sent.append(np.asarray(action))
        self.events.append("send")
        return np.clip(action, -1, 1)

    def hold(self) -> None:
        self.events.append("hold")


@dataclass
class FakeCloud:
    points: np.ndarray
    num_voxels: int = 1024


class FakeBuilder:
    """Stands in for PointCloudBuilder: a constant cloud."""

    def build(self, frames, masks) -> FakeCloud:
        assert len(frames) == len(masks)
        return FakeCloud(np.zeros((1024, 4), np.float32))


class ZeroSource(ActionSource):
    name = "zeros"

    def __init__(self, on_step=None):
        self.on_step = on_step

    def act(self, step, points, proprio):
        assert points.shape == (2, 1024, 4) and proprio.shape == (2, 23)
        if self.on_step is not None:
            self.on_step(step)
        return np.zeros(22)


class ListSink:
    def __init__(self):
        self.records = []
        self.closed = False

    def write(self, record, joint, cloud, frames) -> None:
        self.records.append(record)

    def event(self, stamp, text) -> None:
        self.events = [*getattr(self, "events", []), text]

    def close(self) -> None:
        self.closed = True


def make_loop(cameras, source, robot=None, sink=None, **cfg) -> ControlLoop:
    cfg.setdefault("max_sensor_age_s", 0.15)
    # These tests time their events from the warm-up: no phase-lock watch before tick 0.
    cfg.setdefault("tuning", LoopTuning(phase_lock=False))
    return ControlLoop(
        LoopConfig(rate_hz=20.0, **cfg),
        robot or FakeRobot(),
        cameras,
        source,
        FakeBuilder(),  # type: ignore[arg-type]
        lambda f: np.zeros(f.shape, bool),
        recorder=sink,
    )


class PreparingBuilder(FakeBuilder):
    """Records which frames were prepared (and with which mask) and which were built."""

    def __init__(self):
        self.prepared: dict[int, tuple[Frame, np.ndarray, str]] = {}
        self.built_prepared: list[bool] = []

    def prepare(self, frame, mask) -> None:
        self.prepared[id(frame)] = (frame, mask, threading.current_thread().name)

    def build(self, frames, masks) -> FakeCloud:
        for f, m in zip(frames, masks, strict=True):
            got = self.prepared.get(id(f))
            self.built_prepared.append(got is not None and got[0] is f and got[1] is m)
        return super().build(frames, masks)


def test_frames_are_masked_and_prepared_when_they_arrive_not_in_the_tick():
    cams = [FakeCamera("left"), FakeCamera("right")]
    builder = PreparingBuilder()
    masks = []
    # Every tick builds its own cloud here (the prebuilt cloud: test_prebuild.py).
    tuning = LoopTuning(phase_lock=False, prebuild_cloud=False)
    loop = ControlLoop(
        LoopConfig(rate_hz=20.0, max_steps=8, tuning=tuning),
        FakeRobot(), cams, ZeroSource(), builder,  # type: ignore[arg-type]
        lambda f: masks.append(f) or np.zeros(f.shape, bool),
    )  # fmt: skip
    result = loop.run()
    assert len(result.records) == 8 and all(r.sent is not None for r in result.records)
    # Every frame a tick used came prepared with the mask the tick used: one mask per frame.
    assert len(builder.built_prepared) == 16 and all(builder.built_prepared)
    assert len(masks) == len({id(f) for f in masks})
    threads = {t for _, _, t in builder.prepared.values()}
    assert "sensor-poller" in threads  # (the tick's own poll may take some too)


def test_a_stale_camera_makes_the_loop_hold_and_report_it():
    cams = [FakeCamera("left"), FakeCamera("right")]
    robot, sink = FakeRobot(), ListSink()

    def stall(step: int) -> None:  # timed from the ticks: a loaded machine warms up slowly
        if step == 4:
            cams[1].freeze()  # the right camera stalls for 0.6 s ...
            threading.Timer(0.6, lambda: setattr(cams[1], "frozen", None)).start()  # ... recovers

    res = make_loop(cams, ZeroSource(stall), robot, sink, max_steps=28).run()
    held = [r for r in res.records if r.held]
    assert held, "a camera silent for 0.6 s must trigger holds"
    assert all("right" in r.hold_reason and "left" not in r.hold_reason for r in held)
    first = held[0]
    frozen_at = first.frame_stamps["right"]
    assert first.deadline - frozen_at > 0.15  # held as soon as the frame got too old ...
    before = [r for r in res.records if r.index < first.index]
    assert before and all(not r.held for r in before[-3:])  # ... and not before
    assert not res.records[-1].held  # the camera came back: the loop acts again
    assert robot.events.count("hold") >= len(held)
    assert sink.closed and len(sink.records) == len(res.records)


class BlindSource(ActionSource):
    """Open loop, as a replay: acts without the observation."""

    name = "blind"
    needs_observation = False

    def __init__(self, on_step=None):
        self.on_step = on_step

    def act(self, step, points, proprio):
        if self.on_step is not None:
            self.on_step(step)
        return np.zeros(22)


class StaleJointsRobot(FakeRobot):
    """Joint readings stamped `lag` seconds in the past while `lag` is set."""

    lag = 0.0

    def joint_state(self) -> JointState:
        return JointState(np.zeros(23), time.monotonic() - self.lag)


def test_an_open_loop_source_holds_for_stale_joints_but_not_for_a_stale_camera():
    cams = [FakeCamera("left"), FakeCamera("right")]
    robot = StaleJointsRobot()

    def stall(step: int) -> None:
        if step == 3:
            cams[1].freeze()  # a camera stalls for good: a replay does not look at it
        if step == 8:
            robot.lag = 1.0  # the joints go stale for 0.5 s: that holds a replay too
            threading.Timer(0.5, lambda: setattr(robot, "lag", 0.0)).start()

    res = make_loop(cams, BlindSource(stall), robot, ListSink(), max_steps=30).run()
    held = [r for r in res.records if r.held]
    assert held and all(r.hold_reason.startswith("stale sensor: joints") for r in held)
    assert all("right" not in r.hold_reason for r in held)
    assert res.records[-1].sent is not None  # acting again, the camera still frozen
    assert res.records[-1].frame_stamps["right"] == cams[1].frozen.timestamp


def test_a_sensor_that_never_delivers_fails_the_warm_up_clearly():
    cam = FakeCamera()
    cam.silent = True
    loop = make_loop([cam], ZeroSource(), warmup_timeout_s=0.2)
    with pytest.raises(SensorWarmupError, match="cam0"):
        loop.run()


def test_sigterm_stops_the_loop_and_holds_the_robot():
    robot, sink = FakeRobot(), ListSink()
    loop = make_loop([FakeCamera()], ZeroSource(), robot, sink, max_steps=1000)
    assert threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM)
    threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGTERM)).start()
    t = time.monotonic()
    with handle_signals(loop):
        res = loop.run()
    assert time.monotonic() - t < 3.0
    assert res.stop_reason == "signal SIGTERM"
    assert robot.events[-1] == "hold"  # stopped safely after the last command
    assert sink.closed and sink.events == ["stop: signal SIGTERM"]
    assert signal.getsignal(signal.SIGTERM) is previous  # handler restored


def test_the_signal_handler_called_directly_stops_a_loop_in_a_thread():
    robot, sink = FakeRobot(), ListSink()
    holder = {}

    def on_step(step: int) -> None:
        if step == 3:
            holder["handler"](signal.SIGINT, None)

    loop = make_loop([FakeCamera()], ZeroSource(on_step), robot, sink, max_steps=1000)
    out = {}

    def run() -> None:
        with handle_signals(loop) as handler:  # not the main thread: nothing is installed
            holder["handler"] = handler
            out["res"] = loop.run()

    th = threading.Thread(target=run)
    th.start()
    th.join(timeout=5)
    assert out["res"].stop_reason == "signal SIGINT"
    assert len(robot.sent) == 4 and robot.events[-1] == "hold" and sink.closed


def test_without_realtime_permission_the_loop_warns_and_runs(monkeypatch):
    import pipeline.deploy.loop as loop_mod

    def refuse(*args):
        raise PermissionError("Operation not permitted")

    monkeypatch.setattr(loop_mod.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(loop_mod, "_warned_no_rt", [])
    with pytest.warns(UserWarning, match="normal scheduling"), realtime_settings(LoopTuning()):
        assert sys.getswitchinterval() == LoopTuning().switch_interval_s
    with pytest.raises(ValueError, match=r"1\.\.99"):
        LoopTuning(realtime_priority=0)


# ----- phase lock -----------------------------------------------------------------------------


def _pseudo_delay(k: int) -> float:
    """A repeatable delivery delay in [15, 35) ms for frame k."""
    return 0.015 + 0.02 * ((k * 0.6180339887) % 1.0)


class DelayedCamera(FakeCamera):
    """A 30 Hz stream captured at phase + k / 30 and delivered 15-35 ms later (by the clock)."""

    def __init__(self, name: str = "cam0", phase: float = 0.0123):
        super().__init__(name)
        self.phase = phase

    def latest(self) -> Frame | None:
        now = time.monotonic()
        k = int(np.floor((now - self.phase) * 30.0))
        while self.phase + k / 30.0 + _pseudo_delay(k) > now:
            k -= 1
        return Frame(np.ones((48, 64), np.float32), self.phase + k / 30.0, self.name)


def test_phase_lock_puts_ticks_right_after_the_slowest_delivery():
    gen = np.random.default_rng(0)
    k = np.arange(20)
    stamps = 100.0123 + k / 30.0 + gen.normal(0, 2e-4, 20)  # capture jitter
    delays = gen.uniform(0.015, 0.035, 20)
    t0, why = phase_locked_start(stamps, delays, 0.1, not_before=101.0, margin=0.002)
    assert 101.0 <= t0 < 101.0 + 1 / 30
    lag = (t0 - 100.0123) % (1 / 30)  # where the deadline sits in the camera period
    assert lag == pytest.approx((delays.max() + 0.002) % (1 / 30), abs=5e-4)
    assert "30.0 Hz" in why
    # Stamps on a 5 ms clock (the simulated rig's physics step) and a skipped frame.
    quantised = np.delete(np.floor(stamps / 0.005) * 0.005, 7)
    t0, _ = phase_locked_start(quantised, delays, 0.1, not_before=101.0, margin=0.002)
    lag = (t0 - 100.0123) % (1 / 30)
    assert lag == pytest.approx((delays.max() + 0.002) % (1 / 30), abs=3e-3)
    # A loop period that is not a whole number of camera periods cannot keep a phase.
    t0, why = phase_locked_start(stamps, delays, 0.05, not_before=101.0)
    assert np.isnan(t0) and "whole number" in why
    assert np.isnan(phase_locked_start(stamps[:3], delays[:3], 0.1, 101.0)[0])


@pytest.mark.parametrize("lock", [True, False])
def test_a_phase_locked_loop_sees_frames_no_older_than_the_delivery_delay(lock):
    cam = DelayedCamera()
    said: list[str] = []
    loop = ControlLoop(
        LoopConfig(rate_hz=10.0, max_steps=12, tuning=LoopTuning(phase_lock=lock)),
        FakeRobot(),
        [cam],
        ZeroSource(),
        FakeBuilder(),  # type: ignore[arg-type]
        lambda f: np.zeros(f.shape, bool),
        log=said.append,
    )
    res = loop.run()
    assert any("phase lock on cam0" in m for m in said) == lock
    ages = np.array([r.deadline - r.frame_stamps["cam0"] for r in res.records])
    assert len(ages) == 12
    if lock:
        # The largest delay is just under 35 ms: every tick gets a frame <= 35 + 2 ms old.
        assert np.quantile(ages, 0.9) <= 0.035 + 0.002 + 0.002
        assert ages.min() >= 0.015
    else:  # a free phase: tick 0 one period after the warm-up, at whatever phase that is
        assert ages.max() < 0.035 + 1 / 30 + 0.003


def test_timing_splits_latency_into_camera_delay_wait_and_loop_work():
    from pipeline.deploy.loop import TickRecord
    from pipeline.deploy.recorder import format_timing, timing_stats

    records = []
    for i in range(20):
        t = 0.1 * i
        rec = TickRecord(index=i, deadline=t, start=t + 0.001, skipped=0)
        # Two cameras: the newer frame (captured 30 ms before the tick, delivered 20 ms later)
        # is the one the latency and its split follow.
        rec.frame_stamps = {"a": t - 0.030, "b": t - 0.050}
        rec.frame_received = {"a": t - 0.010, "b": t - 0.040}
        rec.observed = rec.start + 0.0025  # the loop's work: cloud 2.5, student 1, send 0.5 ms
        rec.decided = rec.observed + 0.001
        rec.sent = rec.start + 0.004
        records.append(rec)
    s = timing_stats(records, 10.0)
    assert s["camera_delay_p50_ms"] == pytest.approx(20.0)
    assert s["wait_p50_ms"] == pytest.approx(11.0)
    assert s["tick_to_send_p50_ms"] == pytest.approx(4.0)
    parts = s["camera_delay_p50_ms"] + s["wait_p50_ms"] + s["tick_to_send_p50_ms"]
    assert parts == pytest.approx(s["latency_p50_ms"])  # the three parts add up to it
    assert (s["observe_p50_ms"], s["decide_p50_ms"], s["send_p50_ms"]) == pytest.approx(
        (2.5, 1.0, 0.5)
    )
    line = format_timing(s)
    assert "camera delay p50 20.0 + wait 11.0 + loop work 4.0" in line
    assert "observation p50 2.5 / p99 2.5, student 1.0 / 1.0, send 0.5 / 0.5" in line
