"""ContactExplorer: contact coverage-guided exploration (the paper, Sec. 3-4 and appendix A).

Per step, for every copy (batched torch; shapes: N copies, F fingers, L keypoints, M surface
points, K regions, S = 2^H state clusters, B obstacle boxes):
1. the object-state cluster s from the learned hash of [current, goal] object point clouds;
2. ContactQuery: a keypoint is in contact when it lies within delta_dist of a surface point
   and presses with more than delta_force; a finger when one of its keypoints is, at region
   k_f = xi(m_f) of that keypoint's nearest point m_f; the energy's keypoint l_f is the
   finger's nearest to the surface;
3. the coverage counter C (S, F, K) += 1 for every contact (never reset during training);
4. S_contact = 1/F sum_f I_f g(C[s, f, k_f]) and R_contact = alpha [S_contact - S_max]_+;
5. Phi_f = sum_m g(C[s, f, xi(m)]) w_dir w_occ exp(-|p_lf - p_m| / delta),
   S_energy = 1/F sum_f Phi_f and R_energy = beta [S_energy - S_max]_+,
with the episodic maxima restarting at each episode's start.

An articulated object (the opening tasks' lid and base) has several target parts, each a
rigid body with its own canonical surface (`ExploreContext.surface_part`): the surface is the
parts' points, each in its own frame, and the regions are numbered across them; keypoints and
boxes are taken into each part's frame, every part's energy terms are concatenated along the
region axis, a contact's region is that of its nearest point over all parts, and the state
hash sees every part's points moved by its pose (current and goal).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import torch

from pipeline.sim.tasks.base import quat_to_mat
from pipeline.teacher.occlusion import occlude_points
from pipeline.teacher.state_hash import StateHash, StateHashConfig


@dataclass(frozen=True)
class ContactExplorerConfig:
    """ContactExplorer settings; paper values by default, the authors' code's as options."""

    alpha: float = 200.0  # contact coverage reward scale (paper)
    beta: float = 1.28  # energy reaching reward scale (paper)
    count_weight: Literal["sqrt", "sqrt2"] = "sqrt"  # g(c) = 1/sqrt(c+1); code: 1/sqrt(1+2c)
    contact_distance: float | None = None  # delta_dist (m); None: the task's (paper 0.5 cm)
    contact_force: float | None = None  # delta_force (N); None: the task's (paper 0.01 N)
    # delta (m) of the energy kernel; None: the task's (0.03 m on the hand tasks, as in the
    # authors' code; the paper gives none).
    kernel_scale: float | None = None
    # The ray-box occlusion mask: per surface point (the paper's test, default; on a CPU one
    # compiled loop, `occlusion.py`, at about the region mode's cost), once per region centre
    # applied to the region's points (batched torch 3-4x cheaper than the point mode's, but on
    # the authors' retrieval scene more than 1% off the paper's value in 28-40% of the
    # finger-steps with energy) or off (`benchmarks/occlusion_modes.py`).
    occlusion: Literal["region", "point", "off"] = "point"
    # Region mode: region terms below this fraction of their finger's energy skip the test.
    # (Point mode does not use it: there the error is not bounded relative to the result, as
    # with the large terms blocked the skipped ones are all that is left; 1e-4 put 4-7% of
    # retrieval's finger-steps more than 1% off.)
    occlusion_skip: float = 1e-4
    # Point mode: terms below this absolute weight (direction x kernel, at most 1 per point)
    # skip the test, so a finger's Phi moves by at most M times it (1e-4 for 1024 points); on
    # retrieval within 0.1% of the paper's value on every finger-step with energy.
    occlusion_floor: float = 1e-7
    # Progress shaping's running maximum. Paper: one per episode; `cluster_finger`: one per
    # (copy, state cluster, finger); `cluster_keypoint` (authors' code): the energy at every
    # keypoint (not only each finger's nearest), each with its own maximum per (copy, cluster),
    # a keypoint's gain weighted 1 / (F x its finger's keypoints); contact as `cluster_finger`.
    max_scope: Literal["episode", "cluster_finger", "cluster_keypoint"] = "episode"
    use_contact: bool = True  # False: the `energy_only` ablation
    use_energy: bool = True  # False: the `contact_only` ablation
    state_conditioned: bool = True  # False: the `single_state` ablation (one global counter)
    state_points: int = 32  # FPS subset of the surface points fed to the hash, per cloud
    hash: StateHashConfig = field(default_factory=StateHashConfig)


@dataclass(frozen=True)
class ExploreContext:
    """What a bonus needs to know about the task, fixed for a run."""

    num_envs: int
    keypoint_finger: torch.Tensor  # (L,) finger of each keypoint
    surface_points: torch.Tensor  # (M, 3) canonical, object frame
    surface_normals: torch.Tensor  # (M, 3) canonical outward normals
    surface_regions: torch.Tensor  # (M,) region xi(m)
    num_regions: int
    contact_distance: float
    contact_force: float
    privileged_dim: int
    action_dim: int
    kernel_scale: float = 0.03
    hash_bits: int = 5  # H of the object-state hash when the explorer's config leaves it open
    # (M,) the target part of each surface point (None: one part), the parts in order, each a
    # block of points whose regions are one block of region numbers (the first part's first);
    # each part's points are in its own frame, and the explore rows then carry `part_pose`,
    # `part_rot` and `part_goal` (`BatchedSim.explore`).
    surface_part: torch.Tensor | None = None


def count_weight(c: torch.Tensor, kind: str) -> torch.Tensor:
    """g(c): 1/sqrt(c+1) (paper) or 1/sqrt(1+2c) (authors' code)."""
    return torch.rsqrt(c + 1.0) if kind == "sqrt" else torch.rsqrt(1.0 + 2.0 * c)


def farthest_point_indices(points: torch.Tensor, k: int) -> torch.Tensor:
    """(k,) indices of a farthest-point subset of points (M, 3), starting from index 0."""
    m = points.shape[0]
    k = min(k, m)
    chosen = torch.zeros(k, dtype=torch.long)
    dist = torch.full((m,), float("inf"))
    for i in range(1, k):
        dist = torch.minimum(dist, ((points - points[chosen[i - 1]]) ** 2).sum(-1))
        chosen[i] = torch.argmax(dist)
    return chosen


def to_box_frames(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """(N, B, Q, 3) points (N, Q, 3) in the frame of each box (N, B, 15) of their copy."""
    rot = boxes[..., 6:15].reshape(*boxes.shape[:-1], 3, 3)
    return torch.matmul(points[:, None] - boxes[..., None, :3], rot)  # row form R^T (p - c)


def points_in_box_frames(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """(N, Q, B, 3): the same as `to_box_frames` with the box axis after the point axis, as one
    (N, Q, 3) x (N, 3, 3B) product (R^T (p - c) = p R - c R in row form); several times faster
    on a CPU than the broadcast subtraction and small batched matmuls."""
    n, b = boxes.shape[:2]
    rot = boxes[..., 6:15].reshape(n, b, 3, 3)
    rows = rot.permute(0, 2, 1, 3).reshape(n, 3, b * 3)  # [R_1 | R_2 | ...] per copy
    offset = torch.matmul(boxes[..., None, :3], rot).reshape(n, 1, b * 3)  # c_b R_b
    return (torch.bmm(points, rows) - offset).reshape(n, points.shape[1], b, 3)


def slab_hits(o: torch.Tensor, e: torch.Tensor, half: torch.Tensor, eps: float = 1e-4):
    """(...,) bool: the segment o -> e crosses some box; o, e (..., B, 3) in each box's frame,
    half (..., B, 3) its half sizes. A hit must lie strictly inside (0, 1) along the segment;
    `eps` keeps a segment that ends on a box face (an object resting on a floor) clear."""
    # 1/0 = inf keeps the test right for a segment parallel to a slab (its t bounds become
    # +-inf); torch.where here would cost more than the whole test on a CPU.
    inv = (e - o).reciprocal_()
    t1 = (-half - o) * inv
    t2 = (half - o) * inv
    lo, hi = torch.minimum(t1, t2), torch.maximum(t1, t2)
    t_near = lo.amax(-1)
    t_far = hi.amin(-1)
    return ((t_far >= t_near) & (t_far > eps) & (t_near < 1.0 - eps)).any(-1)


def segments_hit_boxes(start: torch.Tensor, end: torch.Tensor, boxes: torch.Tensor):
    """(P,) bool: whether segment start[p] -> end[p] (P, 3) crosses any of boxes[p] (P, B,
    15): centre, half sizes, row-major rotation (box frame -> world), all in one frame."""
    o = to_box_frames(start[:, None], boxes)[:, :, 0]
    e = to_box_frames(end[:, None], boxes)[:, :, 0]
    return slab_hits(o, e, boxes[..., 3:6])


def progress(score: torch.Tensor, best: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Episodic progress shaping: ([score - best]_+, max(best, score))."""
    return torch.clamp(score - best, min=0.0), torch.maximum(best, score)


# What bonuses read from `BatchedSim.explore` (the rollout keeps these, not the lazy entries).
EXPLORE_KEYS = (
    "keypoints",
    "keypoint_normals",
    "keypoint_force",
    "keypoint_distance",
    "object_pose",
    "object_rot",
    "object_scale",
    "goal_pose",
    "obstacles",
    "part_pose",  # these three only with several target parts
    "part_rot",
    "part_goal",
)


# The explore keys of the object's pose, goal and rotation: the target's, or every part's.
_POSE_KEYS = (("object_pose", "goal_pose", "object_rot"), ("part_pose", "part_goal", "part_rot"))


def explore_rows(explore: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The `EXPLORE_KEYS` entries an explore group has (what a rollout keeps of each step)."""
    return {k: explore[k] for k in EXPLORE_KEYS if k in explore}


def _pick(x: torch.Tensor, l_f: torch.Tensor) -> torch.Tensor:
    """Rows of x (R, L, 3), or (R, P, L, 3) per target part, at each finger's keypoint l_f
    (R, F): (R, F, 3) or (R, P, F, 3)."""
    if x.dim() == 3:
        return x.gather(1, l_f[..., None].expand(-1, -1, 3))
    return x.gather(2, l_f[:, None, :, None].expand(-1, x.shape[1], -1, 3))


class SurfacePart(torch.nn.Module):
    """One target part's canonical surface (its own frame) and the per-point constants of
    `ContactExplorer.region_energy`: non-persistent buffers, rebuilt from the context.

    pts, nrm (M_p, 3); regions (M_p,) in [0, k) (the part's own numbering); `offset`: the
    number of its first region in the whole object's.
    """

    def __init__(
        self, pts: torch.Tensor, nrm: torch.Tensor, regions: torch.Tensor, k: int, offset=0
    ):
        super().__init__()
        self.num_regions, self.offset = k, offset
        self.register_buffer("regions", regions.clone(), persistent=False)
        sizes = torch.bincount(regions, minlength=k).clamp(min=1).float()
        self.register_buffer("_region_size", sizes[:, None], persistent=False)  # (K, 1)
        onehot = torch.nn.functional.one_hot(regions, k).float()  # (M, K)
        self.register_buffer("_region_onehot", onehot, persistent=False)
        self.register_buffer("points0", pts.clone(), persistent=False)
        self.register_buffer("normals0", nrm.clone(), persistent=False)
        # Right-hand sides of the pairwise products in `energy` (q: a keypoint / scale):
        # |q - p|^2 = [q, |q|^2, 1] . [-2p, 1, |p|^2] and (q - p).n = [q, 1] . [n, -p.n].
        ones = torch.ones(1, len(pts))
        self.register_buffer(
            "_rhs_d2", torch.cat([-2 * pts.T, ones, (pts * pts).sum(-1)[None]]), persistent=False
        )
        self.register_buffer(
            "_rhs_n", torch.cat([nrm.T, -(pts * nrm).sum(-1)[None]]), persistent=False
        )
        self.register_buffer("_rhs_kn", -nrm.T.contiguous(), persistent=False)
        self.register_buffer("_centers0", (onehot.T @ pts) / self._region_size, persistent=False)
        # Corners of each region's bounding box (K, 8, 3): the occlusion test clears a whole
        # region against a box when all of them are beyond one of the box's face planes.
        lo = torch.stack([pts[regions == r].amin(0) for r in range(k)])
        hi = torch.stack([pts[regions == r].amax(0) for r in range(k)])
        corner = torch.tensor([[i, j, m] for i in (0, 1) for j in (0, 1) for m in (0, 1)])
        self.register_buffer(
            "_region_corners0", lo[:, None] + corner * (hi - lo)[:, None], persistent=False
        )

    @property
    def extent(self) -> float:
        """The part's largest extent (m)."""
        return float((self.points0.max(0).values - self.points0.min(0).values).max())


class Bonus(torch.nn.Module):
    """The interface every exploration bonus implements (a Module: its state is saved).

    compute(explore, done, obs, action) -> (reward (N,), terms {name: (N,)}) for one step;
    compute_rollout(explores, dones, obs, actions) -> (reward (T, N), terms {name: (T, N)})
    for the T steps of a rollout, in order, with the same result as T calls of `compute`
    (the default makes those calls; a bonus may batch them);
    update() -> diagnostics, once per PPO iteration (train its networks);
    rollout_groups() -> (T, N) integer group of each transition of the last rollout (its
    object-state cluster), or None, for PPO's per-group advantage normalisation.
    """

    def compute(self, explore, done, obs=None, action=None):
        raise NotImplementedError

    def rollout_groups(self) -> torch.Tensor | None:
        return None

    def update(self) -> dict[str, float]:
        return {}

    def compute_rollout(
        self,
        explores: list[Mapping[str, torch.Tensor]],
        dones: torch.Tensor,
        obs: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        rewards, terms = [], {}
        for t, ex in enumerate(explores):
            r, tm = self.compute(
                ex,
                dones[t],
                None if obs is None else obs[t],
                None if actions is None else actions[t],
            )
            rewards.append(r)
            for k, v in tm.items():
                terms.setdefault(k, []).append(v)
        return torch.stack(rewards), {k: torch.stack(v) for k, v in terms.items()}


class ContactExplorer(Bonus):
    """The ContactExplorer bonus; its counters, hash and running maxima are its state."""

    name = "contact_explorer"

    def __init__(self, ctx: ExploreContext, cfg: ContactExplorerConfig | None = None, seed=0):
        super().__init__()
        cfg = cfg or ContactExplorerConfig()
        if cfg.hash.bits is None:  # H: the task's (paper default 5)
            cfg = dataclasses.replace(cfg, hash=dataclasses.replace(cfg.hash, bits=ctx.hash_bits))
        self.cfg = cfg
        self.ctx = ctx
        self.num_fingers = int(ctx.keypoint_finger.max()) + 1
        self.num_clusters = 2**cfg.hash.bits if cfg.state_conditioned else 1
        self.delta_dist = cfg.contact_distance or ctx.contact_distance
        self.delta_force = cfg.contact_force or ctx.contact_force
        n, f, k = ctx.num_envs, self.num_fingers, ctx.num_regions
        self.register_buffer("counts", torch.zeros(self.num_clusters, f, k, dtype=torch.float64))
        self.register_buffer("finger_of", ctx.keypoint_finger.clone())
        # (F, L): 0 where the keypoint is the finger's, inf elsewhere (added to (N, 1, L) rows).
        mine = ctx.keypoint_finger[None, :] == torch.arange(f)[:, None]
        inf = torch.tensor(float("inf"))
        self.register_buffer("_other_inf", torch.where(mine, 0.0, inf), persistent=False)
        self.register_buffer("regions", ctx.surface_regions.clone())
        # The target parts: (start, stop) of each one's points, and its surface constants.
        self.part_spans = self._part_spans(ctx)
        self.num_parts = len(self.part_spans)
        pts, nrm = ctx.surface_points.float(), ctx.surface_normals.float()
        surfaces, first = [], 0
        for p, (a, b) in enumerate(self.part_spans):
            reg = ctx.surface_regions[a:b]
            last = k if p == self.num_parts - 1 else int(reg.max()) + 1
            if int(reg.min()) < first or int(reg.max()) >= last:
                raise ValueError("each target part's regions must follow the previous part's")
            surfaces.append(SurfacePart(pts[a:b], nrm[a:b], reg - first, last - first, first))
            first = last
        self.surfaces = torch.nn.ModuleList(surfaces)
        # The hash's points: an FPS subset of each part's surface (the parts' subsets in order).
        fps = [
            farthest_point_indices(ctx.surface_points[a:b], cfg.state_points) + a
            for a, b in self.part_spans
        ]
        idx = torch.cat(fps)
        self.register_buffer("state_local", ctx.surface_points[idx].clone())  # (P, 3)
        ends = itertools.accumulate(len(i) for i in fps)
        self._state_spans = list(itertools.pairwise([0, *ends]))  # each part's hash points
        # Episodic maxima: (N,) per copy, or (N, S, F) per copy, cluster and finger (the
        # energy's (N, S, L) per keypoint under `cluster_keypoint`).
        shape = (n,) if cfg.max_scope == "episode" else (n, self.num_clusters, f)
        self.per_keypoint = cfg.max_scope == "cluster_keypoint"
        e_shape = (n, self.num_clusters, len(ctx.keypoint_finger)) if self.per_keypoint else shape
        self.register_buffer("best_contact", torch.zeros(shape))
        self.register_buffer("best_energy", torch.zeros(e_shape))
        # A keypoint's share of its finger's energy score: 1 / (F x keypoints of its finger).
        per_finger = torch.bincount(ctx.keypoint_finger, minlength=f).float()
        share = 1.0 / (f * per_finger[ctx.keypoint_finger])
        self.register_buffer("_kp_share", share, persistent=False)
        self.register_buffer("cluster_seen", torch.zeros(self.num_clusters, dtype=torch.bool))
        size = max(sp.extent for sp in self.surfaces)  # the largest part's largest extent
        self.hash = (
            StateHash(
                2 * 3 * len(idx), cfg.hash, seed=seed, min_std=cfg.hash.min_std_fraction * size
            )
            if cfg.state_conditioned
            else None
        )
        self._stats: dict[str, list[torch.Tensor]] = {}
        self.energy_chunk = 1024  # (copy, finger) rows per pass of `compute_rollout`'s energy
        self._goal_cache: tuple[torch.Tensor | None, torch.Tensor | None] = (None, None)

    @staticmethod
    def _part_spans(ctx: ExploreContext) -> list[tuple[int, int]]:
        """(start, stop) of each target part's points in the context's surface."""
        m, part = len(ctx.surface_points), ctx.surface_part
        if part is None:
            return [(0, m)]
        sizes = torch.bincount(part)
        blocks = torch.repeat_interleave(torch.arange(len(sizes)), sizes)
        if len(part) != m or (sizes == 0).any() or not torch.equal(part, blocks):
            raise ValueError("surface_part must number the points' parts 0, 1, ... in blocks")
        return list(itertools.pairwise([0, *itertools.accumulate(sizes.tolist())]))

    # The target part's (the first) surface constants, as one-part code and tests read them.
    @property
    def points0(self) -> torch.Tensor:
        return self.surfaces[0].points0

    @property
    def _region_corners0(self) -> torch.Tensor:
        return self.surfaces[0]._region_corners0

    # ----- pieces, each testable on hand-made inputs ------------------------------------------
    def object_state(
        self, object_pose: torch.Tensor, goal_pose: torch.Tensor, object_rot=None
    ) -> torch.Tensor:
        """(N, 2*P*3) [current, goal] object point clouds: canonical points moved by each pose
        (`object_rot` (N, 3, 3), when given, saves converting the current quaternion).

        With several target parts the poses are each part's, (N, parts, 7) and rot (N, parts,
        3, 3): every part's hash points moved by its own pose, the parts in order."""
        rot = quat_to_mat(object_pose[..., 3:]) if object_rot is None else object_rot
        current = self._cloud(rot, object_pose[..., :3])
        return torch.cat([current, self._goal_cloud(goal_pose)], dim=1).reshape(
            object_pose.shape[0], -1
        )

    def _cloud(self, rot: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """(N, P, 3) the hash's canonical points rotated by rot (N, 3, 3), moved to pos (N, 3);
        per target part with rot (N, parts, 3, 3) and pos (N, parts, 3)."""
        if rot.dim() == 3:
            return torch.matmul(rot, self.state_local.T).transpose(1, 2) + pos[:, None]
        return torch.cat(
            [
                torch.matmul(rot[:, p], self.state_local[a:b].T).transpose(1, 2) + pos[:, p, None]
                for p, (a, b) in enumerate(self._state_spans)
            ],
            dim=1,
        )

    def _goal_cloud(self, goal_pose: torch.Tensor) -> torch.Tensor:
        """(N, P, 3) goal clouds; goals change only at resets, so the last ones are reused."""
        key, cloud = self._goal_cache
        if key is None or key.shape != goal_pose.shape or not torch.equal(key, goal_pose):
            cloud = self._cloud(quat_to_mat(goal_pose[..., 3:]), goal_pose[..., :3])
            self._goal_cache = (goal_pose.clone(), cloud)
        return cloud

    def clusters(self, object_pose: torch.Tensor, goal_pose: torch.Tensor) -> torch.Tensor:
        """(N,) state cluster of each copy (all 0 for the single-state ablation); the poses
        as `object_state` takes them."""
        if self.hash is None:
            return torch.zeros(object_pose.shape[0], dtype=torch.long)
        return self.hash.hash(self.object_state(object_pose, goal_pose))

    def contact_query(
        self, dist: torch.Tensor, force: torch.Tensor, kp_obj: torch.Tensor, scale: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per finger: (contact (N, F) bool, region k_f (N, F), keypoint l_f (N, F)).

        dist, force: (N, L) keypoint to nearest surface point distance and the keypoint's
        contact force with the target; kp_obj (N, L, 3) keypoints in the object frame, or
        (N, parts, L, 3) in each target part's frame (the nearest point is then every part's
        nearest, in its frame); scale (N,) object size factor. The nearest surface point m_f
        is only looked up for fingers in contact (k_f is 0 elsewhere and unused).
        """
        # (N, F, L) with other fingers' keypoints at inf -> nearest keypoint per finger.
        _, l_f = (dist.unsqueeze(1) + self._other_inf).min(dim=2)
        # The paper's contact is a keypoint's: within delta_dist of the surface points and
        # pressing with more than delta_force. A finger is in contact when one of its keypoints
        # is, at the region of that keypoint's nearest point (the nearest such keypoint if
        # several). Asking it only of the finger's nearest keypoint misses contacts whenever a
        # neighbour lies nearer to a sampled surface point than the keypoint that presses (Box
        # Push's ball, 8 keypoints 0.11 m apart against points 0.15 m apart: 3 of 411 steps
        # pushing the outer face were counted).
        pressing = (dist < self.delta_dist) & (force > self.delta_force)  # (N, L)
        d_c, l_c = (dist.masked_fill(~pressing, float("inf")).unsqueeze(1) + self._other_inf).min(2)
        contact = torch.isfinite(d_c)
        k_f = torch.zeros_like(l_f)
        if contact.any():
            ni, fi = torch.nonzero(contact, as_tuple=True)
            if kp_obj.dim() == 3:
                kp = kp_obj[ni, l_c[ni, fi]]  # (C, 3)
                pts = self.points0[None] * scale[ni, None, None]
                k_f[ni, fi] = self.regions[((pts - kp[:, None]) ** 2).sum(-1).argmin(dim=1)]
            else:
                k_f[ni, fi] = self._nearest_regions(kp_obj[ni, :, l_c[ni, fi]], scale[ni])
        return contact, k_f, l_f

    def _nearest_regions(self, kp: torch.Tensor, scale: torch.Tensor, chunk: int = 2048):
        """(C,) region of the nearest surface point over every target part of keypoints kp
        (C, parts, 3), each in each part's frame; scale (C,). Squared distances by one product
        per part (`_rhs_d2`: (C, M_p), not (C, M_p, 3)), in chunks of contacts."""
        out = []
        for i in range(0, len(kp), chunk):
            q = kp[i : i + chunk] / scale[i : i + chunk, None, None]  # canonical frames
            best, region = None, None
            for p, sp in enumerate(self.surfaces):
                qp = q[:, p]
                lhs = torch.cat([qp, (qp * qp).sum(-1, keepdim=True), torch.ones(len(qp), 1)], 1)
                d2, m = (lhs @ sp._rhs_d2).min(dim=1)
                r = sp.regions[m] + sp.offset
                if best is None:
                    best, region = d2, r
                else:  # ties: the earlier part (the target first), as the simulation's
                    nearer = d2 < best
                    best, region = torch.where(nearer, d2, best), torch.where(nearer, r, region)
            out.append(region)
        return torch.cat(out)

    def g(self, c: torch.Tensor) -> torch.Tensor:
        return count_weight(c, self.cfg.count_weight)

    def energy(
        self,
        s: torch.Tensor,
        kp: torch.Tensor,
        kp_normal: torch.Tensor,
        scale: torch.Tensor,
        obstacles: torch.Tensor | None,
    ) -> torch.Tensor:
        """(N, F) contact energy Phi_f of the chosen keypoint of each finger.

        Everything in the object frame, where the surface is the canonical one times `scale`:
        s (N,) clusters; kp, kp_normal (N, F, 3) the keypoint l_f and its outward normal;
        scale (N,); obstacles (N, B, 15) boxes or None. With several target parts, kp,
        kp_normal (N, parts, F, 3) and obstacles (N, parts, B, 15) in each part's frame.
        """
        return (
            self.g(self.counts[s]).float() * self.region_energy(kp, kp_normal, scale, obstacles)
        ).sum(-1)

    def region_energy(
        self,
        kp: torch.Tensor,
        kp_normal: torch.Tensor,
        scale: torch.Tensor,
        obstacles: torch.Tensor | None,
    ) -> torch.Tensor:
        """(N, F, K) the energy terms of `energy` summed per region, before the count weight
        g(C[s, f, k]) (which is constant over a region); with several target parts (kp
        (N, parts, F, 3)) each part's terms against its own points, concatenated along K."""
        if kp.dim() == 3:
            return self._part_energy(self.surfaces[0], kp, kp_normal, scale, obstacles)
        return torch.cat(
            [
                self._part_energy(
                    sp,
                    kp[:, p],
                    kp_normal[:, p],
                    scale,
                    None if obstacles is None else obstacles[:, p],
                )
                for p, sp in enumerate(self.surfaces)
            ],
            dim=-1,
        )

    def _part_energy(
        self,
        sp: SurfacePart,
        kp: torch.Tensor,
        kp_normal: torch.Tensor,
        scale: torch.Tensor,
        obstacles: torch.Tensor | None,
    ) -> torch.Tensor:
        """(N, F, K_p) `region_energy` against one part's surface, all in its frame."""
        n, f = kp.shape[:2]
        sc = scale[:, None, None]
        # In the frame scaled by 1/scale the surface is the canonical one: q = kp / scale,
        # |kp - s p| = s |q - p| and the direction terms do not change.
        q = (kp / sc).reshape(n * f, 3)
        ones = torch.ones(n * f, 1)
        d2 = torch.cat([q, (q * q).sum(-1, keepdim=True), ones], 1) @ sp._rhs_d2
        dist = d2.clamp_(min=1e-18).sqrt_()  # (N*F, M) |q - p|
        w_obj = (torch.cat([q, ones], 1) @ sp._rhs_n).div_(dist).clamp_(0.0, 1.0)
        w_kp = (kp_normal.reshape(n * f, 3) @ sp._rhs_kn).clamp_(0.0, 1.0)  # palm-facing
        rate = (scale / -self.kernel_scale).repeat_interleave(f)[:, None]  # exp(-s|q-p|/delta)
        e = w_obj.mul_(w_kp).mul_(dist.mul_(rate).exp_()).reshape(n, f, -1)  # (N, F, M)
        occlusion = self.cfg.occlusion if obstacles is not None and obstacles.shape[1] else "off"
        if occlusion == "point":
            # On a CPU one compiled loop (`occlusion.py`: the same culling and slab test,
            # without the batched path's gathers, which cost several times the tests).
            mask = self._mask_occluded if e.device.type != "cpu" else self._occlude_compiled
            e = mask(
                e,
                kp,
                sp.points0[None] * sc,
                obstacles,
                groups=sp._region_corners0 * sc[..., None],
                group_of=sp.regions,
            )
        # g(C[s, f, xi(m)]) is constant over a region: sum the energy per region first.
        per_region = (e.reshape(n * f, -1) @ sp._region_onehot).reshape(n, f, -1)  # (N,F,K)
        if occlusion == "region":
            per_region = self._mask_occluded(per_region, kp, sp._centers0 * sc, obstacles)
        return per_region

    @property
    def kernel_scale(self) -> float:
        return self.cfg.kernel_scale or self.ctx.kernel_scale

    def _occlude_compiled(self, w, kp, ends, obstacles, groups, group_of=None) -> torch.Tensor:
        """`_mask_occluded`'s point mode as `occlusion.occlude_points` (CPU tensors)."""
        group_of = self.regions if group_of is None else group_of
        return occlude_points(w, kp, ends, obstacles, groups, group_of, self.cfg.occlusion_floor)

    def _mask_occluded(self, w, kp, ends, obstacles, groups=None, group_of=None) -> torch.Tensor:
        """w (N, F, Q) with the terms whose segment keypoint[n, f] -> ends[n, q] crosses an
        obstacle box set to zero.

        Only terms above `occlusion_skip` of their finger's total (region mode, `groups`
        None) or above `occlusion_floor` (point mode) are ray-tested: the others change Phi_f
        by less than Q times that fraction (or floor) whether blocked or not. With `groups`
        ((N, K, 8, 3) or (1, K, 8, 3): corners of a box around the ends of each surface
        region), a region is cleared against a box at once when the keypoint and all its
        corners lie beyond one face plane of the box (plane included): no segment between them
        enters the box, so this changes nothing. On retrieval that leaves about one (term, box)
        pair in ten: a hand above the object is outside every wall's inner plane, and of the
        floor only the regions on the object's bottom face remain. `group_of` (Q,): the group
        of each end (default: the surface regions).
        """
        if groups is None:  # region mode
            live = w > self.cfg.occlusion_skip * w.sum(-1, keepdim=True)
        else:
            live = w > self.cfg.occlusion_floor
        ni, fi, qi = torch.nonzero(live, as_tuple=True)
        if len(ni) == 0:
            return w
        n, f, q = w.shape
        b = obstacles.shape[1]
        if ends.shape[0] != n:
            ends = ends.expand(n, -1, -1)
        half = obstacles[..., 3:6]  # (N, B, 3)
        if groups is None:  # every end its own group
            k, group_of = q, None
            group_pts = ends[:, :, None]
        else:
            k = groups.shape[1]
            group_of = self.regions if group_of is None else group_of
            group_pts = groups.expand(n, -1, -1, -1)
        bit = torch.tensor([1, 4, 16], dtype=torch.uint8)

        def sides(local: torch.Tensor) -> torch.Tensor:
            """(N, P, B) six bits per point and box from the points in each box's frame
            (N, P, B, 3): beyond its +x, ..., -z plane."""
            h = half[:, None]
            above = (local >= h).to(torch.uint8) * bit
            below = (local <= -h).to(torch.uint8) * (bit * 2)
            return (above + below).sum(-1, dtype=torch.uint8)

        c = group_pts.shape[2]
        corners = points_in_box_frames(group_pts.reshape(n, k * c, 3).contiguous(), obstacles)
        corner_sides = sides(corners).reshape(n, k, c, b)
        apart = corner_sides[:, :, 0]
        for j in range(1, c):
            apart = apart & corner_sides[:, :, j]  # (N, K, B): planes the whole group is beyond
        kp_local = points_in_box_frames(kp.contiguous(), obstacles)  # (N, F, B, 3)
        may_block = (sides(kp_local)[:, :, None] & apart[:, None]) == 0  # (N, F, K, B)
        group = qi if group_of is None else group_of.index_select(0, qi)
        pair = may_block.reshape(n * f * k, b).index_select(0, (ni * f + fi) * k + group)
        ti, bi = torch.nonzero(pair, as_tuple=True)  # the (term, box) pairs to slab-test
        if len(ti) == 0:
            return w
        # Both ends of every pair in its box's frame by flat gathers (one index each: far
        # cheaper on a CPU than two-tensor indexing) from every end in every box's frame, one
        # batched product (cheaper than transforming the pairs one by one).
        ends_local = points_in_box_frames(ends.contiguous(), obstacles)  # (N, Q, B, 3)
        nb = ni.index_select(0, ti)
        start = kp_local.reshape(-1, 3).index_select(0, (nb * f + fi.index_select(0, ti)) * b + bi)
        end = ends_local.reshape(-1, 3).index_select(0, (nb * q + qi.index_select(0, ti)) * b + bi)
        box_half = half.reshape(n * b, 3).index_select(0, nb * b + bi)
        hit = slab_hits(start[:, None], end[:, None], box_half[:, None])
        blocked = torch.zeros(len(ni), dtype=torch.bool)
        blocked[ti[hit]] = True
        w = w.clone()
        w.view(-1)[((ni * f + fi) * q + qi)[blocked]] = 0.0
        return w

    def local_frames(self, explore: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """`to_object_frame`, or with several target parts the same in every part's frame:
        keypoints, keypoint_normals (N, parts, L, 3) and obstacles (N, parts, B, 15)."""
        if self.num_parts == 1:
            return self.to_object_frame(explore)
        rot, pose = explore["part_rot"], explore["part_pose"]
        frames = [
            self.to_object_frame(explore, rot[:, p], pose[:, p, :3]) for p in range(self.num_parts)
        ]
        return {k: torch.stack([fr[k] for fr in frames], 1) for k in frames[0]}

    @staticmethod
    def to_object_frame(
        explore: Mapping[str, torch.Tensor],
        rot: torch.Tensor | None = None,
        pos: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Keypoints, their normals and the obstacle boxes in each copy's object frame (or in
        the frame of rot (N, 3, 3), columns its axes, at pos (N, 3): a target part's)."""
        if rot is None:
            rot, pos = explore["object_rot"], explore["object_pose"][:, :3]
        rt = rot.transpose(1, 2)
        kp = torch.bmm(explore["keypoints"] - pos[:, None], rot)  # R^T (p - t), row form
        kpn = torch.bmm(explore["keypoint_normals"], rot)
        out = {"keypoints": kp, "keypoint_normals": kpn}
        boxes = explore.get("obstacles")
        if boxes is not None and boxes.shape[1]:
            n, b = boxes.shape[:2]
            c = torch.bmm(boxes[..., :3] - pos[:, None], rot)
            r_b = torch.matmul(rt[:, None], boxes[..., 6:15].reshape(n, b, 3, 3))
            out["obstacles"] = torch.cat([c, boxes[..., 3:6], r_b.reshape(n, b, 9)], dim=-1)
        return out

    # ----- the bonus interface ----------------------------------------------------------------
    def compute(
        self,
        explore: Mapping[str, torch.Tensor],
        done: torch.Tensor,
        obs: torch.Tensor | None = None,
        action: torch.Tensor | None = None,
        update_counts: bool = True,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(N,) bonus for the transition that reached `explore`, and its logged terms.

        `done` (N,) marks copies whose episode ended at this step: their episodic maxima
        restart afterwards, so the next episode's first step is measured from zero.
        """
        cfg = self.cfg
        s, local, scale, contact, k_f, l_f = self._clusters_and_contacts(explore, update_counts)
        n, f = contact.shape
        if update_counts:
            # C[s, f, k_f] += 1 for every finger in contact (duplicates accumulate).
            sf = s[:, None].expand(n, f)[contact]
            ff = torch.arange(f)[None].expand(n, f)[contact]
            self.counts.index_put_(
                (sf, ff, k_f[contact]),
                torch.ones_like(sf, dtype=self.counts.dtype),
                accumulate=True,
            )
            self.cluster_seen[s] = True
        terms: dict[str, torch.Tensor] = {"contact_rate": contact.float().mean(1)}
        reward = torch.zeros(n)
        rows = torch.arange(n)
        if cfg.use_contact:
            c_now = self.counts[s[:, None], torch.arange(f)[None], k_f]  # (N, F)
            score_f = contact.float() * self.g(c_now).float() / f  # summed: S_contact
            r_c = self._shaped("best_contact", score_f, rows, s)
            terms["contact_score"] = score_f.sum(1)
            terms["contact_reward"] = cfg.alpha * r_c
            reward = reward + cfg.alpha * r_c
        if cfg.use_energy:
            if self.per_keypoint:  # every keypoint, with its finger's counts
                kp, kpn = local["keypoints"], local["keypoint_normals"]
                per_region = self.region_energy(kp, kpn, scale, local.get("obstacles"))
                weights = self.g(self.counts[s][:, self.finger_of]).float()  # (N, L, K)
                phi_l = (weights * per_region).sum(-1)  # (N, L)
                score_e = phi_l * self._kp_share
                phi = self._finger_sums(score_e) * f  # (N, F) a finger's keypoint mean
            else:
                kp, kpn = _pick(local["keypoints"], l_f), _pick(local["keypoint_normals"], l_f)
                phi = self.energy(s, kp, kpn, scale, local.get("obstacles"))
                score_e = phi / f
            r_e = self._shaped("best_energy", score_e, rows, s)
            terms["energy_score"] = phi.mean(1)
            terms["energy_reward"] = cfg.beta * r_e
            reward = reward + cfg.beta * r_e
        self.reset_episodes(done)
        self._stats.setdefault("finger_contact", []).append(contact.float().mean(0))
        self._stats.setdefault("clusters", []).append(s)
        return reward, terms

    def _clusters_and_contacts(self, explore: Mapping[str, torch.Tensor], update_counts: bool):
        """(s, local, scale, contact, k_f, l_f) of a batch of explore rows: state clusters (the
        hash remembers the states for its training when `update_counts`), the object-frame
        keypoints and boxes, the object scale and the ContactQuery."""
        if self.hash is None:
            s = torch.zeros(explore["object_pose"].shape[0], dtype=torch.long)
        else:
            # Several target parts: every part's pose, goal and rotation.
            pose, goal, rot = _POSE_KEYS[self.num_parts > 1]
            state = self.object_state(explore[pose], explore[goal], explore.get(rot))
            s = self.hash.hash(state)
            if update_counts:
                self.hash.observe(state)
        local = self.local_frames(explore)
        scale = explore["object_scale"]
        contact, k_f, l_f = self.contact_query(
            explore["keypoint_distance"], explore["keypoint_force"], local["keypoints"], scale
        )
        return s, local, scale, contact, k_f, l_f

    def compute_rollout(
        self,
        explores: list[Mapping[str, torch.Tensor]],
        dones: torch.Tensor,
        obs: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
        update_counts: bool = True,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """`compute` for the T steps of a rollout at once: (T, N) rewards and terms, equal to
        T calls of `compute` in order (the tests check it).

        The hash does not change within a rollout (it trains at `update`), so every step's
        cluster comes from one batch; the counter seen at step t is the counter before the
        rollout plus the contacts of steps <= t (a cumulative sum of per-step histograms);
        only the episodic maxima need the steps in order (T cheap (N,) updates). Batching
        the T steps saves the per-operation overhead that dominates at N = 64 on a CPU.
        """
        cfg = self.cfg
        t_len, n = dones.shape
        ex = {k: torch.cat([e[k] for e in explores]) for k in EXPLORE_KEYS if k in explores[0]}
        s, local, scale, contact, k_f, l_f = self._clusters_and_contacts(ex, update_counts)
        f, k = self.num_fingers, self.counts.shape[2]
        cells = self.counts.numel()
        # Flat counter cell of every (step, copy, finger) and the counter after each step.
        cell = (s[:, None] * f + torch.arange(f)[None]) * k + k_f  # (T*N, F)
        step = torch.arange(t_len).repeat_interleave(n)  # (T*N,)
        before = self.counts.reshape(1, cells)
        if update_counts:
            hits = (step[:, None] * cells + cell)[contact]
            hist = torch.bincount(hits, minlength=t_len * cells).reshape(t_len, cells)
            running = before + hist.cumsum(0).to(self.counts.dtype)  # (T, cells)
        else:
            running = before.expand(t_len, cells)
        terms: dict[str, torch.Tensor] = {"contact_rate": contact.float().mean(1)}
        reward = torch.zeros(t_len * n)
        if cfg.use_contact:
            c_now = running.reshape(-1)[step[:, None] * cells + cell]  # (T*N, F)
            score_c = contact.float() * self.g(c_now).float() / f
        if cfg.use_energy:
            if self.per_keypoint:
                kp, kpn = local["keypoints"], local["keypoint_normals"]
            else:
                kp, kpn = _pick(local["keypoints"], l_f), _pick(local["keypoint_normals"], l_f)
            boxes = local.get("obstacles")
            # In chunks of about one step's rows: the (rows*F, M) intermediates then stay in
            # the cache (one (T*N*F, M) pass is slower than T passes over a step's rows).
            chunk = max(1, self.energy_chunk // kp.shape[1:-1].numel())  # rows per copy
            per_region = torch.cat(
                [
                    self.region_energy(
                        kp[i : i + chunk],
                        kpn[i : i + chunk],
                        scale[i : i + chunk],
                        None if boxes is None else boxes[i : i + chunk],
                    )
                    for i in range(0, t_len * n, chunk)
                ]
            )  # (T*N, F, K), or (T*N, L, K) per keypoint
            weights = running.reshape(t_len, -1, f * k)[step, s].reshape(-1, f, k)
            if self.per_keypoint:
                weights = weights[:, self.finger_of]  # each keypoint its finger's counts
                score_e = (self.g(weights).float() * per_region).sum(-1) * self._kp_share
                phi = self._finger_sums(score_e) * f  # (T*N, F)
            else:
                phi = (self.g(weights).float() * per_region).sum(-1)  # (T*N, F)
                score_e = phi / f
        rows = torch.arange(n)
        r_c, r_e = torch.zeros(t_len, n), torch.zeros(t_len, n)
        for t in range(t_len):  # the episodic maxima, in step order
            sl = slice(t * n, (t + 1) * n)
            if cfg.use_contact:
                r_c[t] = self._shaped("best_contact", score_c[sl], rows, s[sl])
            if cfg.use_energy:
                r_e[t] = self._shaped("best_energy", score_e[sl], rows, s[sl])
            self.reset_episodes(dones[t])
        if cfg.use_contact:
            terms["contact_score"] = score_c.sum(1)
            terms["contact_reward"] = cfg.alpha * r_c.reshape(-1)
            reward = reward + cfg.alpha * r_c.reshape(-1)
        if cfg.use_energy:
            terms["energy_score"] = phi.mean(1)
            terms["energy_reward"] = cfg.beta * r_e.reshape(-1)
            reward = reward + cfg.beta * r_e.reshape(-1)
        if update_counts:
            self.counts.copy_(running[-1].reshape(self.counts.shape))
            self.cluster_seen[s] = True
        stats = self._stats
        stats.setdefault("finger_contact", []).extend(contact.float().reshape(t_len, n, f).mean(1))
        stats.setdefault("clusters", []).append(s)
        self._groups = s.reshape(t_len, n)
        return reward.reshape(t_len, n), {k2: v.reshape(t_len, n) for k2, v in terms.items()}

    def rollout_groups(self) -> torch.Tensor | None:
        """The state cluster of every transition of the last `compute_rollout`."""
        return getattr(self, "_groups", None)

    def _shaped(self, best: str, score_f: torch.Tensor, rows, s) -> torch.Tensor:
        """(N,) progress reward [S - S_max]_+ of per-finger scores (N, F) (each already / F),
        updating the maxima in buffer `best`: one per episode (paper: S = sum over fingers)
        or one per (copy, cluster, finger) (`max_scope="cluster_finger"`, authors' code)."""
        if self.cfg.max_scope != "episode":
            gain, getattr(self, best)[rows, s] = progress(score_f, getattr(self, best)[rows, s])
            return gain.sum(1)
        gain, new = progress(score_f.sum(1), getattr(self, best))
        setattr(self, best, new)
        return gain

    def _finger_sums(self, per_keypoint: torch.Tensor) -> torch.Tensor:
        """(R, F) sums over each finger's keypoints of (R, L) values."""
        out = torch.zeros(per_keypoint.shape[0], self.num_fingers)
        return out.index_add_(1, self.finger_of, per_keypoint)

    def reset_episodes(self, done: torch.Tensor) -> None:
        """Restart the episodic maxima of the copies in `done` (N,) bool."""
        self.best_contact[done] = 0.0
        self.best_energy[done] = 0.0

    def update(self) -> dict[str, float]:
        """Train the state hash on the states seen since the last update; diagnostics."""
        out = {}
        if self.hash is not None:
            out = {f"hash_{k}": v for k, v in self.hash.update().items()}
        out.update(self.diagnostics())
        self._stats.clear()
        return out

    def diagnostics(self) -> dict[str, float]:
        """Coverage, clusters in use and per-finger contact rates."""
        out = {
            "coverage": float((self.counts > 0).double().mean()),
            # Distinct clusters the states fell into since the last update (the hash keeps
            # learning, so the all-time count overstates what is in use now).
            "clusters_in_use": float(torch.cat(self._stats["clusters"]).unique().numel())
            if self._stats.get("clusters")
            else 0.0,
            "clusters_seen_total": float(self.cluster_seen.sum()),
            "clusters_with_contacts": float((self.counts.sum((1, 2)) > 0).sum()),
        }
        if self._stats.get("finger_contact"):
            rate = torch.stack(self._stats["finger_contact"]).mean(0)
            for fi, r in enumerate(rate.tolist()):
                out[f"contact_rate_finger{fi}"] = r
        return out
