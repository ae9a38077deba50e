"""Replaying RGB-D from ROS bags (written here with rosbags) into the point-cloud builder."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from pipeline.perception import (
    BagCamera,
    ColorMask,
    Intrinsics,
    PointCloudBuilder,
    RigCalibration,
    SimDepthCamera,
    SimMask,
    decode_depth,
    decode_rgb,
    default_rig,
    target_geom_ids,
)
from pipeline.sim.tasks import make_task

DEPTH, INFO, COLOR = "/cam/depth/image_rect_raw", "/cam/depth/camera_info", "/cam/color/image_raw"


class Messages:
    """Builds sensor_msgs for one typestore (ROS 2 field names, or ROS 1's upper-case K)."""

    def __init__(self, store: Stores):
        self.ts = get_typestore(store)
        self.ros1 = store == Stores.ROS1_NOETIC
        t = self.ts.types
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.Image, self.Info = t["sensor_msgs/msg/Image"], t["sensor_msgs/msg/CameraInfo"]
        self.Roi = t["sensor_msgs/msg/RegionOfInterest"]

    def header(self, stamp: float):
        sec = int(stamp)
        kw = dict(stamp=self.Time(sec=sec, nanosec=round((stamp - sec) * 1e9)), frame_id="cam")
        return self.Header(seq=0, **kw) if self.ros1 else self.Header(**kw)

    def image(self, stamp: float, array: np.ndarray, encoding: str, pad: int = 0):
        h, w = array.shape[:2]
        rows = array.reshape(h, -1).view(np.uint8)
        if pad:
            rows = np.concatenate([rows, np.zeros((h, pad), np.uint8)], axis=1)
        return self.Image(
            header=self.header(stamp),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=rows.shape[1],
            data=np.ascontiguousarray(rows).reshape(-1),
        )

    def info(self, stamp: float, intr: Intrinsics):
        K = intr.K.reshape(-1)
        fields = dict(
            header=self.header(stamp),
            height=intr.height,
            width=intr.width,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=self.Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )
        mats = dict(d=np.zeros(5), k=K, r=np.eye(3).reshape(-1), p=np.zeros(12))
        if self.ros1:
            mats = {k.upper(): v for k, v in mats.items()}
        return self.Info(**fields, **mats)


def write_bag(path: Path, store: Stores, records: list[tuple[str, int, object]]) -> Path:
    """Write (topic, log time ns, message) records to a ROS 2 folder or a ROS 1 .bag file."""
    m = Messages(store)
    types = {
        DEPTH: "sensor_msgs/msg/Image",
        COLOR: "sensor_msgs/msg/Image",
        INFO: "sensor_msgs/msg/CameraInfo",
    }
    if store == Stores.ROS1_NOETIC:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), m.ts.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        writer, serialize = Writer(path, version=9), m.ts.serialize_cdr
    with writer:
        conns = {}
        for topic in dict.fromkeys(t for t, _, _ in records):
            conns[topic] = writer.add_connection(topic, types[topic], typestore=m.ts)
        for topic, t_ns, msg in records:
            writer.write(conns[topic], t_ns, serialize(msg, types[topic]))
    return path


@pytest.fixture(scope="module")
def sim_frames():
    """The default rig, the retrieval model, its front-left camera and one frame of it."""
    rig = default_rig()
    task = make_task("retrieval")
    data = mujoco.MjData(task.model)
    task.reset_copy(task.model, data, np.random.default_rng(0))
    cam = SimDepthCamera(rig.cameras[0])
    return rig, task.model, cam, cam.capture(task.model, data, timestamp=100.0)


@pytest.mark.parametrize("store", [Stores.ROS2_HUMBLE, Stores.ROS1_NOETIC], ids=["ros2", "ros1"])
def test_bag_replay_feeds_the_point_cloud_builder(tmp_path, sim_frames, store):
    rig, model, cam, frame = sim_frames
    intr = cam.calibration.intrinsics
    m = Messages(store)
    depth_mm = np.round(frame.depth * 1000).astype(np.uint16)  # the D435's 16UC1 millimetres
    stamps = [100.0, 100.2, 100.1]  # header stamps, logged out of order
    records = [(INFO, 1, m.info(100.0, intr))]
    for k, s in enumerate(stamps):
        t_ns = 10 + k
        records.append((DEPTH, t_ns, m.image(s, depth_mm + k, "16UC1")))
        records.append((COLOR, t_ns, m.image(s + 0.005, frame.rgb, "rgb8")))
    path = tmp_path / ("bag.bag" if store == Stores.ROS1_NOETIC else "bag")
    write_bag(path, store, records)

    bag = BagCamera(
        path, DEPTH, INFO, COLOR, name="front_left", extrinsics=rig.cameras[0].extrinsics
    )
    assert bag.calibration.intrinsics == intr
    frames = list(bag)
    assert [f.timestamp for f in frames] == pytest.approx(sorted(stamps))
    # Each frame is the one logged with that stamp: offset k mm, decoded to metres.
    for f, k in zip(frames, [0, 2, 1], strict=True):
        valid = depth_mm > 0
        np.testing.assert_allclose(f.depth[valid], (depth_mm[valid] + k) * 1e-3, rtol=1e-6)
        np.testing.assert_array_equal(f.rgb, frame.rgb)

    # Through the shared point-cloud path: the same cloud as from the simulated frame, up to
    # the millimetre quantisation, with the colour mask finding the red cube.
    one_cam = RigCalibration((rig.cameras[0],), rig.workspace_min, rig.workspace_max)
    builder = PointCloudBuilder(one_cam)
    first = frames[0]
    colour_mask = ColorMask((170, 150, 150), (8, 255, 255), open_kernel=0)(first)
    np.testing.assert_array_equal(colour_mask, SimMask(target_geom_ids(model))(frame))
    cloud = builder([first], [colour_mask])
    assert cloud.shape == (1024, 4) and cloud[:, 3].sum() > 0
    ref, _ = builder.crop_points([frame])
    got, _ = builder.crop_points([first])
    assert abs(len(got) - len(ref)) <= 0.01 * len(ref)
    assert np.abs(got.mean(0) - ref.mean(0)).max() < 1e-3

    # latest() walks the replay and ends with None.
    assert [bag.latest().timestamp for _ in range(3)] == pytest.approx(sorted(stamps))
    assert bag.latest() is None
    bag.rewind()
    assert bag.latest().timestamp == pytest.approx(100.0)


def test_bag_errors_name_the_problem(tmp_path, sim_frames):
    _, _, cam, frame = sim_frames
    m = Messages(Stores.ROS2_HUMBLE)
    intr = cam.calibration.intrinsics
    depth_mm = np.round(frame.depth * 1000).astype(np.uint16)
    path = write_bag(
        tmp_path / "bag",
        Stores.ROS2_HUMBLE,
        [(INFO, 1, m.info(0.0, intr)), (DEPTH, 2, m.image(0.0, depth_mm, "16UC1"))],
    )
    with pytest.raises(ValueError, match=r"no topic '/nope'.*topics: /cam/depth/camera_info"):
        BagCamera(path, "/nope", INFO)
    with pytest.raises(ValueError, match=r"carries sensor_msgs/msg/Image, expected .*CameraInfo"):
        BagCamera(path, DEPTH, DEPTH)
    with pytest.raises(FileNotFoundError):
        BagCamera(tmp_path / "missing", DEPTH, INFO)
    # A depth image whose size disagrees with CameraInfo is reported when reached.
    wrong = replace(intr, width=intr.width * 2, height=intr.height * 2)
    path2 = write_bag(
        tmp_path / "bag2",
        Stores.ROS2_HUMBLE,
        [(INFO, 1, m.info(0.0, wrong)), (DEPTH, 2, m.image(0.0, depth_mm, "16UC1"))],
    )
    with pytest.raises(ValueError, match="CameraInfo says 320x240"):
        list(BagCamera(path2, DEPTH, INFO))


def test_image_decoding_handles_float_depth_padding_and_bgr():
    m = Messages(Stores.ROS2_HUMBLE)
    depth = np.array([[0.5, np.nan, 1.25], [np.inf, 0.0, 2.0]], np.float32)
    out = decode_depth(m.image(0.0, depth, "32FC1", pad=4))
    np.testing.assert_array_equal(out, [[0.5, 0.0, 1.25], [0.0, 0.0, 2.0]])
    assert out.dtype == np.float32
    mm = np.array([[1000, 0, 65535]], np.uint16)
    np.testing.assert_allclose(
        decode_depth(m.image(0.0, mm, "16UC1", pad=2)), [[1.0, 0.0, 65.535]], rtol=1e-6
    )
    rgb = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(
        decode_rgb(m.image(0.0, rgb[..., ::-1].copy(), "bgr8", pad=3)), rgb
    )
    np.testing.assert_array_equal(decode_rgb(m.image(0.0, rgb, "rgb8")), rgb)
    with pytest.raises(ValueError, match="unsupported depth encoding 'mono8'"):
        decode_depth(m.image(0.0, rgb[..., 0].copy(), "mono8"))
    with pytest.raises(ValueError, match="unsupported colour encoding"):
        decode_rgb(m.image(0.0, mm, "16UC1"))
    # Big-endian 16-bit depth.
    msg = m.image(0.0, mm.astype(">u2"), "16UC1")
    msg.is_bigendian = 1
    np.testing.assert_allclose(decode_depth(msg), [[1.0, 0.0, 65.535]], rtol=1e-6)


def test_a_garbage_or_truncated_bag_is_one_clear_error_naming_it(tmp_path):
    from pipeline.deploy.recorder import read_bag
    from pipeline.perception.bags import BagError

    rng = np.random.default_rng(0)
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(rng.bytes(5000))
    ros2 = tmp_path / "ros2"
    ros2.mkdir()
    (ros2 / "metadata.yaml").write_bytes(rng.bytes(3000))
    truncated = tmp_path / "truncated.bag"
    truncated.write_bytes(b"#ROSBAG V2.0\n" + rng.bytes(300))
    for bad in (garbage, ros2, truncated):
        with pytest.raises(BagError, match=f"bag {bad} "):
            BagCamera(bad, DEPTH, INFO)
        with pytest.raises(BagError, match=f"bag {bad} "):
            read_bag(bad)
