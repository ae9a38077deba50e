"""Everything the deploy loop saw and sent, in a ROS 2 bag (rosbags), plus timing statistics.

Topics (standard message types, so `ros2 bag play`, Foxglove and rosbags' AnyReader read them):

    /joint_states            sensor_msgs/msg/JointState        the joint sample each tick used
    /deploy/cloud            sensor_msgs/msg/PointCloud2       fused cloud, fields x y z mask
    /deploy/policy_action    std_msgs/msg/Float32MultiArray    (22,) as the source gave it
    /deploy/action           std_msgs/msg/Float32MultiArray    (22,) as sent (clipped)
    /deploy/joint_targets    sensor_msgs/msg/JointState        (23,) targets after safety
    /deploy/timing           std_msgs/msg/Float64MultiArray    one row of TIMING_FIELDS per tick
    /deploy/events           std_msgs/msg/String               holds, safety limits, the end
    /<camera>/depth/image_rect_raw, /<camera>/depth/camera_info    with record_frames only:
                             sensor_msgs Image (32FC1, m) + CameraInfo of each frame used,
                             readable by `perception.BagCamera`

Message stamps and log times are the monotonic stamps of the loop mapped to wall-clock time
by one offset taken when the recorder opens (`clock_offset_s` in the timing JSON). The cloud,
actions and targets exist for ticks that acted; joint states, timing and (for holds) targets
for every tick. Writing happens in the recorder's own thread, off the control tick.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.deploy.loop import TickRecord
from pipeline.deploy.robot import JointState
from pipeline.perception.calibration import CameraCalibration
from pipeline.perception.cameras import Frame

TOPICS = {
    "joints": ("/joint_states", "sensor_msgs/msg/JointState"),
    "cloud": ("/deploy/cloud", "sensor_msgs/msg/PointCloud2"),
    "policy_action": ("/deploy/policy_action", "std_msgs/msg/Float32MultiArray"),
    "action": ("/deploy/action", "std_msgs/msg/Float32MultiArray"),
    "targets": ("/deploy/joint_targets", "sensor_msgs/msg/JointState"),
    "timing": ("/deploy/timing", "std_msgs/msg/Float64MultiArray"),
    "events": ("/deploy/events", "std_msgs/msg/String"),
}
# Columns of /deploy/timing (monotonic s, NaN where a tick did not get that far).
TIMING_FIELDS = (
    "index",
    "deadline",
    "start",
    "observed",
    "decided",
    "sent",
    "finished",
    "latency",
    "latency_oldest",
    "joint_stamp",
    "held",
    "overrun",
    "skipped",
)


def depth_topics(camera: str) -> tuple[str, str]:
    """(image topic, camera-info topic) of a camera's recorded depth frames."""
    return f"/{camera}/depth/image_rect_raw", f"/{camera}/depth/camera_info"


class BagRecorder:
    """Writes TickRecords (and what they refer to) into a new ROS 2 bag, from a thread."""

    def __init__(
        self,
        path: Path,
        joint_names: Sequence[str],
        cameras: Sequence[CameraCalibration] = (),
        record_frames: bool = False,
    ):
        from rosbags.rosbag2 import Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"bag {self.path} exists already; choose another output folder")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.store = get_typestore(Stores.ROS2_HUMBLE)
        self.joint_names = list(joint_names)
        self.record_frames = record_frames
        self.cameras = {c.name: c for c in cameras}
        self.clock_offset_s = time.time() - time.monotonic()
        self._writer: Any = None
        self._conns: dict[str, Any] = {}
        self._last_frame: dict[str, float] = {}
        self.counts: Counter[str] = Counter()
        self._queue: queue.Queue[tuple[Any, ...] | None] = queue.Queue()
        self._error: BaseException | None = None
        self._closed = False
        # SQLite objects belong to the thread that made them: the bag lives in the writer's.
        opened = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(Writer, opened), name="bag-recorder", daemon=True
        )
        self._thread.start()
        opened.wait()
        if self._error is not None:
            self._thread.join()
            raise RuntimeError(f"cannot create bag {self.path}: {self._error}") from self._error

    def _open(self, writer_cls: Any) -> None:
        self._writer = writer_cls(self.path, version=9)
        self._writer.open()
        for key, (topic, msgtype) in TOPICS.items():
            self._conns[key] = self._writer.add_connection(topic, msgtype, typestore=self.store)
        if self.record_frames:
            for name in self.cameras:
                image, info = depth_topics(name)
                self._conns[f"{name}/image"] = self._writer.add_connection(
                    image, "sensor_msgs/msg/Image", typestore=self.store
                )
                self._conns[f"{name}/info"] = self._writer.add_connection(
                    info, "sensor_msgs/msg/CameraInfo", typestore=self.store
                )

    # ----- the loop's side ------------------------------------------------------------------
    def write(
        self,
        record: TickRecord,
        joint: JointState | None,
        cloud: np.ndarray | None,
        frames: Sequence[Frame],
    ) -> None:
        """Queue one tick (returns at once; the thread serialises and writes)."""
        if self._closed:
            raise RuntimeError(f"bag {self.path} is closed")
        self._queue.put(("tick", record, joint, None if cloud is None else cloud.copy(), frames))

    def event(self, stamp: float, text: str) -> None:
        """Queue a free-text event (monotonic stamp)."""
        if not self._closed:
            self._queue.put(("event", stamp, text))

    def close(self) -> None:
        """Write what is queued and close the bag (idempotent); re-raises a writer error."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join()
        if self._error is not None:
            raise RuntimeError(f"writing {self.path} failed: {self._error}") from self._error

    # ----- the thread -------------------------------------------------------------------------
    def _run(self, writer_cls: Any, opened: threading.Event) -> None:
        try:
            self._open(writer_cls)
        except BaseException as e:
            self._error = e
            opened.set()
            return
        opened.set()
        try:
            self._drain()
        finally:
            self._writer.close()

    def _drain(self) -> None:
        while (item := self._queue.get()) is not None:
            if self._error is not None:
                continue  # drain: the loop must not block on a broken bag
            try:
                if item[0] == "tick":
                    self._write_tick(*item[1:])
                else:
                    self._put("events", item[1], self._string(item[2]))
            except BaseException as e:  # reported by close()
                self._error = e

    def _ns(self, stamp: float) -> int:
        return round((stamp + self.clock_offset_s) * 1e9)

    def _put(self, key: str, stamp: float, msg: Any) -> None:
        topic_type = TOPICS[key][1] if key in TOPICS else msg.__msgtype__
        self._writer.write(
            self._conns[key], self._ns(stamp), self.store.serialize_cdr(msg, topic_type)
        )
        self.counts[key] += 1

    def _write_tick(
        self,
        rec: TickRecord,
        joint: JointState | None,
        cloud: np.ndarray | None,
        frames: Sequence[Frame],
    ) -> None:
        t_log = rec.sent if rec.sent is not None else rec.start
        if joint is not None:
            self._put(
                "joints", joint.timestamp, self._joint_state(joint.timestamp, joint.positions)
            )
        if cloud is not None:
            stamps = [s for s in rec.frame_stamps.values() if s is not None]
            self._put("cloud", max(stamps) if stamps else rec.start, self._cloud(rec, cloud))
        if rec.policy_action is not None:
            self._put("policy_action", t_log, self._array32(rec.policy_action, "action"))
        if rec.action is not None:
            self._put("action", t_log, self._array32(rec.action, "action"))
        if rec.targets is not None:
            self._put("targets", t_log, self._joint_state(t_log, rec.targets))
        self._put("timing", rec.start, self._timing(rec))
        if rec.held:
            self._put(
                "events", rec.start, self._string(f"tick {rec.index}: hold: {rec.hold_reason}")
            )
        if rec.limited:
            text = f"tick {rec.index}: safety limited {', '.join(rec.limited)}"
            self._put("events", t_log, self._string(text))
        if self.record_frames:
            for f in frames:
                if self._last_frame.get(f.camera) != f.timestamp and f.camera in self.cameras:
                    self._last_frame[f.camera] = f.timestamp
                    self._put(f"{f.camera}/image", f.timestamp, self._image(f))
                    self._put(f"{f.camera}/info", f.timestamp, self._info(f))

    # ----- messages ---------------------------------------------------------------------------
    def _header(self, stamp: float, frame_id: str) -> Any:
        t = self.store.types
        ns = self._ns(stamp)
        return t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](
                sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000
            ),
            frame_id=frame_id,
        )

    def _joint_state(self, stamp: float, positions: np.ndarray) -> Any:
        empty = np.zeros(0, dtype=np.float64)
        return self.store.types["sensor_msgs/msg/JointState"](
            header=self._header(stamp, "base"),
            name=self.joint_names,
            position=np.asarray(positions, dtype=np.float64),
            velocity=empty,
            effort=empty,
        )

    def _cloud(self, rec: TickRecord, cloud: np.ndarray) -> Any:
        t = self.store.types
        field = t["sensor_msgs/msg/PointField"]
        f32 = field.FLOAT32
        fields = [
            field(name=n, offset=4 * i, datatype=f32, count=1)
            for i, n in enumerate(("x", "y", "z", "mask"))
        ]
        pts = np.ascontiguousarray(cloud, dtype="<f4")
        stamps = [s for s in rec.frame_stamps.values() if s is not None]
        return t["sensor_msgs/msg/PointCloud2"](
            header=self._header(max(stamps) if stamps else rec.start, "base"),
            height=1,
            width=len(pts),
            fields=fields,
            is_bigendian=False,
            point_step=16,
            row_step=16 * len(pts),
            data=pts.view(np.uint8).reshape(-1),
            is_dense=True,
        )

    def _layout(self, label: str, size: int) -> Any:
        t = self.store.types
        dim = t["std_msgs/msg/MultiArrayDimension"](label=label, size=size, stride=size)
        return t["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0)

    def _array32(self, values: np.ndarray, label: str) -> Any:
        v = np.asarray(values, dtype=np.float32)
        return self.store.types["std_msgs/msg/Float32MultiArray"](
            layout=self._layout(label, len(v)), data=v
        )

    def _timing(self, rec: TickRecord) -> Any:
        row = timing_row(rec)
        return self.store.types["std_msgs/msg/Float64MultiArray"](
            layout=self._layout(",".join(TIMING_FIELDS), len(row)), data=row
        )

    def _string(self, text: str) -> Any:
        return self.store.types["std_msgs/msg/String"](data=text)

    def _image(self, f: Frame) -> Any:
        h, w = f.depth.shape
        return self.store.types["sensor_msgs/msg/Image"](
            header=self._header(f.timestamp, f.camera),
            height=h,
            width=w,
            encoding="32FC1",
            is_bigendian=0,
            step=4 * w,
            data=np.ascontiguousarray(f.depth, dtype="<f4").view(np.uint8).reshape(-1),
        )

    def _info(self, f: Frame) -> Any:
        t = self.store.types
        intr = self.cameras[f.camera].intrinsics
        h, w = f.depth.shape
        if (w, h) != intr.resolution:
            intr = intr.scaled(w, h)
        K = intr.K.reshape(-1).astype(np.float64)
        P = np.zeros(12)
        P[[0, 2, 5, 6, 10]] = K[[0, 2, 4, 5, 8]]
        return t["sensor_msgs/msg/CameraInfo"](
            header=self._header(f.timestamp, f.camera),
            height=h,
            width=w,
            distortion_model="plumb_bob",
            d=np.zeros(5),
            k=K,
            r=np.eye(3).reshape(-1),
            p=P,
            binning_x=0,
            binning_y=0,
            roi=t["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            ),
        )


def timing_row(rec: TickRecord) -> np.ndarray:
    """(len(TIMING_FIELDS),) float64 row of one tick (NaN for what did not happen)."""

    def v(x: float | None) -> float:
        return float("nan") if x is None else float(x)

    return np.array(
        [
            rec.index,
            rec.deadline,
            rec.start,
            v(rec.observed),
            v(rec.decided),
            v(rec.sent),
            v(rec.finished),
            v(rec.latency),
            v(rec.latency_oldest),
            v(rec.joint_stamp),
            float(rec.held),
            float(rec.overrun),
            rec.skipped,
        ],
        dtype=np.float64,
    )


def read_bag(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Every message of a bag by topic: [(log time ns, deserialised message), ...]."""
    from pipeline.perception.bags import open_bag

    out: dict[str, list[tuple[int, Any]]] = {}
    with open_bag(path) as reader:
        for conn in reader.connections:
            out.setdefault(conn.topic, [])
        for conn, t_ns, raw in reader.messages():
            out[conn.topic].append((t_ns, reader.deserialize(raw, conn.msgtype)))
    return out


def cloud_array(msg: Any) -> np.ndarray:
    """(N, 4) float32 x, y, z, mask of a /deploy/cloud message."""
    return np.frombuffer(bytes(msg.data), dtype="<f4").reshape(msg.width * msg.height, 4)


# ----- timing statistics ----------------------------------------------------------------------


def _ms(values: Sequence[float] | np.ndarray) -> np.ndarray:
    return np.asarray(values, dtype=np.float64) * 1e3


def _pct(x: np.ndarray, q: float) -> float | None:
    return float(np.percentile(x, q)) if len(x) else None


def timing_stats(records: Sequence[TickRecord], rate_hz: float) -> dict[str, Any]:
    """Tick period, lateness, latency, overruns and holds of a run (milliseconds)."""
    period = 1.0 / rate_hz
    starts = np.array([r.start for r in records])
    index = np.array([r.index for r in records])
    consecutive = np.diff(index) == 1  # periods across skipped ticks are overruns, not jitter
    periods = _ms(np.diff(starts)[consecutive])
    dev = np.abs(periods - period * 1e3)
    lateness = _ms([r.start - r.deadline for r in records])
    sent = [r for r in records if r.sent is not None]
    latency = _ms([r.latency for r in sent if r.latency is not None])
    oldest = _ms([r.latency_oldest for r in sent if r.latency_oldest is not None])
    compute = _ms([r.sent - r.start for r in sent])  # type: ignore[operator]
    # Age of the newest frame used at the tick's deadline: the camera side of the latency.
    age = _ms(
        [
            r.deadline - max(v for v in r.frame_stamps.values() if v is not None)
            for r in sent
            if any(v is not None for v in r.frame_stamps.values())
        ]
    )
    # Arrival of the newest frame used -> send: what the loop itself adds to the latency.
    arrival = _ms(
        [
            r.sent - max(v for v in r.frame_received.values() if v is not None)  # type: ignore[operator]
            for r in sent
            if any(v is not None for v in r.frame_received.values())
        ]
    )
    # The latency split in three, for the newest frame each sent tick used (the parts add up to
    # `latency`): camera delay (capture -> delivery: the rig's, not the loop's), wait (delivery ->
    # the tick that uses it) and the loop's own work (tick -> send: cloud, inference, safety).
    camera_delay, wait = [], []
    for r in sent:
        used = [
            (stamp, r.frame_received.get(name))
            for name, stamp in r.frame_stamps.items()
            if stamp is not None and r.frame_received.get(name) is not None
        ]
        if used:
            stamp, received = max(used)
            camera_delay.append(received - stamp)
            wait.append(r.start - received)
    camera_delay, wait = _ms(camera_delay), _ms(wait)
    # The loop's work in its phases, for ticks that built an observation before acting:
    # tick -> observation (poll, fused cloud, history), -> decision (the student), -> send
    # (training controller, safety layer, the robot's command).
    closed = [
        r
        for r in sent
        if r.observed is not None and r.decided is not None and r.observed <= r.decided
    ]
    observe = _ms([r.observed - r.start for r in closed])  # type: ignore[operator]
    decide = _ms([r.decided - r.observed for r in closed])  # type: ignore[operator]
    send = _ms([r.sent - r.decided for r in closed])  # type: ignore[operator]
    # Of those ticks, the share whose cloud the polling thread had built (prebuild_cloud).
    prebuilt = sum(r.cloud_prebuilt for r in closed) / len(closed) if closed else None
    # ... and the share whose student features of the new frame came precomputed with it.
    ahead = sum(r.features_ahead for r in closed) / len(closed) if closed else None
    # The others: why each built its own cloud, and the loop work of both kinds of tick.
    misses = Counter(r.prebuild_miss for r in closed if r.prebuild_miss is not None)
    work_prebuilt = _ms([r.sent - r.start for r in closed if r.cloud_prebuilt])  # type: ignore[operator]
    work_built = _ms([r.sent - r.start for r in closed if not r.cloud_prebuilt])  # type: ignore[operator]
    holds = [r for r in records if r.held]
    reasons = Counter((r.hold_reason or "").split(":")[0] for r in holds)
    limited = Counter(k for r in records for k in r.limited)
    span = float(starts[-1] - starts[0]) if len(starts) > 1 else 0.0
    return {
        "ticks": len(records),
        "sent": len(sent),
        "rate_hz": rate_hz,
        "span_s": span,
        "period_mean_ms": float(periods.mean()) if len(periods) else None,
        "period_p99_dev_ms": _pct(dev, 99),
        "period_max_dev_ms": float(dev.max()) if len(dev) else None,
        "start_late_p50_ms": _pct(lateness, 50),
        "start_late_p99_ms": _pct(lateness, 99),
        "latency_p50_ms": _pct(latency, 50),
        "latency_p99_ms": _pct(latency, 99),
        "latency_max_ms": float(latency.max()) if len(latency) else None,
        "latency_oldest_p50_ms": _pct(oldest, 50),
        "latency_oldest_p99_ms": _pct(oldest, 99),
        "frame_age_at_tick_p50_ms": _pct(age, 50),
        "frame_age_at_tick_p99_ms": _pct(age, 99),
        "arrival_to_send_p50_ms": _pct(arrival, 50),
        "arrival_to_send_p99_ms": _pct(arrival, 99),
        "camera_delay_p50_ms": _pct(camera_delay, 50),
        "camera_delay_p99_ms": _pct(camera_delay, 99),
        "wait_p50_ms": _pct(wait, 50),
        "wait_p99_ms": _pct(wait, 99),
        "tick_to_send_p50_ms": _pct(compute, 50),
        "tick_to_send_p99_ms": _pct(compute, 99),
        "tick_to_send_max_ms": float(compute.max()) if len(compute) else None,
        "observe_p50_ms": _pct(observe, 50),
        "observe_p99_ms": _pct(observe, 99),
        "decide_p50_ms": _pct(decide, 50),
        "decide_p99_ms": _pct(decide, 99),
        "send_p50_ms": _pct(send, 50),
        "send_p99_ms": _pct(send, 99),
        "cloud_prebuilt_share": prebuilt,
        "features_ahead_share": ahead,
        "prebuild_misses": dict(misses),
        "tick_to_send_prebuilt_p50_ms": _pct(work_prebuilt, 50),
        "tick_to_send_prebuilt_p99_ms": _pct(work_prebuilt, 99),
        "tick_to_send_built_p50_ms": _pct(work_built, 50),
        "tick_to_send_built_p99_ms": _pct(work_built, 99),
        "overruns": sum(r.overrun for r in records),
        "skipped_ticks": int(sum(r.skipped for r in records)),
        "holds": len(holds),
        "hold_reasons": dict(reasons),
        "safety_limited": dict(limited),
    }


def format_timing(stats: dict[str, Any]) -> str:
    """One line of the headline timing figures."""

    def f(key: str, digits: int = 1) -> str:
        v = stats.get(key)
        return "-" if v is None else f"{v:.{digits}f}"

    split = ""
    if stats.get("observe_p50_ms") is not None:
        split = (
            f": observation p50 {f('observe_p50_ms')} / p99 {f('observe_p99_ms')}, student "
            f"{f('decide_p50_ms')} / {f('decide_p99_ms')}, send {f('send_p50_ms')} / "
            f"{f('send_p99_ms')}"
        )
        if stats.get("cloud_prebuilt_share") is not None:
            split += f", cloud prebuilt in {100 * stats['cloud_prebuilt_share']:.0f}% of ticks"
    return (
        f"period {f('period_mean_ms', 2)} ms mean, p99 dev {f('period_p99_dev_ms', 2)} ms; "
        f"sensor-to-action p50 {f('latency_p50_ms')} / p99 {f('latency_p99_ms')} ms "
        f"= camera delay p50 {f('camera_delay_p50_ms')} + wait {f('wait_p50_ms')} + loop work "
        f"{f('tick_to_send_p50_ms')} (loop work p99 {f('tick_to_send_p99_ms')} ms{split}); "
        f"overruns {stats['overruns']}, holds {stats['holds']}"
    )


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Write `data` as indented JSON (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, default=_jsonable))
    return path


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
