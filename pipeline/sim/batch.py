"""N copies of a task stepped by a thread pool, returning batched torch observation groups.

Each copy has its own MjModel (so domain randomisation can differ per copy), MjData and
controller. Physics and the per-copy reads (one `sensordata` copy) run in worker threads
(`mj_step` releases the GIL); everything per step that is not MuJoCo (surface transforms,
rewards) is batched torch, so it moves to a GPU unchanged, except the keypoint-to-surface
distances: one batched Open3D nearest-neighbour query (a KD-tree over the canonical surface
points; one per target part of an articulated object) on the CPU.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, field

import mujoco
import numpy as np
import open3d as o3d
import torch

from pipeline.sim.tasks import Task, make_task
from pipeline.sim.tasks.base import RewardState

_HEALTH_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)
_BADQPOS, _BADQVEL, _BADQACC = (int(w) for w in _HEALTH_WARNINGS)
_norm = mujoco.mju_norm  # the L2 norm, in C


class SurfaceIndex:
    """Exact nearest canonical surface point of many query points: Open3D's KD-tree search.

    One query for all copies' keypoints beats the dense (N*L, M) distance matrix and gives the
    index as well (measured in the step at N=64: 0.25-0.28 against 0.40 ms on Box Push,
    0.45-0.48 against 0.71 ms on retrieval, before the dense argmin). CPU float32 tensors in
    and out (the simulation's reads are on the CPU anyway). Open3D runs the
    query on its own TBB worker pool, outside `BatchedSim`'s thread settings.
    """

    def __init__(self, points: torch.Tensor):
        self._nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points.numpy()))
        self._nns.knn_index()

    def query(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(Q, 3) float32 points -> (Q,) nearest indices (long) and squared distances."""
        idx, d2 = self._nns.knn_search(o3d.core.Tensor.from_numpy(q.contiguous().numpy()), 1)
        # Copies: an Open3D buffer kept alive inside a torch tensor shows up as a leak report
        # on stderr when the process exits.
        return torch.tensor(idx.numpy()[:, 0], dtype=torch.long), torch.tensor(d2.numpy()[:, 0])


@dataclass
class StepResult:
    """One batched step. Shapes: N copies, L keypoints, M surface points, B obstacle boxes."""

    privileged: torch.Tensor  # (N, P) teacher observation
    proprio: torch.Tensor  # (N, J) joint positions (7 arm + 16 hand on the robot tasks)
    # What exploration bonuses read (see `BatchedSim.explore`). It describes the state the
    # action reached, before any auto-reset, like `reward`; the observation groups above are
    # those of the next episode for copies that finished.
    explore: Mapping[str, torch.Tensor]
    reward: torch.Tensor  # (N,) weighted task reward
    reward_terms: dict[str, torch.Tensor]  # (N,) each raw task-reward term
    success: torch.Tensor  # (N,) bool: the episode ended in success at this step
    terminated: torch.Tensor  # (N,) bool: success or failure ended the episode
    truncated: torch.Tensor  # (N,) bool: time limit or unstable physics ended it
    info: dict = field(default_factory=dict)


class LazyGroup(Mapping):
    """A read-only observation group whose costly entries are computed on first access.

    The thunks capture that step's tensors, so a group read after later steps still holds the
    values of the step that produced it.
    """

    def __init__(self, eager: dict[str, torch.Tensor], lazy: dict[str, Callable[[], torch.Tensor]]):
        self._values = dict(eager)
        self._lazy = dict(lazy)

    def __getitem__(self, key: str) -> torch.Tensor:
        if key not in self._values and key in self._lazy:
            self._values[key] = self._lazy.pop(key)()
        return self._values[key]

    def __iter__(self):
        return iter([*self._values, *self._lazy])

    def __len__(self) -> int:
        return len(self._values) + len(self._lazy)

    def __contains__(self, key: object) -> bool:  # without computing a lazy entry
        return key in self._values or key in self._lazy


class BatchedSim:
    """N seeded copies of one task with auto-reset; `step` takes (N, A) actions in [-1, 1]."""

    def __init__(
        self,
        task: Task | str,
        num_envs: int = 64,
        seed: int = 0,
        threads: int | None = None,
        domain_randomization: bool | None = None,
        torch_threads: int | None = None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.task = make_task(task) if isinstance(task, str) else task
        self.num_envs = n = num_envs
        self.cfg = self.task.cfg
        self.dr = self.cfg.dr.enabled if domain_randomization is None else domain_randomization
        self.threads = max(1, min(threads or 2, n))
        # Torch threads for the per-step tensor work (None: leave torch's setting). Measured on
        # an idle 2-core machine, 2 beat 1 (retrieval 5100 against 4600 steps/s); on a loaded
        # one (another job on the cores) 1 wins, as thread wake-ups then wait for a core.
        self.torch_threads = torch_threads
        self._pool = ThreadPoolExecutor(self.threads - 1) if self.threads > 1 else None
        self._all_ids = list(range(n))
        self._max_qacc = self.cfg.max_qacc
        self._max_qvel = self.cfg.max_qvel
        self._substeps = self.cfg.substeps
        # Sensors (every per-step read) are computed on the last physics step of a control
        # step only: the earlier ones would be overwritten unread (10-14% of a physics step).
        self._flags = int(self.task.model.opt.disableflags)
        self._flags_no_sensors = self._flags | int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        base = self.task.model
        self.models = [copy.deepcopy(base) for _ in range(n)]
        self.datas = [mujoco.MjData(m) for m in self.models]
        # Per-copy views into MuJoCo's memory, made once: the step's per-copy Python runs with
        # the GIL held (it serialises the worker threads), so it is kept to slices and C calls.
        self._opts = [m.opt for m in self.models]
        self._ctrl_views = [d.ctrl for d in self.datas]
        self._sensordata = [d.sensordata for d in self.datas]
        self._qacc = [d.qacc for d in self.datas]
        self._qvel = [d.qvel for d in self.datas]
        self._warnings = [d.warning.number for d in self.datas]
        self.controller = self.task.make_controller(base, n)
        self.rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n)]
        self.layout = self.task.read_layout()
        self.buf, self._step_block = self.layout.alloc(n)
        self._sens_rows = list(self.buf["sensors"])  # row views
        spans = self.layout.spans()
        self._spans = [(k, a, b, self.layout.shapes[k]) for k, (a, b) in spans.items()]
        self._pose_span = self.task.sensor_span(("obj_pos", "obj_quat"))
        self._vel_span = self.task.sensor_span(("obj_linvel", "obj_angvel"))
        self._static_t: dict[str, torch.Tensor] | None = None  # torch static reads, per reset
        self._ctrl = np.zeros((n, base.nu))
        self.goal = np.zeros((n, 7))
        self.size_scale = np.ones(n)
        self.steps = torch.zeros(n, dtype=torch.long)
        self.prev_action = torch.zeros(n, self.task.action_dim)
        self.reward_state = RewardState.create(n, self.task.num_keypoints, self.cfg)
        # The object's surface: every target part's canonical points in that part's own frame,
        # concatenated in part order (the target's first), with the part of each point; the
        # regions are numbered across the parts (the target's, then the next part's, ...).
        surfs = self.task.part_surfaces
        self.num_parts = len(surfs)
        self.surface_points = torch.as_tensor(
            np.concatenate([s.points for s in surfs]), dtype=torch.float32
        )
        self.surface_normals = torch.as_tensor(
            np.concatenate([s.normals for s in surfs]), dtype=torch.float32
        )
        first = np.cumsum([0] + [s.num_regions for s in surfs[:-1]])
        self.surface_regions = torch.as_tensor(
            np.concatenate([s.regions + k for s, k in zip(surfs, first, strict=True)]),
            dtype=torch.long,
        )
        self.surface_part = torch.as_tensor(
            np.concatenate([np.full(s.num_points, p) for p, s in enumerate(surfs)]),
            dtype=torch.long,
        )
        self._point_offsets = [int(k) for k in np.cumsum([0] + [s.num_points for s in surfs])]
        # One KD-tree per part, each in its part's frame (the target's: the object's frame).
        self._surface_indexes = [
            SurfaceIndex(self.surface_points[a:b])
            for a, b in itertools.pairwise(self._point_offsets)
        ]
        self._surface_index = self._surface_indexes[0]
        self._part_reads = [p.reads for p in self.task.object_parts]
        self.part_goal = np.zeros((n, self.num_parts, 7))  # `Task.part_goals`, per reset
        self.surface_layout = self._layout()
        self.keypoint_finger = torch.as_tensor(self.task.kp_finger, dtype=torch.long)
        self.keypoint_is_tip = torch.as_tensor(self.task.kp_tip, dtype=torch.bool)
        self._unstable = np.zeros(n, dtype=bool)
        self._obs: dict[str, torch.Tensor] = {}

    def _layout(self) -> torch.Tensor:
        """(M, 3) the surface points of every part placed as the parts stand in the built
        model (the opening tasks: the lid closed on the base), in the target's frame: for
        pictures (`coverage.png`). A one-part task's canonical points."""
        if self.num_parts == 1:
            return self.surface_points
        m = self.task.model
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        ids = self.task.part_body_ids
        pos, rot = d.xpos[ids], d.xmat[ids].reshape(-1, 3, 3)
        out = []
        for p in range(self.num_parts):
            a, b = self._point_offsets[p], self._point_offsets[p + 1]
            world = self.surface_points[a:b].double().numpy() @ rot[p].T + pos[p]
            out.append((world - pos[0]) @ rot[0])
        return torch.as_tensor(np.concatenate(out), dtype=torch.float32)

    # ----- threads --------------------------------------------------------------------------
    def _map(self, fn: Callable[[int], None], ids: np.ndarray | None = None) -> None:
        """Run fn(i) for every copy id on the worker threads (the calling thread is one).

        Workers pull the next id from one shared iterator (its `next` is atomic under the GIL),
        so a thread whose copies are cheap (no contacts) takes more of them: static chunks
        left one core idle while the other finished the contact-heavy copies.
        """
        todo = self._all_ids if ids is None else [int(i) for i in ids]
        if self._pool is None or len(todo) <= 1:
            for i in todo:
                fn(i)
            return
        it = iter(todo)

        def run() -> None:
            for i in it:
                fn(i)

        # The calling thread is one of the workers: one thread hand-off fewer per map.
        futures = [self._pool.submit(run) for _ in range(self.threads - 1)]
        try:
            run()
        finally:  # never return (or raise) while a worker still steps a copy
            wait(futures)
        for f in futures:
            f.result()  # re-raise a worker's exception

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
        self.task.setup_copy(self.task.model, m, rng, self.dr)
        self.goal[i] = self.task.reset_copy(m, d, rng)
        if self.num_parts > 1:
            self.part_goal[i] = self.task.part_goals(d, self.goal[i])
        self.controller.reset_copy(i, d)
        for w in _HEALTH_WARNINGS:
            d.warning[w].number = 0
        self.task.read_static(m, d, self.buf, i)
        self._static_t = None  # rebuilt from the buffers on the next `_reads`
        self._read(i)

    def _read(self, i: int) -> None:
        """Copy i's sensordata into its row of the batch buffer."""
        self._sens_rows[i][:] = self._sensordata[i]

    def refresh_static(self, i: int) -> None:
        """Re-read copy i's reset-time reads (obstacles, clutter) and take a new `goal[i]`.

        For a state set outside `reset` (the deploy rig replays recorded episodes): those
        reads are otherwise only taken, and turned into torch, at a reset.
        """
        self.task.read_static(self.models[i], self.datas[i], self.buf, i)
        if self.num_parts > 1:  # the other parts' goals: where they stand now
            self.part_goal[i] = self.task.part_goals(self.datas[i], self.goal[i])
        self._static_t = None

    def _step_copy(self, i: int) -> None:
        # Only slices and C calls here: this runs with the GIL held except inside mj_step. The
        # reads happen here, while the copy's data is still in this core's cache (gathered
        # after the map, the 64 copies' reads cost several times more in cache misses).
        m, d = self.models[i], self.datas[i]
        self._ctrl_views[i][:] = self._ctrl[i]
        if self._substeps > 1:
            opt = self._opts[i]
            opt.disableflags = self._flags_no_sensors
            mujoco.mj_step(m, d, nstep=self._substeps - 1)
            opt.disableflags = self._flags
        mujoco.mj_step(m, d)
        w = self._warnings[i]  # MuJoCo flags (and resets) NaN/huge qpos, qvel, qacc itself
        # `not (x <= limit)` is also true for NaN.
        if (
            w[_BADQPOS]
            or w[_BADQVEL]
            or w[_BADQACC]
            or not _norm(self._qacc[i]) <= self._max_qacc
            or not _norm(self._qvel[i]) <= self._max_qvel
        ):
            self._unstable[i] = True
        else:
            self._read(i)

    # ----- batch ----------------------------------------------------------------------------
    def reset(self) -> StepResult:
        """Reset every copy; returns observations with zero rewards."""
        self._map(self._reset_copy)
        self.task.contact_reads(self.buf)
        everyone = torch.ones(self.num_envs, dtype=torch.bool)
        self.reward_state.reset(everyone, self.cfg)
        self.steps.zero_()
        self.prev_action.zero_()
        self._observe()
        z = torch.zeros(self.num_envs)
        f = torch.zeros(self.num_envs, dtype=torch.bool)
        return self._result(z, {}, f, f, f, {"unstable_resets": 0})

    def _reads(self) -> dict[str, torch.Tensor]:
        """The batch reads as float32 torch: fresh copies, so later steps never alter them.

        Per-step reads: one conversion of the whole block, then views into it. Reads that change
        only at a reset (obstacles, goals, sizes) are converted once per reset.
        """
        n = self.num_envs
        block = torch.from_numpy(self._step_block).float()
        r = {k: block[:, a:b].reshape(n, *s) for k, a, b, s in self._spans}
        sens = r.pop("sensors")
        r.update(self.task.sensors(sens))
        if self._static_t is None:
            st = {k: torch.from_numpy(self.buf[k]).float() for k in self.layout.static}
            st["goal_pose"] = torch.from_numpy(self.goal).float()
            st["obstacles"] = torch.cat(
                [st["obstacle_pos"], st["obstacle_size"], st["obstacle_mat"]], 2
            )
            st["scale"] = torch.from_numpy(self.size_scale).float()[:, None, None]
            if self.num_parts > 1:
                st["part_goal"] = torch.from_numpy(self.part_goal).float()
            self._static_t = st
        r.update(self._static_t)
        moving = self.task.moving_obstacle_index
        if len(moving):  # free-body obstacles: their boxes as they are now
            boxes = r["obstacles"].clone()
            axes = r.pop("moving_obstacle_axes").reshape(n, len(moving), 3, 3)
            boxes[:, moving, :3] = r.pop("moving_obstacle_pos").reshape(n, len(moving), 3)
            boxes[:, moving, 6:] = axes.transpose(2, 3).reshape(n, len(moving), 9)
            r["obstacles"] = boxes
        ps, vs = self._pose_span, self._vel_span
        r["obj_pose"] = sens[:, ps] if ps else torch.cat([r["obj_pos"], r["obj_quat"]], dim=1)
        r["obj_vel"] = sens[:, vs] if vs else torch.cat([r["obj_linvel"], r["obj_angvel"]], 1)
        if self.num_parts > 1:  # (N, P, 7) and (N, P, 3, 3): every part's pose, axes as rows
            r["part_pose"] = torch.stack(
                [torch.cat([r[f"{k}_pos"], r[f"{k}_quat"]], 1) for k in self._part_reads], 1
            )
            r["part_axes"] = torch.stack([r[f"{k}_axes"] for k in self._part_reads], 1)
        return r

    def _observe(self, ids: torch.Tensor | None = None) -> None:
        """Batched keypoint-to-surface distances from the current reads.

        Distances are taken in each object's frame against the canonical points, so the
        (N, M, 3) world surface is only built when a consumer asks for it (`explore`). With
        `ids` (the copies just reset) only their rows are recomputed. `kp_dist` and `nearest`
        are the target's (the task's reward reads them); with several target parts,
        `obj_dist` and `obj_nearest` are the nearest over every part's surface (`explore`).
        """
        r = self._reads()
        pose, scale = r["obj_pose"], r["scale"]
        if ids is None:
            rot = r["obj_axes"].transpose(1, 2)  # (N, 3, 3): columns are the object's axes
            nearest, dist = self._distances(r["kp_pos"], pose, rot, scale)
        else:
            o = self._obs
            rot, nearest, dist = o["rot"].clone(), o["nearest"].clone(), o["kp_dist"].clone()
            rot[ids] = r["obj_axes"][ids].transpose(1, 2)
            nearest[ids], dist[ids] = self._distances(
                r["kp_pos"][ids], pose[ids], rot[ids], scale[ids]
            )
        prev = self._obs
        self._obs = {"reads": r, "rot": rot, "scale": scale, "nearest": nearest, "kp_dist": dist}
        if self.num_parts == 1:
            return
        part_rot = r["part_axes"].transpose(-1, -2)  # (N, P, 3, 3): columns, each part's axes
        if ids is None:
            obj_nearest, obj_dist = self._part_distances(
                r["kp_pos"], r["part_pose"], part_rot, scale, nearest, dist
            )
        else:
            obj_nearest, obj_dist = prev["obj_nearest"].clone(), prev["obj_dist"].clone()
            obj_nearest[ids], obj_dist[ids] = self._part_distances(
                r["kp_pos"][ids],
                r["part_pose"][ids],
                part_rot[ids],
                scale[ids],
                nearest[ids],
                dist[ids],
            )
        self._obs |= {"part_rot": part_rot, "obj_nearest": obj_nearest, "obj_dist": obj_dist}

    def _part_distances(self, kp, part_pose, part_rot, scale, nearest, dist):
        """(n, L) each keypoint's nearest point over every part's surface (its index in the
        concatenated surface) and the distance to it, from the target's (`nearest`, `dist`):
        each part's KD-tree queried in that part's frame."""
        idx, d = [nearest], [dist]
        for p in range(1, self.num_parts):
            i_p, d_p = self._distances(
                kp, part_pose[:, p], part_rot[:, p], scale, self._surface_indexes[p]
            )
            idx.append(i_p + self._point_offsets[p])
            d.append(d_p)
        best, part = torch.stack(d).min(dim=0)  # ties: the earlier part (the target first)
        return torch.stack(idx).gather(0, part[None])[0], best

    def _distances(self, kp, pose, rot, scale, index=None) -> tuple[torch.Tensor, torch.Tensor]:
        """(n, L) index of each keypoint's nearest surface point and the distance to it (the
        target's surface, or that of `index`, a part's KD-tree)."""
        kp_obj = torch.bmm(kp - pose[:, None, :3], rot)  # rot's columns: the object's axes
        if self.dr:  # sizes are randomised: canonical points times the copy's scale
            kp_obj = kp_obj / scale
        n, L = kp_obj.shape[:2]
        nearest, d2 = (self._surface_index if index is None else index).query(
            kp_obj.reshape(n * L, 3)
        )
        dist = d2.view(n, L).clamp(min=0.0).sqrt()
        return nearest.view(n, L), dist * scale[:, :, 0] if self.dr else dist

    @property
    def explore(self) -> LazyGroup:
        """What exploration bonuses read (world frame, metres, newtons).

        keypoints (N, L, 3), keypoint_normals (N, L, 3), keypoint_force (N, L) contact force with
        the object, keypoint_distance (N, L) to the nearest surface point, keypoint_nearest
        (N, L) its index, surface_points / surface_normals (N, M, 3), object_pose (N, 7),
        object_rot (N, 3, 3) and object_scale (N,) (domain-randomised size; canonical points
        times scale, rotated, plus position = world points), goal_pose (N, 7), obstacles
        (N, B, 15) boxes as centre (3), half sizes (3) and row-major rotation matrix (9).
        The world surface is computed on first access.

        With several target parts (the opening tasks' lid and base) the surface is every
        part's (`surface_part`: the part of each point), the distance, nearest point and
        force are over all parts, object_* and goal_pose stay the target's, and part_pose
        (N, P, 7), part_rot (N, P, 3, 3) and part_goal (N, P, 7) (`Task.part_goals`) give each
        part's pose, rotation (columns: its axes) and goal, the target's first.
        """
        o, r = self._obs, self._obs["reads"]
        pose, rot, scale = r["obj_pose"], o["rot"], o["scale"]
        pts, nrm = self.surface_points, self.surface_normals
        multi = self.num_parts > 1

        def points() -> torch.Tensor:
            if multi:
                return self._part_cat(pts[None] * scale, o["part_rot"], r["part_pose"])
            return torch.einsum("nij,nmj->nmi", rot, pts[None] * scale) + pose[:, None, :3]

        def normals() -> torch.Tensor:
            if multi:
                return self._part_cat(nrm.expand(len(rot), -1, -1), o["part_rot"], None)
            return torch.einsum("nij,mj->nmi", rot, nrm)

        eager = {
            "keypoints": r["kp_pos"],
            "keypoint_normals": r["kp_normal"],
            "keypoint_force": r["kp_force"],
            "keypoint_distance": o["obj_dist"] if multi else o["kp_dist"],
            "keypoint_nearest": o["obj_nearest"] if multi else o["nearest"],
            "object_pose": pose,
            "object_rot": rot,
            "object_scale": scale[:, 0, 0],
            "goal_pose": r["goal_pose"],
            "obstacles": r["obstacles"],
        }
        if multi:
            eager |= {
                "part_pose": r["part_pose"],
                "part_rot": o["part_rot"],
                "part_goal": r["part_goal"],
            }
        lazy = {"surface_points": points, "surface_normals": normals}
        return LazyGroup(eager, lazy)

    def _part_cat(self, local: torch.Tensor, rot: torch.Tensor, pose: torch.Tensor | None):
        """(N, M, 3) each part's block of `local` (N, M, 3) rotated by its rot (N, P, 3, 3),
        plus its position (pose (N, P, 7); None: directions), concatenated."""
        out = []
        for p in range(self.num_parts):
            a, b = self._point_offsets[p], self._point_offsets[p + 1]
            w = torch.einsum("nij,nmj->nmi", rot[:, p], local[:, a:b])
            out.append(w if pose is None else w + pose[:, p, None, :3])
        return torch.cat(out, 1)

    def _result(
        self, reward, terms, success, terminated, truncated, info, explore=None
    ) -> StepResult:
        r = self._obs["reads"]
        return StepResult(
            privileged=self.task.privileged(r, self.prev_action),
            proprio=self.task.proprio(r),
            explore=self.explore if explore is None else explore,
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
        if self.torch_threads is None:
            return self._step(action)
        prev = torch.get_num_threads()
        torch.set_num_threads(self.torch_threads)
        try:
            return self._step(action)
        finally:
            torch.set_num_threads(prev)

    def _step(self, action: torch.Tensor | np.ndarray) -> StepResult:
        a = torch.as_tensor(action, dtype=torch.float32)
        if a.shape != (self.num_envs, self.task.action_dim):
            raise ValueError(
                f"action shape {tuple(a.shape)} != ({self.num_envs}, {self.task.action_dim})"
            )
        a = torch.nan_to_num(a, nan=0.0).clamp(-1.0, 1.0)
        # Phase: actuator targets for every copy at once (IK included), from the last reads.
        reads = self.task.sensors(self.buf["sensors"], self.controller.sensor_keys) | self.buf
        self._ctrl = self.controller.compute(reads, a.double().numpy())
        # Phase: physics and per-copy reads, in the worker threads.
        self._unstable[:] = False
        self._map(self._step_copy)
        self.task.contact_reads(self.buf)
        n_unstable = int(self._unstable.sum())
        if n_unstable:
            unstable = torch.from_numpy(self._unstable.copy())
            # Their reads are stale or garbage: reset now so the rewards below see sane values.
            bad = np.flatnonzero(self._unstable)
            self._map(self._reset_copy, bad)
            self.task.contact_reads(self.buf, bad)
            self.reward_state.reset(unstable, self.cfg)
        self.prev_action = a
        self.steps += 1
        # Phase: observations and rewards, batched torch.
        self._observe()
        r = self._obs["reads"]
        tip = ((r["kp_force"] > self.cfg.contact_force) & self.keypoint_is_tip).any(dim=1)
        gate = self.task.contact_gate(r, tip)
        terms, success = self.task.reward(r, self._obs["kp_dist"], gate, a, self.reward_state)
        terms["gate"] = gate.float()
        reward = self.task.weighted_reward(terms)
        terminated = success | self.task.failed(r)
        truncated = self.steps >= self.cfg.episode_steps
        if n_unstable:
            reward = torch.where(unstable, torch.zeros_like(reward), reward)
            success = success & ~unstable
            terminated = terminated & ~unstable
            truncated = truncated | unstable
        truncated = truncated & ~terminated
        done = terminated | truncated
        info = {"unstable_resets": n_unstable, "episode_length": self.steps.clone()}
        explore = self.explore  # snapshot before the resets below
        # Phase: auto-reset of finished copies (fresh observations for their next episode).
        if done.any():
            ids = np.flatnonzero(done.numpy() & ~self._unstable)
            if len(ids):
                self._map(self._reset_copy, ids)
                self.task.contact_reads(self.buf, ids)
            self.reward_state.reset(done, self.cfg)
            self.steps[done] = 0
            self.prev_action = torch.where(done[:, None], torch.zeros_like(a), a)
            self._observe(torch.from_numpy(np.flatnonzero(done.numpy())))
        return self._result(reward, terms, success, terminated, truncated, info, explore)

    def raw_step(self, ctrl: np.ndarray | None = None) -> None:
        """Physics only, optionally with (N, nu) actuator targets: the benchmark's baseline.

        Sensors are off (they are the step's reads), so this is the physics alone.
        """

        def one(i: int) -> None:
            m, d = self.models[i], self.datas[i]
            if ctrl is not None:
                d.ctrl[:] = ctrl[i]
            m.opt.disableflags = self._flags_no_sensors
            mujoco.mj_step(m, d, nstep=self.cfg.substeps)
            m.opt.disableflags = self._flags

        self._map(one)
