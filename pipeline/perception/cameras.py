"""Depth cameras behind one small interface: ray-cast in simulation, replayed from ROS bags.

`Camera.latest()` returns the newest `Frame` (depth in metres, optional RGB and geom ids);
`SimDepthCamera` renders a MuJoCo scene with `mj_multiRay` (no OpenGL), `BagCamera` replays a
ROS 1 or ROS 2 bag recorded from the real D435s. Both feed the same `PointCloudBuilder`.
"""

from __future__ import annotations

import contextlib
import heapq
import math
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from pipeline.perception.calibration import CameraCalibration, Extrinsics, Intrinsics, rotate

# ----- frames and the camera interface ------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Frame:
    """One depth image (optionally with colour and geom ids) from one camera.

    depth: (H, W) float32 z-depth in metres along the optical axis, 0 = invalid.
    rgb: (H, W, 3) uint8, registered to the depth image, or None.
    geom_ids: (H, W) int32 MuJoCo geom hit by each pixel's ray, -1 = none (simulation only).
    """

    depth: np.ndarray
    timestamp: float  # seconds (simulation time, or the ROS header stamp)
    camera: str  # the camera's name in the rig
    rgb: np.ndarray | None = None
    geom_ids: np.ndarray | None = None

    def __post_init__(self) -> None:
        d = self.depth
        if not isinstance(d, np.ndarray) or d.ndim != 2:
            raise ValueError(f"Frame.depth must be an (H, W) array, got {_shape_of(d)}")
        if d.dtype != np.float32:
            hint = " (millimetres? use depth * 1e-3)" if np.issubdtype(d.dtype, np.integer) else ""
            raise ValueError(f"Frame.depth must be float32 metres, got {d.dtype}{hint}")
        if self.rgb is not None:
            c = self.rgb
            if not isinstance(c, np.ndarray) or c.shape != (*d.shape, 3) or c.dtype != np.uint8:
                raise ValueError(
                    f"Frame.rgb must be uint8 of shape {(*d.shape, 3)} (registered to depth), "
                    f"got {_shape_of(c)} {getattr(c, 'dtype', '')}"
                )
        if self.geom_ids is not None:
            g = self.geom_ids
            if not isinstance(g, np.ndarray) or g.shape != d.shape or g.dtype != np.int32:
                raise ValueError(
                    f"Frame.geom_ids must be int32 of shape {d.shape}, got {_shape_of(g)} "
                    f"{getattr(g, 'dtype', '')}"
                )
        if not isinstance(self.camera, str) or not self.camera:
            raise ValueError(f"Frame.camera must be a camera name, got {self.camera!r}")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the image."""
        return self.depth.shape  # type: ignore[return-value]


class Camera(ABC):
    """A depth camera of the rig; its calibration is known without reading a frame."""

    @property
    @abstractmethod
    def calibration(self) -> CameraCalibration:
        """Intrinsics of the frames it delivers and its camera-to-base extrinsics."""

    @property
    def name(self) -> str:
        """The camera's name in the rig."""
        return self.calibration.name

    @abstractmethod
    def latest(self) -> Frame | None:
        """The newest frame, or None if there is none (yet, or any more)."""

    def subscribe(self, listener: Callable[[], None]) -> None:
        """Call `listener()` (from the camera's thread, so briefly) whenever a new frame is
        ready; a consumer that polls `latest()` then need not wait for its next poll. A camera
        that does not announce its frames is only polled."""
        # Copied on change: a camera thread announcing meanwhile walks the old tuple whole.
        self._listeners = (*self.__dict__.get("_listeners", ()), listener)

    def unsubscribe(self, listener: Callable[[], None]) -> None:
        """Stop calling `listener` (one that was never subscribed: nothing happens)."""
        listeners = list(self.__dict__.get("_listeners", ()))
        if listener in listeners:
            listeners.remove(listener)
            self._listeners = tuple(listeners)

    def _announce(self) -> None:
        """A new frame is ready: tell the listeners (their errors are theirs)."""
        for listener in self.__dict__.get("_listeners", ()):
            with contextlib.suppress(Exception):
                listener()


# ----- depth noise --------------------------------------------------------------------------


@dataclass(frozen=True)
class DepthNoise:
    """Domain randomisation of a simulated depth camera, all drawn from a numpy Generator.

    Per frame: Gaussian z-noise with sigma = sigma_coeff * z^2 (stereo depth error grows with the
    square of distance) and dropped pixels at depth edges. Per episode: a small random offset of
    the camera pose (`jitter`), so the rendered view disagrees with the calibration the point
    cloud is built from, as a real calibration does.
    """

    # 1/m: sigma(z) = coeff * z^2 -> 4 cm (2%) at 2 m, the D435 datasheet figure; 1 cm at 1 m.
    sigma_coeff: float = 0.01
    # m: a pixel whose depth differs from a 4-neighbour's by more is an edge (or borders a hole).
    edge_threshold: float = 0.03
    # A D435 loses (or smears) pixels along depth discontinuities; smearing is not modelled.
    edge_drop_prob: float = 0.5
    jitter_translation: float = 0.005  # m, std per axis of the camera position offset
    jitter_rotation_deg: float = 0.5  # deg, std per axis of the camera rotation offset

    def __post_init__(self) -> None:
        for name in ("sigma_coeff", "edge_threshold", "jitter_translation", "jitter_rotation_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"DepthNoise.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.edge_drop_prob <= 1:
            raise ValueError(
                f"DepthNoise.edge_drop_prob must be in [0, 1], got {self.edge_drop_prob}"
            )

    def sigma(self, z: np.ndarray | float) -> np.ndarray:
        """Depth noise std (m) at z-depth `z` (m), same shape as `z`."""
        return self.sigma_coeff * np.square(np.asarray(z, dtype=float))

    def edge_mask(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) bool: valid pixels next to a depth jump > edge_threshold or an invalid pixel."""
        valid = depth > 0
        edge = np.zeros(depth.shape, dtype=bool)
        # Jumps between horizontal and vertical neighbours mark both pixels of the pair.
        for axis in (0, 1):
            jump = np.abs(np.diff(depth, axis=axis)) > self.edge_threshold
            lo = [slice(None), slice(None)]
            hi = [slice(None), slice(None)]
            lo[axis], hi[axis] = slice(None, -1), slice(1, None)
            edge[tuple(lo)] |= jump
            edge[tuple(hi)] |= jump
        return edge & valid

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W) float32 noisy copy of a clean (H, W) depth image (0 stays invalid)."""
        if depth.ndim != 2:
            raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
        valid = depth > 0
        drop = self.edge_mask(depth)
        drop &= rng.random(depth.shape) < self.edge_drop_prob
        noisy = depth + rng.standard_normal(depth.shape) * self.sigma(depth)
        # A reading at or behind the camera is no reading.
        out = np.where(valid & ~drop & (noisy > 0), noisy, 0.0)
        return out.astype(np.float32)

    def jitter(self, extrinsics: Extrinsics, rng: np.random.Generator) -> Extrinsics:
        """A randomly perturbed copy of camera-to-base `extrinsics` (offset in the camera frame)."""
        rotvec = rng.standard_normal(3) * math.radians(self.jitter_rotation_deg)
        offset = rng.standard_normal(3) * self.jitter_translation
        delta = Extrinsics.from_rotation_translation(_rotvec_to_matrix(rotvec), offset)
        return extrinsics.compose(delta)


def _rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of angle |rotvec| about rotvec (Rodrigues)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = rotvec / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


# ----- simulated depth camera ---------------------------------------------------------------

# Simulation renders at 160x120 (the 640x480 calibration scaled by 1/4). Measured on one core of
# the 2-core dev machine (benchmarks/perception_speed.py): ~4.5 ms per view against ~70 ms at
# 640x480 (16x the rays), so two views plus the cloud cost ~12 ms per sample instead of ~150 ms;
# physics is ~1-2 ms per 10 Hz control step. The fused cloud stays close to the 640x480 one: at
# 1 m a 160x120 pixel covers ~1 cm, the cloud's voxel size, and the target's share of the cloud
# differs by < 1.5 points of percentage. Retrieval's small scene yields ~1k voxels at 160x120,
# so its cloud is padded by a few percent; 320x240 (4x the cost) avoids that if it matters.
DEFAULT_SIM_RESOLUTION = (160, 120)
# What MuJoCo's viewer shows by default: geom groups 0-2 (3-5 are usually collision proxies).
DEFAULT_GEOM_GROUPS = (1, 1, 1, 0, 0, 0)


class SimDepthCamera(Camera):
    """A depth camera ray-cast into a MuJoCo scene with `mj_multiRay` (one ray per pixel).

    The base frame is MuJoCo's world frame. Rays start at the camera centre; depth is z-depth
    (ray length times the ray's cosine to the optical axis), 0 where nothing is hit within
    `max_depth` or the hit is closer than `min_depth`. Each frame carries the hit geom ids (a free
    segmentation) and flat geom colours as RGB (no lighting: enough for colour masks).
    An instance reuses its ray buffers: use one per thread.
    """

    def __init__(
        self,
        calibration: CameraCalibration,
        resolution: tuple[int, int] | None = None,
        noise: DepthNoise | None = None,
        *,
        min_depth: float = 0.1,  # m; a D435 reads nothing closer (~0.1-0.3 m by mode)
        max_depth: float = 10.0,  # m; the D435's rated range
        geom_groups: Sequence[int] = DEFAULT_GEOM_GROUPS,
    ):
        width, height = resolution if resolution is not None else DEFAULT_SIM_RESOLUTION
        nominal = calibration.intrinsics
        if width * nominal.height != height * nominal.width:
            raise ValueError(
                f"resolution {width}x{height} must keep the calibration's aspect ratio "
                f"({nominal.width}x{nominal.height})"
            )
        if not 0 <= min_depth < max_depth:
            raise ValueError(f"need 0 <= min_depth < max_depth, got {min_depth}, {max_depth}")
        if len(geom_groups) != 6:
            raise ValueError(f"geom_groups needs 6 flags (MuJoCo groups 0-5), got {geom_groups}")
        intr = nominal if (width, height) == nominal.resolution else nominal.scaled(width, height)
        self._calibration = replace(calibration, intrinsics=intr)
        self.noise = noise
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self._groups = np.array(geom_groups, dtype=np.uint8)
        rays = intr.pixel_rays()
        norm = np.linalg.norm(rays, axis=1)
        self._unit_rays = rays / norm[:, None]  # (H*W, 3) camera frame
        self._cos = 1.0 / norm  # z-depth per unit of ray length
        self._directions: np.ndarray | None = None  # (H*W*3,) base frame, for the current pose
        self.pose = calibration.extrinsics
        n = width * height
        self._geomid = np.empty(n, dtype=np.int32)
        self._dist = np.empty(n, dtype=np.float64)
        self._latest: Frame | None = None

    @property
    def calibration(self) -> CameraCalibration:
        """Intrinsics at the simulation resolution, nominal (un-jittered) extrinsics."""
        return self._calibration

    @property
    def resolution(self) -> tuple[int, int]:
        """(width, height) of rendered frames."""
        return self._calibration.intrinsics.resolution

    @property
    def pose(self) -> Extrinsics:
        """Camera-to-base pose rays are cast from: the calibration or a jittered copy of it."""
        return self._pose

    @pose.setter
    def pose(self, value: Extrinsics) -> None:
        self._pose = value
        self._directions = None  # recomputed on the next cast, once per pose

    @property
    def ray_directions(self) -> np.ndarray:
        """(H * W, 3) unit ray directions in the base frame for the current pose, row-major."""
        if self._directions is None:
            self._directions = rotate(self._unit_rays, self._pose.rotation).reshape(-1)
        return self._directions.reshape(-1, 3)

    def randomize_pose(self, rng: np.random.Generator) -> Extrinsics:
        """Start an episode: draw the true camera pose from the noise model's jitter."""
        nominal = self._calibration.extrinsics
        self.pose = self.noise.jitter(nominal, rng) if self.noise is not None else nominal
        return self.pose

    def reset_pose(self) -> None:
        """Render from the nominal calibration again."""
        self.pose = self._calibration.extrinsics

    def cast(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Clean (H, W) float32 z-depth (m, 0 = none) and (H, W) int32 geom ids (-1 = none).

        Reads geom poses from `data` as they are: call `mj_forward` (or step) first.
        """
        directions = self.ray_directions
        n = directions.shape[0]
        mujoco.mj_multiRay(
            model,
            data,
            np.ascontiguousarray(self._pose.translation),
            directions.reshape(-1),
            self._groups,
            1,  # flg_static: the shelf, bin and floor are static geoms
            -1,  # bodyexclude: none; the camera sees the robot too
            self._geomid,
            self._dist,
            None,
            n,
            self.max_depth,
        )
        depth = self._dist * self._cos
        hit = (self._geomid >= 0) & (depth >= self.min_depth) & (depth <= self.max_depth)
        w, h = self.resolution
        depth_img = np.where(hit, depth, 0.0).astype(np.float32).reshape(h, w)
        ids = np.where(hit, self._geomid, -1).astype(np.int32).reshape(h, w)
        return depth_img, ids

    def capture(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        timestamp: float | None = None,
        rng: np.random.Generator | None = None,
    ) -> Frame:
        """Render a frame of the scene in `data` (noise applied when configured; needs `rng`).

        timestamp: seconds; default `data.time`.
        """
        if self.noise is not None and rng is None:
            raise ValueError(
                f"camera {self.name!r} has a noise model: pass rng=np.random.Generator"
            )
        depth, ids = self.cast(model, data)
        if self.noise is not None:
            depth = self.noise.apply(depth, rng)  # type: ignore[arg-type]
            ids = np.where(depth > 0, ids, -1).astype(np.int32)
        rgba = model.geom_rgba
        rgb = np.zeros((*depth.shape, 3), dtype=np.uint8)
        seen = ids >= 0
        rgb[seen] = np.clip(rgba[ids[seen], :3] * 255.0 + 0.5, 0, 255).astype(np.uint8)
        frame = Frame(
            depth=depth,
            timestamp=float(data.time if timestamp is None else timestamp),
            camera=self.name,
            rgb=rgb,
            geom_ids=ids,
        )
        self._latest = frame
        return frame

    def latest(self) -> Frame | None:
        """The last captured frame (None before the first `capture`)."""
        return self._latest


# ----- ROS bag replay -----------------------------------------------------------------------

DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
RGB_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8")
IMAGE_TYPE = "sensor_msgs/msg/Image"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"


def decode_depth(msg: Any) -> np.ndarray:
    """(H, W) float32 metres from a sensor_msgs/Image: 16UC1 / mono16 in mm, 32FC1 in m.

    Zero, NaN and infinite readings become 0 (invalid).
    """
    enc = msg.encoding
    if enc in ("16UC1", "mono16"):
        raw = _image_rows(msg, np.dtype(np.uint16), 1)
        return (raw.astype(np.float32) * np.float32(1e-3)).reshape(msg.height, msg.width)
    if enc == "32FC1":
        raw = _image_rows(msg, np.dtype(np.float32), 1).reshape(msg.height, msg.width)
        return np.where(np.isfinite(raw) & (raw > 0), raw, 0.0).astype(np.float32)
    raise ValueError(f"unsupported depth encoding {enc!r}; supported: {', '.join(DEPTH_ENCODINGS)}")


def decode_rgb(msg: Any) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a sensor_msgs/Image in rgb8, bgr8, rgba8 or bgra8."""
    enc = msg.encoding
    if enc not in RGB_ENCODINGS:
        raise ValueError(
            f"unsupported colour encoding {enc!r}; supported: {', '.join(RGB_ENCODINGS)}"
        )
    channels = 4 if enc.endswith("a8") else 3
    img = _image_rows(msg, np.dtype(np.uint8), channels).reshape(msg.height, msg.width, channels)
    img = img[..., :3]
    if enc.startswith("bgr"):
        img = img[..., ::-1]
    return np.ascontiguousarray(img)


def _image_rows(msg: Any, dtype: np.dtype, channels: int) -> np.ndarray:
    """The pixel values of an Image, row padding (`step`) removed and byte order applied."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = w * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < row_bytes or data.size < h * step:
        raise ValueError(
            f"{msg.encoding} image of {w}x{h} needs step >= {row_bytes} and {h * step} bytes, "
            f"got step {step} and {data.size} bytes"
        )
    rows = data[: h * step].reshape(h, step)[:, :row_bytes]
    order = ">" if msg.is_bigendian else "<"
    return np.ascontiguousarray(rows).view(dtype.newbyteorder(order)).astype(dtype).reshape(h, -1)


def _stamp(msg: Any) -> float:
    """Header stamp of a ROS message in seconds."""
    s = msg.header.stamp
    return float(s.sec) + 1e-9 * float(s.nanosec)


class BagCamera(Camera):
    """Replays one RGB-D camera from a ROS 1 (.bag) or ROS 2 (folder) bag with `rosbags`.

    Frames come in header-stamp order (a window of `reorder_window` frames absorbs out-of-order
    logging) with their stamps as timestamps. Intrinsics come from the first CameraInfo on
    `info_topic` (distortion ignored: D435 depth streams are rectified). A colour topic must be
    registered to the depth image (e.g. aligned_depth_to_color); each depth frame takes the
    colour image nearest in stamp within `sync_tolerance` seconds, or none.
    """

    def __init__(
        self,
        path: str | Path,
        depth_topic: str,
        info_topic: str,
        rgb_topic: str | None = None,
        *,
        name: str | None = None,
        extrinsics: Extrinsics | None = None,  # camera-to-base; identity keeps the camera frame
        sync_tolerance: float = 0.02,
        reorder_window: int = 8,
    ):
        self.path = Path(path)
        if reorder_window < 1:
            raise ValueError(f"reorder_window must be >= 1, got {reorder_window}")
        self.depth_topic, self.info_topic, self.rgb_topic = depth_topic, info_topic, rgb_topic
        self.sync_tolerance = float(sync_tolerance)
        self.reorder_window = int(reorder_window)
        with self._reader() as reader:
            topics = {c.topic: c.msgtype for c in reader.connections}
            wanted = [(depth_topic, IMAGE_TYPE), (info_topic, INFO_TYPE)]
            if rgb_topic is not None:
                wanted.append((rgb_topic, IMAGE_TYPE))
            for topic, msgtype in wanted:
                if topic not in topics:
                    listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items()))
                    raise ValueError(f"bag {self.path} has no topic {topic!r}; topics: {listing}")
                if topics[topic] != msgtype:
                    raise ValueError(f"topic {topic!r} carries {topics[topic]}, expected {msgtype}")
            info = None
            conns = [c for c in reader.connections if c.topic == info_topic]
            for conn, _, raw in reader.messages(connections=conns):
                info = reader.deserialize(raw, conn.msgtype)
                break
        if info is None:
            raise ValueError(f"bag {self.path}: no CameraInfo message on {info_topic!r}")
        K = getattr(info, "k", None)
        if K is None:  # ROS 1 spells the field K
            K = info.K
        intr = Intrinsics.from_matrix(K, int(info.width), int(info.height))
        if name is None:
            name = depth_topic.strip("/").split("/")[0] or "camera"
        self._calibration = CameraCalibration(name, intr, extrinsics or Extrinsics.identity())
        self._replay: Iterator[Frame] | None = None

    @property
    def calibration(self) -> CameraCalibration:
        """Intrinsics from the bag's CameraInfo, the given extrinsics."""
        return self._calibration

    def _reader(self):
        from pipeline.perception.bags import open_bag

        return open_bag(self.path)

    def __iter__(self) -> Iterator[Frame]:
        """A fresh pass over all frames of the bag, in stamp order."""
        return self._frames()

    def latest(self) -> Frame | None:
        """Advance the replay by one frame and return it; None once the bag is exhausted."""
        if self._replay is None:
            self._replay = self._frames()
        return next(self._replay, None)

    def rewind(self) -> None:
        """Restart `latest()` from the bag's first frame."""
        self._replay = None

    def _frames(self) -> Iterator[Frame]:
        intr = self._calibration.intrinsics
        pending: list[tuple[float, int, np.ndarray]] = []  # heap of (stamp, seq, depth)
        colours: deque[tuple[float, np.ndarray]] = deque(maxlen=4 * self.reorder_window)
        seq = 0

        def nearest_colour(stamp: float) -> np.ndarray | None:
            if not colours:
                return None
            t, img = min(colours, key=lambda c: abs(c[0] - stamp))
            return img if abs(t - stamp) <= self.sync_tolerance else None

        def emit(stamp: float, depth: np.ndarray) -> Frame:
            return Frame(depth=depth, timestamp=stamp, camera=self.name, rgb=nearest_colour(stamp))

        topics = {self.depth_topic, self.rgb_topic}
        with self._reader() as reader:
            conns = [c for c in reader.connections if c.topic in topics]
            for conn, _, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.topic == self.depth_topic:
                    depth = decode_depth(msg)
                    if depth.shape != (intr.height, intr.width):
                        raise ValueError(
                            f"depth image on {self.depth_topic!r} is {depth.shape[1]}x"
                            f"{depth.shape[0]}, CameraInfo says {intr.width}x{intr.height}"
                        )
                    heapq.heappush(pending, (_stamp(msg), seq, depth))
                    seq += 1
                else:
                    rgb = decode_rgb(msg)
                    if rgb.shape[:2] != (intr.height, intr.width):
                        raise ValueError(
                            f"colour image on {self.rgb_topic!r} is {rgb.shape[1]}x{rgb.shape[0]}, "
                            f"depth is {intr.width}x{intr.height}: record depth aligned to colour"
                        )
                    colours.append((_stamp(msg), rgb))
                # Hold a few frames back so late colour images and late depth frames find
                # their place; the window is small, so memory stays a few frames.
                while len(pending) > self.reorder_window:
                    stamp, _, depth = heapq.heappop(pending)
                    yield emit(stamp, depth)
            while pending:
                stamp, _, depth = heapq.heappop(pending)
                yield emit(stamp, depth)


def _shape_of(x: Any) -> str:
    return f"shape {x.shape}" if hasattr(x, "shape") else type(x).__name__
