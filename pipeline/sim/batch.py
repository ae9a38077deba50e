"""N copies of a task stepped by a thread pool, returning batched torch observation groups.

Each copy has its own MjModel (so domain randomisation can differ per copy), MjData and
controller. Physics and the per-copy numpy reads run in worker threads (`mj_step` releases the
GIL); everything per step that is not MuJoCo (surface transforms, keypoint distances, rewards)
is batched torch, so it moves to a GPU unchanged.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch

from pipeline.sim.tasks import Task, make_task
from pipeline.sim.tasks.base import RewardState, quat_to_mat, reward_terms, weighted_reward

_HEALTH_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


@dataclass
class StepResult:
    """One batched step. Shapes: N copies, L keypoints, M surface points, B obstacle boxes."""

    privileged: torch.Tensor  # (N, P) teacher observation
    proprio: torch.Tensor  # (N, J) joint positions (7 arm + 16 hand on the robot tasks)
    explore: dict[str, torch.Tensor]  # what exploration bonuses read, see `BatchedSim.explore`
    reward: torch.Tensor  # (N,) weighted task reward
    reward_terms: dict[str, torch.Tensor]  # (N,) each raw task-reward term
    success: torch.Tensor  # (N,) bool: the episode ended in success at this step
    terminated: torch.Tensor  # (N,) bool: success or failure ended the episode
    truncated: torch.Tensor  # (N,) bool: time limit or unstable physics ended it
    info: dict = field(default_factory=dict)


class BatchedSim:
    """N seeded copies of one task with auto-reset; `step` takes (N, A) actions in [-1, 1]."""

    def __init__(
        self,
        task: Task | str,
        num_envs: int = 64,
        seed: int = 0,
        threads: int | None = None,
        domain_randomization: bool | None = None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.task = make_task(task) if isinstance(task, str) else task
        self.num_envs = n = num_envs
        self.cfg = self.task.cfg
        self.dr = self.cfg.dr.enabled if domain_randomization is None else domain_randomization
        self.threads = max(1, min(threads or 2, n))
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self._chunks = np.array_split(np.arange(n), self.threads)
        base = self.task.model
        self.models = [copy.deepcopy(base) for _ in range(n)]
        self.datas = [mujoco.MjData(m) for m in self.models]
        self.controllers = [self.task.make_controller(m) for m in self.models]
        self.rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n)]
        self.layout = self.task.read_layout()
        self.buf = self.layout.alloc(n)
        self.goal = np.zeros((n, 7))
        self.size_scale = np.ones(n)
        self.steps = torch.zeros(n, dtype=torch.long)
        self.prev_action = torch.zeros(n, self.task.action_dim)
        self.reward_state = RewardState.create(n, self.task.num_keypoints, self.cfg)
        surf = self.task.surface
        self.surface_points = torch.as_tensor(np.array(surf.points), dtype=torch.float32)
        self.surface_normals = torch.as_tensor(np.array(surf.normals), dtype=torch.float32)
        self.surface_regions = torch.as_tensor(np.array(surf.regions), dtype=torch.long)
        self.keypoint_finger = torch.as_tensor(self.task.kp_finger, dtype=torch.long)
        self.keypoint_is_tip = torch.as_tensor(self.task.kp_tip, dtype=torch.bool)
        self._unstable = np.zeros(n, dtype=bool)
        self._obs: dict[str, torch.Tensor] = {}

    # ----- threads --------------------------------------------------------------------------
    def _map(self, fn: Callable[[int], None], ids: np.ndarray | None = None) -> None:
        """Run fn(i) for every copy id, split across the worker threads."""
        if ids is None:
            chunks = self._chunks
        else:
            chunks = [c for c in np.array_split(ids, self.threads) if len(c)]

        def run(chunk: np.ndarray) -> None:
            for i in chunk:
                fn(int(i))

        if self._pool is None or len(chunks) <= 1:
            for c in chunks:
                run(c)
        else:
            for f in [self._pool.submit(run, c) for c in chunks]:
                f.result()

    def close(self) -> None:
        """Stop the worker threads."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> BatchedSim:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ----- per copy -------------------------------------------------------------------------
    def _reset_copy(self, i: int) -> None:
        m, d, rng = self.models[i], self.datas[i], self.rngs[i]
        if self.dr:
            self.size_scale[i] = self.task.randomize_copy(self.task.model, m, rng)
        self.goal[i] = self.task.reset_copy(m, d, rng)
        self.controllers[i].reset(d)
        for w in _HEALTH_WARNINGS:
            d.warning[w].number = 0
        self.task.read_copy(m, d, self.buf, i)

    def _step_copy(self, i: int, action: np.ndarray) -> None:
        m, d = self.models[i], self.datas[i]
        try:
            self.controllers[i].apply(d, action)
            mujoco.mj_step(m, d, nstep=self.cfg.substeps)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            self._unstable[i] = True
            return
        bad = any(d.warning[w].number > 0 for w in _HEALTH_WARNINGS)
        finite = np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
        if bad or not finite or (m.nv and np.abs(d.qacc).max() > self.cfg.max_qacc):
            self._unstable[i] = True
        else:
            self.task.read_copy(m, d, self.buf, i)

    # ----- batch ----------------------------------------------------------------------------
    def reset(self) -> StepResult:
        """Reset every copy; returns observations with zero rewards."""
        self._map(self._reset_copy)
        everyone = torch.ones(self.num_envs, dtype=torch.bool)
        self.reward_state.reset(everyone, self.cfg)
        self.steps.zero_()
        self.prev_action.zero_()
        self._observe()
        z = torch.zeros(self.num_envs)
        f = torch.zeros(self.num_envs, dtype=torch.bool)
        return self._result(z, {}, f, f, f, {"unstable_resets": 0})

    def _reads(self) -> dict[str, torch.Tensor]:
        r = {k: torch.from_numpy(v).float() for k, v in self.buf.items()}
        r["goal_pose"] = torch.from_numpy(self.goal).float()
        return r

    def _observe(self) -> None:
        """Batched observation groups from the current reads (torch)."""
        r = self._reads()
        pose = r["obj_pose"]
        rot = quat_to_mat(pose[:, 3:])  # (N, 3, 3)
        scale = torch.from_numpy(self.size_scale).float()[:, None, None]
        local = self.surface_points[None] * scale  # (N, M, 3)
        surf = torch.einsum("nij,nmj->nmi", rot, local) + pose[:, None, :3]
        normals = torch.einsum("nij,mj->nmi", rot, self.surface_normals)
        dist, nearest = torch.cdist(r["kp_pos"], surf).min(dim=2)  # (N, L)
        self._obs = {
            "reads": r,
            "surface_points": surf,
            "surface_normals": normals,
            "kp_dist": dist,
            "kp_nearest": nearest,
        }

    @property
    def explore(self) -> dict[str, torch.Tensor]:
        """What exploration bonuses read (world frame, metres, newtons).

        keypoints (N, L, 3), keypoint_normals (N, L, 3), keypoint_force (N, L) contact force with
        the target, keypoint_distance (N, L) to the nearest surface point, keypoint_nearest
        (N, L) its index, surface_points / surface_normals (N, M, 3), object_pose (N, 7),
        goal_pose (N, 7), obstacles (N, B, 10) boxes as centre, half sizes, quaternion.
        """
        o, r = self._obs, self._obs["reads"]
        return {
            "keypoints": r["kp_pos"],
            "keypoint_normals": r["kp_normal"],
            "keypoint_force": r["kp_force"],
            "keypoint_distance": o["kp_dist"],
            "keypoint_nearest": o["kp_nearest"],
            "surface_points": o["surface_points"],
            "surface_normals": o["surface_normals"],
            "object_pose": r["obj_pose"],
            "goal_pose": r["goal_pose"],
            "obstacles": r["obstacles"],
        }

    def _result(self, reward, terms, success, terminated, truncated, info) -> StepResult:
        r = self._obs["reads"]
        return StepResult(
            privileged=self.task.privileged(r, self.prev_action),
            proprio=self.task.proprio(r),
            explore=self.explore,
            reward=reward,
            reward_terms=terms,
            success=success,
            terminated=terminated,
            truncated=truncated,
            info=info,
        )

    def step(self, action: torch.Tensor | np.ndarray) -> StepResult:
        """Apply (N, A) actions for one control step; finished copies are reset automatically.

        The observations returned for a finished copy are those of its new episode; its reward,
        success and done flags belong to the step that ended the old one.
        """
        a = torch.as_tensor(action, dtype=torch.float32)
        if a.shape != (self.num_envs, self.task.action_dim):
            raise ValueError(
                f"action shape {tuple(a.shape)} != ({self.num_envs}, {self.task.action_dim})"
            )
        a = torch.nan_to_num(a, nan=0.0).clamp(-1.0, 1.0)
        a_np = a.double().numpy()
        self._unstable[:] = False
        # Phase: physics and per-copy reads, in the worker threads.
        self._map(lambda i: self._step_copy(i, a_np[i]))
        unstable = torch.from_numpy(self._unstable.copy())
        if unstable.any():
            # Their reads are stale or garbage: reset now so the rewards below see sane values.
            self._map(self._reset_copy, np.flatnonzero(self._unstable))
            self.reward_state.reset(unstable, self.cfg)
        self.prev_action = a
        self.steps += 1
        # Phase: observations and rewards, batched torch.
        self._observe()
        r = self._obs["reads"]
        tip = ((r["kp_force"] > self.cfg.contact_force) & self.keypoint_is_tip).any(dim=1)
        gate = self.task.contact_gate(r, tip)
        terms, success = reward_terms(
            self._obs["kp_dist"],
            r["obj_pose"][:, :3],
            r["goal_pose"][:, :3],
            gate,
            self.reward_state,
            self.cfg,
        )
        terms["gate"] = gate.float()
        reward = weighted_reward(terms, self.cfg)
        reward = torch.where(unstable, torch.zeros_like(reward), reward)
        success = success & ~unstable
        terminated = (success | self.task.failed(r)) & ~unstable
        truncated = ((self.steps >= self.cfg.episode_steps) | unstable) & ~terminated
        done = terminated | truncated
        info = {"unstable_resets": int(unstable.sum()), "episode_length": self.steps.clone()}
        # Phase: auto-reset of finished copies (fresh observations for their next episode).
        if done.any():
            ids = np.flatnonzero(done.numpy() & ~self._unstable)
            if len(ids):
                self._map(self._reset_copy, ids)
            self.reward_state.reset(done, self.cfg)
            self.steps[done] = 0
            self.prev_action = torch.where(done[:, None], torch.zeros_like(a), a)
            self._observe()
        return self._result(reward, terms, success, terminated, truncated, info)

    def raw_step(self) -> None:
        """Physics only (no controller, reads, observations or rewards): the benchmark baseline."""
        self._map(lambda i: mujoco.mj_step(self.models[i], self.datas[i], nstep=self.cfg.substeps))
