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


class PressAndDrag:
    """A scripted singulation solution: a fingertip onto the book's top, press, drag it out.

    It exists to show that the task is solvable with this robot and scene (a test keeps it
    so): rise, move over the top face near its front edge, descend until the fingertip has
    pressed for a few steps, then pull towards the robot while pressing down. One instance per
    batch; it keeps each copy's phase and restarts a copy when its episode starts again.
    """

    def __init__(
        self,
        sim: BatchedSim,
        gain: float = 0.7,
        press: float = 0.01,
        curl: float = 0.3,
        keypoint: str = "rh_middle_distal_kp",
    ):
        task = sim.task
        if not isinstance(task, Singulation):
            raise TypeError(f"press-and-drag is written for singulation, not {task.name}")
        self.sim, self.gain, self.press = sim, gain, press
        self.kp = task.hand_names.keypoint_sites.index(keypoint)
        self.half = np.asarray(task.target_shape.size) / 2
        self.hand = np.zeros(16)
        self.hand[[1, 5, 9]] = curl  # MCP flexion of index, middle, ring
        self.phase = np.zeros(sim.num_envs, dtype=int)
        self.pressed = np.zeros(sim.num_envs, dtype=int)

    def __call__(self) -> torch.Tensor:
        sim, cfg = self.sim, self.sim.task.cfg.action
        restarted = sim.steps.numpy() == 0
        self.phase[restarted], self.pressed[restarted] = 0, 0
        ex = sim.explore
        obj = ex["object_pose"].double().numpy()[:, :3]
        kps = ex["keypoints"].double().numpy()[:, self.kp]
        hand_now = sim._obs["reads"]["hand_q"].double().numpy()
        acts = np.zeros((sim.num_envs, sim.task.action_dim))
        for i in range(sim.num_envs):
            top = obj[i] + np.array([-0.02, 0.0, self.half[2]])  # just behind the front edge
            if self.phase[i] == 0:  # over the top face, coming from above
                target = top + np.array([0.0, 0.0, 0.04])
                if kps[i, 2] < top[2] + 0.03:
                    target = np.array([kps[i, 0], kps[i, 1], top[2] + 0.06])
                if np.linalg.norm(kps[i] - top - [0.0, 0.0, 0.04]) < 0.01:
                    self.phase[i] = 1
            elif self.phase[i] == 1:  # down onto the top face
                target = top - np.array([0.0, 0.0, self.press])
                self.pressed[i] += 1
                if kps[i, 2] < top[2] + 0.003 or self.pressed[i] > 12:
                    self.phase[i] = 2
            else:  # pull towards the robot, pressing down
                target = kps[i] + np.array([-0.03, 0.0, -self.press])
            acts[i, :3] = np.clip(self.gain * (target - kps[i]) / cfg.pos_scale, -1, 1)
            acts[i, 6:] = np.clip((self.hand - hand_now[i]) / cfg.hand_scale, -1, 1)
        return torch.as_tensor(acts, dtype=torch.float32)
