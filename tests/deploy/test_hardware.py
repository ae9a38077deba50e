"""Hardware adapters against fake SDKs (xArm, Dynamixel, RealSense): calls, units, errors."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import dataclasses
import math
import sys
import time
from types import ModuleType, SimpleNamespace
from typing import ClassVar

import numpy as np
import pytest
import torch

from pipeline.deploy.hardware import (
    HardwareConfig,
    HardwareError,
    HardwareRig,
    HardwareSdkError,
    LeapHand,
    LeapHandConfig,
    RealSenseCamera,
    RealSenseConfig,
    XArmArm,
    XArmConfig,
    import_sdk,
)
from pipeline.deploy.run import DeployConfig, run_deploy
from pipeline.distill.student import Student, save_student
from pipeline.perception.calibration import default_rig
from pipeline.sim.tasks import make_task

START_Q = [float(v) for v in make_task("singulation")._start_q]


# ----- fake SDKs ------------------------------------------------------------------------------


def fake_xarm_sdk(angles: list[float] | None = None) -> ModuleType:
    mod = ModuleType("xarm.wrapper")

    class XArmAPI:
        instances: ClassVar[list] = []

        def __init__(self, port, is_radian=False):
            self.port, self.is_radian = port, is_radian
            self.connected = True
            self.calls: list[tuple] = []
            self.angles = list(angles or START_Q)
            XArmAPI.instances.append(self)

        def clean_error(self):
            self.calls.append(("clean_error",))
            return 0

        def set_tcp_load(self, weight, center_of_gravity):
            self.calls.append(("set_tcp_load", weight, list(center_of_gravity)))
            return 0

        def motion_enable(self, enable=True):
            self.calls.append(("motion_enable", enable))
            return 0

        def set_mode(self, mode):
            self.calls.append(("set_mode", mode))
            return 0

        def set_state(self, state):
            self.calls.append(("set_state", state))
            return 0

        def get_servo_angle(self, is_radian=None):
            return 0, [*self.angles, 0.0]  # some firmware appends a gripper value

        def set_servo_angle_j(self, angles, speed=None, mvacc=None, mvtime=None, is_radian=None):
            assert is_radian is True
            self.calls.append(("set_servo_angle_j", list(angles)))
            self.angles = list(angles)
            return 0

        def disconnect(self):
            self.calls.append(("disconnect",))
            self.connected = False

    mod.XArmAPI = XArmAPI
    return mod


def fake_dynamixel_sdk() -> ModuleType:
    mod = ModuleType("dynamixel_sdk")
    mod.COMM_SUCCESS = 0
    bus = {"pos": {}, "regs": {}, "closed": False}
    mod.bus = bus

    class PortHandler:
        def __init__(self, port):
            self.port = port

        def openPort(self):
            return True

        def setBaudRate(self, baud):
            bus["baud"] = baud
            return True

        def closePort(self):
            bus["closed"] = True

    class PacketHandler:
        def __init__(self, version):
            assert version == 2.0

        def write1ByteTxRx(self, port, dxl_id, addr, value):
            bus["regs"][(dxl_id, addr)] = value
            return 0, 0

        def write2ByteTxRx(self, port, dxl_id, addr, value):
            bus["regs"][(dxl_id, addr)] = value
            return 0, 0

    class GroupSyncWrite:
        def __init__(self, port, packet, addr, length):
            assert (addr, length) == (116, 4)
            self.params = {}

        def addParam(self, dxl_id, data):
            self.params[dxl_id] = int.from_bytes(bytes(data), "little", signed=True)
            return True

        def clearParam(self):
            self.params = {}

        def txPacket(self):
            bus["pos"].update(self.params)
            return 0

    class GroupSyncRead:
        def __init__(self, port, packet, addr, length):
            assert (addr, length) == (132, 4)
            self.ids = []

        def addParam(self, dxl_id):
            self.ids.append(dxl_id)
            return True

        def txRxPacket(self):
            return 0

        def isAvailable(self, dxl_id, addr, length):
            return True

        def getData(self, dxl_id, addr, length):
            return bus["pos"].get(dxl_id, 2048) & 0xFFFFFFFF  # the register's raw bits

    mod.PortHandler, mod.PacketHandler = PortHandler, PacketHandler
    mod.GroupSyncWrite, mod.GroupSyncRead = GroupSyncWrite, GroupSyncRead
    return mod


def fake_realsense_sdk(depth_m: float = 0.8, intrinsics=None) -> ModuleType:
    rs = ModuleType("pyrealsense2")
    rs.stream = SimpleNamespace(depth="depth", color="color")
    rs.format = SimpleNamespace(z16="z16", rgb8="rgb8")
    rs.timestamp_domain = SimpleNamespace(
        hardware_clock="hw", system_time="system", global_time="global"
    )
    intr = intrinsics or default_rig().cameras[0].intrinsics
    state = {"started": []}
    rs.state = state

    class config:
        def enable_device(self, serial):
            self.serial = serial

        def enable_stream(self, stream, w, h, fmt, fps):
            setattr(self, f"{stream}_stream", (w, h, fmt, fps))

    class DepthFrame:
        def __init__(self, w, h):
            self.raw = np.full((h, w), round(depth_m * 1000), np.uint16)
            self.stamp_ms = (time.time() - 0.025) * 1e3  # captured 25 ms ago (host clock)

        def __bool__(self):
            return True

        def get_data(self):
            return self.raw

        def get_timestamp(self):
            return self.stamp_ms

        def get_frame_timestamp_domain(self):
            return rs.timestamp_domain.global_time

    class Frames:
        def __init__(self, w, h):
            self.depth, self.color = DepthFrame(w, h), np.zeros((h, w, 3), np.uint8)

        def get_depth_frame(self):
            return self.depth

        def get_color_frame(self):
            return SimpleNamespace(get_data=lambda: self.color, __bool__=lambda: True)

    class Pipeline:
        def start(self, conf):
            self.conf = conf
            state["started"].append(conf.serial)
            profile = SimpleNamespace(
                get_device=lambda: SimpleNamespace(
                    first_depth_sensor=lambda: SimpleNamespace(get_depth_scale=lambda: 0.001)
                ),
                get_stream=lambda s: SimpleNamespace(
                    as_video_stream_profile=lambda: SimpleNamespace(
                        get_intrinsics=lambda: SimpleNamespace(
                            fx=intr.fx, fy=intr.fy, ppx=intr.cx, ppy=intr.cy
                        )
                    )
                ),
            )
            return profile

        def wait_for_frames(self, timeout_ms):
            time.sleep(1 / 30)
            w, h, _, _ = self.conf.depth_stream
            return Frames(w, h)

        def stop(self):
            state["stopped"] = True

    class align:
        def __init__(self, stream):
            assert stream == "depth"

        def process(self, frames):
            return frames

    rs.config, rs.pipeline, rs.align = config, Pipeline, align
    return rs


def hardware_yaml(tmp_path) -> tuple:
    path = tmp_path / "hardware.yaml"
    path.write_text(
        "xarm: {ip: 10.0.0.2}\n"
        "hand: {port: /dev/fake}\n"
        "cameras:\n"
        "  - {name: front_left, serial: '111'}\n"
        "  - {name: front_right, serial: '222'}\n"
    )
    return path


# ----- tests ----------------------------------------------------------------------------------


def test_a_missing_sdk_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "xarm.wrapper", None)  # as if not installed
    with pytest.raises(HardwareSdkError, match="pip install xarm-python-sdk"):
        XArmArm(XArmConfig()).connect()
    with pytest.raises(HardwareSdkError, match="missing"):
        import_sdk("surely_no_such_sdk_module")


def test_xarm_streams_radian_joint_targets_in_servo_mode():
    sdk = fake_xarm_sdk()
    arm = XArmArm(XArmConfig(ip="10.0.0.2"), sdk)
    arm.connect()
    api = sdk.XArmAPI.instances[-1]
    assert api.port == "10.0.0.2" and api.is_radian
    assert ("motion_enable", True) in api.calls and ("set_mode", 1) in api.calls
    assert api.calls.index(("set_mode", 1)) < api.calls.index(("set_state", 0))
    # The controller is told the LEAP hand's payload before motion is enabled.
    load = next(c for c in api.calls if c[0] == "set_tcp_load")
    assert api.calls.index(load) < api.calls.index(("motion_enable", True))
    assert load[1] == pytest.approx(0.746, rel=0.01)
    assert 40 < load[2][2] < 150  # mm along the flange axis: the palm and fingers' centre
    np.testing.assert_allclose(arm.read(), START_Q)  # 7 joints, the extra value dropped
    arm.write(np.arange(7) * 0.1)
    assert api.calls[-1] == (
        "set_servo_angle_j",
        [0.0, 0.1, 0.2, 0.30000000000000004, 0.4, 0.5, 0.6000000000000001],
    )
    arm.disconnect()
    assert api.calls[-2:] == [("set_state", 4), ("disconnect",)]


def test_xarm_payload_from_the_config():
    sdk = fake_xarm_sdk()
    XArmArm(XArmConfig(payload_kg=0.9, payload_com_mm=(0, 0, 70)), sdk).connect()
    assert ("set_tcp_load", 0.9, [0.0, 0.0, 70.0]) in sdk.XArmAPI.instances[-1].calls
    with pytest.raises(ValueError, match="together"):
        XArmConfig(payload_kg=0.9).payload()
    with pytest.raises(ValueError, match=r"0\.\.3\.5"):
        XArmConfig(payload_kg=9.0, payload_com_mm=(0, 0, 0)).payload()


def test_xarm_error_codes_raise():
    sdk = fake_xarm_sdk()
    arm = XArmArm(XArmConfig(), sdk)
    arm.connect()
    sdk.XArmAPI.instances[-1].set_servo_angle_j = lambda *a, **k: 9
    with pytest.raises(HardwareError, match="code 9"):
        arm.write(np.zeros(7))


def test_leap_hand_position_units_and_sync_io():
    sdk = fake_dynamixel_sdk()
    hand = LeapHand(LeapHandConfig(port="/dev/fake"), sdk)
    hand.connect()
    regs = sdk.bus["regs"]
    assert all(regs[(i, 11)] == 5 and regs[(i, 64)] == 1 for i in range(16))  # mode, torque on
    np.testing.assert_allclose(hand.read(), 0.0, atol=1e-12)  # 2048 ticks = flat hand = 0 rad
    q = np.linspace(-0.5, 1.5, 16)
    hand.write(q)
    assert sdk.bus["pos"][0] == round((q[0] + math.pi) * 4096 / (2 * math.pi))
    np.testing.assert_allclose(hand.read(), q, atol=2 * math.pi / 4096)
    sdk.bus["pos"][3] = -5  # a negative int32 register reads back negative
    assert hand.read()[3] == pytest.approx(-5 * 2 * math.pi / 4096 - math.pi)
    hand.disconnect()
    assert sdk.bus["closed"] and regs[(0, 64)] == 0
    with pytest.raises(ValueError, match="16 distinct"):
        LeapHandConfig(ids=(0, 1, 2))


def test_realsense_frames_in_metres_with_monotonic_stamps():
    rig = default_rig()
    cal = rig.camera("front_left")
    rs = fake_realsense_sdk(depth_m=0.8)
    cam = RealSenseCamera(RealSenseConfig("front_left", "111"), cal, rs)
    cam.start()
    try:
        t = time.monotonic() + 1.0
        while cam.latest() is None and time.monotonic() < t:
            time.sleep(0.01)
        f = cam.latest()
    finally:
        cam.stop()
    assert f is not None and f.camera == "front_left" and f.depth.dtype == np.float32
    assert f.depth.shape == (480, 640) and np.allclose(f.depth, 0.8)
    assert f.rgb is not None and f.rgb.shape == (480, 640, 3)
    age = time.monotonic() - f.timestamp
    assert 0.02 < age < 0.5  # the host-clock stamp (25 ms before delivery) mapped to monotonic
    assert rs.state["started"] == ["111"] and rs.state["stopped"]
    with pytest.raises(ValueError, match="calibrated at"):
        RealSenseCamera(RealSenseConfig("front_left", "1", width=320, height=240), cal, rs)


def test_hardware_file_is_read_and_checked(tmp_path):
    cfg = HardwareConfig.from_yaml(hardware_yaml(tmp_path))
    assert cfg.xarm.ip == "10.0.0.2" and cfg.hand.port == "/dev/fake"
    assert [c.serial for c in cfg.cameras] == ["111", "222"]
    bad = tmp_path / "bad.yaml"
    bad.write_text("xarm: {ip: x}\ncamera: []\n")
    with pytest.raises(ValueError, match="unknown keys"):
        HardwareConfig.from_yaml(bad)
    with pytest.raises(FileNotFoundError):
        HardwareConfig.from_yaml(tmp_path / "none.yaml")
    bad.write_text("xarm: {ip: [unclosed\n")
    with pytest.raises(ValueError, match=f"{bad} is not valid YAML"):
        HardwareConfig.from_yaml(bad)
    bad.write_text("xarm: {ip: x, speed_of_light: 3}\ncameras: [{name: a, serial: '1'}]\n")
    with pytest.raises(ValueError, match="speed_of_light"):
        HardwareConfig.from_yaml(bad)
    # deploy reads the file before it makes its output folder or touches a device
    from pipeline.cli import main
    from pipeline.distill.student import Student, save_student

    student = tmp_path / "student.safetensors"
    save_student(student, Student(), {"task": "singulation"})
    out = tmp_path / "runs" / "r"
    with pytest.raises(ValueError, match="speed_of_light"):
        main(["deploy", "--hardware", str(bad), "--student", str(student), "--out", str(out)])
    assert not (tmp_path / "runs").exists()


def test_the_hardware_robot_sends_only_safe_targets():
    sdks = {"xarm.wrapper": fake_xarm_sdk(), "dynamixel_sdk": fake_dynamixel_sdk()}
    cfg = HardwareConfig(cameras=())
    rig = HardwareRig(cfg, make_task("singulation"), sdks=sdks)
    rig.start()
    try:
        robot = rig.robot
        for _ in range(5):
            robot.send_action(np.full(22, 5.0))  # absurd actions: clipped, then limited
        cmd = robot.last_command
        api = sdks["xarm.wrapper"].XArmAPI.instances[-1]
        sent_arm = np.array(api.calls[-1][1])
        np.testing.assert_allclose(sent_arm, cmd.targets[:7])
        conv = robot.converter
        assert np.all(cmd.targets >= conv.joint_low - 1e-9) and np.all(
            cmd.targets <= conv.joint_high + 1e-9
        )
        hand_ticks = sdks["dynamixel_sdk"].bus["pos"]
        assert len(hand_ticks) == 16
    finally:
        rig.stop()
    assert ("set_state", 4) in api.calls  # stopped on the way out


def test_deploy_runs_on_the_fake_hardware(tmp_path, monkeypatch):
    """`pipeline deploy --hardware FILE` end to end with every SDK faked."""
    monkeypatch.setitem(sys.modules, "xarm", ModuleType("xarm"))
    monkeypatch.setitem(sys.modules, "xarm.wrapper", fake_xarm_sdk())
    monkeypatch.setitem(sys.modules, "dynamixel_sdk", fake_dynamixel_sdk())
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_realsense_sdk(depth_m=0.8))
    torch.manual_seed(0)
    student = tmp_path / "student.safetensors"
    save_student(student, Student(), {"task": "singulation"})
    cfg = DeployConfig(
        hardware=hardware_yaml(tmp_path), student=student, max_steps=4, out=tmp_path / "run",
        max_sensor_age_s=0.3,
    )  # fmt: skip
    summary = run_deploy(cfg)
    assert summary["outcome"] is None and summary["mode"] == "student"
    assert summary["timing"]["ticks"] == 4 and summary["timing"]["sent"] >= 1


def test_a_two_robot_task_drives_two_fake_xarms_and_hands(tmp_path):
    """`left:` in the hardware file is the second robot: a two-robot task's 44-d action goes
    to both arms (each its own controller and safety layer), the left xArm is told the mirrored
    hand's payload."""
    path = tmp_path / "two.yaml"
    path.write_text(
        "xarm: {ip: 10.0.0.2}\n"
        "hand: {port: /dev/fake0}\n"
        "left: {xarm: {ip: 10.0.0.3}, hand: {port: /dev/fake1}}\n"
        "cameras: [{name: front_left, serial: '111'}]\n"
    )
    cfg = HardwareConfig.from_yaml(path)
    assert cfg.left is not None and cfg.left[0].ip == "10.0.0.3"
    sdks = {"xarm.wrapper": fake_xarm_sdk(), "dynamixel_sdk": fake_dynamixel_sdk()}
    rig = HardwareRig(dataclasses.replace(cfg, cameras=()), make_task("board_lifting"), sdks=sdks)
    rig.start()
    try:
        robot = rig.robot
        assert robot.action_dim == 44 and robot.joint_state().positions.shape == (46,)
        a = np.zeros(44)
        a[2] = 1.0  # the right arm up; the left one holds
        robot.send_action(a)
        right, left = sdks["xarm.wrapper"].XArmAPI.instances[-2:]
        assert (right.port, left.port) == ("10.0.0.2", "10.0.0.3")
        sent_r, sent_l = (np.array(x.calls[-1][1]) for x in (right, left))
        cmd = robot.last_command
        np.testing.assert_allclose(sent_r, cmd.targets[:7])
        np.testing.assert_allclose(sent_l, cmd.targets[23:30])
        assert np.abs(sent_r - START_Q).max() > 1e-3
        load_r = next(c for c in right.calls if c[0] == "set_tcp_load")
        load_l = next(c for c in left.calls if c[0] == "set_tcp_load")
        assert load_r[1] == pytest.approx(load_l[1])
        assert load_r[2][1] == pytest.approx(-load_l[2][1], abs=1e-6)  # mirrored across y
    finally:
        rig.stop()
