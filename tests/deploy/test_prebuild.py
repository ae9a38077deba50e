"""The loop's prebuilt cloud: built in the polling thread when a frame completes a fresh set,
reused by the tick that takes exactly those frames and masks, identical to the tick's own."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import threading
import time

import numpy as np
import pytest

from pipeline.deploy.loop import ActionSource, ControlLoop, LoopConfig, LoopTuning, Tick
from pipeline.perception.calibration import (
    CameraCalibration,
    Extrinsics,
    Intrinsics,
    RigCalibration,
)
from pipeline.perception.cameras import Camera, Frame
from pipeline.perception.pointcloud import PointCloudBuilder
from tests.deploy.test_loop import BlindSource, FakeRobot, ListSink

INTR = Intrinsics.d435(64, 48)
RIG = RigCalibration(
    (
        CameraCalibration("left", INTR, Extrinsics.identity()),
        CameraCalibration(
            "right", INTR, Extrinsics.from_rotation_translation(np.eye(3), (0.1, 0, 0))
        ),
    ),
    np.array([-1.0, -1.0, 0.5]),
    np.array([1.0, 1.0, 1.5]),
)


def make_builder() -> PointCloudBuilder:
    # Small: FPS and the voxel cap both run on two 64x48 views (~6k points).
    return PointCloudBuilder(RIG, num_points=256, max_fps_points=512)


def mask(frame: Frame) -> np.ndarray:
    return frame.depth < 1.0  # a new array per call, as a real provider


def frame(camera: str, stamp: float, seed: int) -> Frame:
    rng = np.random.default_rng(seed)
    depth = (0.8 + 0.4 * rng.random((48, 64))).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0.0
    return Frame(depth, stamp, camera)


class ManualCamera(Camera):
    """Delivers whatever frame the test set last (the same object until it is replaced)."""

    def __init__(self, name: str):
        self._cal = RIG.camera(name)
        self.frame: Frame | None = None

    @property
    def calibration(self) -> CameraCalibration:
        return self._cal

    def latest(self) -> Frame | None:
        return self.frame


class StreamCamera(ManualCamera):
    """40 Hz frames, each delivered 10 ms after its capture (one Frame object per capture)."""

    rate, delay = 40.0, 0.010

    def __init__(self, name: str, seed: int):
        super().__init__(name)
        self.seed = seed

    def latest(self) -> Frame | None:
        k = int(np.floor((time.monotonic() - self.delay) * self.rate))
        if self.frame is None or self.frame.timestamp != k / self.rate:
            self.frame = frame(self.name, k / self.rate, self.seed * 1_000_003 + k)
        return self.frame


def stream_loop(
    source: ActionSource, steps: int, **tuning
) -> tuple[ControlLoop, CountingBuilder, CloudSink]:
    """A 20 Hz loop on two 40 Hz streams, phase-locked to tick 10 ms after their delivery
    (at a random phase, a tick just after a delivery finds the frame not yet polled)."""
    builder, sink = CountingBuilder(), CloudSink()
    tuning = dict(phase_lock=True, phase_lock_s=0.3, phase_margin_s=0.01) | tuning
    loop = ControlLoop(
        LoopConfig(rate_hz=20.0, max_steps=steps, tuning=LoopTuning(**tuning)),
        FakeRobot(), [StreamCamera("left", 1), StreamCamera("right", 2)], source, builder, mask,
        recorder=sink, log=lambda line: None,
    )  # fmt: skip
    return loop, builder, sink


class CloudSource(ActionSource):
    """Acts on the newest cloud: its first 22 x coordinates (so an action shows the cloud)."""

    name = "cloud"

    def act(self, step, points, proprio):
        return points[-1, :22, 0].numpy().astype(np.float64)


class CloudSink(ListSink):
    def write(self, record, joint, cloud, frames) -> None:
        self.records.append((record, cloud, list(frames)))


class CountingBuilder(PointCloudBuilder):
    """Counts builds by thread; a build outside the main thread takes `delay` s longer."""

    def __init__(self, delay: float = 0.0):
        super().__init__(RIG, num_points=256, max_fps_points=512)
        self.delay = delay
        self.threads: list[str] = []

    def build(self, frames, masks=None):
        self.threads.append(threading.current_thread().name)
        if threading.current_thread() is not threading.main_thread():
            time.sleep(self.delay)
        return super().build(frames, masks)


def manual_loop(builder=None, **tuning) -> tuple[ControlLoop, dict[str, ManualCamera], CloudSink]:
    cams = {n: ManualCamera(n) for n in ("left", "right")}
    sink = CloudSink()
    # (a generous max age: a loaded machine may take a while between these tests' steps)
    cfg = LoopConfig(
        rate_hz=20.0, max_sensor_age_s=2.0, tuning=LoopTuning(phase_lock=False, **tuning)
    )
    loop = ControlLoop(
        cfg, FakeRobot(), list(cams.values()), CloudSource(), builder or make_builder(), mask,
        recorder=sink,
    )  # fmt: skip
    return loop, cams, sink


def deliver(loop: ControlLoop, cams: dict[str, ManualCamera], **frames: Frame) -> None:
    """The cameras deliver these frames; one poll (from this thread) takes them in."""
    for name, f in frames.items():
        cams[name].frame = f
    loop.poller.poll_once()


def tick(loop: ControlLoop, sink: CloudSink, index: int = 0):
    now = time.monotonic()
    rec, finished = loop._tick(Tick(index, now, now, 0), index)
    assert not finished and rec.sent is not None, rec.hold_reason
    got, cloud, frames = sink.records[-1]
    assert got is rec
    return rec, cloud, frames


def fresh_cloud(frames: list[Frame]) -> np.ndarray:
    """What a tick builds from these frames, with a new builder and new masks."""
    return make_builder().build(frames, [mask(f) for f in frames]).points


def test_the_prebuilt_cloud_is_the_one_the_tick_would_build():
    loop, cams, sink = manual_loop()
    t = time.monotonic() - 0.01
    fl, fr = frame("left", t, 1), frame("right", t + 0.003, 2)
    deliver(loop, cams, left=fl, right=fr)  # (prepares both views, as the poller does)
    built = loop.prebuild()
    assert built is not None and built.num_voxels > 256  # the voxel cap and FPS both ran
    want = make_builder().build([fl, fr], [mask(fl), mask(fr)])
    assert np.array_equal(built.points, want.points)
    assert (built.num_voxels, built.voxel_size) == (want.num_voxels, want.voxel_size)
    # Unprepared views through the loop's own builder: the same cloud again.
    again = loop.builder.build([fl, fr], [mask(fl), mask(fr)])
    assert np.array_equal(built.points, again.points)
    assert loop.prebuild() is None  # that set is built already
    # The tick that takes exactly these frames uses it (the very object) and acts on it.
    rec, cloud, frames = tick(loop, sink)
    assert frames == [fl, fr] and frames[0] is fl and frames[1] is fr
    assert rec.cloud_prebuilt and cloud is built.points
    assert np.array_equal(rec.policy_action, built.points[:22, 0])


def test_a_tick_that_took_other_frames_or_masks_builds_its_own():
    builder = CountingBuilder()
    loop, cams, sink = manual_loop(builder)
    t = time.monotonic() - 0.05
    fl1, fr1 = frame("left", t, 1), frame("right", t, 2)
    deliver(loop, cams, left=fl1, right=fr1)
    assert loop.prebuild() is not None and len(builder.threads) == 1
    # A newer frame on one camera than the prebuilt set (it came in the tick's own poll).
    fl2 = frame("left", t + 0.033, 3)
    cams["left"].frame = fl2
    rec, cloud, frames = tick(loop, sink, 0)
    assert frames[0] is fl2 and frames[1] is fr1
    assert not rec.cloud_prebuilt and len(builder.threads) == 2 and rec.prebuild_miss == "in_tick"
    assert np.array_equal(cloud, fresh_cloud([fl2, fr1]))
    # Prebuilt now, that set is used ...
    assert loop.prebuild() is not None
    rec, cloud, _ = tick(loop, sink, 1)
    assert rec.cloud_prebuilt and len(builder.threads) == 3 and rec.prebuild_miss is None
    assert np.array_equal(cloud, fresh_cloud([fl2, fr1]))
    # ... unless the tick's masks are not the objects it was built with (a mask evicted and
    # made again): the same frames, built again.
    loop._masks.clear()
    rec, cloud, _ = tick(loop, sink, 2)
    assert not rec.cloud_prebuilt and len(builder.threads) == 4 and rec.prebuild_miss == "none"
    assert np.array_equal(cloud, fresh_cloud([fl2, fr1]))


def test_only_complete_fresh_sets_are_prebuilt():
    loop, cams, _ = manual_loop()
    now = time.monotonic()
    deliver(loop, cams, left=frame("left", now - 0.01, 1))
    assert loop.prebuild() is None and not loop._prebuilt  # the right camera has no frame
    deliver(loop, cams, right=frame("right", now - 3.0, 2))
    assert loop.prebuild() is None and not loop._prebuilt  # ... one older than the max age
    deliver(loop, cams, right=frame("right", now - 0.02, 3))
    assert loop.prebuild() is not None and len(loop._prebuilt) == 1
    # Off: nothing is prebuilt; an open-loop source (a replay) never prebuilds.
    off, off_cams, _ = manual_loop(prebuild_cloud=False)
    deliver(off, off_cams, left=frame("left", now, 1), right=frame("right", now, 2))
    assert off.prebuild() is None and not off._prebuilt
    blind = ControlLoop(
        LoopConfig(rate_hz=20.0), FakeRobot(), list(off_cams.values()), BlindSource(),
        make_builder(), mask,
    )  # fmt: skip
    blind.poller.poll_once()
    assert blind.prebuild() is None and not blind._prebuilt


def test_the_cache_keeps_the_newest_few_sets():
    from pipeline.deploy.loop import PREBUILT

    loop, cams, _ = manual_loop()
    t = time.monotonic() - 0.1
    fr = frame("right", t, 0)
    lefts = [frame("left", t + 0.01 * i, i + 1) for i in range(PREBUILT + 3)]
    for f in lefts:
        deliver(loop, cams, left=f, right=fr)
        assert loop.prebuild() is not None
    assert len(loop._prebuilt) == PREBUILT
    assert [e.frames[0] for e in loop._prebuilt.values()] == lefts[-PREBUILT:]


@pytest.mark.parametrize(
    "delay, wait, waits", [(0.02, 0.2, True), (0.2, 0.02, False), (0.02, 0, False)]
)
def test_a_tick_waits_for_a_prebuild_in_progress_up_to_its_bound(delay, wait, waits):
    builder = CountingBuilder(delay)
    loop, cams, sink = manual_loop(builder, prebuild_wait_s=wait)
    t = time.monotonic() - 0.01
    deliver(loop, cams, left=frame("left", t, 1), right=frame("right", t, 2))
    th = threading.Thread(target=loop.prebuild, name="sensor-poller")
    th.start()
    while not loop._prebuilt:  # claimed: the build is under way
        time.sleep(0.0005)
    begin = time.monotonic()
    rec, cloud, frames = tick(loop, sink)
    took = time.monotonic() - begin
    th.join()
    assert rec.cloud_prebuilt == waits
    assert rec.prebuild_miss == (None if waits else "late")
    # (as a multiset: with no wait the tick may start its own build before the poller's)
    assert sorted(builder.threads) == sorted(["sensor-poller"] + ([] if waits else ["MainThread"]))
    if not waits:
        assert took >= wait  # gave up after the bound, then built
    assert np.array_equal(cloud, fresh_cloud(frames))


@pytest.mark.parametrize("prebuild", [True, False])
def test_a_dry_run_acts_on_prebuilt_clouds_identical_to_its_own(prebuild):
    loop, builder, sink = stream_loop(CloudSource(), 14, prebuild_cloud=prebuild)
    result = loop.run()
    assert len(result.records) == 14
    # Builds ahead: counted, a few per tick at most (only sets a tick may take).
    assert result.prebuilds == builder.threads.count("sensor-poller")
    assert (result.prebuilds > 0) == prebuild and result.prebuilds <= 4 * 14
    sent = [(r, c, f) for r, c, f in sink.records if r.sent is not None]
    assert len(sent) >= 10  # (a loaded machine may hold for a late frame now and then)
    prebuilt = [r.cloud_prebuilt for r, _, _ in sent]
    if prebuild:
        # Ticks found their cloud built (on an idle machine nearly all: the benchmark's share;
        # a loaded one delays the polling thread past the tick's short wait now and then).
        assert any(prebuilt), prebuilt
        assert "sensor-poller" in builder.threads
    else:
        assert not any(prebuilt) and "sensor-poller" not in builder.threads
    for r, cloud, frames in sent:  # the cloud of its frames, and the action on that cloud
        want = fresh_cloud(frames)
        assert np.array_equal(cloud, want)
        assert np.array_equal(r.policy_action, want[:22, 0])
    assert not loop._prebuilt  # released at the end


def test_a_dry_run_with_the_student_encodes_prebuilt_clouds_ahead_and_acts_the_same():
    """The student's per-frame features of a prebuilt cloud are computed in the polling thread
    (`precompute_features`); the ticks that find them act exactly as the student does on
    their observation history."""
    import torch

    from pipeline.deploy.loop import PolicySource
    from pipeline.distill.student import Student, StudentConfig

    torch.manual_seed(0)
    small = StudentConfig(num_points=256, point_features=(16, 32), head=(32,))
    model = Student(small).eval()

    class Watched(PolicySource):
        def __init__(self, student):
            super().__init__(student)
            self.seen: list = []

        def act(self, step, points, proprio):
            self.seen.append((points.clone(), proprio.clone()))
            return super().act(step, points, proprio)

    source = Watched(model)
    loop, _, sink = stream_loop(source, 12, precompute_features=True)
    loop.run()
    sent = [r for r, _, _ in sink.records if r.sent is not None]
    assert len(sent) >= 8 and len(source.seen) == len(sent)
    # A prebuilt cloud comes with its features (encoded before the prebuild is done; on a
    # loaded machine a newer frame arriving during the build skips that now and then).
    prebuilt = [r.features_ahead for r in sent if r.cloud_prebuilt]
    assert prebuilt and sum(prebuilt) >= len(prebuilt) / 2, [
        (r.cloud_prebuilt, r.features_ahead) for r in sent
    ]
    with torch.no_grad():
        for r, (points, proprio) in zip(sent, source.seen, strict=True):
            want = model.act(points, proprio).numpy()
            assert np.abs(r.policy_action - want).max() < 1e-6


def test_a_run_listens_to_its_cameras_only_while_it_runs():
    cams = [AnnouncingCamera("left"), AnnouncingCamera("right")]
    cfg = LoopConfig(rate_hz=20.0, max_steps=2, tuning=LoopTuning(phase_lock=False))
    loop = ControlLoop(cfg, FakeRobot(), cams, BlindSource(), make_builder(), mask)
    during: list[int] = []
    loop.source.reset = lambda: during.append(len(cams[0].__dict__["_listeners"]))
    stop = threading.Event()

    def stream() -> None:  # fresh frames every 20 ms, announced
        k = 0
        while not stop.wait(0.02):
            for c in cams:
                c.deliver(frame(c.name, time.monotonic(), k % 7))
            k += 1

    feeder = threading.Thread(target=stream, daemon=True)
    feeder.start()
    try:
        loop.run()
        assert during == [1]  # the poller's wake-up, while it ran
        assert all(not c.__dict__["_listeners"] for c in cams)  # and gone after
        off = LoopConfig(
            rate_hz=20.0, max_steps=2, tuning=LoopTuning(phase_lock=False, wake_on_frame=False)
        )
        ControlLoop(off, FakeRobot(), cams, BlindSource(), make_builder(), mask).run()
        assert all(not c.__dict__.get("_listeners") for c in cams)
    finally:
        stop.set()
        feeder.join()


def test_an_open_loop_source_never_uses_prebuilt_clouds():
    loop, builder, _ = stream_loop(BlindSource(), 8)
    result = loop.run()
    assert len(result.records) == 8 and not any(r.cloud_prebuilt for r in result.records)
    assert builder.threads and set(builder.threads) == {"MainThread"}  # built for the record


def test_timing_reports_the_share_of_prebuilt_clouds():
    from pipeline.deploy.loop import TickRecord
    from pipeline.deploy.recorder import format_timing, timing_stats

    records = []
    for i in range(8):
        rec = TickRecord(index=i, deadline=0.1 * i, start=0.1 * i, skipped=0)
        rec.frame_stamps, rec.frame_received = {"a": rec.start - 0.03}, {"a": rec.start - 0.01}
        rec.observed, rec.decided, rec.sent = (
            rec.start + 0.002,
            rec.start + 0.004,
            rec.start + 0.005,
        )
        rec.cloud_prebuilt = i % 4 != 0
        rec.features_ahead = i % 2 == 1
        if not rec.cloud_prebuilt:  # a tick that builds its own cloud takes longer
            rec.prebuild_miss = "late" if i == 0 else "none"
            rec.sent += 0.004
        records.append(rec)
    s = timing_stats(records, 10.0)
    assert s["cloud_prebuilt_share"] == pytest.approx(0.75)
    assert s["prebuild_misses"] == {"late": 1, "none": 1}
    assert s["features_ahead_share"] == pytest.approx(0.5)
    assert s["tick_to_send_prebuilt_p99_ms"] == pytest.approx(5.0)
    assert s["tick_to_send_built_p50_ms"] == pytest.approx(9.0)
    assert "cloud prebuilt in 75% of ticks" in format_timing(s)
    assert timing_stats(records[:0], 10.0)["cloud_prebuilt_share"] is None


def test_while_ticking_only_the_set_the_next_tick_takes_is_prebuilt():
    """A frame delivered more than one frame interval before the next tick will be replaced
    before it (no build); the newest frames of both cameras delivered within one are built."""
    loop, cams, _ = manual_loop()

    class NextTick:
        next_deadline = 0.0

    loop._sched = NextTick()
    now = time.monotonic()
    for k, stamp in enumerate((now - 0.060, now - 0.030)):  # 30 ms apart: the frame interval
        deliver(loop, cams, left=frame("left", stamp, k), right=frame("right", stamp, 10 + k))
    NextTick.next_deadline = now + 0.100  # delivered 100 ms before the tick: not its set
    assert loop.prebuild() is None and not loop._prebuilt
    NextTick.next_deadline = now + 0.010  # within one interval, stamped before the tick
    assert loop.prebuild() is not None and len(loop._prebuilt) == 1
    NextTick.next_deadline = now - 0.040  # a tick before the newest frames' stamps
    loop._prebuilt.clear()
    assert loop.prebuild() is None


class AnnouncingCamera(ManualCamera):
    """Tells its listeners when the test delivers a frame, as the rig's cameras do."""

    def deliver(self, f: Frame) -> None:
        self.frame = f
        self._announce()


def test_a_camera_that_announces_a_frame_wakes_the_poller_at_once():
    from pipeline.deploy.loop import SensorBuffer, SensorPoller, camera_source

    cam = AnnouncingCamera("left")
    buf: SensorBuffer[Frame] = SensorBuffer("left", 4)
    seen: list[float] = []
    poller = SensorPoller(
        [(buf, camera_source(cam))],
        rate_hz=0.5,  # a poll every 2 s: only the wake-up can be quick
        after_poll=lambda names: seen.append(time.monotonic()),
    )
    cam.subscribe(poller.wake)
    poller.start()
    try:
        time.sleep(0.05)
        sent = time.monotonic()
        cam.deliver(frame("left", sent, 0))
        deadline = time.monotonic() + 1.5
        while not seen and time.monotonic() < deadline:
            time.sleep(0.002)
        assert seen and seen[0] - sent < 0.5  # woken, not the 2 s poll
        assert buf.latest() is not None and buf.latest().value is cam.frame
        # Unsubscribed, a delivery waits for the next poll.
        cam.unsubscribe(poller.wake)
        cam.unsubscribe(poller.wake)  # twice: nothing happens
        n = len(seen)
        cam.deliver(frame("left", time.monotonic(), 1))
        time.sleep(0.3)
        assert len(seen) == n
    finally:
        begin = time.monotonic()
        poller.stop()
        assert time.monotonic() - begin < 1.0  # stop wakes the thread too


def test_a_listener_that_fails_does_not_stop_a_cameras_delivery():
    cam = AnnouncingCamera("left")
    calls: list[int] = []

    def broken() -> None:
        raise RuntimeError("listener bug")

    cam.subscribe(broken)
    cam.subscribe(lambda: calls.append(1))
    cam.deliver(frame("left", 0.0, 0))
    assert calls == [1] and cam.latest() is cam.frame


def test_an_unexpected_prebuild_error_is_said_once_and_the_tick_builds():
    class PollerBug(CountingBuilder):
        def build(self, frames, masks=None):
            if threading.current_thread() is not threading.main_thread():
                raise TypeError("a bug on the prebuild path")
            return super().build(frames, masks)

    logged: list[str] = []
    loop, cams, sink = manual_loop(PollerBug())
    loop.log = logged.append
    for k in range(2):
        t = time.monotonic() - 0.01
        deliver(loop, cams, left=frame("left", t, 10 + k), right=frame("right", t, 20 + k))
        th = threading.Thread(target=loop.prebuild, name="sensor-poller")
        th.start()
        th.join()
        rec, cloud, frames = tick(loop, sink, k)
        assert not rec.cloud_prebuilt and np.array_equal(cloud, fresh_cloud(frames))
        assert rec.prebuild_miss == "failed"
    assert len(logged) == 1 and "TypeError: a bug on the prebuild path" in logged[0]


def test_the_polling_thread_gets_its_priority_or_says_why_not(monkeypatch):
    import os

    calls: list[tuple[int, int, str]] = []

    def setscheduler(pid, policy, param):
        calls.append((pid, param.sched_priority, threading.current_thread().name))
        if len(calls) > 1:
            raise PermissionError("Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", setscheduler)
    logged: list[str] = []
    for prio in (7, 7, None):
        loop, _, _ = manual_loop(poller_priority=prio)
        loop.log = logged.append
        loop.poller.start()
        loop.poller.stop()
    # Set in the polling thread itself (pid 0: the calling thread), said when refused, and
    # left alone when None.
    assert calls == [(0, 7, "sensor-poller"), (0, 7, "sensor-poller")]
    assert len(logged) == 1 and "keeps normal scheduling" in logged[0]
    with pytest.raises(ValueError, match="poller_priority"):
        LoopTuning(poller_priority=0)


def test_a_frame_is_prebuilt_while_its_replacement_could_still_miss_the_tick():
    """`_for_tick`: frame s (stamp t, interval gap) may be the tick's while its camera's next
    frame, captured at t + gap, could arrive after the deadline with the largest delay kept."""
    from pipeline.deploy.loop import SensorBuffer

    loop, _, _ = manual_loop()
    margin = loop.cfg.tuning.phase_margin_s
    buf: SensorBuffer[int] = SensorBuffer("left", 8)
    for k, delay in enumerate((0.015, 0.035, 0.015)):  # 33 ms frames, 15-35 ms delays
        buf.push(k * 0.033, k, k * 0.033 + delay)
    s = buf.latest()
    assert buf.max_delay() == pytest.approx(0.035) and buf.interval() == pytest.approx(0.033)
    last = 0.066 + 0.033 + 0.035 + margin  # the latest deadline its successor may miss
    # Delivered 39 ms before this tick, more than one interval: still its frame if the next
    # one is slow (its own 15 ms delay alone would say it is surely replaced).
    assert loop._for_tick(buf, s, 0.120)
    assert loop._for_tick(buf, s, last - 1e-6)
    assert not loop._for_tick(buf, s, last + 1e-3)  # the next frame surely arrives first
    assert not loop._for_tick(buf, s, 0.060)  # stamped after the tick
    assert SensorBuffer("x").max_delay() is None


def test_work_ahead_runs_on_current_sets_and_stops_after_a_failure():
    class Ahead(CloudSource):
        def __init__(self, fail: bool):
            self.fail, self.seen = fail, []

        def precompute(self, cloud):
            self.seen.append(cloud)
            if self.fail:
                raise RuntimeError("encoder broke")

    for fail in (False, True):
        logged: list[str] = []
        loop, cams, _ = manual_loop(precompute_features=True)
        loop.source, loop.log = Ahead(fail), logged.append
        t = time.monotonic() - 0.01
        fr = frame("right", t, 9)
        for k in range(2):
            deliver(loop, cams, left=frame("left", t + k * 0.01, k), right=fr)
            built = loop.prebuild()
            assert built is not None  # a failing precompute leaves the cloud to the tick
        # Each prebuilt cloud was handed over, before its prebuild was marked done; after a
        # failure, said once, no more.
        assert len(loop.source.seen) == (1 if fail else 2)
        assert loop.source.seen[-1] is not None and len(logged) == int(fail)
        # A set that a newer frame has replaced is not worked on.
        fl = cams["left"].frame
        assert not loop._superseded((fl, fr))
        deliver(loop, cams, left=frame("left", t + 0.05, 7))
        assert loop._superseded((fl, fr))


def test_work_ahead_is_off_by_default():
    class Ahead(CloudSource):
        seen = 0

        def precompute(self, cloud):
            type(self).seen += 1

    loop, cams, _ = manual_loop()
    loop.source = Ahead()
    t = time.monotonic() - 0.01
    deliver(loop, cams, left=frame("left", t, 1), right=frame("right", t, 2))
    assert loop.prebuild() is not None and Ahead.seen == 0
