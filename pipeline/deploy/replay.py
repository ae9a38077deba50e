"""Open-loop replay of a recorded episode: its actions, sent in real time from its first state.

A collected frame k holds the state *before* action k (`sim.qpos`, `sim.qvel`) and action k.
Replay therefore puts the rig in frame 0's state, sends actions 0 .. T-2 at the loop's rate and
compares the object's pose at control step T-1 with frame T-1's: a check that the real-time
rig, the deploy action path and the safety layer reproduce what training simulated.

The episode's domain-randomised physics (friction, masses, sizes, gains: `sim.model`, recorded
by `pipeline collect`) is written into the rig's model first, so a randomised episode replays
as exactly as an unrandomised one. Datasets from before that feature replay with the nominal
physics and diverge by as much as the draw mattered (the report says so). What the dataset
does not store is recovered where it can be: the goal and singulation's fixed books (MuJoCo
mocap bodies) from frame 0's privileged observation.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.deploy.loop import ActionSource
from pipeline.deploy.robot import ACTION_DIM, HAND_ONLY_ACTION_DIM, SimRig
from pipeline.sim.tasks import Task


@dataclass(frozen=True, eq=False)
class RecordedEpisode:
    """One episode's actions and simulator states, frame k = (state before action k, action k)."""

    actions: np.ndarray  # (T, A) in [-1, 1]: A = 22, or 16 for a hand-only task
    qpos: np.ndarray  # (T, nq) MuJoCo positions
    qvel: np.ndarray  # (T, nv) MuJoCo velocities
    privileged: np.ndarray | None = None  # (T, P) teacher observation, for goal and clutter
    model_params: np.ndarray | None = None  # (D,) the episode's randomised physics, if recorded
    index: int = 0  # episode index in its dataset
    source: str = ""  # the dataset it came from

    def __post_init__(self) -> None:
        T = len(self.actions)
        if T < 2:
            raise ValueError(f"an episode to replay needs at least 2 frames, got {T}")
        dims = (ACTION_DIM, HAND_ONLY_ACTION_DIM, 2 * ACTION_DIM)
        if self.actions.ndim != 2 or self.actions.shape[1] not in dims:
            raise ValueError(
                f"actions must be (T, {ACTION_DIM}), (T, {HAND_ONLY_ACTION_DIM}) (hand-only) or "
                f"(T, {2 * ACTION_DIM}) (two robots), got {self.actions.shape}"
            )
        if self.qpos.ndim != 2 or self.qvel.ndim != 2 or len(self.qpos) != T or len(self.qvel) != T:
            raise ValueError(
                f"qpos {self.qpos.shape} and qvel {self.qvel.shape} need one row per action ({T})"
            )

    def __len__(self) -> int:
        return len(self.actions)


def load_episode(root: Path, index: int = 0) -> RecordedEpisode:
    """Episode `index` of the LeRobot dataset at `root` (written by `pipeline collect`)."""
    from pipeline.distill.dataset import episode_frames

    sub, order = episode_frames(
        root,
        index,
        ("action", "sim.qpos", "sim.qvel"),
        "only datasets written with the simulator state (pipeline collect) can be replayed",
    )
    priv = (
        np.asarray(sub["observation.privileged"])[order]
        if "observation.privileged" in sub.column_names
        else None
    )

    def col(name: str) -> np.ndarray:
        return np.asarray(sub[name], dtype=np.float64)[order]

    return RecordedEpisode(
        actions=col("action"),
        qpos=col("sim.qpos"),
        qvel=col("sim.qvel"),
        privileged=None if priv is None else np.asarray(priv, dtype=np.float64),
        model_params=_first_exact(sub, "sim.model", int(order[0])),
        index=index,
        source=str(root),
    )


def _first_exact(sub: Any, name: str, row: int) -> np.ndarray | None:
    """Row `row` of a float64 column as stored (the numpy format rounds to float32)."""
    if name not in sub.column_names:
        return None
    col = sub.with_format("arrow")[name]
    return np.asarray(col[row].values.to_numpy(zero_copy_only=False), dtype=np.float64)


def privileged_part(task: Task, privileged: np.ndarray, name: str) -> np.ndarray | None:
    """The named part of a (P,) privileged observation (task.privileged_layout), or None."""
    layout = task.privileged_layout()
    if name not in layout or privileged.shape[-1] != sum(layout.values()):
        return None
    start = 0
    for key, width in layout.items():
        if key == name:
            return privileged[start : start + width]
        start += width
    return None


def start_scene(task: Task, model: Any, episode: RecordedEpisode) -> dict[str, np.ndarray | None]:
    """Goal (7,) and mocap positions (nmocap, 3) of the episode's start, where recoverable."""
    goal = mocap = None
    if episode.privileged is not None:
        p0 = episode.privileged[0]
        g = privileged_part(task, p0, "goal_pos")
        q = privileged_part(task, p0, "goal_quat")  # tasks with a goal orientation (in-hand)
        if g is not None:
            goal = np.array([*g, *(q if q is not None else (1.0, 0.0, 0.0, 0.0))])
        others = privileged_part(task, p0, "non_target_pos")
        # The fixed clutter of the scenes is its mocap bodies, in the order they were added.
        if others is not None and others.size and others.size == 3 * model.nmocap:
            mocap = others.reshape(model.nmocap, 3)
    return {"goal": goal, "mocap_pos": mocap}


class ReplaySource(ActionSource):
    """Sends a recorded episode's actions 0 .. T-2, then reports that it has finished."""

    name = "replay"
    needs_observation = False  # open loop: sent at the tick, before the cloud is built

    def __init__(self, episode: RecordedEpisode):
        self.episode = episode

    def act(
        self, step: int, points: torch.Tensor | None, proprio: torch.Tensor | None
    ) -> np.ndarray | None:
        if step >= len(self.episode) - 1:
            return None
        return self.episode.actions[step]


def check_replayable(episode: RecordedEpisode, action_dim: int, task: str) -> None:
    """ValueError unless the episode's actions fit the rig's robot."""
    if episode.actions.shape[1] != action_dim:
        raise ValueError(
            f"episode {episode.index} of {episode.source or 'its dataset'} has "
            f"{episode.actions.shape[1]}-d actions; the rig's {task!r} robot takes "
            f"{action_dim}-d ones (a dataset of another task?)"
        )


def prepare_rig(rig: SimRig, episode: RecordedEpisode) -> None:
    """Put the rig in the episode's first state, frozen until the first action arrives."""
    check_replayable(episode, rig.robot.action_dim, rig.task.name)
    if episode.model_params is not None:
        rig.task.apply_randomized_params(rig.model, episode.model_params)
    scene = start_scene(rig.task, rig.model, episode)
    rig.reset_to(episode.qpos[0], episode.qvel[0], scene["goal"], scene["mocap_pos"], freeze=True)


def pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(position error m, rotation angle deg) between two (7,) poses (xyz + wxyz quaternion)."""
    pos = float(np.linalg.norm(a[:3] - b[:3]))
    qa = a[3:] / np.linalg.norm(a[3:])
    qb = b[3:] / np.linalg.norm(b[3:])
    dot = min(1.0, abs(float(qa @ qb)))
    return pos, math.degrees(2.0 * math.acos(dot))


def replay_report(rig: SimRig, episode: RecordedEpisode, wait_s: float = 0.5) -> dict[str, Any]:
    """How far the rig's object ended (and strayed) from the recording, per control step.

    Also the largest robot joint error over the episode (rad), which isolates the action path
    (controller, safety layer, timing) from the object's contact dynamics.
    """
    final = len(episode) - 1
    deadline = time.monotonic() + wait_s
    while len(rig.monitor.qpos) <= final and time.monotonic() < deadline:
        rig.advance()
        time.sleep(0.005)
    qpos = list(rig.monitor.qpos)
    if len(qpos) <= final:
        raise RuntimeError(
            f"the rig reached control step {len(qpos) - 1} of {final}: the replay stopped early"
        )
    a = rig.task.target_qpos
    joints = np.concatenate([np.concatenate([i.arm_qpos, i.hand_qpos]) for i in rig._indices])
    errors = [pose_error(qpos[k][a : a + 7], episode.qpos[k, a : a + 7]) for k in range(final + 1)]
    joint_err = max(
        float(np.abs(qpos[k][joints] - episode.qpos[k, joints]).max()) for k in range(final + 1)
    )
    moved = episode.qpos[final, a : a + 3] - episode.qpos[0, a : a + 3]
    pos, ang = errors[final]
    # Command k should take effect on control boundary k (physics step k * substeps); one that
    # lands elsewhere (a stalled loop, a busy machine) explains a joint error by itself.
    sub = rig.substeps
    offsets = [s - k * sub for k, s in enumerate(rig.command_steps[:final])]
    return {
        "episode": episode.index,
        "dataset": episode.source,
        "physics": "recorded" if episode.model_params is not None else "nominal (not recorded)",
        "steps": final,
        "final_position_error_m": pos,
        "final_angle_error_deg": ang,
        "max_position_error_m": max(e[0] for e in errors),
        "max_angle_error_deg": max(e[1] for e in errors),
        "max_joint_error_rad": joint_err,
        "commands_off_schedule": sum(o != 0 for o in offsets),
        "max_command_offset_ms": max((abs(o) for o in offsets), default=0) * rig.dt * 1e3,
        "object_moved_m": float(np.linalg.norm(moved)),
        "robot_moved_rad": float(
            np.abs(episode.qpos[final, joints] - episode.qpos[0, joints]).max()
        ),
    }
