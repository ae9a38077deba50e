"""The asynchronous 10 Hz control loop: sensors at their own rates, a drift-free tick, safety.

Threads: each camera delivers frames at its native rate (its own thread, or the driver's), a
poller thread moves new camera frames and joint states into one small ring buffer per sensor,
and the control tick runs in the caller's thread. Each tick, in order:

1. wait for the tick's absolute deadline t_k = t_0 + k / rate (sleep, then a short spin);
2. take from each sensor the newest sample stamped at or before t_k; a sensor with none, or
   one older than `max_sensor_age_s`, makes the tick hold the robot and report it;
3. build the observation with the perception code of training (mask provider, fused point
   cloud, two-step history);
4. ask the action source (the student, or a recorded episode) for the action;
5. send it (the robot runs it through the training controller and the safety layer);
6. hand everything the tick saw and sent to the recorder (its own thread).

SIGINT and SIGTERM (`handle_signals`) end the loop after the current tick; the loop then holds
the robot and closes the recording.
"""

from __future__ import annotations

import bisect
import contextlib
import math
import os
import signal
import sys
import threading
import time
import warnings
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from pipeline.deploy.robot import EpisodeOutcome, JointState, Robot
from pipeline.distill.student import ObservationHistory, Student
from pipeline.perception.cameras import Camera, Frame
from pipeline.perception.pointcloud import BuiltCloud, EmptyPointCloudError, PointCloudBuilder

# ----- per-sensor ring buffers ----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Sample[T]:
    """One sensor reading with its capture time and the time the loop received it."""

    timestamp: float  # monotonic s: when the sensor measured it
    received: float  # monotonic s: when it reached the loop's buffer
    value: T


class SensorBuffer[T]:
    """The last `capacity` samples of one sensor, ordered by timestamp; thread-safe."""

    def __init__(self, name: str, capacity: int = 16):
        if capacity < 1:
            raise ValueError(f"buffer capacity must be >= 1, got {capacity}")
        self.name = name
        self.capacity = capacity
        self._stamps: list[float] = []
        self._samples: list[Sample[T]] = []
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._samples)

    def push(self, timestamp: float, value: T, received: float | None = None) -> bool:
        """Insert a sample in timestamp order; False if one with this timestamp is held."""
        if not math.isfinite(timestamp):
            raise ValueError(f"sensor {self.name!r}: timestamp must be finite, got {timestamp}")
        received = time.monotonic() if received is None else received
        with self._lock:
            i = bisect.bisect_left(self._stamps, timestamp)
            if i < len(self._stamps) and self._stamps[i] == timestamp:
                return False
            if len(self._stamps) == self.capacity and i == 0:
                return False  # older than everything kept
            self._stamps.insert(i, timestamp)
            self._samples.insert(i, Sample(timestamp, received, value))
            if len(self._stamps) > self.capacity:
                del self._stamps[0], self._samples[0]
            return True

    def newest_before(self, t: float) -> Sample[T] | None:
        """The newest sample with timestamp <= t, or None."""
        with self._lock:
            i = bisect.bisect_right(self._stamps, t)
            return self._samples[i - 1] if i else None

    def latest(self) -> Sample[T] | None:
        """The newest sample, or None."""
        with self._lock:
            return self._samples[-1] if self._samples else None


Source = Callable[[], "tuple[float, Any] | None"]  # -> (timestamp, value) or None


class SensorPoller:
    """Moves new samples of several sources into their buffers, from its own thread.

    A source that raises is reported in `errors` (and stops being fresh, so the loop holds).
    """

    def __init__(
        self,
        sources: Sequence[tuple[SensorBuffer, Source]],
        rate_hz: float = 200.0,
        on_new: Callable[[str], None] | None = None,
    ):
        """on_new(name) is called (in the polling thread) after a new sample of `name`."""
        if not rate_hz > 0:
            raise ValueError(f"poll rate must be > 0, got {rate_hz}")
        self.sources = list(sources)
        self.on_new = on_new
        self.period = 1.0 / rate_hz
        self.errors: dict[str, str] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def poll_once(self) -> None:
        """Read every source once."""
        for buf, read in self.sources:
            try:
                got = read()
            except Exception as e:  # a driver error must not kill the loop: it goes stale
                self.errors[buf.name] = f"{type(e).__name__}: {e}"
                continue
            if got is not None and buf.push(got[0], got[1]) and self.on_new is not None:
                self.on_new(buf.name)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.poll_once()

    def start(self) -> None:
        """Start polling in a daemon thread."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sensor-poller", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None


def camera_source(camera: Camera) -> Source:
    """A poll function for a camera: its latest frame and that frame's timestamp."""

    def read() -> tuple[float, Frame] | None:
        f = camera.latest()
        return None if f is None else (f.timestamp, f)

    return read


def joint_source(robot: Robot) -> Source:
    """A poll function for the robot's joint state."""

    def read() -> tuple[float, JointState]:
        s = robot.joint_state()
        return s.timestamp, s

    return read


# ----- the tick -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Tick:
    """One control tick: its grid index, nominal deadline and actual start (monotonic s)."""

    index: int  # k in t_0 + k * period (skipped ticks keep their numbers)
    deadline: float
    start: float
    skipped: int  # grid ticks dropped just before this one because the loop ran late


class TickScheduler:
    """Ticks at t_0 + k * period: absolute deadlines, so waiting errors never accumulate.

    Waits by sleeping until `spin_s` before the deadline, then spinning on the clock, which
    absorbs the sleep's wake-up jitter. A tick whose deadline has already passed by more than
    a period (the previous one overran) is skipped and counted, never bunched.
    """

    def __init__(
        self,
        rate_hz: float,
        spin_s: float = 0.0015,
        stop: threading.Event | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        if not rate_hz > 0:
            raise ValueError(f"tick rate must be > 0 Hz, got {rate_hz}")
        if not 0 <= spin_s < 1.0 / rate_hz:
            raise ValueError(f"spin_s must be in [0, period), got {spin_s}")
        self.period = 1.0 / rate_hz
        self.spin_s = spin_s
        self.stop = stop or threading.Event()
        self.clock = clock
        self.t0: float | None = None
        self._next = 0

    def start(self, t0: float | None = None) -> None:
        """Put tick 0 at t0 (default: one period from now)."""
        self.t0 = self.clock() + self.period if t0 is None else t0
        self._next = 0

    def deadline(self, k: int) -> float:
        """Nominal time of tick k."""
        if self.t0 is None:
            raise RuntimeError("TickScheduler.start() was not called")
        return self.t0 + k * self.period

    @property
    def next_deadline(self) -> float | None:
        """Nominal time of the next tick to wait for (None before `start`)."""
        return None if self.t0 is None else self.t0 + self._next * self.period

    def wait(self) -> Tick | None:
        """Block until the next tick's deadline; None if `stop` was set meanwhile."""
        k = self._next
        now = self.clock()
        late = math.floor((now - self.deadline(k)) / self.period)
        skipped = max(0, late)
        k += skipped
        target = self.deadline(k)
        coarse = target - self.spin_s - self.clock()
        if coarse > 0 and self.stop.wait(coarse):
            return None
        while self.clock() < target:
            if self.stop.is_set():
                return None
        self._next = k + 1
        return Tick(k, target, self.clock(), skipped)


# ----- action sources -------------------------------------------------------------------------


class ActionSource(ABC):
    """Where actions come from: the student, or a recorded episode."""

    name: str = "source"

    def reset(self) -> None:
        """A new episode begins."""

    @abstractmethod
    def act(self, step: int, points: torch.Tensor, proprio: torch.Tensor) -> np.ndarray | None:
        """(22,) action for sent step `step` from the (H, P, 4) cloud and (H, 23) proprio
        history; None when the source has nothing more to send."""


class PolicySource(ActionSource):
    """The student policy (actions in [-1, 1])."""

    name = "student"

    def __init__(self, student: Student):
        self.student = student.eval()

    def act(self, step: int, points: torch.Tensor, proprio: torch.Tensor) -> np.ndarray:
        return self.student.act(points, proprio).numpy().astype(np.float64)


# ----- the loop -------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoopTuning:
    """How the loop uses the machine; the defaults were measured on the 2-core dev machine."""

    spin_s: float = 0.0015  # s busy-waited before each deadline (absorbs sleep jitter)
    poll_hz: float = 200.0  # how often the poller looks for new samples
    # s before a deadline in which a new frame starts building its cloud ahead of the tick
    # (a bit more than one 33 ms camera period); 0 builds every cloud in the tick.
    prebuild_window_s: float = 0.045
    prebuild_guard_s: float = 0.004  # s a build ahead must end before the tick wakes
    buffer_size: int = 16  # samples kept per sensor (0.5 s of a 30 Hz camera)
    # s: Python hands the GIL to a waiting thread after this long; the default 5 ms let a
    # camera thread's numpy work delay a tick's wake-up by up to 5 ms.
    switch_interval_s: float = 0.0005
    torch_threads: int = 1  # one intra-op thread: spinning OpenMP workers steal the 2 cores
    # SCHED_FIFO priority (1-99) for the tick thread, None: normal scheduling. Needs root or
    # CAP_SYS_NICE; without them the loop warns and runs normally.
    realtime_priority: int | None = None

    def __post_init__(self) -> None:
        if not self.switch_interval_s > 0 or self.torch_threads < 1:
            raise ValueError("switch_interval_s must be > 0 and torch_threads >= 1")
        if not self.poll_hz > 0 or self.buffer_size < 1:
            raise ValueError("poll_hz must be > 0 and buffer_size >= 1")
        if self.prebuild_window_s < 0 or self.prebuild_guard_s < 0 or self.spin_s < 0:
            raise ValueError("spin_s, prebuild_window_s and prebuild_guard_s must be >= 0")


@dataclass(frozen=True)
class LoopConfig:
    """What the control loop runs for and when it holds."""

    rate_hz: float = 10.0  # the student was trained at the task's 10 Hz control rate
    # s: a sensor whose newest sample before the tick is older makes the tick hold. Camera
    # frames are normally 15-70 ms old at a tick (delivery delay + up to one 33 ms period).
    max_sensor_age_s: float = 0.15
    max_steps: int | None = None  # ticks to run (None: until duration_s or the source ends)
    duration_s: float | None = None  # s to run (None: until max_steps or the source ends)
    stop_on_success: bool = True  # end the run when the rig reports the task's success
    abort_after_hold_s: float = 2.0  # s of uninterrupted holding before the run is aborted
    warmup_timeout_s: float = 10.0  # s to wait for every sensor's first sample
    tuning: LoopTuning = field(default_factory=LoopTuning)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        if not self.max_sensor_age_s > 0:
            raise ValueError(f"max_sensor_age_s must be > 0, got {self.max_sensor_age_s}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        if not self.tuning.spin_s < self.period:
            raise ValueError(f"spin_s must be shorter than the {self.period} s period")

    @property
    def period(self) -> float:
        """s between ticks."""
        return 1.0 / self.rate_hz


@dataclass(eq=False)
class TickRecord:
    """Everything one tick saw, decided and sent (times are monotonic s)."""

    index: int
    deadline: float
    start: float
    skipped: int
    joint_stamp: float | None = None
    frame_stamps: dict[str, float | None] = field(default_factory=dict)
    frame_received: dict[str, float | None] = field(default_factory=dict)
    observed: float | None = None  # observation built
    decided: float | None = None  # action source answered
    sent: float | None = None  # action written
    finished: float | None = None  # tick done (recording handed off)
    hold_reason: str | None = None  # why the tick held instead of acting
    overrun: bool = False  # the tick ended after the next deadline
    policy_action: np.ndarray | None = None  # (22,) as the source gave it
    action: np.ndarray | None = None  # (22,) as sent (clipped)
    targets: np.ndarray | None = None  # (23,) joint targets after the safety layer
    limited: tuple[str, ...] = ()  # safety limits that changed the targets
    num_voxels: int | None = None  # occupied voxels of the cloud (padding below 1024)

    @property
    def held(self) -> bool:
        return self.hold_reason is not None

    @property
    def latency(self) -> float | None:
        """s from the capture of the newest frame used to the send."""
        stamps = [s for s in self.frame_stamps.values() if s is not None]
        if self.sent is None or not stamps:
            return None
        return self.sent - max(stamps)

    @property
    def latency_oldest(self) -> float | None:
        """s from the capture of the oldest frame used to the send."""
        stamps = [s for s in self.frame_stamps.values() if s is not None]
        if self.sent is None or not stamps:
            return None
        return self.sent - min(stamps)


class TickSink(Protocol):
    """Where the loop hands what it saw and sent (the bag recorder)."""

    def write(
        self,
        record: TickRecord,
        joint: JointState | None,
        cloud: np.ndarray | None,
        frames: Sequence[Frame],
    ) -> None: ...

    def close(self) -> None: ...


@dataclass(eq=False)
class LoopResult:
    """What a run of the loop did."""

    records: list[TickRecord]
    stop_reason: str
    outcome: EpisodeOutcome | None  # from the simulated rig; None on hardware
    sensor_errors: dict[str, str]
    rate_hz: float
    prebuilt: dict[str, int] = field(default_factory=dict)  # clouds built ahead: hits, misses

    @property
    def holds(self) -> list[TickRecord]:
        return [r for r in self.records if r.held]

    @property
    def sent(self) -> int:
        return sum(r.sent is not None for r in self.records)


class SensorWarmupError(RuntimeError):
    """A sensor delivered nothing within the warm-up time."""


MaskProvider = Callable[[Frame], np.ndarray]  # frame -> (H, W) bool target mask


class CloudPrebuilder:
    """Builds the point cloud of each camera's newest frames shortly before a tick.

    A tick needs the cloud of the newest frame per camera stamped at or before its deadline;
    all of them have arrived by then. So when a frame arrives within `window_s` of the next
    deadline, this thread builds the cloud of the newest frame set at once, and the tick,
    looking it up by the frames' stamps, only has to infer. A set not built ahead (a frame that
    arrived in the last milliseconds) is built by the tick itself: the cloud is the same either
    way, only the latency differs.

    Open3D holds the GIL for milliseconds per call, so a build running when the tick wakes
    would delay the tick: a build only starts if the slowest of the recent ones would still
    end `guard_s` before the deadline.
    """

    def __init__(
        self,
        builder: PointCloudBuilder,
        mask: MaskProvider,
        buffers: Sequence[SensorBuffer[Frame]],
        window_s: float,
        next_deadline: Callable[[], float | None],
        guard_s: float = 0.004,
    ):
        self.builder, self.mask = builder, mask
        self.buffers = list(buffers)
        self.window_s = window_s
        self.guard_s = guard_s
        self.next_deadline = next_deadline
        self._durations: deque[float] = deque([0.015], maxlen=20)  # s, recent build times
        self.hits = self.misses = self.prebuilt = 0
        self._cache: dict[tuple[float, ...], BuiltCloud | Exception] = {}
        self._building: tuple[float, ...] | None = None
        self._cond = threading.Condition()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def build(self, frames: Sequence[Frame]) -> BuiltCloud:
        """The cloud of `frames` (one per camera, in camera order) with their masks."""
        return self.builder.build(frames, [self.mask(f) for f in frames])

    def notify(self, name: str) -> None:
        """A sensor has a new sample (called from the poller's thread)."""
        self._wake.set()

    def get(self, frames: Sequence[Frame]) -> BuiltCloud:
        """The cloud of `frames`: prebuilt if it was, else built now (in the caller's thread)."""
        key = tuple(f.timestamp for f in frames)
        with self._cond:
            while self._building == key:
                self._cond.wait()
            got = self._cache.get(key)
        if got is None:
            self.misses += 1
            return self.build(frames)
        self.hits += 1
        if isinstance(got, Exception):
            raise got
        return got

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._wake.wait(0.05):
                continue
            self._wake.clear()
            deadline = self.next_deadline()
            now = time.monotonic()
            if deadline is None or deadline - now > self.window_s:
                continue
            if now + max(self._durations) > deadline - self.guard_s:
                continue  # would still hold the GIL when the tick wakes: the tick builds it
            samples = [b.latest() for b in self.buffers]
            if any(s is None for s in samples):
                continue
            frames = [s.value for s in samples]  # type: ignore[union-attr]
            key = tuple(f.timestamp for f in frames)
            with self._cond:
                if key in self._cache or self._building == key:
                    continue
                self._building = key
            result: BuiltCloud | Exception
            t = time.monotonic()
            try:
                result = self.build(frames)
            except EmptyPointCloudError as e:
                result = e  # the tick holds with this reason
            self._durations.append(time.monotonic() - t)
            with self._cond:
                self._cache[key] = result
                while len(self._cache) > 8:
                    del self._cache[next(iter(self._cache))]
                self._building = None
                self.prebuilt += 1
                self._cond.notify_all()

    def start(self) -> None:
        """Start the building thread (a window of 0 s disables it)."""
        if self.window_s <= 0:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="cloud-prebuilder", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (idempotent)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None


class ControlLoop:
    """Runs the tick until the step or time budget, the source, success, or a stop request."""

    def __init__(
        self,
        cfg: LoopConfig,
        robot: Robot,
        cameras: Sequence[Camera],
        source: ActionSource,
        builder: PointCloudBuilder,
        mask: MaskProvider,
        history: ObservationHistory | None = None,
        recorder: TickSink | None = None,
        status: Callable[[], EpisodeOutcome] | None = None,
    ):
        if not cameras:
            raise ValueError("the control loop needs at least one camera")
        names = [c.name for c in cameras]
        if len(set(names)) != len(names) or "joints" in names:
            raise ValueError(f"camera names must be unique and not 'joints', got {names}")
        self.cfg = cfg
        self.robot = robot
        self.cameras = list(cameras)
        self.source = source
        self.builder = builder
        self.mask = mask
        self.history = history or ObservationHistory(2)
        self.recorder = recorder
        self.status = status
        self.stop_event = threading.Event()
        self.stop_reason: str | None = None
        self.joints: SensorBuffer[JointState] = SensorBuffer("joints", cfg.tuning.buffer_size)
        self.frames: dict[str, SensorBuffer[Frame]] = {
            c.name: SensorBuffer(c.name, cfg.tuning.buffer_size) for c in self.cameras
        }
        self._sched: TickScheduler | None = None
        self.prebuilder = CloudPrebuilder(
            builder,
            mask,
            list(self.frames.values()),
            cfg.tuning.prebuild_window_s,
            lambda: None if self._sched is None else self._sched.next_deadline,
            cfg.tuning.prebuild_guard_s,
        )
        self.poller = SensorPoller(
            [(self.joints, joint_source(robot))]
            + [(self.frames[c.name], camera_source(c)) for c in self.cameras],
            cfg.tuning.poll_hz,
            on_new=self.prebuilder.notify,
        )

    def request_stop(self, reason: str) -> None:
        """End the run after the current tick (safe to call from a signal handler)."""
        if self.stop_reason is None:
            self.stop_reason = reason
        self.stop_event.set()

    # ----- run ------------------------------------------------------------------------------
    def run(self) -> LoopResult:
        """Warm up, tick, then hold the robot and close the recording, whatever happened."""
        cfg = self.cfg
        records: list[TickRecord] = []
        try:
            with realtime_settings(cfg.tuning):
                self.poller.start()
                self.prebuilder.start()
                self._warm_up()
                self.history.reset()
                self.source.reset()
                sched = self._sched = TickScheduler(cfg.rate_hz, cfg.tuning.spin_s, self.stop_event)
                sched.start()
                end = None if cfg.duration_s is None else sched.deadline(0) + cfg.duration_s
                step = 0  # actions sent so far (the source's index)
                hold_since: float | None = None
                while not self.stop_event.is_set():
                    tick = sched.wait()
                    if tick is None:
                        break
                    if end is not None and tick.deadline >= end:
                        self.request_stop("duration reached")
                        break
                    rec, finished = self._tick(tick, step)
                    records.append(rec)
                    if rec.sent is not None:
                        step += 1
                        hold_since = None
                    elif rec.held:
                        hold_since = tick.deadline if hold_since is None else hold_since
                        if tick.deadline - hold_since >= cfg.abort_after_hold_s:
                            self.request_stop(
                                f"held for {cfg.abort_after_hold_s:g} s: {rec.hold_reason}"
                            )
                    if finished:
                        self.request_stop(f"{self.source.name} finished")
                    elif cfg.max_steps is not None and len(records) >= cfg.max_steps:
                        self.request_stop("max steps reached")
                    elif cfg.stop_on_success and self.status is not None and self.status().success:
                        self.request_stop("task success")
        finally:
            # Phase: stop safely, whatever ended the run (exception, signal, budget).
            try:
                self.robot.hold()
            finally:
                self.poller.stop()
                self.prebuilder.stop()
                if self.recorder is not None:
                    self.recorder.close()
        return LoopResult(
            records,
            self.stop_reason or "stopped",
            self.status() if self.status is not None else None,
            dict(self.poller.errors),
            cfg.rate_hz,
            {
                "built_ahead": self.prebuilder.prebuilt,
                "hits": self.prebuilder.hits,
                "misses": self.prebuilder.misses,
            },
        )

    def _warm_up(self) -> None:
        """Wait until every sensor has a sample taken after the loop began."""
        begin = time.monotonic()
        buffers = [self.joints, *self.frames.values()]
        while True:
            self.poller.poll_once()
            missing = [b.name for b in buffers if (s := b.latest()) is None or s.timestamp < begin]
            if not missing:
                return
            if time.monotonic() - begin > self.cfg.warmup_timeout_s:
                errors = "; ".join(f"{k}: {v}" for k, v in self.poller.errors.items())
                raise SensorWarmupError(
                    f"no data from {', '.join(missing)} within {self.cfg.warmup_timeout_s:g} s"
                    + (f" ({errors})" if errors else "")
                    + "; check that the cameras and the robot are connected and streaming"
                )
            if self.stop_event.wait(0.005):
                return

    def _tick(self, tick: Tick, step: int) -> tuple[TickRecord, bool]:
        """One tick; returns its record and whether the source has finished."""
        cfg = self.cfg
        rec = TickRecord(tick.index, tick.deadline, tick.start, tick.skipped)
        # Phase: the newest sample of each sensor stamped at or before the deadline.
        self.poller.poll_once()  # samples delivered since the poller's last look
        joint = self.joints.newest_before(tick.deadline)
        frames = {n: b.newest_before(tick.deadline) for n, b in self.frames.items()}
        rec.joint_stamp = None if joint is None else joint.timestamp
        rec.frame_stamps = {n: None if s is None else s.timestamp for n, s in frames.items()}
        rec.frame_received = {n: None if s is None else s.received for n, s in frames.items()}
        stale = [
            f"{name} ({'no sample' if s is None else f'{tick.deadline - s.timestamp:.3f} s old'})"
            for name, s in [("joints", joint), *frames.items()]
            if s is None or tick.deadline - s.timestamp > cfg.max_sensor_age_s
        ]
        used = [s.value for s in frames.values() if s is not None]
        if stale:
            state = None if joint is None else joint.value
            return self._hold(rec, f"stale sensor: {', '.join(stale)}", state, None, used), False
        assert joint is not None
        # Phase: observation, with the perception code of training.
        try:
            built = self.prebuilder.get(used)
        except EmptyPointCloudError as e:
            return self._hold(rec, f"empty point cloud: {e}", joint.value, None, used), False
        cloud = built.points
        rec.num_voxels = built.num_voxels
        points, proprio = self.history.push(cloud, joint.value.positions)
        rec.observed = time.monotonic()
        # Phase: the action (student inference, or the next recorded action).
        action = self.source.act(step, points, proprio)
        rec.decided = time.monotonic()
        if action is None:
            rec.finished = rec.decided
            return rec, True
        rec.policy_action = np.asarray(action, dtype=np.float64).copy()
        # Phase: send (training controller, then safety layer, inside the robot).
        rec.action = self.robot.send_action(rec.policy_action)
        rec.sent = time.monotonic()
        cmd = self.robot.last_command
        if cmd is not None:
            rec.targets, rec.limited = cmd.targets, cmd.limited
        # Phase: hand off to the recorder; its thread serialises and writes.
        self._finish(rec, joint.value, cloud, used)
        return rec, False

    def _hold(
        self,
        rec: TickRecord,
        reason: str,
        joint: JointState | None,
        cloud: np.ndarray | None,
        frames: Sequence[Frame],
    ) -> TickRecord:
        self.robot.hold()
        self.history.reset()  # the history must not bridge the gap
        rec.hold_reason = reason
        cmd = self.robot.last_command
        if cmd is not None:
            rec.targets = cmd.targets
        self._finish(rec, joint, cloud, frames)
        return rec

    def _finish(
        self,
        rec: TickRecord,
        joint: JointState | None,
        cloud: np.ndarray | None,
        frames: Sequence[Frame],
    ) -> None:
        rec.finished = time.monotonic()
        rec.overrun = rec.finished > rec.deadline + self.cfg.period
        if self.recorder is not None:
            self.recorder.write(rec, joint, cloud, frames)


# ----- process settings and signals -----------------------------------------------------------


@contextlib.contextmanager
def realtime_settings(tuning: LoopTuning) -> Iterator[None]:
    """Shorter GIL hand-offs, single-threaded torch and (optionally) SCHED_FIFO for the
    calling thread, for the loop's duration."""
    interval, threads = sys.getswitchinterval(), torch.get_num_threads()
    sys.setswitchinterval(tuning.switch_interval_s)
    torch.set_num_threads(tuning.torch_threads)
    policy = None
    if tuning.realtime_priority is not None:
        try:
            policy = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(tuning.realtime_priority))
        except (AttributeError, OSError) as e:
            policy = None
            warnings.warn(
                f"cannot give the control tick SCHED_FIFO priority {tuning.realtime_priority} "
                f"({e}); running with normal scheduling (needs root or CAP_SYS_NICE)",
                stacklevel=3,
            )
    try:
        yield
    finally:
        sys.setswitchinterval(interval)
        torch.set_num_threads(threads)
        if policy is not None:
            os.sched_setscheduler(0, policy[0], policy[1])


@contextlib.contextmanager
def handle_signals(loop: ControlLoop) -> Iterator[Callable[[int, Any], None]]:
    """SIGINT / SIGTERM ask the loop to stop (it then holds the robot and closes the bag).

    Yields the handler (tests call it directly). Outside the main thread, where Python cannot
    install handlers, only the handler is yielded.
    """

    def handler(signum: int, frame: Any) -> None:
        loop.request_stop(f"signal {signal.Signals(signum).name}")

    if threading.current_thread() is not threading.main_thread():
        yield handler
        return
    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield handler
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
