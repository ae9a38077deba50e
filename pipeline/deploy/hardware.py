"""Hardware adapters behind the deploy interfaces: xArm7 arm, LEAP hand, RealSense cameras.

NOT YET RUN ON HARDWARE. Written from the vendors' documented Python APIs and tested only
against fake SDK objects (tests/deploy/test_hardware.py). Before the first real run, check on
the bench, robot e-stop in hand: joint zero offsets and directions (our MuJoCo arm follows the
xArm7 manual's modified D-H table; the LEAP hand's joint 0 is the flat hand at 180 deg), the
Dynamixel ids and their order, and that the camera intrinsics match the rig file.

- `XArmArm`: `xarm.wrapper.XArmAPI` in servo mode (mode 1): `set_servo_angle_j` streams joint
  targets, `get_servo_angle` reads joints, radians throughout (`is_radian=True`).
- `LeapHand`: 16 Dynamixel XC330/XL330 servos through `dynamixel_sdk` (protocol 2.0) in
  current-based position mode, sync write of goal positions, sync read of present positions.
- `RealSenseCamera`: a `pyrealsense2` pipeline streaming z16 depth in its own thread, frames
  converted to metres and stamped in this process's monotonic clock.

The SDKs are imported when an adapter connects, so the package works without them; a missing
SDK raises `HardwareSdkError` saying what to install.
"""

from __future__ import annotations

import importlib
import math
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from pipeline.deploy.robot import (
    ARM_DIM,
    JOINT_DIM,
    ArmHandRobot,
    BimanualRobot,
    JointDriver,
    JointState,
)
from pipeline.deploy.safety import SafetyConfig
from pipeline.perception.calibration import CameraCalibration, default_rig
from pipeline.perception.cameras import Camera, Frame
from pipeline.perception.masks import ColorMask
from pipeline.sim.tasks.bimanual import BimanualTask
from pipeline.sim.tasks.hand_arm import HandArmTask

HAND_DIM = JOINT_DIM - ARM_DIM

INSTALL_HINTS = {
    "xarm.wrapper": "the xArm SDK: pip install xarm-python-sdk",
    "dynamixel_sdk": "the Dynamixel SDK: pip install dynamixel-sdk",
    "pyrealsense2": "the RealSense SDK: pip install pyrealsense2",
}


class HardwareSdkError(ImportError):
    """A vendor SDK an adapter needs is not installed."""


class HardwareError(RuntimeError):
    """A device refused a command or returned an error code."""


def import_sdk(name: str) -> ModuleType:
    """Import a vendor SDK module, or raise HardwareSdkError with the install command."""
    try:
        return importlib.import_module(name)
    except ImportError as e:
        hint = INSTALL_HINTS.get(name, name)
        raise HardwareSdkError(f"module {name!r} is missing; install {hint}") from e


# ----- configs --------------------------------------------------------------------------------


@dataclass(frozen=True)
class XArmConfig:
    """The xArm7 controller."""

    ip: str = "192.168.1.185"  # the controller box's address (the SDK's examples use this)
    servo_mode: int = 1  # servo motion mode: set_servo_angle_j executes only the last target
    # The mounted hand as payload (kg; centre of mass in mm, flange frame), sent with
    # `set_tcp_load` on connect so that the controller's gravity compensation carries it.
    # None: the simulated LEAP hand's (`pipeline.sim.robot.hand_payload`, zero pose); set both
    # when your mount adds mass (adapter plate, cables).
    payload_kg: float | None = None
    payload_com_mm: tuple[float, float, float] | None = None

    def payload(self, side: str = "right") -> tuple[float, list[float]]:
        """(mass kg, [x, y, z] mm) to send to the controller (`side`: the mounted hand's)."""
        if (self.payload_kg is None) != (self.payload_com_mm is None):
            raise ValueError("xarm: set payload_kg and payload_com_mm together, or neither")
        if self.payload_kg is not None and self.payload_com_mm is not None:
            if not 0.0 <= self.payload_kg <= 3.5:  # the xArm7's rated payload
                raise ValueError(f"xarm: payload_kg {self.payload_kg} outside 0..3.5 kg")
            return float(self.payload_kg), [float(v) for v in self.payload_com_mm]
        from pipeline.sim.robot import hand_payload

        mass, com = hand_payload(side=side)
        return mass, [float(v) * 1e3 for v in com]


@dataclass(frozen=True)
class LeapHandConfig:
    """The LEAP hand's Dynamixel bus."""

    port: str = "/dev/ttyUSB0"
    baudrate: int = 4_000_000  # LEAP's U2D2 setting
    ids: tuple[int, ...] = tuple(range(16))  # motor id of each hand joint, in LEAP order
    zero_offset_rad: float = math.pi  # LEAP: the flat hand (our 0 rad) reads 180 deg
    operating_mode: int = 5  # current-based position control (limits squeezing force)
    current_limit_ma: float = 350.0  # LEAP's recommended limit for XC330s

    def __post_init__(self) -> None:
        if len(self.ids) != HAND_DIM or len(set(self.ids)) != HAND_DIM:
            raise ValueError(f"the LEAP hand needs {HAND_DIM} distinct motor ids, got {self.ids}")


@dataclass(frozen=True)
class RealSenseConfig:
    """One RealSense depth camera; `name` must match a camera of the rig calibration."""

    name: str
    serial: str
    width: int = 640
    height: int = 480
    fps: int = 30
    color: bool = True  # also stream colour, registered to depth (colour target masks)
    # s subtracted from the arrival time when the device gives no host-clock timestamp.
    fallback_latency_s: float = 0.03


@dataclass(frozen=True)
class HardwareConfig:
    """Which devices make up the real rig."""

    xarm: XArmConfig = field(default_factory=XArmConfig)
    hand: LeapHandConfig = field(default_factory=LeapHandConfig)
    cameras: tuple[RealSenseConfig, ...] = ()
    rig: Path | None = None  # rig calibration file; None: data/rigs/two_d435.yaml
    # The second robot of a two-robot task (`left: {xarm: {...}, hand: {...}}`): the left
    # LEAP hand on its own xArm; `xarm` and `hand` above are then the right robot.
    left: tuple[XArmConfig, LeapHandConfig] | None = None
    # The target's colour box for `perception.ColorMask` (OpenCV HSV), the real rig's mask.
    mask_hsv_low: tuple[int, int, int] = (0, 120, 70)
    mask_hsv_high: tuple[int, int, int] = (10, 255, 255)

    @staticmethod
    def from_yaml(path: Path) -> HardwareConfig:
        """Read `xarm: {ip}`, `hand: {port, ids, ...}`, `cameras: [{name, serial}, ...]`."""
        import yaml

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"hardware file {path} not found")
        try:
            raw = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ValueError(f"{path} is not valid YAML: {str(e).splitlines()[0]}") from None
        if not isinstance(raw, dict):
            raise ValueError(f"{path}: expected a mapping of xarm, hand, cameras")
        try:
            return HardwareConfig._from_dict(raw, path)
        except TypeError as e:  # an unknown field in one of the sections
            raise ValueError(f"{path}: {e}") from None

    @staticmethod
    def _from_dict(raw: dict, path: Path) -> HardwareConfig:
        known = {"xarm", "hand", "cameras", "rig", "mask_hsv_low", "mask_hsv_high", "left"}
        unknown = set(raw) - known
        if unknown:
            raise ValueError(f"{path}: unknown keys {sorted(unknown)}; known: {sorted(known)}")

        def hand_cfg(raw_hand) -> LeapHandConfig:
            hand = dict(raw_hand or {})
            if "ids" in hand:
                hand["ids"] = tuple(hand["ids"])
            return LeapHandConfig(**hand)

        left = raw.get("left")
        if left is not None:
            if not isinstance(left, dict) or set(left) - {"xarm", "hand"}:
                raise ValueError(f"{path}: 'left' holds the second robot's 'xarm' and 'hand'")
            left = (XArmConfig(**(left.get("xarm") or {})), hand_cfg(left.get("hand")))
        cams = tuple(RealSenseConfig(**c) for c in raw.get("cameras") or ())
        if not cams:
            raise ValueError(f"{path}: list the RealSense cameras under 'cameras'")
        return HardwareConfig(
            xarm=XArmConfig(**(raw.get("xarm") or {})),
            hand=hand_cfg(raw.get("hand")),
            left=left,
            cameras=cams,
            rig=None if raw.get("rig") is None else Path(raw["rig"]),
            mask_hsv_low=tuple(raw.get("mask_hsv_low", (0, 120, 70))),
            mask_hsv_high=tuple(raw.get("mask_hsv_high", (10, 255, 255))),
        )


# ----- xArm -----------------------------------------------------------------------------------


class XArmArm:
    """The xArm7's 7 joints over the xArm Python SDK (servo mode, radians)."""

    def __init__(self, cfg: XArmConfig, sdk: ModuleType | None = None, hand_side: str = "right"):
        self.cfg = cfg
        self._sdk = sdk
        self.hand_side = hand_side  # the mounted LEAP hand (its payload)
        self.api: Any = None

    def _check(self, code: int, what: str) -> None:
        if code != 0:
            raise HardwareError(f"xArm {self.cfg.ip}: {what} returned code {code}")

    def connect(self) -> None:
        """Connect, clear errors, set the hand's payload, enable motion, servo mode, ready."""
        sdk = self._sdk or import_sdk("xarm.wrapper")
        self.api = api = sdk.XArmAPI(self.cfg.ip, is_radian=True)
        if not getattr(api, "connected", True):
            raise HardwareError(f"no xArm controller answers at {self.cfg.ip}")
        api.clean_error()
        mass, com_mm = self.cfg.payload(self.hand_side)
        self._check(api.set_tcp_load(mass, com_mm), "set_tcp_load")
        self._check(api.motion_enable(enable=True), "motion_enable")
        self._check(api.set_mode(self.cfg.servo_mode), "set_mode")
        self._check(api.set_state(0), "set_state(0)")

    def read(self) -> np.ndarray:
        """(7,) joint angles (rad)."""
        code, angles = self.api.get_servo_angle(is_radian=True)
        self._check(code, "get_servo_angle")
        q = np.asarray(angles, dtype=np.float64)[:ARM_DIM]
        if q.shape != (ARM_DIM,):
            raise HardwareError(f"xArm {self.cfg.ip} reported {len(angles)} joints, expected 7")
        return q

    def write(self, q: np.ndarray) -> None:
        """Stream (7,) joint targets (rad); the controller executes only the newest."""
        code = self.api.set_servo_angle_j([float(v) for v in q], is_radian=True)
        self._check(code, "set_servo_angle_j")

    def disconnect(self) -> None:
        """Stop motion (state 4) and close the connection."""
        if self.api is None:
            return
        try:
            self.api.set_state(4)
        finally:
            self.api.disconnect()
            self.api = None


# ----- LEAP hand ------------------------------------------------------------------------------

# Dynamixel X-series control table (protocol 2.0).
ADDR_OPERATING_MODE = 11
ADDR_CURRENT_LIMIT = 38
ADDR_TORQUE_ENABLE = 64
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_POSITION = 132
TICKS_PER_REV = 4096
CURRENT_UNIT_MA = 2.69  # mA per unit of the current registers (XC330 / XM series)


class LeapHand:
    """The LEAP hand's 16 Dynamixels: position targets in, positions out (rad, LEAP order)."""

    def __init__(self, cfg: LeapHandConfig, sdk: ModuleType | None = None):
        self.cfg = cfg
        self._sdk = sdk
        self.port: Any = None
        self.packet: Any = None
        self._writer: Any = None
        self._reader: Any = None
        self._sdk_mod: Any = None

    def _ok(self, result: tuple[int, ...], what: str, dxl_id: int | None = None) -> None:
        comm, err = result[-2], result[-1]
        sdk = self._sdk_mod
        if comm != sdk.COMM_SUCCESS:
            where = f" (motor {dxl_id})" if dxl_id is not None else ""
            raise HardwareError(f"LEAP hand {self.cfg.port}: {what}{where} failed: comm {comm}")
        if err != 0:
            raise HardwareError(f"LEAP hand {self.cfg.port}: {what} motor {dxl_id} error {err}")

    def connect(self) -> None:
        """Open the port; per motor: torque off, operating mode, current limit, torque on."""
        sdk = self._sdk_mod = self._sdk or import_sdk("dynamixel_sdk")
        cfg = self.cfg
        self.port = sdk.PortHandler(cfg.port)
        if not self.port.openPort():
            raise HardwareError(f"cannot open {cfg.port} (is the U2D2 plugged in? permissions?)")
        if not self.port.setBaudRate(cfg.baudrate):
            raise HardwareError(f"cannot set {cfg.port} to {cfg.baudrate} baud")
        self.packet = sdk.PacketHandler(2.0)
        limit = round(cfg.current_limit_ma / CURRENT_UNIT_MA)
        for i in cfg.ids:
            p, h = self.packet, self.port
            self._ok(p.write1ByteTxRx(h, i, ADDR_TORQUE_ENABLE, 0), "torque off", i)
            self._ok(p.write1ByteTxRx(h, i, ADDR_OPERATING_MODE, cfg.operating_mode), "mode", i)
            self._ok(p.write2ByteTxRx(h, i, ADDR_CURRENT_LIMIT, limit), "current limit", i)
            self._ok(p.write1ByteTxRx(h, i, ADDR_TORQUE_ENABLE, 1), "torque on", i)
        self._writer = sdk.GroupSyncWrite(self.port, self.packet, ADDR_GOAL_POSITION, 4)
        self._reader = sdk.GroupSyncRead(self.port, self.packet, ADDR_PRESENT_POSITION, 4)
        for i in cfg.ids:
            if not self._reader.addParam(i):
                raise HardwareError(f"LEAP hand: cannot add motor {i} to the sync read")

    def to_ticks(self, q: np.ndarray) -> np.ndarray:
        """(16,) rad -> (16,) int goal positions, clipped to one turn."""
        t = np.round((np.asarray(q) + self.cfg.zero_offset_rad) * TICKS_PER_REV / (2 * math.pi))
        return np.clip(t, 0, TICKS_PER_REV - 1).astype(np.int64)

    def to_rad(self, ticks: np.ndarray) -> np.ndarray:
        """(16,) present positions -> (16,) rad."""
        return np.asarray(ticks, dtype=np.float64) * (2 * math.pi / TICKS_PER_REV) - (
            self.cfg.zero_offset_rad
        )

    def read(self) -> np.ndarray:
        """(16,) joint positions (rad) in LEAP order."""
        sdk = self._sdk_mod
        comm = self._reader.txRxPacket()
        if comm != sdk.COMM_SUCCESS:
            raise HardwareError(f"LEAP hand {self.cfg.port}: sync read failed: comm {comm}")
        ticks = []
        for i in self.cfg.ids:
            if not self._reader.isAvailable(i, ADDR_PRESENT_POSITION, 4):
                raise HardwareError(f"LEAP hand: no position from motor {i}")
            raw = int(self._reader.getData(i, ADDR_PRESENT_POSITION, 4))
            ticks.append(raw - (1 << 32) if raw >= 1 << 31 else raw)  # int32 register
        return self.to_rad(np.array(ticks))

    def write(self, q: np.ndarray) -> None:
        """Sync-write (16,) position targets (rad)."""
        w = self._writer
        w.clearParam()
        for i, t in zip(self.cfg.ids, self.to_ticks(q), strict=True):
            if not w.addParam(i, list(int(t).to_bytes(4, "little", signed=True))):
                raise HardwareError(f"LEAP hand: cannot add motor {i} to the sync write")
        comm = w.txPacket()
        if comm != self._sdk_mod.COMM_SUCCESS:
            raise HardwareError(f"LEAP hand {self.cfg.port}: sync write failed: comm {comm}")

    def disconnect(self) -> None:
        """Torque off (the hand goes limp: release objects first) and close the port."""
        if self.port is None:
            return
        try:
            for i in self.cfg.ids:
                self.packet.write1ByteTxRx(self.port, i, ADDR_TORQUE_ENABLE, 0)
        finally:
            self.port.closePort()
            self.port = None


class HardwareJointDriver(JointDriver):
    """xArm7 + LEAP hand as one (23,) joint driver."""

    def __init__(self, arm: XArmArm, hand: LeapHand):
        self.arm, self.hand = arm, hand

    def connect(self) -> None:
        self.arm.connect()
        try:
            self.hand.connect()
        except BaseException:
            self.arm.disconnect()
            raise

    def disconnect(self) -> None:
        try:
            self.arm.disconnect()
        finally:
            self.hand.disconnect()

    def read(self) -> JointState:
        """Both devices read one after the other; stamped before the first read (older)."""
        t = time.monotonic()
        return JointState(np.concatenate([self.arm.read(), self.hand.read()]), t)

    def write(self, targets: np.ndarray) -> None:
        self.arm.write(targets[:ARM_DIM])
        self.hand.write(targets[ARM_DIM:])


# ----- RealSense ------------------------------------------------------------------------------


class RealSenseCamera(Camera):
    """A RealSense depth stream in its own thread, as `Frame`s in metres (monotonic stamps)."""

    def __init__(
        self, cfg: RealSenseConfig, calibration: CameraCalibration, sdk: ModuleType | None = None
    ):
        if calibration.name != cfg.name:
            raise ValueError(f"camera {cfg.name!r} got the calibration of {calibration.name!r}")
        intr = calibration.intrinsics
        if (cfg.width, cfg.height) != intr.resolution:
            raise ValueError(
                f"camera {cfg.name!r} streams {cfg.width}x{cfg.height} but is calibrated at "
                f"{intr.width}x{intr.height}"
            )
        self.cfg = cfg
        self._calibration = calibration
        self._sdk = sdk
        self._pipeline: Any = None
        self._align: Any = None
        self._scale = 0.001
        self._latest: Frame | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: str | None = None

    @property
    def calibration(self) -> CameraCalibration:
        return self._calibration

    def latest(self) -> Frame | None:
        return self._latest

    def start(self) -> None:
        """Start the device's depth stream and the thread that converts its frames."""
        rs = self._rs = self._sdk or import_sdk("pyrealsense2")
        cfg = self.cfg
        pipe = rs.pipeline()
        conf = rs.config()
        conf.enable_device(cfg.serial)
        conf.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        if cfg.color:
            conf.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.rgb8, cfg.fps)
            self._align = rs.align(rs.stream.depth)  # colour resampled onto the depth pixels
        profile = pipe.start(conf)
        self._scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        got = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        want = self._calibration.intrinsics
        if not np.allclose(
            [got.fx, got.fy, got.ppx, got.ppy], [want.fx, want.fy, want.cx, want.cy], rtol=0.02
        ):
            warnings.warn(
                f"camera {cfg.name!r} ({cfg.serial}) reports fx {got.fx:.1f} fy {got.fy:.1f} "
                f"cx {got.ppx:.1f} cy {got.ppy:.1f}, the rig file says {want}; recalibrate",
                stacklevel=2,
            )
        self._pipeline = pipe
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"realsense-{cfg.name}", daemon=True)
        self._thread.start()

    def _stamp(self, frame: Any) -> float:
        rs = self._rs
        domain = frame.get_frame_timestamp_domain()
        now_mono, now_wall = time.monotonic(), time.time()
        if domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
            # Host-clock milliseconds: map into the monotonic clock the loop ticks on.
            return now_mono - (now_wall - frame.get_timestamp() * 1e-3)
        return now_mono - self.cfg.fallback_latency_s

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                frames = self._pipeline.wait_for_frames(1000)
            except RuntimeError as e:  # a timeout: the loop sees the camera go stale
                self.error = str(e)
                continue
            if self._align is not None:
                frames = self._align.process(frames)
            depth = frames.get_depth_frame()
            if not depth:
                continue
            raw = np.asanyarray(depth.get_data())
            metres = raw.astype(np.float32) * np.float32(self._scale)
            rgb = None
            if self._align is not None:
                color = frames.get_color_frame()
                rgb = np.ascontiguousarray(np.asanyarray(color.get_data())) if color else None
            self._latest = Frame(
                depth=metres, timestamp=self._stamp(depth), camera=self.name, rgb=rgb
            )
            self._announce()

    def stop(self) -> None:
        """Stop the thread and the stream (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._pipeline is not None:
            self._pipeline.stop()
            self._pipeline = None


# ----- the real rig ---------------------------------------------------------------------------


class HardwareRig:
    """The xArm + LEAP robot and the RealSense cameras, started and stopped together."""

    def __init__(
        self,
        cfg: HardwareConfig,
        task: HandArmTask | BimanualTask,
        safety: SafetyConfig | None = None,
        sdks: dict[str, ModuleType] | None = None,
    ):
        """sdks: module name -> SDK module to use instead of importing it (tests' fakes)."""
        sdks = sdks or {}
        self.calibration = default_rig(cfg.rig)
        names = set(self.calibration.names)
        unknown = [c.name for c in cfg.cameras if c.name not in names]
        if unknown:
            raise ValueError(f"cameras {unknown} are not in the rig file (it has {sorted(names)})")
        self.cameras = [
            RealSenseCamera(c, self.calibration.camera(c.name), sdks.get("pyrealsense2"))
            for c in cfg.cameras
        ]

        def driver(arm: XArmConfig, hand: LeapHandConfig, side: str) -> HardwareJointDriver:
            return HardwareJointDriver(
                XArmArm(arm, sdks.get("xarm.wrapper"), hand_side=side),
                LeapHand(hand, sdks.get("dynamixel_sdk")),
            )

        self.robot: ArmHandRobot | BimanualRobot
        if isinstance(task, BimanualTask):
            if cfg.left is None:
                raise ValueError(
                    f"{task.name!r} needs two robots: describe the left one under 'left' "
                    "(its 'xarm' and 'hand') in the hardware file"
                )
            self.robot = BimanualRobot(
                ArmHandRobot(driver(cfg.xarm, cfg.hand, "right"), task.arm_view("r"), safety),
                ArmHandRobot(driver(*cfg.left, "left"), task.arm_view("l"), safety),
            )
        else:
            self.robot = ArmHandRobot(driver(cfg.xarm, cfg.hand, "right"), task, safety)
        self.mask = ColorMask(cfg.mask_hsv_low, cfg.mask_hsv_high)

    def outcome(self) -> None:
        """The real world reports no task success."""
        return None

    def start(self) -> None:
        """Connect the robot (it holds where it is), then start the camera streams."""
        self.robot.connect()
        try:
            for cam in self.cameras:
                cam.start()
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        """Hold and disconnect the robot, stop the cameras (idempotent)."""
        try:
            self.robot.disconnect()
        finally:
            for cam in self.cameras:
                cam.stop()

    def __enter__(self) -> HardwareRig:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
