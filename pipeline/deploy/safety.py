"""The last gate before the motors: joint limits, per-step change limits, a workspace box.

The layer works on joint targets, the commands the arm and hand servos actually receive, so
its guarantees hold whatever produced the targets (the student through the differential-IK
controller, a replayed action, a hold). For every call, with `reference` the previous target
it let through (or, after `reset`, the measured joints moved inside the limits):

1. every target is finite and inside [low + margin, high - margin];
2. every target is within `max_arm_step` / `max_hand_step` of the reference;
3. the flange position of the arm targets lies inside the workspace box whenever the
   reference's does; from outside the box a target may only bring the flange closer to it.

(1) and (2) are per-joint clips into the intersection of two boxes, which always contains the
reference. (3) then shortens the arm's step towards the reference (bisection on the segment,
which stays inside both boxes because they are convex): only fractions whose flange position
was checked are ever returned, so no limit is let through by rounding or by a non-convex
workspace image.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

ARM_DIM = 7  # xArm7 joints first, then the 16 LEAP hand joints


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the safety layer (the joint ranges themselves come from the robot model)."""

    joint_margin: float = 0.0  # rad kept clear of each joint limit (the controller clips at 0)
    # rad per control step; the IK controller moves the arm at most 0.2 rad per step, so this
    # only catches faults (2.5 rad/s, below the xArm7's 3.14 rad/s joint speed limit).
    max_arm_step: float = 0.25
    # rad per control step; the policy changes hand targets by at most 0.15 rad per step.
    max_hand_step: float = 0.25
    # Flange box in the robot base frame (m): above the shelf and clear of the cameras.
    workspace_low: tuple[float, float, float] = (0.15, -0.50, 0.12)
    workspace_high: tuple[float, float, float] = (0.95, 0.50, 0.75)
    bisection_iters: int = 14  # step fraction resolution 2^-14 when the box cuts a step

    def __post_init__(self) -> None:
        if not self.joint_margin >= 0:
            raise ValueError(f"joint_margin must be >= 0 rad, got {self.joint_margin}")
        for name in ("max_arm_step", "max_hand_step"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0 rad, got {getattr(self, name)}")
        lo, hi = np.asarray(self.workspace_low), np.asarray(self.workspace_high)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError(
                f"workspace box needs 3 low < high values, got {self.workspace_low} and "
                f"{self.workspace_high}"
            )
        if self.bisection_iters < 1:
            raise ValueError(f"bisection_iters must be >= 1, got {self.bisection_iters}")


@dataclass(frozen=True, eq=False)
class SafeTargets:
    """Joint targets after the safety layer and which limits changed them."""

    targets: np.ndarray  # (23,) rad, 7 arm + 16 hand
    limited: tuple[str, ...]  # subset of: nonfinite, joint_limit, arm_step, hand_step, workspace


def box_distance(p: np.ndarray, low: np.ndarray, high: np.ndarray) -> float:
    """Euclidean distance (m) from point p (3,) to the box [low, high]; 0 inside."""
    excess = np.maximum(low - p, 0.0) + np.maximum(p - high, 0.0)
    return float(np.sqrt(excess @ excess))


class SafetyLayer:
    """Clips (23,) joint targets against joint limits, step limits and the flange workspace."""

    def __init__(
        self,
        cfg: SafetyConfig,
        joint_low: np.ndarray,
        joint_high: np.ndarray,
        flange_position: Callable[[np.ndarray], np.ndarray],
    ):
        """joint_low / joint_high: (23,) rad; flange_position: arm joints (7,) -> (3,) m."""
        low = np.asarray(joint_low, dtype=np.float64).reshape(-1)
        high = np.asarray(joint_high, dtype=np.float64).reshape(-1)
        if low.shape != high.shape or low.shape[0] <= ARM_DIM:
            raise ValueError(f"joint limits need one (low, high) per joint, got {low.shape}")
        lo, hi = low + cfg.joint_margin, high - cfg.joint_margin
        if not np.all(lo <= hi):
            bad = np.flatnonzero(lo > hi).tolist()
            raise ValueError(f"joint_margin {cfg.joint_margin} rad is wider than joints {bad}")
        self.cfg = cfg
        self.low, self.high = lo, hi
        self.step = np.where(np.arange(len(lo)) < ARM_DIM, cfg.max_arm_step, cfg.max_hand_step)
        self.box_low = np.asarray(cfg.workspace_low, dtype=np.float64)
        self.box_high = np.asarray(cfg.workspace_high, dtype=np.float64)
        self.flange_position = flange_position
        self._reference: np.ndarray | None = None

    @property
    def dim(self) -> int:
        """Number of joints (23)."""
        return len(self.low)

    @property
    def reference(self) -> np.ndarray | None:
        """(23,) the last targets let through, or None after `reset`."""
        return None if self._reference is None else self._reference.copy()

    def reset(self) -> None:
        """Forget the previous targets: the next call steps from the measured joints."""
        self._reference = None

    def clip_to_limits(self, q: np.ndarray) -> np.ndarray:
        """(23,) q moved inside the joint limits (with margin)."""
        return np.clip(q, self.low, self.high)

    def __call__(self, targets: np.ndarray, measured: np.ndarray) -> SafeTargets:
        """Safe (23,) targets for the requested (23,) targets given the (23,) measured joints."""
        targets = np.asarray(targets, dtype=np.float64)
        measured = np.asarray(measured, dtype=np.float64)
        if targets.shape != (self.dim,) or measured.shape != (self.dim,):
            raise ValueError(
                f"targets and measured joints must both be ({self.dim},), got "
                f"{targets.shape} and {measured.shape}"
            )
        if not np.all(np.isfinite(measured)):
            raise ValueError(f"measured joint positions are not finite: {measured}")
        limited: list[str] = []
        ref = self._reference
        if ref is None:
            ref = self.clip_to_limits(measured)
        # Phase: no NaN or inf leaves the layer; a non-finite joint keeps its reference.
        bad = ~np.isfinite(targets)
        if bad.any():
            limited.append("nonfinite")
            targets = np.where(bad, ref, targets)
        # Phase: per-joint box = joint limits intersected with the step limits (contains ref).
        lo = np.maximum(self.low, ref - self.step)
        hi = np.minimum(self.high, ref + self.step)
        out = np.clip(targets, lo, hi)
        changed = out != targets
        if np.any(changed & ((targets < self.low) | (targets > self.high))):
            limited.append("joint_limit")
        beyond_step = np.abs(targets - ref) > self.step
        if np.any(changed[:ARM_DIM] & beyond_step[:ARM_DIM]):
            limited.append("arm_step")
        if np.any(changed[ARM_DIM:] & beyond_step[ARM_DIM:]):
            limited.append("hand_step")
        # Phase: the flange must stay in the workspace box (or not move away from it).
        arm = self._inside_workspace(out[:ARM_DIM], ref[:ARM_DIM])
        if arm is not None:
            limited.append("workspace")
            out[:ARM_DIM] = arm
        self._reference = out.copy()
        return SafeTargets(out, tuple(limited))

    def _inside_workspace(self, arm: np.ndarray, ref_arm: np.ndarray) -> np.ndarray | None:
        """None if `arm` (7,) is acceptable, else the farthest checked point towards it."""
        allowed = box_distance(self.flange_position(ref_arm), self.box_low, self.box_high)

        def ok(q: np.ndarray) -> bool:
            d = box_distance(self.flange_position(q), self.box_low, self.box_high)
            return d <= allowed

        if ok(arm):
            return None
        good, bad = 0.0, 1.0  # step fractions known to pass / to fail
        step = arm - ref_arm
        for _ in range(self.cfg.bisection_iters):
            mid = 0.5 * (good + bad)
            if ok(ref_arm + mid * step):
                good = mid
            else:
                bad = mid
        return ref_arm + good * step
