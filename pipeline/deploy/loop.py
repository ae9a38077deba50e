"""The asynchronous 10 Hz control loop: sensors at their own rates, a drift-free tick, safety.

Threads: each camera delivers frames at its native rate (its own thread, or the driver's), a
poller thread moves new camera frames and joint states into one small ring buffer per sensor
(and, as they arrive, masks and crops each frame and builds the fused cloud of the newest frame
of every camera: `ControlLoop.prebuild`), and the control tick runs in the caller's thread.
Each tick, in order:

1. wait for the tick's absolute deadline t_k = t_0 + k / rate (sleep, then a short spin);
2. take from each sensor the newest sample stamped at or before t_k; a sensor with none, or
   one older than `max_sensor_age_s`, makes the tick hold the robot and report it (an
   open-loop replay, blind by design, holds for stale joint readings only);
3. build the observation with the perception code of training (mask provider, fused point
   cloud, two-step history); the cloud is the poller's when it was built from exactly the
   frames the tick took, else built here;
4. ask the action source (the student, or a recorded episode) for the action;
5. send it (the robot runs it through the training controller and the safety layer);
6. hand everything the tick saw and sent to the recorder (its own thread).

SIGINT and SIGTERM (`handle_signals`) end the loop after the current tick; the loop then holds
the robot and closes the recording.
"""

from __future__ import annotations

import bisect
import contextlib
import gc
import math
import os
import signal
import sys
import threading
import time
import warnings
from abc import ABC, abstractmethod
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

    def holds(self, timestamp: float) -> bool:
        """Whether a sample with this timestamp is held."""
        with self._lock:
            i = bisect.bisect_left(self._stamps, timestamp)
            return i < len(self._stamps) and self._stamps[i] == timestamp

    def newest_before(self, t: float) -> Sample[T] | None:
        """The newest sample with timestamp <= t, or None."""
        with self._lock:
            i = bisect.bisect_right(self._stamps, t)
            return self._samples[i - 1] if i else None

    def latest(self) -> Sample[T] | None:
        """The newest sample, or None."""
        with self._lock:
            return self._samples[-1] if self._samples else None

    def max_delay(self) -> float | None:
        """The largest delivery delay (received - timestamp) of the samples kept, or None."""
        with self._lock:
            return max((x.received - x.timestamp for x in self._samples), default=None)

    def interval(self) -> float | None:
        """Time between the two newest samples' stamps (None with fewer than two)."""
        with self._lock:
            return self._stamps[-1] - self._stamps[-2] if len(self._stamps) > 1 else None


Source = Callable[[], "tuple[float, Any] | None"]  # -> (timestamp, value) or None


class SensorPoller:
    """Moves new samples of several sources into their buffers, from its own thread.

    A source that raises is reported in `errors` (and stops being fresh, so the loop holds).
    """

    def __init__(
        self,
        sources: Sequence[tuple[SensorBuffer, Source]],
        rate_hz: float = 200.0,
        on_new: Callable[[str, Any], None] | None = None,
        after_poll: Callable[[list[str]], None] | None = None,
        on_start: Callable[[], None] | None = None,
    ):
        """on_new(buffer name, value): called with each new sample before it enters its
        buffer, by whichever thread polls (the loop prepares a frame's view there, so a tick
        never takes a frame not yet prepared); after_poll(buffer names): called in
        the polling thread only, after one of its own polls found new samples and their
        on_new calls (the loop builds the newest frames' cloud there). Errors of both are
        ignored (the tick that uses the sample meets them again). on_start(): called first
        in the polling thread (the loop sets its scheduling there)."""
        if not rate_hz > 0:
            raise ValueError(f"poll rate must be > 0, got {rate_hz}")
        self.sources = list(sources)
        self.on_new = on_new
        self.after_poll = after_poll
        self.on_start = on_start
        self.period = 1.0 / rate_hz
        self.errors: dict[str, str] = {}
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None

    def wake(self) -> None:
        """Poll now rather than at the next period (a camera's new frame: `Camera.subscribe`),
        so a frame is prepared, and the cloud prebuilt, when it arrives, not up to one poll
        period later."""
        self._wake.set()

    def poll_once(self) -> list[str]:
        """Read every source once; returns the names of the buffers that got a new sample."""
        new = []
        for buf, read in self.sources:
            try:
                got = read()
            except Exception as e:  # a driver error must not kill the loop: it goes stale
                self.errors[buf.name] = f"{type(e).__name__}: {e}"
                continue
            if got is None:
                continue
            received = time.monotonic()
            # A new sample is prepared before it enters its buffer: a tick can take a frame only
            # once it is prepared (else a tick polling at that moment built it unprepared).
            if self.on_new is not None and not buf.holds(got[0]):
                with contextlib.suppress(Exception):
                    self.on_new(buf.name, got[1])
            if buf.push(got[0], got[1], received):
                new.append(buf.name)
        return new

    def _run(self) -> None:
        if self.on_start is not None:
            with contextlib.suppress(Exception):
                self.on_start()
        while True:
            self._wake.wait(self.period)
            self._wake.clear()
            if self._stop.is_set():
                return
            new = self.poll_once()
            if new and self.after_poll is not None:
                with contextlib.suppress(Exception):
                    self.after_poll(new)

    def start(self) -> None:
        """Start polling in a daemon thread."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sensor-poller", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (idempotent)."""
        self._stop.set()
        self._wake.set()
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


def phase_locked_start(
    stamps: Sequence[float],
    delays: Sequence[float],
    loop_period: float,
    not_before: float,
    margin: float = 0.002,
) -> tuple[float, str]:
    """(t0, why): the first tick deadline >= not_before that lies `max(delays) + margin` after
    a capture of a periodic stream, or (nan, why not).

    stamps: capture times of consecutive frames (s); delays: their capture -> arrival times.
    The stream's period and phase come from a least-squares fit of the stamps to a regular
    grid, so one late capture does not move the lock. The tick grid keeps that phase only if
    the loop period is a whole number of stream periods.
    """
    t = np.sort(np.asarray(stamps, dtype=np.float64))
    if len(t) < 4 or len(delays) == 0:
        return math.nan, f"only {len(t)} frames seen"
    gaps = np.diff(t)
    median = float(np.median(gaps))
    if not median > 0:
        return math.nan, "frames without distinct capture times"
    # Mean of the gaps that are not skipped frames: stamps quantised to a clock tick (the
    # simulated rig's 5 ms physics step gives gaps of 35, 35, 30 ms) average out; then the
    # fit, refined once with its own period.
    period = float(gaps[gaps < 1.5 * median].mean())
    for _ in range(2):
        n = np.round((t - t[0]) / period)
        period, offset = (float(v) for v in np.polyfit(n, t, 1))  # t ~ offset + period n
    ratio = loop_period / period
    if round(ratio) < 1 or abs(ratio - round(ratio)) > 0.01:
        return math.nan, (
            f"the loop period ({loop_period * 1e3:.1f} ms) is not a whole number of camera "
            f"periods ({period * 1e3:.1f} ms)"
        )
    lag = float(np.max(delays)) + margin
    anchor = offset + period * n[-1] + lag  # a deadline right after the newest frame arrived
    k = math.ceil((not_before - anchor) / period)
    return float(anchor + k * period), (
        f"ticks {lag * 1e3:.1f} ms after the captures of a {1 / period:.1f} Hz stream"
    )


# ----- action sources -------------------------------------------------------------------------


class ActionSource(ABC):
    """Where actions come from: the student, or a recorded episode."""

    name: str = "source"
    # False for open-loop sources: the loop then sends before it builds the observation and
    # calls `act(step, None, None)`.
    needs_observation: bool = True

    def reset(self) -> None:
        """A new episode begins."""

    def precompute(self, cloud: np.ndarray) -> None:
        """Work ahead on a (P, 4) cloud that the next tick may act on (the polling thread
        calls it with each prebuilt cloud that no newer frame has replaced); by default
        nothing."""

    @abstractmethod
    def act(
        self, step: int, points: torch.Tensor | None, proprio: torch.Tensor | None
    ) -> np.ndarray | None:
        """(22,) action for sent step `step` from the (H, P, 4) cloud and (H, 23) proprio
        history; None when the source has nothing more to send."""


class PolicySource(ActionSource):
    """The student policy (actions in [-1, 1]).

    A frame's PointNet features are computed once: the history of the next tick holds the
    same frame again, and its features are taken from the previous tick (matched by the
    frame's values, so a repeated or replaced frame is never mixed up). This halves the
    inference time at a two-frame history. `encoder="onnx"` (the deploy default) runs that
    per-frame encoder and the head as in-memory ONNX Runtime graphs of the same weights
    (`OnnxStudentParts`: two calls without the interpreter lock); "torch" runs the module.
    `precompute` encodes a prebuilt cloud in the polling thread, before the tick that takes
    it (matched by values as well), leaving the tick only the head. An ONNX student
    (`--runtime onnx`) has no separate encoder and runs its whole graph each tick.
    """

    name = "student"

    def __init__(self, student: Student, encoder: str = "torch", threads: int = 1):
        if encoder not in ("torch", "onnx"):
            raise ValueError(f"encoder must be 'torch' or 'onnx', got {encoder!r}")
        self.student = student.eval()
        self.cached = hasattr(student, "encode")
        self.encoder = encoder if self.cached else "graph"
        # The per-frame encoder and the head: the torch module's, or its in-memory ONNX twins.
        self._parts: Any = student
        if self.cached and encoder == "onnx":
            from pipeline.distill.export import OnnxStudentParts

            self._parts = OnnxStudentParts(student, threads=threads)
        self._frames: list[tuple[torch.Tensor, torch.Tensor]] = []  # (cloud, features)
        # Clouds encoded ahead by `precompute` (the newest few), and whether the last `act`
        # found its newest frame's features there.
        self._ahead: list[tuple[torch.Tensor, torch.Tensor]] = []
        self._ahead_lock = threading.Lock()
        self.used_ahead = False

    def _encode(self, cloud: torch.Tensor) -> torch.Tensor:
        if self._parts is not self.student:
            return self._parts.encode(cloud)
        with torch.no_grad():
            return self.student.encode(cloud[None])[0]

    def reset(self) -> None:
        self._frames = []
        with self._ahead_lock:
            self._ahead = []

    def precompute(self, cloud: np.ndarray) -> None:
        if not self.cached:
            return
        c = torch.as_tensor(cloud, dtype=torch.float32)
        f = self._encode(c)
        with self._ahead_lock:
            self._ahead = [*self._ahead[-(AHEAD - 1) :], (c, f)]

    def act(
        self, step: int, points: torch.Tensor | None, proprio: torch.Tensor | None
    ) -> np.ndarray:
        if points is None or proprio is None:
            raise ValueError("the student needs the point cloud and proprio history")
        if not self.cached:
            return self.student.act(points, proprio).numpy().astype(np.float64)
        self.student.check_shapes(points, proprio)
        with self._ahead_lock:
            ahead = self._ahead
        # The previous tick's frames, those encoded ahead, then this tick's new ones, matched
        # by value (the history's rows are copies).
        known = [*self._frames, *ahead]
        features = []
        for cloud in points:
            i = next((i for i, (seen, _) in enumerate(known) if torch.equal(seen, cloud)), None)
            if i is None:  # a new frame (an episode's first fills every slot: encoded once)
                f = self._encode(cloud)
                known.append((cloud, f))
            else:
                f = known[i][1]
            features.append(f)
        # Where the newest frame's features came from (i: the last one looked up).
        n = len(self._frames)
        self.used_ahead = i is not None and n <= i < n + len(ahead)
        self._frames = list(zip(points, features, strict=True))
        action = self._parts.act_from_features(torch.stack(features), proprio)
        return action.numpy().astype(np.float64)


AHEAD = 6  # clouds `PolicySource.precompute` keeps (2-3 ticks of prebuilds)


# ----- the loop -------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoopTuning:
    """How the loop uses the machine; the defaults were measured on the 2-core dev machine."""

    spin_s: float = 0.0015  # s busy-waited before each deadline (absorbs sleep jitter)
    poll_hz: float = 200.0  # how often the poller looks for new samples
    buffer_size: int = 16  # samples kept per sensor (0.5 s of a 30 Hz camera)
    # s: Python hands the GIL to a waiting thread after this long. With Python's 5 ms a busy
    # pure-Python thread delayed a 2 ms sleep's wake-up by 9 ms at p99, 2.4 ms with 0.5 ms
    # (the full dry run, whose threads mostly sit in C, showed no difference).
    switch_interval_s: float = 0.0005
    torch_threads: int = 1  # one intra-op thread: spinning OpenMP workers steal the 2 cores
    # SCHED_FIFO priority (1-99) of the tick thread while it runs, None: normal scheduling.
    # Measured on the loaded 2-core machine (60 s dry runs): p99 period deviation 0.05-0.17 ms
    # against 1.6-4.6 ms, tick-to-send p99 12 ms against 16-21 ms. Needs root or
    # CAP_SYS_NICE; without them the loop warns once and runs with normal scheduling.
    realtime_priority: int | None = 10
    # SCHED_FIFO priority of the polling thread (below the tick's), None: normal scheduling.
    # It prepares frames and prebuilds the cloud a tick may wait for: at normal priority any
    # other thread of the machine (the rig's physics and cameras, a training run) can delay
    # that build past the tick. Same permissions as `realtime_priority`; without them the
    # polling thread keeps normal scheduling (said once).
    poller_priority: int | None = 5
    # Phase lock: put the tick grid just after the moment the first camera's frames have all
    # arrived (capture + the largest delivery delay seen while locking + margin), instead of
    # at a random phase of the 30 Hz stream. The newest frame at a tick is then as young as
    # the delivery delay allows, every tick (a free-running phase adds up to one frame period).
    # Needs the loop period to be a whole number of camera periods (100 ms = 3 x 33.3 ms).
    phase_lock: bool = True
    phase_lock_s: float = 0.6  # s of the stream watched to find its phase and delays
    phase_margin_s: float = 0.002  # s added to the largest delivery delay seen
    # Collect once, then move every object alive into the garbage collector's permanent
    # generation for the run. Python's full collections otherwise walk everything the process
    # has imported (torch, LeRobot, Open3D: ~0.5 M objects, 200 ms on the 2-core machine) and
    # hold the GIL meanwhile: a tick that lands on one is a tenth of a second late.
    freeze_gc: bool = True
    # Make each frame's target mask and cropped view when it arrives (in the polling thread),
    # not in the tick that uses it: 0.4-0.8 ms less work per tick with two cameras (a frame
    # that arrives in the tick's own poll is still done there).
    prepare_frames: bool = True
    # The polling thread polls as soon as a camera announces a frame (`Camera.subscribe`),
    # not only every 1 / poll_hz: a frame is prepared, and the cloud prebuilt, on arrival
    # instead of up to one poll period (5 ms) later; cameras that do not announce are polled.
    wake_on_frame: bool = True
    # Build the fused cloud (fuse, voxel means, farthest point sampling: most of the
    # observation phase) in the polling thread when a frame completes the set the next tick
    # may take: the newest frame of every camera, stamped before that tick, younger than
    # `max_sensor_age_s` and not surely replaced before the tick (its camera's next frame,
    # one interval later, could arrive after it with the largest delivery delay seen): two
    # to three builds per tick with two 30 Hz cameras of 15-35 ms delay (`LoopResult.prebuilds`
    # counts them). A tick that takes exactly those frames (and masks) uses that cloud, waiting
    # for it if it is still being built (up to `prebuild_wait_s`), instead of building it: the
    # same function of the same inputs, so the same cloud. Any other set (a frame that arrives
    # in the tick's own poll, a late camera) is built in the tick. Off for open-loop sources (a
    # replay sends before it builds).
    prebuild_cloud: bool = True
    # s a tick waits for a prebuild of its frames still in progress before it builds the cloud
    # itself (0: never waits). A build in progress has at most one build time (3-4 ms) left,
    # so waiting for it beats starting another, which would also compete with it for the
    # cores and the interpreter lock; the bound is about two builds, for a polling thread
    # that is held up. (With the polling thread at normal priority on a loaded machine,
    # 10 s dry runs at load 11, a tick that waited waited 7.5 ms at p50 and 24 ms at worst.)
    prebuild_wait_s: float = 0.006
    # Also run the action source's work ahead on each prebuilt cloud (`ActionSource.precompute`:
    # the student's per-frame PointNet encoder), in the polling thread before the prebuild is
    # done; the tick then runs only the head. Off by default: on the idle 2-core machine (60 s
    # dry runs, two each, 2026-12-25) it cut the loop work's p50 from 4.3-4.4 to 3.0-3.2 ms
    # but raised its p99 from 8.6 to 9.2-9.4 ms: the busier polling thread takes in more
    # frames late, and 85% of the ticks found their cloud prebuilt against 89-95%.
    precompute_features: bool = False

    def __post_init__(self) -> None:
        if not self.phase_lock_s > 0 or self.phase_margin_s < 0:
            raise ValueError("phase_lock_s must be > 0 and phase_margin_s >= 0")
        if not self.switch_interval_s > 0 or self.torch_threads < 1:
            raise ValueError("switch_interval_s must be > 0 and torch_threads >= 1")
        if not self.poll_hz > 0 or self.buffer_size < 1:
            raise ValueError("poll_hz must be > 0 and buffer_size >= 1")
        if self.spin_s < 0:
            raise ValueError(f"spin_s must be >= 0, got {self.spin_s}")
        if self.prebuild_wait_s < 0:
            raise ValueError(f"prebuild_wait_s must be >= 0, got {self.prebuild_wait_s}")
        for name in ("realtime_priority", "poller_priority"):
            value = getattr(self, name)
            if value is not None and not 1 <= value <= 99:
                raise ValueError(f"{name} must be in 1..99, got {value}")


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
    cloud_prebuilt: bool = False  # the cloud came built from the polling thread (prebuild)
    features_ahead: bool = False  # the newest frame's student features came precomputed
    # Why a tick that builds an observation built its own cloud: "in_tick" (a frame received
    # after the tick began: its own poll, or the poller just then, took it in), "none" (no
    # prebuild of its frames: a set the poller did not expect), "late" (still in progress
    # after `prebuild_wait_s`), "failed" (the prebuild raised), "off".
    prebuild_miss: str | None = None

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

    def event(self, stamp: float, text: str) -> None: ...

    def close(self) -> None: ...


@dataclass(eq=False)
class LoopResult:
    """What a run of the loop did."""

    records: list[TickRecord]
    stop_reason: str
    outcome: EpisodeOutcome | None  # from the simulated rig; None on hardware
    sensor_errors: dict[str, str]
    rate_hz: float
    prebuilds: int = 0  # builds the polling thread started ahead (also failed or empty ones)

    @property
    def holds(self) -> list[TickRecord]:
        return [r for r in self.records if r.held]

    @property
    def sent(self) -> int:
        return sum(r.sent is not None for r in self.records)


class SensorWarmupError(RuntimeError):
    """A sensor delivered nothing within the warm-up time."""


MaskProvider = Callable[[Frame], np.ndarray]  # frame -> (H, W) bool target mask
PREBUILT = 3  # frame sets whose fused clouds the loop keeps built ahead (the newest)


@dataclass(eq=False)
class _Prebuild:
    """The fused cloud of one frame set, built by the polling thread ahead of the tick."""

    frames: tuple[Frame, ...]  # the newest of each camera, in the loop's camera order
    done: threading.Event = field(default_factory=threading.Event)
    # Set before `done`: the masks built with, and the cloud (None if its build failed).
    masks: tuple[np.ndarray, ...] = ()
    cloud: BuiltCloud | None = None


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
        log: Callable[[str], None] = print,
    ):
        """status: the rig's episode outcome (simulation only); log: where holds are reported."""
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
        self.log = log
        self.stop_event = threading.Event()
        self.stop_reason: str | None = None
        self.stop_signal: int | None = None  # the signal that stopped the run, if one did
        self.joints: SensorBuffer[JointState] = SensorBuffer("joints", cfg.tuning.buffer_size)
        self.frames: dict[str, SensorBuffer[Frame]] = {
            c.name: SensorBuffer(c.name, cfg.tuning.buffer_size) for c in self.cameras
        }
        self.poller = SensorPoller(
            [(self.joints, joint_source(robot))]
            + [(self.frames[c.name], camera_source(c)) for c in self.cameras],
            cfg.tuning.poll_hz,
            on_new=self._arrived,
            after_poll=self._polled,
            on_start=self._poller_started,
        )
        # A frame's target mask, made once per frame (by frame identity; the newest few kept).
        self._masks: dict[int, tuple[Frame, np.ndarray]] = {}
        self._masks_lock = threading.Lock()
        # Fused clouds built ahead by the polling thread, by their frames' identities (the
        # entries hold the frames, so no other frame can take their ids); the newest PREBUILT.
        self._prebuilds = cfg.tuning.prebuild_cloud and source.needs_observation
        self._prebuilt: dict[tuple[int, ...], _Prebuild] = {}
        self._prebuilt_lock = threading.Lock()
        self._prebuild_failed = False  # an unexpected prebuild error was logged
        # The source's work ahead on prebuilt clouds (off after its first failure).
        self._precomputes = self._prebuilds and cfg.tuning.precompute_features
        self._prebuild_count = 0  # builds started by `_prebuild`
        self._sched: TickScheduler | None = None  # while the loop ticks (not while it locks)

    def _mask_of(self, frame: Frame) -> np.ndarray:
        with self._masks_lock:
            got = self._masks.get(id(frame))
        if got is not None and got[0] is frame:
            return got[1]
        mask = self.mask(frame)
        with self._masks_lock:
            got = self._masks.get(id(frame))
            if got is not None and got[0] is frame:
                return got[1]  # another thread made it meanwhile: one mask per frame
            self._masks[id(frame)] = (frame, mask)
            while len(self._masks) > 2 * len(self.cameras) + 2:
                del self._masks[next(iter(self._masks))]
        return mask

    def _poller_started(self) -> None:
        """In the polling thread as it starts: its SCHED_FIFO priority (`poller_priority`)."""
        prio = self.cfg.tuning.poller_priority
        if prio is None:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))  # (this thread)
        except (AttributeError, OSError) as e:
            self.log(f"the polling thread keeps normal scheduling ({e}; SCHED_FIFO {prio} "
                     "needs root or CAP_SYS_NICE)")  # fmt: skip

    def _arrived(self, name: str, value: Any) -> None:
        """A new sample reached its buffer: a frame's mask and cropped view are made now, in
        the polling thread, rather than in the tick that uses the frame."""
        prepare = getattr(self.builder, "prepare", None)  # (stand-in builders may lack it)
        if name in self.frames and self.cfg.tuning.prepare_frames and prepare is not None:
            prepare(value, self._mask_of(value))

    def _polled(self, names: list[str]) -> None:
        """The polling thread found new samples (and prepared them): a new frame makes a new
        set of the newest frames, whose cloud is built now."""
        sched = self._sched  # read once: `run` clears it as it ends
        if sched is not None and any(n in self.frames for n in names):
            self._prebuild(sched)

    def prebuild(self) -> BuiltCloud | None:
        """Build the fused cloud of the newest frame of every camera, if each is younger than
        `max_sensor_age_s`, the set is not built yet and, while the loop ticks, it is the set
        the next tick may take (`_for_tick`), and keep it for the tick that takes
        exactly these frames. Returns it; None when there is no such set, or when the build
        failed (an empty cloud: the tick taking these frames builds them and meets the error)."""
        return self._prebuild(self._sched)

    def _prebuild(self, sched: TickScheduler | None) -> BuiltCloud | None:
        if not self._prebuilds:
            return None
        deadline = None if sched is None else sched.next_deadline
        now = time.monotonic()
        newest = []
        for buf in self.frames.values():
            s = buf.latest()
            if s is None or now - s.timestamp > self.cfg.max_sensor_age_s:
                return None
            if deadline is not None and not self._for_tick(buf, s, deadline):
                return None
            newest.append(s)
        frames = tuple(s.value for s in newest)
        key = tuple(map(id, frames))
        entry = _Prebuild(frames)
        with self._prebuilt_lock:
            if key in self._prebuilt:
                return None
            self._prebuilt[key] = entry  # before building: a tick taking these frames waits
            self._prebuild_count += 1
            while len(self._prebuilt) > PREBUILT:
                del self._prebuilt[next(iter(self._prebuilt))]
        try:
            entry.masks = tuple(self._mask_of(f) for f in frames)
            entry.cloud = self.builder.build(list(frames), list(entry.masks))
            # The source's work ahead, before `done`: a tick waiting for this cloud then finds
            # its features too (set after, it would encode them itself meanwhile, a second
            # encoder run taking the other core). Not for a set a newer frame has replaced.
            if self._precomputes and not self._superseded(frames):
                self._precompute(entry.cloud.points)
        except EmptyPointCloudError:
            pass  # expected now and then: the tick taking these frames meets it and holds
        except Exception as e:  # a bug on this path: said once, the ticks build for themselves
            if not self._prebuild_failed:
                self._prebuild_failed = True
                self.log(f"prebuilding the cloud failed ({type(e).__name__}: {e}); "
                         "the ticks build it themselves")  # fmt: skip
        finally:
            entry.done.set()
        return entry.cloud

    def _superseded(self, frames: tuple[Frame, ...]) -> bool:
        """Whether a camera has delivered a frame newer than its one in `frames`."""
        for buf, f in zip(self.frames.values(), frames, strict=True):
            s = buf.latest()
            if s is not None and s.value is not f:
                return True
        return False

    def _precompute(self, cloud: np.ndarray) -> None:
        try:
            self.source.precompute(cloud)
        except Exception as e:  # said once, then off: the ticks compute it (and meet the error)
            self._precomputes = False
            self.log(f"precomputing on the prebuilt cloud failed ({type(e).__name__}: {e}); "
                     "the ticks compute it themselves")  # fmt: skip

    def _for_tick(self, buf: SensorBuffer, s: Sample, deadline: float) -> bool:
        """Whether the tick at `deadline` may take frame `s` of camera `buf`: stamped before
        the tick, and the camera's next frame (captured one frame interval later) can still
        arrive after the tick, given the largest delivery delay among the frames kept (plus
        `phase_margin_s`). A frame that is surely replaced before the tick is not built:
        two 30 Hz cameras deliver six frames a 10 Hz tick. (The frame's own delay instead
        of the largest missed a quarter of the ticks at 15-35 ms delays: a slow next frame
        leaves the tick with a frame delivered more than one interval before it.)"""
        gap, delay = buf.interval(), buf.max_delay()
        if gap is None or delay is None or s.timestamp > deadline:
            return False
        return s.timestamp + gap + delay + self.cfg.tuning.phase_margin_s >= deadline

    def _prebuilt_for(self, frames: Sequence[Frame]) -> tuple[_Prebuild | None, str | None]:
        """(the finished prebuild of exactly these frames (the same objects, in camera order),
        waited for while the polling thread builds it (up to `prebuild_wait_s`), None) and
        (None, why there is none: "none", "late", "failed")."""
        with self._prebuilt_lock:
            entry = self._prebuilt.get(tuple(map(id, frames)))
        if entry is None or any(a is not b for a, b in zip(entry.frames, frames, strict=True)):
            return None, "none"
        if not entry.done.wait(self.cfg.tuning.prebuild_wait_s):
            return None, "late"
        return (entry, None) if entry.cloud is not None else (None, "failed")

    def _cloud(self, rec: TickRecord, frames: list[Frame]) -> BuiltCloud:
        """The tick's fused cloud: prebuilt from exactly these frames and masks, else built."""
        # The prebuild first: waiting for it also waits for the masks it makes.
        entry, miss = self._prebuilt_for(frames) if self._prebuilds else (None, "off")
        masks = [self._mask_of(f) for f in frames]
        if entry is not None and all(a is b for a, b in zip(entry.masks, masks, strict=True)):
            assert entry.cloud is not None
            rec.cloud_prebuilt = True
            return entry.cloud
        if miss is None:  # (masks remade meanwhile: a set it did not build)
            miss = "none"
        if miss == "none" and any(
            t is not None and t >= rec.start for t in rec.frame_received.values()
        ):
            miss = "in_tick"  # a frame received after the tick began
        rec.prebuild_miss = miss
        return self.builder.build(frames, masks)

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
        wake = self.poller.wake if cfg.tuning.wake_on_frame else None
        try:
            self.poller.start()  # before realtime_settings: threads inherit the policy
            for cam in self.cameras if wake is not None else ():
                cam.subscribe(wake)
            with realtime_settings(cfg.tuning):
                self._warm_up()
                self.history.reset()
                self.source.reset()
                sched = TickScheduler(cfg.rate_hz, cfg.tuning.spin_s, self.stop_event)
                sched.start(self._lock_phase() if cfg.tuning.phase_lock else None)
                self._sched = sched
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
                        if hold_since is not None:
                            self.log(f"tick {tick.index}: sensors fresh again, acting")
                        step += 1
                        hold_since = None
                    elif rec.held:
                        if hold_since is None:
                            self.log(f"tick {tick.index}: holding the robot: {rec.hold_reason}")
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
            self._sched = None
            # Phase: stop safely, whatever ended the run (exception, signal, budget).
            try:
                self.robot.hold()
            finally:
                for cam in self.cameras if wake is not None else ():
                    cam.unsubscribe(wake)
                self.poller.stop()
                with self._prebuilt_lock:
                    self._prebuilt.clear()  # (the frames they hold)
                if self.recorder is not None:
                    self.recorder.event(time.monotonic(), f"stop: {self.stop_reason or 'error'}")
                    self.recorder.close()
        return LoopResult(
            records,
            self.stop_reason or "stopped",
            self.status() if self.status is not None else None,
            dict(self.poller.errors),
            cfg.rate_hz,
            self._prebuild_count,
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

    def _lock_phase(self) -> float | None:
        """Watch the first camera for `phase_lock_s` and return the phase-locked first deadline
        (None, said once, when the stream does not allow a lock)."""
        tuning, cam = self.cfg.tuning, self.cameras[0].name
        buf = self.frames[cam]
        seen: dict[float, float] = {}  # capture stamp -> arrival
        begin = time.monotonic()
        while time.monotonic() - begin < tuning.phase_lock_s and not self.stop_event.is_set():
            self.poller.poll_once()  # 1 ms resolution on arrivals (the poller thread: 5 ms)
            s = buf.latest()
            if s is not None and s.timestamp >= begin and s.timestamp not in seen:
                seen[s.timestamp] = s.received
            time.sleep(0.001)
        stamps = sorted(seen)
        t0, why = phase_locked_start(
            stamps,
            [seen[t] - t for t in stamps],
            self.cfg.period,
            time.monotonic() + self.cfg.period,
            tuning.phase_margin_s,
        )
        if math.isnan(t0):
            self.log(f"phase lock off ({why}): ticking at a free phase")
            return None
        self.log(f"phase lock on {cam}: {why}")
        return t0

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
        # An open-loop source (replay) acts blind: only its joint readings can make it hold.
        watched = [("joints", joint)]
        if self.source.needs_observation:
            watched += frames.items()
        stale = [
            f"{name} ({'no sample' if s is None else f'{tick.deadline - s.timestamp:.3f} s old'})"
            for name, s in watched
            if s is None or tick.deadline - s.timestamp > cfg.max_sensor_age_s
        ]
        used = [s.value for s in frames.values() if s is not None]
        if stale:
            state = None if joint is None else joint.value
            return self._hold(rec, f"stale sensor: {', '.join(stale)}", state, None, used), False
        assert joint is not None
        # Open loop (replay): send first, so the send's timing is the tick's, not the cloud
        # build's; the observation is still built for the recording.
        open_loop = not self.source.needs_observation
        if open_loop and self._act_and_send(rec, step, None, None):
            return rec, True
        # Phase: observation, with the perception code of training (the cloud prebuilt from
        # these frames when the last of them arrived, or built now).
        try:
            built = self._cloud(rec, used)
        except EmptyPointCloudError as e:
            if rec.sent is not None:  # sent already: record the tick without a cloud
                self._finish(rec, joint.value, None, used)
                return rec, False
            return self._hold(rec, f"empty point cloud: {e}", joint.value, None, used), False
        cloud = built.points
        rec.num_voxels = built.num_voxels
        points, proprio = self.history.push(cloud, joint.value.positions)
        rec.observed = time.monotonic()
        # Phase: the action (student inference), then the send (training controller, then
        # safety layer, inside the robot).
        if not open_loop and self._act_and_send(rec, step, points, proprio):
            return rec, True
        # Phase: hand off to the recorder; its thread serialises and writes.
        self._finish(rec, joint.value, cloud, used)
        return rec, False

    def _act_and_send(self, rec: TickRecord, step: int, points, proprio) -> bool:
        """Ask the source for this tick's action and send it; True when the source is done."""
        action = self.source.act(step, points, proprio)
        rec.decided = time.monotonic()
        rec.features_ahead = bool(getattr(self.source, "used_ahead", False))
        if action is None:
            rec.finished = rec.decided
            return True
        self._send(rec, action)
        return False

    def _send(self, rec: TickRecord, action: np.ndarray) -> None:
        rec.policy_action = np.asarray(action, dtype=np.float64).copy()
        rec.action = self.robot.send_action(rec.policy_action)
        rec.sent = time.monotonic()
        cmd = self.robot.last_command
        if cmd is not None:
            rec.targets, rec.limited = cmd.targets, cmd.limited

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


_warned_no_rt: list[bool] = []  # warn once per process


@contextlib.contextmanager
def realtime_settings(tuning: LoopTuning) -> Iterator[None]:
    """Shorter GIL hand-offs, single-threaded torch, a frozen garbage collector and
    (optionally) SCHED_FIFO for the calling thread, for the loop's duration."""
    interval, threads = sys.getswitchinterval(), torch.get_num_threads()
    if tuning.freeze_gc:
        gc.collect()
        gc.freeze()
    sys.setswitchinterval(tuning.switch_interval_s)
    torch.set_num_threads(tuning.torch_threads)
    policy = None
    if tuning.realtime_priority is not None:
        try:
            policy = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(tuning.realtime_priority))
        except (AttributeError, OSError) as e:
            policy = None
            if not _warned_no_rt:
                _warned_no_rt.append(True)
                warnings.warn(
                    f"cannot give the control tick SCHED_FIFO priority "
                    f"{tuning.realtime_priority} ({e}); running with normal scheduling (needs "
                    "root or CAP_SYS_NICE; --tuning.realtime-priority None silences this)",
                    stacklevel=3,
                )
    try:
        yield
    finally:
        if tuning.freeze_gc:
            gc.unfreeze()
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
        if loop.stop_signal is None:
            loop.stop_signal = signum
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
