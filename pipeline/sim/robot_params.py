"""Published parameters of the LEAP hand (right) and the xArm7, as data for the builders.

Source: `../shared/reference/robot_parameters.md`, transcribed from the public reference models
(the LEAP hand's official URDF as converted in MuJoCo Menagerie `leap_hand/right_hand.xml`;
Menagerie `ufactory_xarm7`). Units: metres, kilograms, radians; quaternions (w, x, y, z).
Numbers only: `pipeline.sim.robot` turns them into MjSpec bodies, and
`tests/sim/test_robot_fidelity.py` holds the compiled model to reference figures computed
independently of this file.
"""

from __future__ import annotations

from dataclasses import dataclass

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Box = tuple[Vec3, Vec3] | tuple[Vec3, Vec3, Quat]  # (half sizes, pos[, quat]) in the body frame

# ----- LEAP hand (right) ----------------------------------------------------------------------

# Fingers and joints in the real hand's motor order (LEAP API, URDF joints 0-15): per long
# finger MCP side, MCP flexion, PIP, DIP; then the thumb's CMC, axial, MCP, IP.
LEAP_FINGERS: tuple[str, ...] = ("index", "middle", "ring", "thumb")
LEAP_FINGER_JOINTS: tuple[str, ...] = ("mcp_side", "mcp_flex", "pip", "dip")
LEAP_THUMB_JOINTS: tuple[str, ...] = ("rot", "twist", "mcp", "ip")

# Joint ranges of the official URDF / LEAP API `LEAPsim_limits` (what the real hand's software
# clamps to). Menagerie lists th_axl -0.349..2.094 and th_mcp -0.47..2.443 instead.
LEAP_RANGES: dict[str, tuple[float, float]] = {
    "mcp_side": (-1.047, 1.047),
    "mcp_flex": (-0.314, 2.23),
    "pip": (-0.506, 1.885),
    "dip": (-0.366, 2.042),
    "rot": (-0.349, 2.094),  # th_cmc
    "twist": (-0.47, 2.443),  # th_axl
    "mcp": (-1.20, 1.90),  # th_mcp
    "ip": (-1.34, 1.88),  # th_ipl
}


@dataclass(frozen=True)
class LinkParams:
    """One body of the reference hand: frame in its parent, the hinge at its origin about -z."""

    ref: str  # the reference's body name
    link: str  # our link name: base / proximal / middle / distal
    parent: str  # the reference's parent body ("palm" for the finger roots)
    pos: Vec3
    quat: Quat
    joint: str  # our joint name (LEAP_FINGER_JOINTS / LEAP_THUMB_JOINTS)
    mass: float
    com: Vec3
    inertia: Vec3  # principal moments
    iquat: Quat  # principal axes in the body frame


LEAP_PALM_INERTIAL = (
    0.237,
    (-0.049542, -0.042914, -0.010227),
    (0.000407345, 0.000304759, 0.000180736),
    (0.565586, 0.427629, -0.574956, 0.408254),
)

_Q_BS: Quat = (0.500003, 0.5, 0.5, -0.499997)
_Q_PX: Quat = (0.500003, -0.5, -0.499997, 0.5)
_Q_MD: Quat = (0.500003, 0.5, -0.5, 0.499997)
_ROOTS: dict[str, tuple[str, Vec3]] = {
    "index": ("if", (-0.007, 0.023, -0.0187)),
    "middle": ("mf", (-0.0071, -0.0224, -0.0187)),
    "ring": ("rf", (-0.00709, -0.0678, -0.0187)),
}
_DS_POS: dict[str, Vec3] = {
    "index": (0.0, -0.0361, 0.0002),
    "middle": (0.0, -0.0361, 0.0002),
    "ring": (0.0, -0.03609, 0.0002),
}


def _long_finger(finger: str) -> tuple[LinkParams, ...]:
    p, root = _ROOTS[finger]
    # Chain order: MCP flexion on the palm, the side joint riding on the flexing link.
    return (
        LinkParams(
            f"{p}_bs", "base", "palm", root, _Q_BS, "mcp_flex", 0.044,
            (-0.022516, 0.033882, 0.016359), (1.74972e-05, 1.61504e-05, 7.21342e-06),
            (0.388092, 0.677951, -0.247713, 0.573067),
        ),
        LinkParams(
            f"{p}_px", "proximal", f"{p}_bs", (-0.0122, 0.0381, 0.0145), _Q_PX, "mcp_side", 0.032,
            (0.0075, -0.0002, -0.011), (4.8853e-06, 4.3733e-06, 3.0933e-06),
            (0.0, 0.707107, 0.0, 0.707107),
        ),
        LinkParams(
            f"{p}_md", "middle", f"{p}_px", (0.015, 0.0143, -0.013), _Q_MD, "pip", 0.037,
            (0.0054215, -0.029148, 0.015), (8.28004e-06, 8.1598e-06, 5.39516e-06),
            (0.687228, 0.687228, 0.166487, 0.166487),
        ),
        LinkParams(
            f"{p}_ds", "distal", f"{p}_md", _DS_POS[finger], (1.0, 0.0, 0.0, 0.0), "dip", 0.016,
            (-0.0008794, -0.027019, 0.014594), (3.71863e-06, 3.02396e-06, 1.6518e-06),
            (0.702905, 0.710643, -0.0212937, -0.0214203),
        ),
    )  # fmt: skip


_THUMB: tuple[LinkParams, ...] = (
    LinkParams(
        "th_mp", "base", "palm", (-0.0693, -0.0012, -0.0216), (0.707109, 0.0, 0.707105, 0.0),
        "rot", 0.032, (0.0075, -0.0002, -0.011), (4.8853e-06, 4.3733e-06, 3.0933e-06),
        (0.0, 0.707107, 0.0, 0.707107),
    ),
    LinkParams(
        "th_bs", "proximal", "th_mp", (0.0, 0.0143, -0.013), _Q_MD, "twist", 0.003,
        (0.0, 0.0, -0.0070806), (6.1932e-07, 5.351e-07, 2.1516e-07), (0.707107, 0.707107, 0.0, 0.0),
    ),
    LinkParams(
        "th_px", "middle", "th_bs", (0.0, 0.0145, -0.017), (0.707109, -0.707105, 0.0, 0.0),
        "mcp", 0.038, (-0.0020593, 0.015912, -0.013733), (9.87104e-06, 9.32653e-06, 4.36203e-06),
        (0.698518, 0.697382, -0.104933, 0.121324),
    ),
    LinkParams(
        "th_ds", "distal", "th_px", (0.0, 0.0466, 0.0002), (1.32679e-06, 0.0, 0.0, 1.0), "ip",
        0.049, (0.00096191, -0.024203, -0.014419), (2.08591e-05, 2.0402e-05, 4.71335e-06),
        (0.35287, 0.311272, -0.632839, 0.614904),
    ),
)  # fmt: skip

# Per finger (LEAP_FINGERS order), the links in chain order (palm outwards).
LEAP_LINKS: dict[str, tuple[LinkParams, ...]] = {
    "index": _long_finger("index"),
    "middle": _long_finger("middle"),
    "ring": _long_finger("ring"),
    "thumb": _THUMB,
}

# Collision boxes of the reference, by link (the three long fingers share theirs).
_PALM_BOXES: tuple[Box, ...] = (
    ((0.011, 0.013, 0.017), (-0.009, 0.008, -0.011)),
    ((0.011, 0.013, 0.017), (-0.009, -0.037, -0.011)),
    ((0.011, 0.013, 0.017), (-0.009, -0.082, -0.011)),
    ((0.029, 0.01, 0.023), (-0.066, -0.078, -0.0115), (0.989016, 0.0, 0.0, -0.147806)),
    ((0.01, 0.06, 0.015), (-0.03, -0.035, -0.003)),
    ((0.005, 0.06, 0.01), (-0.032, -0.035, -0.024), (0.923956, 0.0, 0.382499, 0.0)),
    ((0.012, 0.058, 0.023), (-0.048, -0.033, -0.0115)),
    ((0.022, 0.026, 0.023), (-0.078, -0.053, -0.0115)),
    ((0.002, 0.018, 0.017), (-0.098, -0.009, -0.006)),
    ((0.022, 0.028, 0.002), (-0.078, -0.003, 0.01)),
)
_FINGER_BOXES: dict[str, tuple[Box, ...]] = {
    "base": (
        ((0.01, 0.003, 0.017), (0.0, 0.018, 0.0147)),
        ((0.014, 0.02, 0.01), (-0.027, 0.042, 0.015)),
        ((0.017, 0.003, 0.01), (-0.0262, 0.02, 0.0146)),
        ((0.01, 0.012, 0.004), (-0.0295, 0.035, 0.029)),
        ((0.007, 0.01, 0.002), (0.0, 0.005, 0.03)),
        ((0.007, 0.01, 0.002), (0.0, 0.005, -0.001)),
    ),
    "proximal": (((0.017, 0.013, 0.011), (0.0075, -0.0002, -0.011)),),
    "middle": (
        ((0.008, 0.003, 0.013), (0.0, -0.02, 0.015)),
        ((0.01, 0.002, 0.017), (0.0, -0.016, 0.015)),
        ((0.007, 0.01, 0.002), (0.0, -0.0045, 0.03)),
        ((0.007, 0.01, 0.002), (0.0, -0.0045, 0.0)),
        ((0.017, 0.011, 0.013), (0.0075, -0.035, 0.015)),
    ),
    "distal": (
        ((0.01, 0.003, 0.015), (0.0, -0.017, 0.015)),
        ((0.007, 0.011, 0.002), (0.0, -0.006, 0.03)),
        ((0.007, 0.011, 0.002), (0.0, -0.006, -0.001)),
    ),
}
_THUMB_BOXES: dict[str, tuple[Box, ...]] = {
    "base": (((0.017, 0.013, 0.011), (-0.0075, -0.0002, -0.011)),),
    "proximal": (
        ((0.009, 0.0165, 0.002), (0.0, 0.0, -0.0015)),
        ((0.007, 0.002, 0.01), (0.0, -0.015, -0.013)),
        ((0.007, 0.002, 0.01), (0.0, 0.015, -0.013)),
    ),
    "middle": (
        ((0.01, 0.02, 0.012), (0.0, 0.0105, -0.014)),
        ((0.01, 0.002, 0.016), (0.0, 0.031, -0.015)),
        ((0.007, 0.01, 0.002), (0.0, 0.042, 0.001)),
        ((0.007, 0.01, 0.002), (0.0, 0.042, -0.029)),
        ((0.005, 0.012, 0.009), (-0.0135, 0.0175, -0.011656)),
    ),
    "distal": (
        ((0.01, 0.018, 0.012), (0.0, -0.0085, -0.015)),
        ((0.01, 0.002, 0.015), (0.0, -0.029, -0.014)),
        ((0.004, 0.012, 0.009), (0.015, -0.0175, -0.0115)),
    ),
}


def leap_boxes(finger: str | None, link: str) -> tuple[Box, ...]:
    """Collision boxes of the palm (`finger=None`) or of one finger link."""
    if finger is None:
        return _PALM_BOXES
    return (_THUMB_BOXES if finger == "thumb" else _FINGER_BOXES)[link]


# The fingertip pads: the reference's collision meshes `tip.obj` and `thumb_tip.obj` (convex,
# 52 vertices each), vertices in millimetres in the distal body's frame, rounded to 0.1 mm.
LEAP_TIP_HULL_MM: tuple[Vec3, ...] = (
    (2.0, -19.9, 26.6), (-6.6, -19.6, 26.6), (-5.9, -39.6, 26.7), (2.0, -39.7, 26.6),
    (5.5, -19.7, 25.5), (9.6, -19.7, 19.1), (7.9, -19.8, 5.4), (-8.6, -19.6, 3.1),
    (-9.6, -19.6, 25.1), (4.8, -39.9, 25.9), (8.4, -19.7, 22.7), (-8.4, -44.9, 25.3),
    (-9.5, -19.6, 4.1), (7.6, -40.1, 23.7), (-9.8, -43.4, 25.0), (-11.3, -21.9, 21.4),
    (-10.7, -20.2, 14.6), (4.2, -44.3, 24.9), (9.6, -19.7, 9.8), (-6.2, -19.7, 2.4),
    (-9.7, -43.7, 4.0), (-11.0, -45.2, 22.8), (9.5, -39.7, 19.7), (3.4, -19.8, 2.7),
    (9.5, -40.8, 14.4), (-6.2, -39.8, 2.4), (-11.2, -21.7, 7.0), (-8.3, -44.8, 3.8),
    (0.9, -46.1, 24.6), (3.5, -47.8, 22.1), (6.9, -44.4, 22.5), (9.2, -40.3, 8.1),
    (-10.9, -48.2, 19.6), (5.3, -40.8, 3.4), (2.6, -39.9, 2.4), (-9.2, -48.4, 21.9),
    (-11.0, -46.2, 6.6), (8.6, -44.3, 18.9), (-11.0, -48.5, 10.7), (8.3, -40.4, 6.1),
    (8.4, -44.5, 9.9), (1.1, -43.9, 3.2), (0.3, -49.3, 20.3), (-10.1, -49.7, 16.0),
    (-8.7, -48.0, 6.3), (5.8, -47.8, 14.6), (5.9, -45.2, 6.1), (3.1, -47.1, 5.8),
    (-9.3, -49.2, 8.8), (0.4, -50.0, 13.6), (3.3, -49.0, 9.4), (0.2, -49.8, 10.3),
)  # fmt: skip
LEAP_THUMB_TIP_HULL_MM: tuple[Vec3, ...] = (
    (2.0, -31.9, -2.4), (-6.3, -31.7, -2.4), (-2.4, -51.9, -2.3), (6.5, -31.8, -4.1),
    (-9.5, -31.5, -4.0), (3.1, -51.5, -2.5), (8.9, -31.8, -7.2), (9.6, -31.7, -19.1),
    (-9.4, -31.6, -25.0), (-7.7, -53.7, -2.7), (-9.3, -31.7, -3.6), (6.8, -51.6, -4.3),
    (-8.6, -56.7, -3.8), (-9.9, -55.6, -4.2), (-6.2, -31.7, -26.6), (1.6, -57.5, -4.2),
    (8.9, -52.0, -7.4), (9.6, -31.7, -9.9), (-11.2, -57.7, -6.9), (-10.6, -33.7, -23.8),
    (-11.2, -33.7, -21.4), (-11.3, -33.9, -8.0), (6.8, -55.4, -5.5), (5.6, -31.7, -25.4),
    (2.3, -31.8, -26.6), (-8.8, -54.4, -25.8), (9.5, -52.9, -10.1), (9.6, -51.5, -19.2),
    (-6.7, -53.3, -26.4), (1.9, -51.6, -26.6), (4.7, -59.3, -7.3), (8.9, -31.8, -21.8),
    (-10.8, -57.7, -23.0), (-8.8, -60.0, -6.4), (0.3, -61.3, -8.7), (9.0, -51.6, -21.7),
    (7.4, -51.7, -24.2), (-9.1, -57.8, -24.5), (-10.7, -61.2, -15.0), (8.6, -56.2, -9.4),
    (8.4, -56.5, -18.9), (1.3, -56.9, -25.2), (-9.2, -61.4, -9.3), (6.7, -58.9, -10.4),
    (7.0, -57.1, -21.6), (2.7, -61.5, -11.7), (-9.1, -60.6, -21.4), (5.1, -57.4, -23.6),
    (-8.8, -62.1, -14.6), (5.6, -59.9, -17.9), (1.7, -60.2, -21.8), (0.6, -61.9, -18.1),
)  # fmt: skip

# Fingertip points (sites of the reference) in the distal body's frame.
LEAP_TIP_SITE: dict[str, Vec3] = {
    "index": (0.0, -0.048, 0.015),
    "middle": (0.0, -0.048, 0.015),
    "ring": (0.0, -0.048, 0.015),
    "thumb": (0.0, -0.06, -0.015),
}

# Contact exclusions of the reference (beyond parent-child, which MuJoCo filters anyway): the
# palm against every proximal link, and the MCP links against each other.
LEAP_EXCLUDES: tuple[tuple[str, str], ...] = (
    *(("palm", b) for b in ("if_bs", "mf_bs", "rf_bs", "th_mp", "if_px", "mf_px", "rf_px")),
    *(("palm", b) for b in ("th_bs", "if_md", "mf_md", "rf_md", "th_px")),
    ("if_bs", "mf_bs"),
    ("if_bs", "rf_bs"),
    ("mf_bs", "rf_bs"),
    ("th_mp", "if_bs"),
    ("th_mp", "mf_bs"),
    ("th_mp", "rf_bs"),
)

# Total of the reference's inertials (palm + 15 links), kg.
LEAP_MASS = 0.746

# ----- xArm7 ----------------------------------------------------------------------------------

# Inertials of the reference (Menagerie ufactory_xarm7), base then links 1-7, in the link frames
# of the vendor's modified D-H convention (the same frames our builder uses):
# (mass, com, principal moments, principal axes quat).
XARM7_INERTIALS: tuple[tuple[float, Vec3, Vec3, Quat], ...] = (
    (0.88556, (-0.021131, -0.0016302, 0.056488), (0.00382023, 0.00335282, 0.00167725),
     (0.696843, 0.20176, 0.10388, 0.680376)),
    (2.382, (-0.0002, 0.02905, -0.01233), (0.00569127, 0.00533384, 0.00293865),
     (0.978953, -0.202769, -0.00441617, -0.0227264)),
    (1.869, (0.00022, -0.12856, 0.01735), (0.00959898, 0.00937717, 0.00201315),
     (0.50198, 0.86483, -0.00778841, 0.00483285)),
    (1.6383, (0.0466, -0.02463, -0.00768), (0.00351721, 0.00294089, 0.00195868),
     (0.913819, 0.289775, 0.281481, -0.0416455)),
    (1.7269, (0.07047, -0.11575, 0.012), (0.00657137, 0.00647948, 0.00186763),
     (0.422108, 0.852026, -0.126025, 0.282832)),
    (1.3203, (-0.00032, 0.01604, -0.026), (0.00534729, 0.00499076, 0.0013489),
     (0.999311, -0.0304457, 0.000577067, 0.0212082)),
    (1.325, (0.06469, 0.03278, 0.02141), (0.00245421, 0.00221646, 0.00107273),
     (-0.217672, 0.772419, 0.16258, 0.574069)),
    (0.17, (0.0, -0.00677, -0.01098), (0.000132176, 9.3e-05, 5.85236e-05),
     (0.487612, 0.512088, -0.512088, 0.487612)),
)  # fmt: skip
# Position servos per joint: kp (N m / rad), kv (N m s / rad), force range (N m); joint damping
# (N m s / rad) and frictionloss (N m).
XARM7_KP: tuple[float, ...] = (1500.0, 1500.0, 1000.0, 1000.0, 1000.0, 800.0, 800.0)
XARM7_KV: tuple[float, ...] = (150.0, 150.0, 100.0, 100.0, 100.0, 80.0, 80.0)
XARM7_FORCE: tuple[float, ...] = (50.0, 50.0, 30.0, 30.0, 30.0, 20.0, 20.0)
XARM7_DAMPING: tuple[float, ...] = (10.0, 10.0, 5.0, 5.0, 5.0, 2.0, 2.0)
XARM7_FRICTIONLOSS = 1.0
