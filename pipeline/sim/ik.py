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


def clean_action(action: np.ndarray) -> np.ndarray:
    """A new array: the action clipped to [-1, 1], NaN entries zeroed (a third of the cost of
    `np.nan_to_num` then `np.clip`)."""
    a = np.clip(action, -1.0, 1.0)
    a[np.isnan(a)] = 0.0
    return a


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


def flange_jacobian(flange_pos, joint_pos, joint_axis) -> np.ndarray:
    """(N, 6, 7) flange Jacobian of a chain of hinges from their world anchors and axes.

    flange_pos (N, 3); joint_pos, joint_axis (N, 7, 3). A hinge's column is [axis x (flange -
    anchor); axis], what `mj_jacSite` gives for the arm's dofs, here for all copies at once.
    """
    lin = np.cross(joint_axis, flange_pos[:, None, :] - joint_pos)
    return np.concatenate([lin, joint_axis], axis=2).transpose(0, 2, 1)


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


def rotvec_to_mat_batch(v: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) rotation matrices (Rodrigues)."""
    angle = np.linalg.norm(v, axis=-1)
    safe = np.where(angle < 1e-12, 1.0, angle)
    k = v / safe[:, None]
    kx = np.zeros((len(v), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def mat_to_rotvec_batch(r: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 3) rotation vectors (log map, robust near 0 and pi)."""
    cos = np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    vee = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], 1)
    sin = np.sin(angle)
    small = sin < 1e-6
    out = vee * (angle / np.where(small, 1.0, 2 * sin))[:, None]
    out[small & (angle < 1.0)] = 0.5 * vee[small & (angle < 1.0)]  # angle ~ 0: first order
    for i in np.flatnonzero(small & (angle >= 1.0)):  # angle ~ pi: axis from R + I
        out[i] = mat_to_rotvec(r[i])
    return out


@dataclass(frozen=True)
class ArmHandActionConfig:
    """Scales of the teacher's action (each component in [-1, 1])."""

    pos_scale: float = 0.02  # m of flange translation per control step (0.2 m/s at 10 Hz)
    rot_scale: float = 0.10  # rad of flange rotation per control step
    hand_scale: float = 0.15  # rad of hand joint-target change per control step
    max_lead_pos: float = 0.04  # m the commanded flange pose may lead the measured one
    max_lead_rot: float = 0.3  # rad, same for orientation (anti-windup when blocked)
    damping: float = 0.02  # damped least squares
    max_joint_step: float = 0.2  # rad of arm joint-target change per control step


class ArmHandController:
    """Batched: action (N, 22) = delta flange pose (6) + delta hand joint targets (16) -> ctrl.

    Everything it reads is a sensor of the task (the flange pose, the arm joints and each
    joint's anchor and axis), so there is no per-copy work: the Jacobian, the targets and the
    damped-least-squares solve run for all copies at once, one (N, 6, 6) solve.
    """

    action_dim = 22
    # The task's sensors it reads: flange pose, arm joints, the joints' world anchors and axes.
    sensor_keys = ("flange_pos", "flange_axes", "arm_q", "arm_joint_pos", "arm_joint_axis")

    def __init__(
        self,
        model: mujoco.MjModel,
        index: RobotIndex,
        n: int,
        cfg: ArmHandActionConfig | None = None,
    ):
        self.index = index
        self.cfg = cfg or ArmHandActionConfig()
        self.nu = model.nu
        self.ctrl = np.zeros((n, model.nu))
        self.target_pos = np.zeros((n, 3))
        self.target_mat = np.tile(np.eye(3), (n, 1, 1))

    def reset_copy(self, i: int, data: mujoco.MjData) -> None:
        """Anchor copy i's commanded pose and targets at its current state."""
        s = self.index.flange_site
        self.target_pos[i] = data.site_xpos[s]
        self.target_mat[i] = data.site_xmat[s].reshape(3, 3)
        self.ctrl[i] = data.ctrl

    def compute(self, reads: dict, action: np.ndarray) -> np.ndarray:
        """(N, nu) actuator targets for one control step from (N, 22) actions in [-1, 1]."""
        a = clean_action(action)
        cfg, idx = self.cfg, self.index
        pos, mat = reads["flange_pos"], np.swapaxes(reads["flange_axes"], 1, 2)
        # The commanded pose integrates the deltas (a zero action holds the pose exactly), but
        # may only lead the measured pose by a bounded amount: no wind-up while blocked.
        tp = self.target_pos + cfg.pos_scale * a[:, :3]
        lead = tp - pos
        dist = np.linalg.norm(lead, axis=1, keepdims=True)
        tp = np.where(
            dist > cfg.max_lead_pos, pos + lead * (cfg.max_lead_pos / np.maximum(dist, 1e-12)), tp
        )
        tm = rotvec_to_mat_batch(cfg.rot_scale * a[:, 3:6]) @ self.target_mat
        lead_rot = mat_to_rotvec_batch(tm @ np.swapaxes(mat, 1, 2))
        ang = np.linalg.norm(lead_rot, axis=1)
        over = ang > cfg.max_lead_rot
        if over.any():
            clipped = lead_rot[over] * (cfg.max_lead_rot / ang[over])[:, None]
            tm[over] = rotvec_to_mat_batch(clipped) @ mat[over]
            lead_rot[over] = clipped
        self.target_pos, self.target_mat = tp, tm
        # One damped-least-squares step from the measured joints towards the commanded pose.
        err = np.concatenate([tp - pos, lead_rot], axis=1)
        jac = flange_jacobian(pos, reads["arm_joint_pos"], reads["arm_joint_axis"])
        dq = dls_step(jac, err, cfg.damping)
        big = np.abs(dq).max(axis=1, keepdims=True) / cfg.max_joint_step
        dq = dq / np.maximum(big, 1.0)
        q = np.clip(reads["arm_q"] + dq, idx.arm_range[:, 0], idx.arm_range[:, 1])
        self.ctrl[:, idx.arm_act] = q
        hand = self.ctrl[:, idx.hand_act] + cfg.hand_scale * a[:, 6:22]
        self.ctrl[:, idx.hand_act] = np.clip(hand, idx.hand_range[:, 0], idx.hand_range[:, 1])
        return self.ctrl


class HandOnlyController:
    """Batched: action (N, 16) in [-1, 1] -> hand joint targets; the arm holds its targets.

    `mode` "absolute": the action maps linearly onto each joint's range; "delta" (the in-hand
    tasks' teacher action, like the hand part of `ArmHandController`): the targets move by
    `hand_scale` rad per unit of action per control step, clipped to the joints' ranges.
    """

    action_dim = 16
    sensor_keys = ()

    def __init__(
        self,
        model: mujoco.MjModel,
        index: RobotIndex,
        n: int,
        mode: str = "absolute",
        hand_scale: float = 0.15,
    ):
        if mode not in ("absolute", "delta"):
            raise ValueError(f"hand-only controller mode must be absolute or delta, got {mode!r}")
        self.index = index
        self.mode = mode
        self.hand_scale = hand_scale
        self.ctrl = np.zeros((n, model.nu))

    def reset_copy(self, i: int, data: mujoco.MjData) -> None:
        """Keep the arm's targets (and, in delta mode, the hand's) as they are after the reset."""
        self.ctrl[i] = data.ctrl

    def compute(self, buf: dict, action: np.ndarray) -> np.ndarray:
        """(N, nu) actuator targets for (N, 16) actions in [-1, 1]; the arm holds its targets."""
        a = clean_action(action)
        idx = self.index
        lo, hi = idx.hand_range[:, 0], idx.hand_range[:, 1]
        if self.mode == "absolute":
            self.ctrl[:, idx.hand_act] = lo + (a + 1.0) * 0.5 * (hi - lo)
        else:
            hand = self.ctrl[:, idx.hand_act] + self.hand_scale * a
            self.ctrl[:, idx.hand_act] = np.clip(hand, lo, hi)
        return self.ctrl
