"""Mask providers: colour threshold, simulator ground truth, and SAM 2's missing-package error."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import sys

import cv2
import numpy as np
import pytest

from pipeline.perception import ColorMask, Frame, Sam2Mask, SimMask, target_geom_ids


def frame_with_rgb(rgb: np.ndarray) -> Frame:
    return Frame(np.ones(rgb.shape[:2], np.float32), 0.0, "cam", rgb=rgb)


def hsv_colour(h: int, s: int, v: int) -> np.ndarray:
    """The RGB uint8 colour with OpenCV HSV (h, s, v)."""
    return cv2.cvtColor(np.array([[[h, s, v]]], np.uint8), cv2.COLOR_HSV2RGB)[0, 0]


def test_colour_mask_finds_the_object_and_opens_away_specks():
    rgb = np.zeros((60, 80, 3), np.uint8)
    rgb[:] = hsv_colour(60, 200, 200)  # green background
    rgb[20:40, 30:55] = hsv_colour(110, 220, 200)  # a blue object
    rgb[5, 5] = rgb[50, 70] = hsv_colour(110, 220, 200)  # single-pixel specks
    mask = ColorMask((100, 150, 100), (120, 255, 255))(frame_with_rgb(rgb))
    expected = np.zeros((60, 80), bool)
    expected[20:40, 30:55] = True
    assert mask.dtype == bool and mask.shape == (60, 80)
    np.testing.assert_array_equal(mask, expected)
    raw = ColorMask((100, 150, 100), (120, 255, 255), open_kernel=0)(frame_with_rgb(rgb))
    assert raw[5, 5] and raw[50, 70]


def test_colour_mask_hue_range_can_wrap_through_red():
    rgb = np.zeros((10, 30, 3), np.uint8)
    rgb[:, :10] = hsv_colour(175, 200, 200)  # red just below 180
    rgb[:, 10:20] = hsv_colour(3, 200, 200)  # red just above 0
    rgb[:, 20:] = hsv_colour(90, 200, 200)  # cyan
    mask = ColorMask((170, 100, 100), (8, 255, 255))(frame_with_rgb(rgb))
    assert mask[:, :20].all() and not mask[:, 20:].any()


def test_colour_mask_errors():
    with pytest.raises(ValueError, match="HSV bounds"):
        ColorMask((0, 0, 0), (200, 255, 255))
    with pytest.raises(ValueError, match="low <= high"):
        ColorMask((0, 200, 0), (10, 100, 255))
    with pytest.raises(ValueError, match="no rgb"):
        ColorMask((0, 0, 0), (10, 255, 255))(Frame(np.ones((4, 4), np.float32), 0.0, "cam"))


def test_sim_mask_reads_geom_ids(hand_scenes):
    ids = np.full((4, 5), -1, np.int32)
    ids[1:3, 2:4] = 7
    ids[0, 0] = 8
    frame = Frame(np.ones((4, 5), np.float32), 0.0, "cam", geom_ids=ids)
    np.testing.assert_array_equal(SimMask([7])(frame), ids == 7)
    np.testing.assert_array_equal(SimMask([7, 8])(frame), ids >= 7)
    with pytest.raises(ValueError, match="no geom ids"):
        SimMask([7])(Frame(np.ones((4, 5), np.float32), 0.0, "cam"))
    model = hand_scenes["singulation"].model
    geoms = target_geom_ids(model)
    assert [model.geom(int(g)).name for g in geoms] == ["target_geom"]
    with pytest.raises(ValueError, match="no body named 'nope'"):
        target_geom_ids(model, "nope")


def test_sam2_mask_explains_how_to_install_it(monkeypatch, tmp_path):
    # None in sys.modules makes `import sam2` fail whether or not it is installed.
    for name in ("sam2", "sam2.build_sam", "sam2.sam2_image_predictor"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError) as info:
        Sam2Mask(
            tmp_path / "sam2.1_hiera_tiny.pt",
            "configs/sam2.1/sam2.1_hiera_t.yaml",
            box=[0, 0, 9, 9],
        )
    message = str(info.value)
    assert "pip install" in message and "sam2" in message and "checkpoint" in message
