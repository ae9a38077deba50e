"""A scripted approach for the hand tasks: bring a palmar keypoint onto the target's surface.

Not a policy worth learning from: it shows a new user the robot touching the target, and the
tests use it to check that contacts register with the paper's distance and force thresholds.
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.sim.batch import BatchedSim
from pipeline.sim.tasks.singulation import Singulation


def _hint(task: Singulation) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Object-frame aim point (3,) and outward normal (3,), hand targets (16,), keypoint index."""
    hand = np.zeros(16)
    half = np.asarray(task.target_shape.size) / 2
    kp = task.hand_names.keypoint_sites.index("rh_middle_middle_kp")
    # Press the slightly curled long fingers' pads on the book's face towards the robot.
    hand[[1, 5, 9]] = 0.15
    return np.array([-half[0], 0.0, 0.5 * half[2]]), np.array([-1.0, 0.0, 0.0]), hand, kp


def approach_actions(
    sim: BatchedSim, gain: float = 0.5, press: float = 0.004, standoff: float = 0.05
) -> torch.Tensor:
    """(N, 22) actions moving one palmar keypoint onto the aim point, `press` m past the surface.

    The keypoint first lines up with the aim point `standoff` m out along the surface normal,
    then moves in along the normal: the fingers never sweep across the scene to get there.
    """
    task = sim.task
    if not isinstance(task, Singulation):
        raise TypeError(f"the scripted approach is written for singulation, not {task.name}")
    aim, aim_normal, hand_q, kp = _hint(task)
    ex = sim.explore
    pose = ex["object_pose"].double().numpy()
    kps = ex["keypoints"].double().numpy()[:, kp]
    reads = sim._obs["reads"]
    hand_now = reads["hand_q"].double().numpy()
    acts = np.zeros((sim.num_envs, task.action_dim))
    cfg = task.cfg.action
    for i in range(sim.num_envs):
        w, x, y, z = pose[i, 3:]
        rot = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        n_out = rot @ aim_normal
        surface = pose[i, :3] + rot @ aim
        off = kps[i] - surface
        lateral = off - np.dot(off, n_out) * n_out
        if np.linalg.norm(lateral) > 0.01:
            target = surface + standoff * n_out
        else:
            target = surface - press * n_out
        err = target - kps[i]
        acts[i, :3] = np.clip(gain * err / cfg.pos_scale, -1, 1)
        acts[i, 6:] = np.clip((hand_q - hand_now[i]) / cfg.hand_scale, -1, 1)
    return torch.as_tensor(acts, dtype=torch.float32)
