"""Differential inverse kinematics and the action -> actuator-target controllers.

The teacher acts in the paper's space: a delta end-effector pose (3 translation + 3 rotation as
a world-frame rotation vector, scaled) and 16 delta hand joint targets. Damped least squares on
the flange Jacobian turns the pose delta into arm joint targets that respect the joint limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from pipeline.sim.robot import RobotIndex


def rotvec_to_mat(v: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector (3,) (axis * angle, radians)."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def mat_to_rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a rotation matrix (3, 3)."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(r).reshape(9))
    vel = np.empty(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def pose_error(pos, mat, target_pos, target_mat) -> np.ndarray:
    """(6,) [position error m, rotation-vector error rad], world frame, target minus current."""
    return np.concatenate([target_pos - pos, mat_to_rotvec(target_mat @ mat.T)])


_EYE6 = np.eye(6)


def dls_step(jac: np.ndarray, err: np.ndarray, damping: float) -> np.ndarray:
    """Damped least squares: dq = J^T (J J^T + d^2 I)^-1 e. jac (..., 6, n), err (..., 6)."""
    jt = np.swapaxes(jac, -1, -2)
    y = np.linalg.solve(jac @ jt + (damping * damping) * _EYE6, err[..., None])
    return (jt @ y)[..., 0]


@dataclass(frozen=True)
class IKConfig:
    """Damped-least-squares settings."""

    damping: float = 0.02  # keeps steps bounded near singularities
    max_step: float = 0.2  # rad per iteration, so one bad Jacobian cannot throw the arm
    control_iters: int = 1  # per control step: the target is close and errors carry over
    solve_iters: int = 200  # iterations for a full solve (resets, tests)
    tol_pos: float = 2e-4  # m
    tol_rot: float = 2e-3  # rad


class DiffIK:
    """Flange-pose IK for the arm, on a scratch MjData so the simulated state is untouched."""

    def __init__(self, model: mujoco.MjModel, index: RobotIndex, cfg: IKConfig | None = None):
        self.model = model
        self.index = index
        self.cfg = cfg or IKConfig()
        self.scratch = mujoco.MjData(model)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self.lo = index.arm_range[:, 0]
        self.hi = index.arm_range[:, 1]

    def flange_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange position (3,) and rotation (3, 3) for arm joints q (7,)."""
        d = self.scratch
        d.qpos[self.index.arm_qpos] = q
        mujoco.mj_kinematics(self.model, d)
        s = self.index.flange_site
        return d.site_xpos[s].copy(), d.site_xmat[s].reshape(3, 3).copy()

    def solve(
        self,
        q_init: np.ndarray,
        target_pos: np.ndarray,
        target_mat: np.ndarray,
        iters: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Arm joints (7,) reaching the target flange pose from q_init, and the final error (6,)."""
        cfg = self.cfg
        m, d, idx = self.model, self.scratch, self.index
        q = np.clip(np.asarray(q_init, dtype=float).copy(), self.lo, self.hi)
        err = np.zeros(6)
        for _ in range(cfg.solve_iters if iters is None else iters):
            d.qpos[idx.arm_qpos] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            s = idx.flange_site
            err = pose_error(d.site_xpos[s], d.site_xmat[s].reshape(3, 3), target_pos, target_mat)
            if np.linalg.norm(err[:3]) < cfg.tol_pos and np.linalg.norm(err[3:]) < cfg.tol_rot:
                break
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, s)
            jac = np.vstack([self._jacp, self._jacr])[:, idx.arm_dof]
            dq = dls_step(jac, err, cfg.damping)
            scale = np.abs(dq).max() / cfg.max_step
            if scale > 1:
                dq /= scale
            q = np.clip(q + dq, self.lo, self.hi)
        else:
            d.qpos[idx.arm_qpos] = q
            mujoco.mj_kinematics(m, d)
            s = idx.flange_site
            err = pose_error(d.site_xpos[s], d.site_xmat[s].reshape(3, 3), target_pos, target_mat)
        return q, err


@dataclass(frozen=True)
class ArmHandActionConfig:
    """Scales of the teacher's action (each component in [-1, 1])."""

    pos_scale: float = 0.02  # m of flange translation per control step (0.2 m/s at 10 Hz)
    rot_scale: float = 0.10  # rad of flange rotation per control step
    hand_scale: float = 0.15  # rad of hand joint-target change per control step
    max_lead_pos: float = 0.04  # m the commanded flange pose may lead the measured one
    max_lead_rot: float = 0.3  # rad, same for orientation (anti-windup when blocked)


class ArmHandController:
    """Action (22,) = delta flange pose (6) + delta hand joint targets (16) -> data.ctrl."""

    action_dim = 22

    def __init__(
        self,
        model: mujoco.MjModel,
        index: RobotIndex,
        cfg: ArmHandActionConfig | None = None,
        ik: IKConfig | None = None,
    ):
        self.index = index
        self.cfg = cfg or ArmHandActionConfig()
        self.ik = DiffIK(model, index, ik)
        self.target_pos = np.zeros(3)
        self.target_mat = np.eye(3)

    def reset(self, data: mujoco.MjData) -> None:
        """Anchor the commanded flange pose at the measured one (after a reset)."""
        s = self.index.flange_site
        self.target_pos = data.site_xpos[s].copy()
        self.target_mat = data.site_xmat[s].reshape(3, 3).copy()

    def apply(self, data: mujoco.MjData, action: np.ndarray) -> None:
        """Write actuator targets for one control step; action components are clipped to [-1, 1]."""
        a = np.clip(np.nan_to_num(action, nan=0.0), -1.0, 1.0)
        idx, cfg = self.index, self.cfg
        s = idx.flange_site
        # The commanded pose integrates the deltas (a zero action holds the pose exactly, where
        # "measured + delta" would drift with the servo lag), but may only lead the measured
        # pose by a bounded amount, so it never winds up while the hand is blocked.
        pos = data.site_xpos[s]
        mat = data.site_xmat[s].reshape(3, 3)
        target_pos = self.target_pos + cfg.pos_scale * a[:3]
        lead = target_pos - pos
        dist = np.linalg.norm(lead)
        if dist > cfg.max_lead_pos:
            target_pos = pos + lead * (cfg.max_lead_pos / dist)
        target_mat = rotvec_to_mat(cfg.rot_scale * a[3:6]) @ self.target_mat
        lead_rot = mat_to_rotvec(target_mat @ mat.T)
        ang = np.linalg.norm(lead_rot)
        if ang > cfg.max_lead_rot:
            target_mat = rotvec_to_mat(lead_rot * (cfg.max_lead_rot / ang)) @ mat
        self.target_pos, self.target_mat = target_pos, target_mat
        q_cmd = data.ctrl[idx.arm_act]
        q, _ = self.ik.solve(q_cmd, target_pos, target_mat, iters=self.ik.cfg.control_iters)
        data.ctrl[idx.arm_act] = q
        hand = data.ctrl[idx.hand_act] + cfg.hand_scale * a[6:22]
        data.ctrl[idx.hand_act] = np.clip(hand, idx.hand_range[:, 0], idx.hand_range[:, 1])


class HandOnlyController:
    """Action (16,) in [-1, 1] = absolute hand joint targets over their ranges; wrist fixed."""

    action_dim = 16

    def __init__(self, model: mujoco.MjModel, index: RobotIndex):
        self.index = index

    def reset(self, data: mujoco.MjData) -> None:
        """Nothing to anchor: targets are absolute."""

    def apply(self, data: mujoco.MjData, action: np.ndarray) -> None:
        """Map [-1, 1] linearly onto each hand joint's range; the arm holds its targets."""
        a = np.clip(np.nan_to_num(action, nan=0.0), -1.0, 1.0)
        lo, hi = self.index.hand_range[:, 0], self.index.hand_range[:, 1]
        data.ctrl[self.index.hand_act] = lo + (a + 1.0) * 0.5 * (hi - lo)
