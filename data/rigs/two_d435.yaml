# Default camera rig: two RealSense D435 depth cameras at 640x480 in front of the robot (x > 0),
# left and right of the hand workspace, outside the arm's reach, looking down at the shelf / bin.
# Loaded by pipeline.perception.default_rig(); the built-in fallback
# (pipeline.perception.calibration.builtin_default_rig) holds the same values.
#
# Conventions: base frame = robot base = MuJoCo world (metres). Extrinsics map camera -> base,
# with OpenCV camera axes (x right, y down, z forward). Each camera gives either `matrix`
# (4x4, e.g. from a hand-eye calibration) or `look_at` (eye, target, optional up).
# Intrinsics: D435 depth FOV 87 x 58 deg at 640x480, fx = 320 / tan(43.5 deg),
# fy = 240 / tan(29 deg), principal point at the image centre (pixel centres at integers).
version: 1
workspace:
  # Crop box (inclusive): the hand workspace x 0.3-0.9, y +-0.4, z 0-0.5 with 5 cm to spare,
  # except z starts 5 cm above the floor, so the floor plane and its noisy points (up to 3 cm
  # above it) are cut; the shelf top (10 cm) and the cube's top (8 cm) stay.
  min: [0.25, -0.45, 0.05]
  max: [0.95, 0.45, 0.55]
cameras:
  - name: front_left
    intrinsics: {width: 640, height: 480, fx: 337.20964008990796, fy: 432.97146126514167, cx: 319.5, cy: 239.5}
    extrinsics:
      look_at: {eye: [0.45, 0.55, 0.75], target: [0.6, 0.0, 0.15], up: [0.0, 0.0, 1.0]}
  - name: front_right
    intrinsics: {width: 640, height: 480, fx: 337.20964008990796, fy: 432.97146126514167, cx: 319.5, cy: 239.5}
    extrinsics:
      look_at: {eye: [0.45, -0.55, 0.75], target: [0.6, 0.0, 0.15], up: [0.0, 0.0, 1.0]}
