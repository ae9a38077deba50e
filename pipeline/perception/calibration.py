"""Camera calibration: pinhole intrinsics, camera-to-base extrinsics and the rig file.

Frames and conventions used throughout `pipeline.perception`:
- the base frame is the robot base, which is MuJoCo's world frame (the base sits at the origin);
- a camera frame follows OpenCV: x right, y down, z forward along the optical axis;
- an `Extrinsics` maps camera coordinates to base coordinates: p_base = R @ p_cam + t;
- pixel (u, v) is column u, row v, with integer coordinates at pixel centres (OpenCV).

A rig file (YAML, see `data/rigs/two_d435.yaml`) holds every camera's intrinsics and
extrinsics plus the workspace crop box; `RigCalibration.load` validates it and names the bad
field in its error, `RigCalibration.save` writes it atomically.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import yaml

# RealSense D435 depth field of view (public datasheet): 87 x 58 degrees.
D435_DEPTH_HFOV_DEG = 87.0
D435_DEPTH_VFOV_DEG = 58.0

RIG_FILE_VERSION = 1
# data/ beside the package's repository root: pipeline/perception/calibration.py -> repo/data.
DATA_DIR = Path(__file__).resolve().parents[2] / "data"
DEFAULT_RIG_PATH = DATA_DIR / "rigs" / "two_d435.yaml"

# Rotation matrices loaded from files are re-orthonormalised when they are this close to SO(3);
# further off they are rejected (a typo, not rounding).
_ROTATION_TOLERANCE = 1e-4


class RigFileError(ValueError):
    """A rig file or dict that cannot be used; the message names the source and the bad field."""


# ----- intrinsics ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an undistorted image of `width` x `height` pixels."""

    width: int
    height: int
    fx: float  # focal lengths in pixels
    fy: float
    cx: float  # principal point in pixels (pixel centres at integers)
    cy: float

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"Intrinsics.{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
                raise ValueError(f"Intrinsics.{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"Intrinsics.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Intrinsics focal lengths must be positive, got {self.fx}, {self.fy}")

    @classmethod
    def d435(
        cls,
        width: int = 640,
        height: int = 480,
        hfov_deg: float = D435_DEPTH_HFOV_DEG,
        vfov_deg: float = D435_DEPTH_VFOV_DEG,
    ) -> Intrinsics:
        """A D435 depth stream spanning the datasheet FOV at `width` x `height`, centred.

        Each focal length comes from its own FOV, so the image covers exactly 87 x 58 degrees
        at any resolution (pixels are not square at 4:3); a real camera's CameraInfo K replaces
        these nominal values.
        """
        if not (0 < hfov_deg < 180 and 0 < vfov_deg < 180):
            raise ValueError(f"FOV must be in (0, 180) degrees, got {hfov_deg} x {vfov_deg}")
        fx = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        fy = (height / 2) / math.tan(math.radians(vfov_deg) / 2)
        return cls(width, height, fx, fy, (width - 1) / 2, (height - 1) / 2)

    @classmethod
    def from_matrix(cls, K: np.ndarray | Sequence[float], width: int, height: int) -> Intrinsics:
        """From a 3x3 camera matrix (or its 9 row-major entries, as in CameraInfo.k)."""
        K = np.asarray(K, dtype=float).reshape(-1)
        if K.size != 9:
            raise ValueError(f"camera matrix K needs 9 entries, got {K.size}")
        return cls(width, height, K[0], K[4], K[2], K[5])

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def resolution(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera resampled to `width` x `height` (pixel centres kept consistent)."""
        sx, sy = width / self.width, height / self.height
        # A pixel centre u maps to (u + 0.5) * s - 0.5: the image edges stay at the edges.
        return Intrinsics(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
        )

    def pixel_rays(self) -> np.ndarray:
        """(H * W, 3) float64 rays ((u - cx) / fx, (v - cy) / fy, 1), row-major (index v*W+u).

        A pixel's point at z-depth d is d * ray, in the camera frame.
        """
        u = (np.arange(self.width, dtype=float) - self.cx) / self.fx
        v = (np.arange(self.height, dtype=float) - self.cy) / self.fy
        rays = np.empty((self.height, self.width, 3))
        rays[..., 0] = u[None, :]
        rays[..., 1] = v[:, None]
        rays[..., 2] = 1.0
        return rays.reshape(-1, 3)

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates (u, v) of (N, 3) camera-frame points (z > 0 expected)."""
        points = _as_points(points, "points")
        z = points[:, 2]
        return np.stack(
            [self.fx * points[:, 0] / z + self.cx, self.fy * points[:, 1] / z + self.cy], 1
        )


# ----- extrinsics ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Extrinsics:
    """A rigid transform as a (4, 4) matrix; as camera extrinsics it maps camera -> base."""

    matrix: np.ndarray

    def __post_init__(self) -> None:
        T = np.array(self.matrix, dtype=float)  # a private copy
        if T.shape != (4, 4):
            raise ValueError(f"Extrinsics.matrix must be 4x4, got shape {T.shape}")
        if not np.all(np.isfinite(T)):
            raise ValueError("Extrinsics.matrix must be finite")
        if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
            raise ValueError(f"Extrinsics.matrix last row must be [0, 0, 0, 1], got {T[3]}")
        T[:3, :3] = _orthonormal(T[:3, :3])
        T[3] = [0.0, 0.0, 0.0, 1.0]
        T.flags.writeable = False
        object.__setattr__(self, "matrix", T)

    @classmethod
    def identity(cls) -> Extrinsics:
        """The identity transform."""
        return cls(np.eye(4))

    @classmethod
    def from_rotation_translation(
        cls, rotation: np.ndarray, translation: np.ndarray | Sequence[float]
    ) -> Extrinsics:
        """From a (3, 3) rotation and a (3,) translation."""
        T = np.eye(4)
        T[:3, :3] = np.asarray(rotation, dtype=float)
        T[:3, 3] = np.asarray(translation, dtype=float).reshape(3)
        return cls(T)

    @classmethod
    def look_at(
        cls,
        eye: Sequence[float] | np.ndarray,
        target: Sequence[float] | np.ndarray,
        up: Sequence[float] | np.ndarray = (0.0, 0.0, 1.0),
    ) -> Extrinsics:
        """A camera at `eye` (base frame, m) whose optical axis (+z) points at `target`.

        The image's up (-y) leans towards `up`; x is right in the image (OpenCV convention).
        """
        eye = np.asarray(eye, dtype=float).reshape(3)
        forward = np.asarray(target, dtype=float).reshape(3) - eye
        if np.linalg.norm(forward) < 1e-9:
            raise ValueError(f"look_at: eye and target coincide at {eye}")
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, np.asarray(up, dtype=float).reshape(3))
        if np.linalg.norm(right) < 1e-9:
            raise ValueError(f"look_at: viewing direction {forward} is parallel to up {up}")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return cls.from_rotation_translation(np.stack([right, down, forward], axis=1), eye)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) rotation; its columns are the camera axes in the base frame."""
        return self.matrix[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        """(3,) translation: the camera centre in the base frame."""
        return self.matrix[:3, 3]

    def compose(self, other: Extrinsics) -> Extrinsics:
        """self then other: if self maps B -> A and other maps C -> B, the result maps C -> A."""
        return Extrinsics(self.matrix @ other.matrix)

    def __matmul__(self, other: Extrinsics) -> Extrinsics:
        return self.compose(other)

    def inverse(self) -> Extrinsics:
        """The inverse transform (base -> camera for camera extrinsics)."""
        R, t = self.rotation, self.translation
        return Extrinsics.from_rotation_translation(R.T, -R.T @ t)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points mapped by the transform, in the input's float dtype."""
        points = _as_points(points, "points")
        out = rotate(points, self.rotation)
        out += self.translation.astype(points.dtype)
        return out

    def allclose(self, other: Extrinsics, atol: float = 1e-9) -> bool:
        """Whether the two matrices agree entry-wise within `atol`."""
        return bool(np.allclose(self.matrix, other.matrix, atol=atol, rtol=0.0))

    def __repr__(self) -> str:
        return f"Extrinsics(translation={self.translation.round(4).tolist()})"


# ----- cameras and rigs ---------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """One camera: a unique name, its intrinsics and its camera-to-base extrinsics."""

    name: str
    intrinsics: Intrinsics
    extrinsics: Extrinsics

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(
                f"CameraCalibration.name must be a non-empty string, got {self.name!r}"
            )
        if not isinstance(self.intrinsics, Intrinsics):
            raise TypeError(f"intrinsics must be Intrinsics, got {type(self.intrinsics).__name__}")
        if not isinstance(self.extrinsics, Extrinsics):
            raise TypeError(f"extrinsics must be Extrinsics, got {type(self.extrinsics).__name__}")


@dataclass(frozen=True, eq=False)
class RigCalibration:
    """The cameras of a rig and the workspace crop box (base frame, metres, inclusive)."""

    cameras: tuple[CameraCalibration, ...]
    workspace_min: np.ndarray  # (3,) x, y, z lower corner
    workspace_max: np.ndarray  # (3,) upper corner

    def __post_init__(self) -> None:
        cams = tuple(self.cameras)
        if not cams:
            raise ValueError("RigCalibration needs at least one camera")
        names = [c.name for c in cams]
        if len(set(names)) != len(names):
            raise ValueError(f"RigCalibration camera names must be unique, got {names}")
        lo = np.array(self.workspace_min, dtype=float).reshape(-1)
        hi = np.array(self.workspace_max, dtype=float).reshape(-1)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError(f"workspace bounds must have 3 entries, got {lo.size} and {hi.size}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(f"workspace needs finite min < max per axis, got {lo} and {hi}")
        lo.flags.writeable = hi.flags.writeable = False
        object.__setattr__(self, "cameras", cams)
        object.__setattr__(self, "workspace_min", lo)
        object.__setattr__(self, "workspace_max", hi)

    @property
    def names(self) -> tuple[str, ...]:
        """Camera names in rig order."""
        return tuple(c.name for c in self.cameras)

    def camera(self, name: str) -> CameraCalibration:
        """The camera called `name`, or a KeyError listing the rig's cameras."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r} in the rig; cameras: {', '.join(self.names)}")

    # ----- files ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain-data form, as written to YAML (extrinsics as full 4x4 matrices)."""
        return {
            "version": RIG_FILE_VERSION,
            "workspace": {
                "min": [float(v) for v in self.workspace_min],
                "max": [float(v) for v in self.workspace_max],
            },
            "cameras": [
                {
                    "name": c.name,
                    "intrinsics": {
                        "width": c.intrinsics.width,
                        "height": c.intrinsics.height,
                        "fx": c.intrinsics.fx,
                        "fy": c.intrinsics.fy,
                        "cx": c.intrinsics.cx,
                        "cy": c.intrinsics.cy,
                    },
                    "extrinsics": {
                        "matrix": [[float(v) for v in row] for row in c.extrinsics.matrix]
                    },
                }
                for c in self.cameras
            ],
        }

    @classmethod
    def from_dict(cls, data: Any, source: str = "<dict>") -> RigCalibration:
        """Validate and build a rig from `to_dict`'s form; errors name `source` and the field.

        Extrinsics are either `matrix` (4x4 camera-to-base) or `look_at` (eye, target and
        optional up, as in `Extrinsics.look_at`).
        """
        r = _Reader(source)
        r.mapping(data, "")
        r.keys(data, "", required={"version", "workspace", "cameras"})
        if data["version"] != RIG_FILE_VERSION:
            r.fail("version", f"must be {RIG_FILE_VERSION}, got {data['version']!r}")
        ws = data["workspace"]
        r.mapping(ws, "workspace")
        r.keys(ws, "workspace", required={"min", "max"})
        lo = r.vector(ws["min"], "workspace.min", 3)
        hi = r.vector(ws["max"], "workspace.max", 3)
        bad = [a for a, lo_a, hi_a in zip("xyz", lo, hi, strict=True) if not lo_a < hi_a]
        if bad:
            r.fail("workspace", f"min must be below max on every axis; not on {', '.join(bad)}")
        cams = data["cameras"]
        if not isinstance(cams, list) or not cams:
            r.fail("cameras", "must be a non-empty list")
        cameras = [r.camera(c, f"cameras[{i}]") for i, c in enumerate(cams)]
        names = [c.name for c in cameras]
        for i, name in enumerate(names):
            if name in names[:i]:
                r.fail(f"cameras[{i}].name", f"duplicate camera name {name!r}")
        return cls(tuple(cameras), lo, hi)

    @classmethod
    def load(cls, path: str | Path) -> RigCalibration:
        """Read and validate a rig YAML file; RigFileError names the file and the bad field."""
        path = Path(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise RigFileError(f"rig file {path} does not exist") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise RigFileError(f"rig file {path} is not valid YAML: {e}") from None
        return cls.from_dict(data, source=str(path))

    def save(self, path: str | Path) -> Path:
        """Write the rig as YAML atomically (temporary file in the same folder, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = (
            "# Camera rig: intrinsics (pixels), camera-to-base extrinsics (OpenCV camera axes:\n"
            "# x right, y down, z forward) and the workspace crop box (base frame, metres).\n"
            + yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)
        )
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a calibration is an ordinary file
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path


# ----- the default rig ----------------------------------------------------------------------
# Two D435s in front of the robot (x > 0), left and right of the workspace, outside the arm's
# 0.7 m reach, looking down at the shelf / bin. Checked numerically on singulation and retrieval:
# from the suggested (1.25, +-0.5, 0.6) the shelf's back wall hides the books completely; from
# here both cameras see the target object in every task (tests/perception/test_sim_camera.py).
DEFAULT_EYES = {"front_left": (0.45, 0.55, 0.75), "front_right": (0.45, -0.55, 0.75)}
DEFAULT_LOOK_AT = (0.6, 0.0, 0.15)
# The crop box covers the hand workspace (x 0.3-0.9, y +-0.4, z 0-0.5) with 5 cm to spare,
# except at the bottom: it starts 5 cm above the floor. The floor is background, and its noisy
# points (DepthNoise: sigma about 1 cm at 1 m) reach 3 cm above it at 640x480; farthest point
# sampling favours such isolated points. Nothing the tasks manipulate is visible below 5 cm (the
# shelf top is at 10 cm; the cube shows only its top, at 8 cm, over the bin's 11 cm walls).
DEFAULT_WORKSPACE = ((0.25, -0.45, 0.05), (0.95, 0.45, 0.55))


def builtin_default_rig() -> RigCalibration:
    """The default two-D435 rig as built in code; `data/rigs/two_d435.yaml` holds the same."""
    intr = Intrinsics.d435(640, 480)
    cams = tuple(
        CameraCalibration(name, intr, Extrinsics.look_at(eye, DEFAULT_LOOK_AT))
        for name, eye in DEFAULT_EYES.items()
    )
    return RigCalibration(cams, *DEFAULT_WORKSPACE)


def default_rig(path: str | Path | None = None) -> RigCalibration:
    """The rig at `path` (default: data/rigs/two_d435.yaml), or the built-in one if it is absent."""
    path = DEFAULT_RIG_PATH if path is None else Path(path)
    if not path.exists():
        return builtin_default_rig()
    return RigCalibration.load(path)


# ----- helpers ------------------------------------------------------------------------------
def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.floating):
        points = points.astype(float)
    return points


def rotate(vectors: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N, 3) rows of `vectors` rotated by (3, 3) R (R @ v per row), in their float dtype.

    Element-wise on purpose: a BLAS matmul here wakes OpenBLAS's worker threads, which then
    spin and, on the 2-core machines, measured 50-100 ms slower ray casts and matmuls.
    """
    R = np.asarray(R, dtype=vectors.dtype)
    out = np.empty_like(vectors)
    for i in range(3):
        col = vectors[:, 0] * R[i, 0]
        col += vectors[:, 1] * R[i, 1]
        col += vectors[:, 2] * R[i, 2]
        out[:, i] = col
    return out


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """The nearest rotation to R; ValueError if R is not a rotation up to rounding."""
    if not np.allclose(R.T @ R, np.eye(3), atol=_ROTATION_TOLERANCE) or np.linalg.det(R) <= 0:
        raise ValueError(f"rotation part is not a proper rotation matrix:\n{R}")
    u, _, vt = np.linalg.svd(R)
    return u @ vt


class _Reader:
    """Field checks for `RigCalibration.from_dict`, raising RigFileError with the field's path."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, field: str, message: str) -> NoReturn:
        where = f"{self.source}: {field}" if field else self.source
        raise RigFileError(f"{where} {message}")

    def mapping(self, value: Any, field: str) -> None:
        if not isinstance(value, Mapping):
            self.fail(field or "top level", f"must be a mapping, got {type(value).__name__}")

    def keys(self, value: Mapping, field: str, required: set[str], optional=frozenset()) -> None:
        prefix = f"{field}." if field else ""
        missing = sorted(required - set(value))
        if missing:
            self.fail(f"{prefix}{missing[0]}", "is missing")
        unknown = sorted(set(value) - required - set(optional))
        if unknown:
            self.fail(f"{prefix}{unknown[0]}", "is not a known field (typo?)")

    def number(self, value: Any, field: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(field, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            self.fail(field, f"must be finite, got {value!r}")
        return float(value)

    def vector(self, value: Any, field: str, n: int) -> np.ndarray:
        if not isinstance(value, list) or len(value) != n:
            self.fail(field, f"must be a list of {n} numbers, got {value!r}")
        return np.array([self.number(v, f"{field}[{i}]") for i, v in enumerate(value)])

    def camera(self, value: Any, field: str) -> CameraCalibration:
        self.mapping(value, field)
        self.keys(value, field, required={"name", "intrinsics", "extrinsics"})
        name = value["name"]
        if not isinstance(name, str) or not name:
            self.fail(f"{field}.name", f"must be a non-empty string, got {name!r}")
        return CameraCalibration(
            name,
            self.intrinsics(value["intrinsics"], f"{field}.intrinsics"),
            self.extrinsics(value["extrinsics"], f"{field}.extrinsics"),
        )

    def intrinsics(self, value: Any, field: str) -> Intrinsics:
        self.mapping(value, field)
        self.keys(value, field, required={"width", "height", "fx", "fy", "cx", "cy"})
        size = {}
        for k in ("width", "height"):
            v = value[k]
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                self.fail(f"{field}.{k}", f"must be a positive integer, got {v!r}")
            size[k] = v
        nums = {k: self.number(value[k], f"{field}.{k}") for k in ("fx", "fy", "cx", "cy")}
        for k in ("fx", "fy"):
            if nums[k] <= 0:
                self.fail(f"{field}.{k}", f"must be positive, got {nums[k]}")
        return Intrinsics(size["width"], size["height"], **nums)

    def extrinsics(self, value: Any, field: str) -> Extrinsics:
        self.mapping(value, field)
        if ("matrix" in value) == ("look_at" in value):
            self.fail(field, "needs exactly one of 'matrix' (4x4) or 'look_at' (eye, target, up)")
        if "matrix" in value:
            self.keys(value, field, required={"matrix"})
            rows = value["matrix"]
            if not isinstance(rows, list) or len(rows) != 4:
                self.fail(f"{field}.matrix", "must be a list of 4 rows of 4 numbers")
            T = np.stack(
                [self.vector(row, f"{field}.matrix[{i}]", 4) for i, row in enumerate(rows)]
            )
            try:
                return Extrinsics(T)
            except ValueError as e:
                self.fail(f"{field}.matrix", f"is not a rigid transform: {e}")
        self.keys(value, field, required={"look_at"})
        la = value["look_at"]
        sub = f"{field}.look_at"
        self.mapping(la, sub)
        self.keys(la, sub, required={"eye", "target"}, optional={"up"})
        eye = self.vector(la["eye"], f"{sub}.eye", 3)
        target = self.vector(la["target"], f"{sub}.target", 3)
        up = self.vector(la.get("up", [0.0, 0.0, 1.0]), f"{sub}.up", 3)
        try:
            return Extrinsics.look_at(eye, target, up)
        except ValueError as e:
            self.fail(sub, str(e))
