"""Target masks: which pixels of a frame show the manipulated object.

One interface, `MaskProvider(frame) -> (H, W) bool`, three sources: the simulator's geom ids
(`SimMask`, ground truth), an HSV colour threshold (`ColorMask`, a coloured real object) and
SAM 2 (`Sam2Mask`, an optional extra with its own weights).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path

import cv2
import mujoco
import numpy as np

from pipeline.perception.cameras import Frame


class MaskProvider(ABC):
    """Maps a frame to its (H, W) bool target mask."""

    @abstractmethod
    def __call__(self, frame: Frame) -> np.ndarray:
        """(H, W) bool: True on pixels of the target object."""


def target_geom_ids(model: mujoco.MjModel, body: str = "target") -> np.ndarray:
    """(G,) int32 ids of the geoms attached to `body` (the tasks' manipulated object)."""
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    if bid < 0:
        raise ValueError(f"model has no body named {body!r}")
    ids = np.flatnonzero(model.geom_bodyid == bid).astype(np.int32)
    if ids.size == 0:
        raise ValueError(f"body {body!r} has no geoms")
    return ids


class SimMask(MaskProvider):
    """Ground truth in simulation: pixels whose ray hit one of the target geoms."""

    def __init__(self, target_geom_ids: Sequence[int] | np.ndarray):
        ids = np.asarray(target_geom_ids, dtype=np.int32).reshape(-1)
        if ids.size == 0:
            raise ValueError("SimMask needs at least one target geom id")
        self.geom_ids = ids

    def __call__(self, frame: Frame) -> np.ndarray:
        if frame.geom_ids is None:
            raise ValueError(
                f"frame from {frame.camera!r} has no geom ids: SimMask needs SimDepthCamera frames"
            )
        return np.isin(frame.geom_ids, self.geom_ids)


class ColorMask(MaskProvider):
    """Pixels whose colour lies in an HSV box, cleaned by a small morphological opening.

    HSV in OpenCV's 8-bit ranges: H in [0, 180), S and V in [0, 255]. A hue range that wraps
    (red) is given with low hue > high hue, e.g. low (170, 120, 70), high (10, 255, 255).
    """

    def __init__(
        self,
        hsv_low: Sequence[int],
        hsv_high: Sequence[int],
        open_kernel: int = 3,  # px; removes specks smaller than this, 0 or 1 = no opening
    ):
        low, high = np.asarray(hsv_low, dtype=int), np.asarray(hsv_high, dtype=int)
        if low.shape != (3,) or high.shape != (3,):
            raise ValueError(f"hsv_low and hsv_high need 3 values, got {hsv_low}, {hsv_high}")
        limits = np.array([179, 255, 255])
        if np.any(low < 0) or np.any(high < 0) or np.any(low > limits) or np.any(high > limits):
            raise ValueError(f"HSV bounds must lie in [0, {limits.tolist()}], got {low}, {high}")
        if np.any(low[1:] > high[1:]):
            raise ValueError(f"S and V need low <= high, got {low}, {high}")
        if open_kernel < 0:
            raise ValueError(f"open_kernel must be >= 0, got {open_kernel}")
        self.hsv_low, self.hsv_high = low, high
        self._kernel = (
            cv2.getStructuringElement(cv2.MORPH_RECT, (open_kernel, open_kernel))
            if open_kernel > 1
            else None
        )

    def __call__(self, frame: Frame) -> np.ndarray:
        if frame.rgb is None:
            raise ValueError(f"frame from {frame.camera!r} has no rgb image: ColorMask needs one")
        hsv = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2HSV)
        lo, hi = self.hsv_low, self.hsv_high
        if lo[0] <= hi[0]:
            mask = cv2.inRange(hsv, _u8(lo), _u8(hi))
        else:  # hue wraps through 0: [lo, 179] or [0, hi]
            a = cv2.inRange(hsv, _u8(lo), _u8([179, hi[1], hi[2]]))
            b = cv2.inRange(hsv, _u8([0, lo[1], lo[2]]), _u8(hi))
            mask = cv2.bitwise_or(a, b)
        if self._kernel is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
        return mask > 0


def _u8(values) -> np.ndarray:
    return np.asarray(values, dtype=np.uint8)


SAM2_INSTALL_HINT = (
    "Sam2Mask needs the optional package 'sam2' (Meta's SAM 2), which pipeline does not install: "
    "pip install 'git+https://github.com/facebookresearch/sam2.git' (it needs torch), then "
    "download a checkpoint (e.g. sam2.1_hiera_tiny.pt from the SAM 2 release) and pass "
    "checkpoint=<path> and model_cfg=<its config, e.g. configs/sam2.1/sam2.1_hiera_t.yaml>"
)


class Sam2Mask(MaskProvider):
    """SAM 2 image segmentation prompted with target points and/or a box (pixel coordinates).

    `sam2` is imported on construction, so the rest of the package works without it.
    """

    def __init__(
        self,
        checkpoint: str | Path,
        model_cfg: str,
        points: Sequence[Sequence[float]] | None = None,  # (K, 2) u, v on the target
        box: Sequence[float] | None = None,  # (4,) u0, v0, u1, v1 around the target
        device: str = "cpu",
    ):
        try:
            from sam2.build_sam import build_sam2
            from sam2.sam2_image_predictor import SAM2ImagePredictor
        except ImportError as e:
            raise ImportError(SAM2_INSTALL_HINT) from e
        checkpoint = Path(checkpoint)
        if not checkpoint.is_file():
            raise FileNotFoundError(f"SAM 2 checkpoint {checkpoint} not found. {SAM2_INSTALL_HINT}")
        if points is None and box is None:
            raise ValueError("Sam2Mask needs a prompt: points on the target and/or a box")
        self.points = (
            None if points is None else np.asarray(points, dtype=np.float32).reshape(-1, 2)
        )
        self.box = None if box is None else np.asarray(box, dtype=np.float32).reshape(4)
        self._predictor = SAM2ImagePredictor(build_sam2(model_cfg, str(checkpoint), device=device))

    def __call__(self, frame: Frame) -> np.ndarray:
        if frame.rgb is None:
            raise ValueError(f"frame from {frame.camera!r} has no rgb image: Sam2Mask needs one")
        self._predictor.set_image(frame.rgb)
        labels = None if self.points is None else np.ones(len(self.points), dtype=np.int32)
        masks, _, _ = self._predictor.predict(
            point_coords=self.points, point_labels=labels, box=self.box, multimask_output=False
        )
        return np.asarray(masks[0]) > 0
