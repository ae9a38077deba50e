"""Scripted policies for the hand tasks: they show that a scene can be solved by this robot.

`approach_actions` brings a palmar keypoint onto the target's surface (the tests use it to check
that contacts register with the paper's distance and force thresholds); `PressAndDrag` solves
singulation and `HookAndLift` solves retrieval (and the others their tasks: `HandlePinch`,
`SqueezeAndLift`, `LiftLid`). None is a policy worth learning from.
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.sim.batch import BatchedSim
from pipeline.sim.ik import mat_to_rotvec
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
    sim: BatchedSim,
    gain: float = 0.5,
    press: float = 0.004,
    standoff: float = 0.05,
    hint: tuple[np.ndarray, np.ndarray, np.ndarray, int] | None = None,
) -> torch.Tensor:
    """(N, 22) actions moving one palmar keypoint onto the aim point, `press` m past the surface.

    The keypoint first lines up with the aim point `standoff` m out along the surface normal,
    then moves in along the normal: the fingers never sweep across the scene to get there.
    `hint`: (object-frame aim point, its outward normal, hand joint targets (16,), keypoint
    index); singulation has its own (the book's face towards the robot).
    """
    task = sim.task
    if hint is None:
        if not isinstance(task, Singulation):
            raise TypeError(f"approach_actions needs a hint on {task.name} (singulation has one)")
        hint = _hint(task)
    aim, aim_normal, hand_q, kp = hint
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


class _Phases:
    """Per-copy phase of a scripted policy and the steps spent in it; a copy whose episode
    starts again starts again at phase 0."""

    def __init__(self, n: int):
        self.phase = np.zeros(n, dtype=int)
        self.count = np.zeros(n, dtype=int)

    def tick(self, sim: BatchedSim) -> None:
        """Once per control step, before the copies' phases are read."""
        restarted = sim.steps.numpy() == 0
        self.phase[restarted], self.count[restarted] = 0, 0
        self.count += 1

    def go(self, i: int, nxt: int) -> None:
        """Copy i moves on to phase `nxt` (its step count restarts if that is a new phase)."""
        if nxt != self.phase[i]:
            self.phase[i], self.count[i] = nxt, 0


class HookAndLift:
    """A scripted retrieval solution: hook the far face, lift the object up the exit wall, pinch it.

    It shows that the authors' retrieval scene is solvable with this robot (a test keeps it so;
    about 45% of seeded copies succeed within the 10 s episode). The hand keeps the default
    start's orientation (palm down, fingers towards the far wall) with index and ring tucked in
    and the middle finger pointing straight down (`HOOK_HAND`). Per copy, in phases:
    0. the middle fingertip over the top face's far edge;  1. down onto it, pressing;
    2. drag the object onto the exit wall (this opens a 4 cm gap behind it, room for a finger);
    3.-6. back off, up, over the gap and down it, the pad towards the far face;
    7.-8. press the object onto the (slippery) exit wall and lift: the pad's friction carries it;
    9. once it is 5 cm up, close the thumb on the near face above the rim, still lifting;
    10. straight up until it clears the rim;  11. carry its centre to the goal and hold it.
    A copy that loses the object goes back to phase 3. Positions are the middle pad's, read
    through the flange (the finger is soft: its own keypoint sways as it presses).
    """

    PRESS = 0.02  # m past the far face the pad is driven: the pressing (and so friction) force
    THUMB = np.array([1.92, 0.36, -0.76, 1.56])  # thumb pad on the near face, beside the middle
    # A tiled 5 cm cube: the thumb pad 4.7 cm in front of the middle pad and level with it (the
    # cube's near face above the rim), from a search over the thumb's joints.
    THUMB_TILED = np.array([1.923, -0.366, 0.009, 0.252])
    # A tiled cube is pinched once 3 cm up (its near face 1.5 cm above the rim; any later and
    # its bottom clears the rim and the pad pushes it over the near wall), with the thumb
    # closing half as far again past its contact pose.
    TILED_PINCH, TILED_OVERSHOOT = 0.03, 0.5
    SQUEEZE = 0.3  # rad past contact for the middle finger's MCP once pinching

    def __init__(self, sim: BatchedSim, gain: float = 0.6, rot_gain: float = 0.5):
        from pipeline.sim.tasks.retrieval import HOOK_HAND, Retrieval
        from pipeline.sim.tasks.tiled_retrieval import TiledRetrieval

        task = sim.task
        if not isinstance(task, Retrieval | TiledRetrieval):
            raise TypeError(f"hook-and-lift is written for (tiled) retrieval, not {task.name}")
        if isinstance(task, TiledRetrieval) and task.cfg.target_slot >= task.cfg.columns:
            raise ValueError("hook-and-lift lifts a tiled cube of the near row only")
        self.sim, self.task, self.gain, self.rot_gain = sim, task, gain, rot_gain
        self.tiled = isinstance(task, TiledRetrieval)
        n = sim.num_envs
        self.phases = _Phases(n)
        self.half = np.asarray(task.target_shape.size) / 2
        self.hook = np.array(HOOK_HAND)
        self.open = self.hook.copy()
        self.open[12:] = (0.3, 0.0, 0.0, 0.0)  # thumb out of the way while the hand goes in
        self.ready = self.hook[12:].copy()
        # Pinch: the thumb closes past its contact pose by as much again as it moved.
        if self.tiled:
            self.pinch = self.THUMB_TILED + self.TILED_OVERSHOOT * (self.THUMB_TILED - self.ready)
        else:
            self.pinch = self.THUMB + (self.THUMB - self.ready)
        # The flange orientation of the default start and the middle pad in the flange frame.
        self.rot, self.pad_in_flange = task.hook_frame(task.model)

    def _targets(self, i: int, pad: np.ndarray, obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Copy i's pad target (3,) and hand joint targets (16,); advances its phase."""
        c = self.task.cfg
        ph, k = self.phases.phase[i], self.phases.count[i]
        hand = self.open.copy() if ph < 5 else self.hook.copy()
        far, top, y = obj[0] + self.half[0], obj[2] + self.half[2], obj[1]
        rest = c.floor_top + self.half[2]  # the object's centre height standing on the floor
        rim, nxt = c.rim, ph
        if self.tiled:  # the cube's start (under its goal): dragged to the near wall's side
            goal = self.sim.goal[i, :3]
            dragged = goal[0] - (c.gap - 0.002)
        else:  # from the box's middle onto the exit wall (20 mm of clearance)
            goal = np.array(c.goal)
            dragged = c.box_center[0] - 0.017
        if ph == 0:
            target = np.array([far - 0.01, y, rim + 0.03])
            nxt = 1 if np.linalg.norm(pad - target) < 0.01 else 0
        elif ph == 1:
            target = np.array([far - 0.01, y, top - 0.008])
            nxt = 2 if k > 4 else 1
        elif ph == 2:
            target = np.array([pad[0] - 0.03, y, top - 0.008])
            nxt = 3 if obj[0] < dragged or k > 10 else 2
        elif ph == 3:
            target = np.array([far + 0.012, y, pad[2] + 0.005])
            nxt = 4 if k >= 2 else 3
        elif ph == 4:
            target = np.array([far + 0.012, y, rim + 0.025])
            nxt = 5 if pad[2] > rim + 0.018 else 4
        elif ph == 5:
            target = np.array([far + 0.007, y, rim + 0.025])
            nxt = 6 if abs(pad[0] - target[0]) < 0.004 else 5
        elif ph == 6:  # down the gap: the pad a little above the object's middle
            low = rest + 0.008 if self.tiled else rim - 0.07
            target = np.array([far + 0.007, y, low])
            nxt = 7 if pad[2] < low + 0.01 or k > 10 else 6
        elif ph == 7:
            target = np.array([far - self.PRESS, y, pad[2]])
            nxt = 8 if k > 3 else 7
        elif ph == 8:
            target = np.array([far - self.PRESS, y, pad[2] + 0.03])
            # Until the near face is well above the rim (a tiled cube: soon, before the pad
            # pushes it over the near wall's edge).
            if obj[2] > rest + (self.TILED_PINCH if self.tiled else 0.05):
                nxt = 9
            elif obj[2] < rest + 0.004 and k > 6:
                nxt = 3  # it slipped off: try again
        else:
            hand[5] += self.SQUEEZE
            hand[12:] = self.pinch
            if ph == 9:  # (a tiled cube held where it is while the thumb closes)
                lift = 0.0 if self.tiled else 0.012
                target = np.array([far - self.PRESS, y, pad[2] + lift])
                nxt = 10 if k > 8 else 9
            elif ph == 10:
                target = np.array([pad[0], y, pad[2] + 0.03])
                if obj[2] - self.half[2] > rim + 0.03:
                    nxt = 11
                elif obj[2] < rest + 0.01:
                    nxt = 3  # dropped it
            else:
                target = pad + (goal - obj)
        self.phases.go(i, nxt)
        return target, hand

    def __call__(self) -> torch.Tensor:
        sim, task = self.sim, self.task
        cfg = task.cfg.action
        self.phases.tick(sim)
        reads = sim._obs["reads"]
        obj = sim.explore["object_pose"].double().numpy()[:, :3]
        mat = np.swapaxes(reads["flange_axes"].double().numpy(), 1, 2)
        pad = reads["flange_pos"].double().numpy() + mat @ self.pad_in_flange
        hand_now = sim.controller.ctrl[:, task.robot.hand_act]
        acts = np.zeros((sim.num_envs, task.action_dim))
        for i in range(sim.num_envs):
            gain = 1.0 if self.phases.phase[i] == 0 else self.gain  # free space: full speed
            target, hand = self._targets(i, pad[i], obj[i])
            acts[i, :3] = np.clip(gain * (target - pad[i]) / cfg.pos_scale, -1, 1)
            err = mat_to_rotvec(self.rot @ mat[i].T)
            acts[i, 3:6] = np.clip(self.rot_gain * err / cfg.rot_scale, -1, 1)
            # Joint targets relative to the commanded ones (the measured joints lag and sag).
            acts[i, 6:] = np.clip((hand - hand_now[i]) / cfg.hand_scale, -1, 1)
        return torch.as_tensor(acts, dtype=torch.float32)


TILED_PINCH = 0.045
TILED_OVERSHOOT = 0.3


class HandlePinch:
    """A scripted grasping solution for the mug: pinch its handle's bar between the index and
    middle fingers and lift.

    The hand hangs down (the grasping start); per copy: 0. the fingertips' midpoint over the
    bar;  1. down beside it, the bar between the two fingers;  2. the two fingers' MCP
    side joints squeeze towards each other for a few steps;  3. straight up, squeezing.
    """

    SQUEEZE = 0.4  # rad of each MCP side joint towards the other finger

    def __init__(self, sim: BatchedSim, gain: float = 0.7):
        from pipeline.sim.tasks.grasping import HANDLE_BAR, Grasping

        task = sim.task
        if not isinstance(task, Grasping) or task.cfg.object != "mug":
            raise TypeError(f"the handle pinch is written for grasping the mug, not {task.name}")
        self.sim, self.task, self.gain = sim, task, gain
        names = task.hand_names.keypoint_sites
        self.kps = [names.index("rh_index_distal_kp"), names.index("rh_middle_distal_kp")]
        self.bar = np.array(HANDLE_BAR)
        n = sim.num_envs
        self.phases = _Phases(n)

    def __call__(self) -> torch.Tensor:
        sim, task = self.sim, self.task
        cfg = task.cfg.action
        self.phases.tick(sim)
        ex = sim.explore
        pose = ex["object_pose"].double().numpy()
        kp = ex["keypoints"].double().numpy()
        mid = kp[:, self.kps].mean(1)
        hand_now = sim.controller.ctrl[:, task.robot.hand_act]
        acts = np.zeros((sim.num_envs, task.action_dim))
        for i in range(sim.num_envs):
            w, z = pose[i, 3], pose[i, 6]
            yaw = 2 * np.arctan2(z, w)  # the mug only turns about z on the table
            c, s = np.cos(yaw), np.sin(yaw)
            b = self.bar
            bar = pose[i, :3] + np.array([c * b[0] - s * b[1], s * b[0] + c * b[1], b[2]])
            hand = np.zeros(16)
            ph, k = self.phases.phase[i], self.phases.count[i]
            if ph == 0:
                target = bar + np.array([0.0, 0.0, 0.08])
                nxt = 1 if np.linalg.norm(mid[i] - target) < 0.01 else 0
            elif ph == 1:
                target = bar - np.array([0.0, 0.0, 0.005])
                nxt = 2 if mid[i, 2] < bar[2] + 0.005 or k > 15 else 1
            else:
                hand[0], hand[4] = self.SQUEEZE, -self.SQUEEZE  # index and middle MCP side
                target = mid[i] + np.array([0.0, 0.0, 0.05 if ph == 3 else 0.0])
                nxt = 3 if ph == 3 or k > 6 else 2
            self.phases.go(i, nxt)
            acts[i, :3] = np.clip(self.gain * (target - mid[i]) / cfg.pos_scale, -1, 1)
            acts[i, 6:] = np.clip((hand - hand_now[i]) / cfg.hand_scale, -1, 1)
        return torch.as_tensor(acts, dtype=torch.float32)


class SqueezeAndLift:
    """A scripted board-lifting solution: both hands (fingers down, palms facing each other) go
    beside the board's ends, press it between their palms and lift it.

    Phases by control step (every copy resets together): approach beside the ends with a gap,
    press in by `press` (the arm servos push the palm against the board), then rise while
    pressing. Each arm's action drives its flange towards its target and holds its start
    orientation; the hands keep their joints.
    """

    def __init__(
        self,
        sim,
        press: float = 0.03,
        lift: float = 0.40,
        tip_height: float = 0.015,
        approach_steps: int = 15,
        press_steps: int = 10,
    ):
        from pipeline.sim.tasks.bimanual import SIDES, BimanualTask

        if not isinstance(sim.task, BimanualTask):
            raise ValueError(f"SqueezeAndLift needs a bimanual task, not {sim.task.name!r}")
        self.sim, self.task, self.sides = sim, sim.task, SIDES
        self.press, self.lift, self.tip_height = press, lift, tip_height
        self.approach_steps, self.press_steps = approach_steps, press_steps
        self.rot = {s: rot for s, (_, rot) in self.task.start_poses().items()}
        self.k = 0

    def __call__(self) -> torch.Tensor:
        sim, task = self.sim, self.task
        cfg = task.cfg
        reads = sim._obs["reads"]
        obj = sim.explore["object_pose"].double().numpy()[:, :3]
        half_y = cfg.board_size[1] / 2
        acts = np.zeros((sim.num_envs, task.action_dim))
        a = cfg.action
        for j, (side, sign) in enumerate(zip(self.sides, (-1.0, 1.0), strict=True)):
            pos = reads[f"{side}_flange_pos"].double().numpy()
            mat = np.swapaxes(reads[f"{side}_flange_axes"].double().numpy(), 1, 2)
            tips = reads[f"{side}_tip_pos"].double().numpy()
            # The hand's reach below the flange (fingers down): the tips at the board's middle.
            reach = (pos[:, 2] - tips[:, :3, 2].mean(1))[:, None]
            grip_z = cfg.table_top + cfg.board_size[2] / 2 + self.tip_height + reach[:, 0]
            # The palmar plate is about 2 cm off the flange axis, towards the board.
            gap = 0.02 + 0.03 if self.k < self.approach_steps else 0.02 - self.press
            target = np.stack([obj[:, 0], obj[:, 1] + sign * (half_y + gap), grip_z], axis=1)
            if self.k >= self.approach_steps + self.press_steps:
                target[:, 2] = grip_z + self.lift
            acts[:, 22 * j : 22 * j + 3] = np.clip((target - pos) / a.pos_scale, -1, 1)
            for i in range(sim.num_envs):
                err = mat_to_rotvec(self.rot[side] @ mat[i].T)
                acts[i, 22 * j + 3 : 22 * j + 6] = np.clip(err / a.rot_scale, -1, 1)
        self.k += 1
        return torch.as_tensor(acts, dtype=torch.float32)


def _turn_x(v: np.ndarray, angle: float) -> np.ndarray:
    """Vector(s) or matrix columns `v` turned by `angle` about -x (the box's hinge axis)."""
    c, s = np.cos(angle), np.sin(angle)
    turn = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    return turn @ v


class LiftLid:
    """A scripted box-opening solution: the left hand presses the base's +x ledge down, the
    right hand's fingertips go under the lid's overhanging free edge and push it up along the
    hinge's arc to the goal angle, then hold it there.

    Phases by control step (every copy resets together): approach (both hands to their
    stand-off points), slide in (the right fingertips under the overhang, the left ones onto
    the ledge, pressing), lift (the fingertip target turns about the hinge to `angle`), hold.
    Orientations stay at the start; the hands keep their joints.

    The same on the waffle iron (`WaffleOpening`: the task says where): the left hand presses
    the base's handle, the right pads go under the lid's handle and, as the lid turns, slide
    `inward` (4 cm) along it towards the hinge, so that the right arm still reaches the lid
    near a quarter turn, and the left hand's flange keeps its pads' offset from the end of the
    approach (`hold_left`). The task's `lift_lid` gives these.
    """

    def __init__(
        self,
        sim,
        angle: float = 1.62,
        approach_steps: int = 15,
        slide_steps: int = 10,
        lift_steps: int = 50,
        press: float = 0.01,
        push: float = -0.004,
        clearance: float = 0.02,
        lead: float = 0.15,
        inward: float | None = None,
        hold_left: bool | None = None,
    ):
        from pipeline.sim.tasks.bimanual import SIDES, BoxOpening

        if not isinstance(sim.task, BoxOpening):
            raise ValueError(f"LiftLid needs a box- or waffle-opening task, not {sim.task.name!r}")
        self.sim, self.task, self.sides = sim, sim.task, SIDES
        self.angle, self.press, self.push, self.clearance = angle, press, push, clearance
        self.lead = lead
        # The task's own settings where not given (the box's: none; `BoxOpening.lift_lid`).
        opts = sim.task.lift_lid
        self.inward = opts.get("inward", 0.0) if inward is None else inward
        self.hold_left = opts.get("hold_left", False) if hold_left is None else hold_left
        self._left_offset = None
        self.approach_steps, self.slide_steps, self.lift_steps = (
            approach_steps,
            slide_steps,
            lift_steps,
        )
        from pipeline.sim.tasks.bimanual import PALM_UP_FINGERS_LEFT

        # The right hand turns palm up (fingers towards the box) on the way; the left keeps
        # its start orientation.
        self.rot = {"r": PALM_UP_FINGERS_LEFT, "l": self.task.start_poses()["l"][1]}
        # Per side: the fingertip keypoints of the index, middle and ring fingers (their pads).
        fingers, tip = np.asarray(self.task.keypoint_fingers()), self.task.keypoint_is_tip()
        self.tips = {
            s: np.flatnonzero(np.asarray(tip) & np.isin(fingers, [4 * j, 4 * j + 1, 4 * j + 2]))
            for j, s in enumerate(SIDES)
        }
        self.k = 0

    def _tip_targets(self, reads) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Per side (N, 3) world target of the hand's fingertip pads this step, and the
        right hand's (N,) lift angle: the ramp, but never more than `lead` ahead of the lid
        (the pads stay under it when it lags)."""
        task, k = self.task, self.k
        base = reads["base_pos"].double().numpy()
        axes = reads["base_axes"].double().numpy()  # rows: the base's axes in the world
        n = base.shape[0]
        # Left: above the part of the base it holds (the box: its +x ledge), then pressing.
        drop = 0.05 if k < self.approach_steps else -self.press
        left = np.tile(task.hold_point() + np.array([0.0, 0.0, drop]), (n, 1))
        # Right: the pads (palm up) under the overhang (the waffle iron: its lid's handle),
        # pressing up on it, relative to the hinge in the base frame; first in front of the
        # edge, then slid under and turned.
        hinge = task.hinge_offset()
        face, lift = task.lift_offset()
        under = np.array([0.0, face - self.clearance, lift + self.push])
        frac = (k - self.approach_steps - self.slide_steps) / self.lift_steps
        ramp = float(np.clip(frac, 0.0, 1.0)) * self.angle
        lid = task.lid_angle(reads).double().numpy()
        angle = np.minimum(ramp, np.maximum(lid, 0.0) + self.lead)
        if k < self.approach_steps:
            right = np.tile(hinge + under + [0.0, -0.06, -0.01], (n, 1))
            angle[:] = 0.0
        elif self.inward:  # the pads slide along the lid towards the hinge as it turns
            slid = under + np.outer(angle / self.angle, [0.0, self.inward, 0.0])
            right = hinge + np.stack([_turn_x(u, a) for u, a in zip(slid, angle, strict=True)])
        else:
            right = hinge + np.stack([_turn_x(under, a) for a in angle])
        to_world = lambda p: base + (p[:, None, :] @ axes)[:, 0]  # noqa: E731 (per copy)
        return {"r": to_world(right), "l": to_world(left)}, angle

    def __call__(self) -> torch.Tensor:
        sim, task = self.sim, self.task
        a = task.cfg.action
        reads = sim._obs["reads"]
        targets, angle = self._tip_targets(reads)
        acts = np.zeros((sim.num_envs, task.action_dim))
        for j, side in enumerate(self.sides):
            pos = reads[f"{side}_flange_pos"].double().numpy()
            mat = np.swapaxes(reads[f"{side}_flange_axes"].double().numpy(), 1, 2)
            tips = reads["kp_pos"].double().numpy()[:, self.tips[side]].mean(1)
            offset = pos - tips
            if side == "l" and self.hold_left and self.k >= self.approach_steps:
                # Pressing, the pads stick and the fingers bend: the flange keeps the pads'
                # offset from the end of the approach (chasing the pads, it would walk away).
                if self._left_offset is None:
                    self._left_offset = offset
                offset = self._left_offset
            goal = targets[side] + offset  # the flange where the pads reach the target
            acts[:, 22 * j : 22 * j + 3] = np.clip((goal - pos) / a.pos_scale, -1, 1)
            for i in range(sim.num_envs):
                # The right hand turns with the lid (its palm stays on the lid's underside).
                rot = _turn_x(self.rot[side], angle[i]) if side == "r" else self.rot[side]
                err = mat_to_rotvec(rot @ mat[i].T)
                acts[i, 22 * j + 3 : 22 * j + 6] = np.clip(err / a.rot_scale, -1, 1)
        self.k += 1
        return torch.as_tensor(acts, dtype=torch.float32)
