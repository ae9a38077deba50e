"""Perception: calibrated depth cameras (simulated or replayed), target masks, and the fused
masked point cloud the student policy sees: (1024, 4) float32 x, y, z, m in the robot base frame.

    rig = default_rig()
    cams = [SimDepthCamera(c) for c in rig.cameras]
    frames = [cam.capture(model, data) for cam in cams]
    mask = SimMask(target_geom_ids(model))
    cloud = PointCloudBuilder(rig)(frames, [mask(f) for f in frames])
"""

from __future__ import annotations

from pipeline.perception.calibration import (
    DEFAULT_RIG_PATH,
    CameraCalibration,
    Extrinsics,
    Intrinsics,
    RigCalibration,
    RigFileError,
    builtin_default_rig,
    default_rig,
)
from pipeline.perception.cameras import (
    DEFAULT_SIM_RESOLUTION,
    BagCamera,
    Camera,
    DepthNoise,
    Frame,
    SimDepthCamera,
    decode_depth,
    decode_rgb,
)
from pipeline.perception.masks import ColorMask, MaskProvider, Sam2Mask, SimMask, target_geom_ids
from pipeline.perception.pointcloud import (
    BuiltCloud,
    EmptyPointCloudError,
    PointCloudBuilder,
    backproject,
    crop_to_box,
    farthest_point_sample,
    pad_by_repetition,
    voxel_downsample,
)

__all__ = [
    "DEFAULT_RIG_PATH",
    "DEFAULT_SIM_RESOLUTION",
    "BagCamera",
    "BuiltCloud",
    "Camera",
    "CameraCalibration",
    "ColorMask",
    "DepthNoise",
    "EmptyPointCloudError",
    "Extrinsics",
    "Frame",
    "Intrinsics",
    "MaskProvider",
    "PointCloudBuilder",
    "RigCalibration",
    "RigFileError",
    "Sam2Mask",
    "SimDepthCamera",
    "SimMask",
    "backproject",
    "builtin_default_rig",
    "crop_to_box",
    "decode_depth",
    "decode_rgb",
    "default_rig",
    "farthest_point_sample",
    "pad_by_repetition",
    "target_geom_ids",
    "voxel_downsample",
]
