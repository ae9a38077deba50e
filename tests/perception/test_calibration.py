"""Intrinsics, extrinsics (compose, inverse, look_at) and the rig YAML file."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import copy
import math

import numpy as np
import pytest
import yaml

from pipeline.perception import (
    DEFAULT_RIG_PATH,
    CameraCalibration,
    Extrinsics,
    Intrinsics,
    RigCalibration,
    RigFileError,
    builtin_default_rig,
    default_rig,
)
from pipeline.perception.cameras import _rotvec_to_matrix


def random_transform(rng: np.random.Generator) -> Extrinsics:
    R = _rotvec_to_matrix(rng.normal(size=3))
    return Extrinsics.from_rotation_translation(R, rng.normal(size=3))


# ----- intrinsics -------------------------------------------------------------------------
def test_d435_intrinsics_span_the_datasheet_fov():
    intr = Intrinsics.d435(640, 480)
    # The outer edges of the outermost pixels lie at u = -0.5 and u = W - 0.5.
    hfov = math.degrees(2 * math.atan((intr.width - 0.5 - intr.cx) / intr.fx))
    vfov = math.degrees(2 * math.atan((intr.height - 0.5 - intr.cy) / intr.fy))
    assert hfov == pytest.approx(87.0)
    assert vfov == pytest.approx(58.0)
    assert (intr.cx, intr.cy) == (319.5, 239.5)


def test_scaled_intrinsics_keep_the_geometry():
    full = Intrinsics.d435(640, 480)
    small = full.scaled(160, 120)
    assert small.resolution == (160, 120)
    p = np.array([[0.1, -0.05, 1.0], [-0.3, 0.2, 0.8]])
    uv_full, uv_small = full.project(p), small.project(p)
    # A pixel centre u of the big image is at (u + 0.5) / 4 - 0.5 in the small one.
    np.testing.assert_allclose(uv_small, (uv_full + 0.5) / 4 - 0.5, atol=1e-9)
    assert small.scaled(640, 480) == full


def test_pixel_rays_are_row_major_and_backproject_through_project():
    intr = Intrinsics(8, 6, 5.0, 4.0, 3.2, 2.7)
    rays = intr.pixel_rays()
    assert rays.shape == (48, 3)
    uv = intr.project(rays * 2.0)
    v, u = np.divmod(np.arange(48), 8)
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(width=0), "width"),
        (dict(height=2.5), "height"),
        (dict(fx=-1.0), "focal"),
        (dict(cy=float("nan")), "cy"),
    ],
)
def test_intrinsics_reject_bad_values(kwargs, field):
    args = dict(width=4, height=3, fx=2.0, fy=2.0, cx=1.5, cy=1.0) | kwargs
    with pytest.raises(ValueError, match=field):
        Intrinsics(**args)


# ----- extrinsics -------------------------------------------------------------------------
def test_compose_and_inverse_are_consistent():
    rng = np.random.default_rng(0)
    a, b = random_transform(rng), random_transform(rng)
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-12)
    np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, atol=1e-12)
    assert a.compose(a.inverse()).allclose(Extrinsics.identity(), atol=1e-12)
    assert (a @ b).inverse().allclose(b.inverse() @ a.inverse(), atol=1e-12)


def test_extrinsics_reject_what_is_not_a_rigid_transform():
    with pytest.raises(ValueError, match="4x4"):
        Extrinsics(np.eye(3))
    shear = np.eye(4)
    shear[0, 1] = 0.3
    with pytest.raises(ValueError, match="rotation"):
        Extrinsics(shear)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="rotation"):
        Extrinsics(mirror)
    bottom = np.eye(4)
    bottom[3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        Extrinsics(bottom)


def test_extrinsics_are_immutable_copies():
    m = np.eye(4)
    e = Extrinsics(m)
    m[0, 3] = 5.0
    assert e.translation[0] == 0.0
    with pytest.raises(ValueError):
        e.matrix[0, 3] = 1.0


@pytest.mark.parametrize(
    "eye, target",
    [
        ((1.25, 0.5, 0.6), (0.6, 0.0, 0.1)),
        ((0.45, -0.55, 0.75), (0.6, 0.0, 0.15)),
        ((0, 0, 0), (1, 0, 0)),
    ],
)
def test_look_at_points_the_optical_axis_at_the_target(eye, target):
    e = Extrinsics.look_at(eye, target)
    R = e.rotation
    direction = np.subtract(target, eye) / np.linalg.norm(np.subtract(target, eye))
    np.testing.assert_allclose(R[:, 2], direction, atol=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # The target sits on the optical axis, in front of the camera.
    p = e.inverse().apply(np.array([target], dtype=float))[0]
    np.testing.assert_allclose(p[:2], 0.0, atol=1e-12)
    assert p[2] == pytest.approx(np.linalg.norm(np.subtract(target, eye)))
    # OpenCV: image x is horizontal, image y (down) points away from world up.
    assert abs(R[2, 0]) < 1e-12
    assert R[2, 1] < 0


def test_look_at_rejects_degenerate_views():
    with pytest.raises(ValueError, match="parallel"):
        Extrinsics.look_at((0, 0, 1), (0, 0, 0))
    with pytest.raises(ValueError, match="coincide"):
        Extrinsics.look_at((1, 1, 1), (1, 1, 1))


# ----- rig files --------------------------------------------------------------------------
def assert_same_rig(a: RigCalibration, b: RigCalibration) -> None:
    assert a.names == b.names
    np.testing.assert_allclose(a.workspace_min, b.workspace_min)
    np.testing.assert_allclose(a.workspace_max, b.workspace_max)
    for ca, cb in zip(a.cameras, b.cameras, strict=True):
        assert ca.intrinsics == cb.intrinsics
        assert ca.extrinsics.allclose(cb.extrinsics, atol=1e-12)


def test_rig_yaml_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    rig = RigCalibration(
        (
            CameraCalibration("a", Intrinsics.d435(), random_transform(rng)),
            CameraCalibration(
                "b", Intrinsics(1280, 720, 640.1, 639.9, 641.0, 359.2), Extrinsics.identity()
            ),
        ),
        (-0.1, -0.2, 0.0),
        (0.5, 0.6, 0.7),
    )
    path = rig.save(tmp_path / "sub" / "rig.yaml")
    assert_same_rig(RigCalibration.load(path), rig)
    # Atomic write: nothing but the file itself is left behind.
    assert [p.name for p in path.parent.iterdir()] == ["rig.yaml"]
    # Saving over an existing file replaces it.
    rig.save(path)
    assert_same_rig(RigCalibration.load(path), rig)


def test_default_rig_file_matches_the_builtin_fallback(tmp_path):
    assert DEFAULT_RIG_PATH.is_file(), "data/rigs/two_d435.yaml is missing"
    assert_same_rig(RigCalibration.load(DEFAULT_RIG_PATH), builtin_default_rig())
    assert_same_rig(default_rig(), builtin_default_rig())
    assert_same_rig(default_rig(tmp_path / "absent.yaml"), builtin_default_rig())
    rig = default_rig()
    assert rig.names == ("front_left", "front_right")
    assert all(c.intrinsics.resolution == (640, 480) for c in rig.cameras)


def _mutations():
    """(name, edit of the default rig's dict, text the error must contain)."""

    def set_(path, value):
        def edit(d):
            node = d
            for k in path[:-1]:
                node = node[k]
            node[path[-1]] = value

        return edit

    def delete(path):
        def edit(d):
            node = d
            for k in path[:-1]:
                node = node[k]
            del node[path[-1]]

        return edit

    return [
        ("missing workspace", delete(["workspace"]), "workspace is missing"),
        (
            "missing fx",
            delete(["cameras", 0, "intrinsics", "fx"]),
            "cameras[0].intrinsics.fx is missing",
        ),
        (
            "string fy",
            set_(["cameras", 1, "intrinsics", "fy"], "big"),
            "cameras[1].intrinsics.fy must be a number",
        ),
        (
            "negative fx",
            set_(["cameras", 0, "intrinsics", "fx"], -3.0),
            "cameras[0].intrinsics.fx must be positive",
        ),
        (
            "float width",
            set_(["cameras", 0, "intrinsics", "width"], 640.5),
            "intrinsics.width must be a positive integer",
        ),
        (
            "typo key",
            set_(["cameras", 0, "intrinsic"], {}),
            "cameras[0].intrinsic is not a known field",
        ),
        ("short min", set_(["workspace", "min"], [0.0, 0.0]), "workspace.min must be a list of 3"),
        ("inverted box", set_(["workspace", "max", 2], -1.0), "not on z"),
        ("no cameras", set_(["cameras"], []), "cameras must be a non-empty list"),
        ("duplicate", set_(["cameras", 1, "name"], "front_left"), "cameras[1].name duplicate"),
        ("version", set_(["version"], 2), "version must be 1"),
        (
            "bad matrix",
            set_(
                ["cameras", 0, "extrinsics"],
                {"matrix": [[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
            ),
            "cameras[0].extrinsics.matrix is not a rigid transform",
        ),
        (
            "short row",
            set_(
                ["cameras", 0, "extrinsics"],
                {"matrix": [[1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
            ),
            "cameras[0].extrinsics.matrix[0] must be a list of 4",
        ),
        (
            "both forms",
            set_(["cameras", 0, "extrinsics", "matrix"], np.eye(4).tolist()),
            "exactly one of 'matrix'",
        ),
        (
            "look at up",
            set_(["cameras", 0, "extrinsics", "look_at", "up"], [1.0, 0.0]),
            "cameras[0].extrinsics.look_at.up must be a list of 3",
        ),
    ]


@pytest.mark.parametrize("name, edit, message", _mutations(), ids=[m[0] for m in _mutations()])
def test_bad_rig_files_name_the_bad_field(tmp_path, name, edit, message):
    data = yaml.safe_load(DEFAULT_RIG_PATH.read_text())
    data = copy.deepcopy(data)
    edit(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(RigFileError) as info:
        RigCalibration.load(path)
    assert message in str(info.value)
    assert str(path) in str(info.value)


def test_unreadable_rig_files_give_clear_errors(tmp_path):
    with pytest.raises(RigFileError, match="does not exist"):
        RigCalibration.load(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("cameras: [unclosed\n")
    with pytest.raises(RigFileError, match="not valid YAML"):
        RigCalibration.load(bad)
    bad.write_text("- just a list\n")
    with pytest.raises(RigFileError, match="top level must be a mapping"):
        RigCalibration.load(bad)


def test_rig_lookup_by_name():
    rig = builtin_default_rig()
    assert rig.camera("front_right").name == "front_right"
    with pytest.raises(KeyError, match="front_left, front_right"):
        rig.camera("top")
