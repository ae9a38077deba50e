"""ContactExplorer's equations on hand-made inputs, and the learned state hash."""

import dataclasses
import math

import pytest
import torch

import pipeline  # noqa: F401  (configures OpenMP before torch loads)
from pipeline.sim.batch import BatchedSim
from pipeline.sim.tasks.base import quat_to_mat
from pipeline.sim.tasks.box_push import BoxPush, BoxPushConfig
from pipeline.teacher.bonuses import explore_context
from pipeline.teacher.explorer import (
    ContactExplorer,
    ContactExplorerConfig,
    ExploreContext,
    points_in_box_frames,
    segments_hit_boxes,
    slab_hits,
    to_box_frames,
)
from pipeline.teacher.state_hash import StateHash, StateHashConfig

# Four surface points on the plane z = 0 (normals +z), two regions; two fingers of two
# keypoints each.
POINTS = torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.2, 0, 0], [0.21, 0, 0]])
NORMALS = torch.tensor([[0.0, 0, 1]] * 4)
REGIONS = torch.tensor([0, 0, 1, 1])
FAR = torch.tensor([0.0, 0.0, 5.0])


def context(n: int = 2) -> ExploreContext:
    return ExploreContext(
        num_envs=n,
        keypoint_finger=torch.tensor([0, 0, 1, 1]),
        surface_points=POINTS,
        surface_normals=NORMALS,
        surface_regions=REGIONS,
        num_regions=2,
        contact_distance=0.005,
        contact_force=0.01,
        privileged_dim=4,
        action_dim=2,
        kernel_scale=0.03,
    )


def explorer(**cfg) -> ContactExplorer:
    return ContactExplorer(context(), ContactExplorerConfig(**cfg), seed=0)


def explore(kp: torch.Tensor, force: torch.Tensor, kp_normal=None, obstacles=None) -> dict:
    """An explore group for keypoints kp (N, 4, 3) with the object at the origin."""
    n = kp.shape[0]
    dist = torch.cdist(kp, POINTS[None].expand(n, -1, -1)).amin(-1)
    pose = torch.tensor([0.0, 0, 0, 1, 0, 0, 0]).expand(n, 7).clone()
    if kp_normal is None:
        kp_normal = torch.tensor([0.0, 0, -1]).expand(n, 4, 3)  # palms facing down
    return {
        "keypoints": kp,
        "keypoint_normals": kp_normal,
        "keypoint_force": force,
        "keypoint_distance": dist,
        "object_pose": pose,
        "object_rot": torch.eye(3).expand(n, 3, 3),
        "object_scale": torch.ones(n),
        "goal_pose": pose.clone(),
        "obstacles": torch.zeros(n, 0, 15) if obstacles is None else obstacles,
    }


def touching(point: int | None, n: int = 2) -> dict:
    """Keypoint 0 (finger 0) pressing on surface point `point` in every copy; the rest far."""
    kp = FAR.expand(n, 4, 3).clone()
    force = torch.zeros(n, 4)
    if point is not None:
        kp[:, 0] = POINTS[point] + torch.tensor([0.0, 0, 0.002])
        force[:, 0] = 1.0
    return explore(kp, force)


NOT_DONE = torch.zeros(2, dtype=torch.bool)
DONE = torch.ones(2, dtype=torch.bool)


def test_contact_query_finds_the_touched_region_and_needs_force():
    ce = explorer()
    ex = touching(2)
    local = ce.to_object_frame(ex)
    contact, k_f, l_f = ce.contact_query(
        ex["keypoint_distance"], ex["keypoint_force"], local["keypoints"], ex["object_scale"]
    )
    assert contact[:, 0].all() and not contact[:, 1].any()
    assert (k_f[:, 0] == 1).all() and (l_f[:, 0] == 0).all()
    ex["keypoint_force"][:] = 0.001  # close but not pressing: no contact
    contact, _, _ = ce.contact_query(
        ex["keypoint_distance"], ex["keypoint_force"], local["keypoints"], ex["object_scale"]
    )
    assert not contact.any()


def test_a_finger_touches_where_its_pressing_keypoint_is_not_its_nearest_one():
    """The contact is a keypoint's (within delta_dist and pressing): a finger whose keypoint
    nearest to the surface does not press, while another of its keypoints presses within
    delta_dist, touches at the pressing keypoint's region (Box Push's ball: a neighbour of the
    pressing keypoint is often nearer to a sampled surface point)."""
    ce = explorer()
    kp = FAR.expand(2, 4, 3).clone()
    kp[:, 0] = POINTS[0] + torch.tensor([0.0, 0, 0.001])  # nearest, region 0, no force
    kp[:, 1] = POINTS[2] + torch.tensor([0.0, 0, 0.004])  # finger 0 too, region 1, pressing
    force = torch.zeros(2, 4)
    force[:, 1] = 1.0
    ex = explore(kp, force)
    local = ce.to_object_frame(ex)
    contact, k_f, l_f = ce.contact_query(
        ex["keypoint_distance"], ex["keypoint_force"], local["keypoints"], ex["object_scale"]
    )
    assert contact[:, 0].all() and not contact[:, 1].any()
    assert (k_f[:, 0] == 1).all()  # the region the pressing keypoint touches
    assert (l_f[:, 0] == 0).all()  # the energy still takes the finger's nearest keypoint

    def query(kp, force):
        ex = explore(kp, force)
        local = ce.to_object_frame(ex)
        return ce.contact_query(
            ex["keypoint_distance"], ex["keypoint_force"], local["keypoints"], ex["object_scale"]
        )

    # Both of finger 0's keypoints pressing: the nearer one's region.
    force[:, 0] = 1.0
    contact, k_f, _ = query(kp, force)
    assert contact[:, 0].all() and (k_f[:, 0] == 0).all()
    # Pressing, but beyond delta_dist of the surface: no contact.
    kp[:, :2, 2] = 0.02
    contact, _, _ = query(kp, force)
    assert not contact.any()
    # Another finger's keypoint pressing near finger 0's nearest one counts for that finger only.
    kp[:, 0, 2] = 0.001
    kp[:, 2] = POINTS[3] + torch.tensor([0.0, 0, 0.002])
    force[:] = 0.0
    force[:, 2] = 1.0
    contact, k_f, _ = query(kp, force)
    assert not contact[:, 0].any() and contact[:, 1].all() and (k_f[:, 1] == 1).all()


def test_novel_contact_pays_more_than_a_repeated_one():
    # One counter, so the hash's online statistics cannot move the copies between clusters.
    ce = explorer(use_energy=False, state_conditioned=False)
    # Both copies touch the same (cluster, finger, region) in one batched step: each sees
    # the count after both increments, C = 2, and is paid alpha * g(2) / F.
    first, _ = ce.compute(touching(0), DONE)
    assert first == pytest.approx(torch.full((2,), 200 * (1 / math.sqrt(3)) / 2))
    # Next episode, same finger and region (C = 4) ...
    again, _ = ce.compute(touching(0), DONE)
    # ... pays less than a contact on a region never touched.
    novel, _ = ce.compute(touching(2), DONE)
    assert (again < first).all() and (novel > again).all()
    assert novel == pytest.approx(first)
    assert ce.counts[0, 0].tolist() == [4.0, 2.0]  # both copies counted


def test_progress_shaping_pays_improvements_only_and_restarts_each_episode():
    ce = explorer(use_energy=False, state_conditioned=False)
    ce.counts[0, 0, 0] = 10.0  # region 0 is well explored, region 1 is not
    r1, _ = ce.compute(touching(0), NOT_DONE)
    r2, _ = ce.compute(touching(0), NOT_DONE)  # lower score than the episode's best: nothing
    r3, _ = ce.compute(touching(None), NOT_DONE)
    r4, _ = ce.compute(touching(2), DONE)  # a better (novel) contact in the episode pays
    r5, _ = ce.compute(touching(0), NOT_DONE)  # new episode: measured from zero again
    assert (r1 > 0).all() and (r2 == 0).all() and (r3 == 0).all()
    assert (r4 > 0).all() and (r5 > 0).all()


def test_energy_progress_pays_only_when_the_hand_gets_closer():
    ce = explorer(use_contact=False)
    rewards = []
    for z in (0.1, 0.05, 0.08, 0.02):
        kp = FAR.expand(2, 4, 3).clone()
        kp[:, 0] = torch.tensor([0.0, 0, z])
        kp[:, 2] = torch.tensor([0.2, 0, z])
        r, _ = ce.compute(explore(kp, torch.zeros(2, 4)), NOT_DONE)
        rewards.append(r[0].item())
    assert rewards[0] > 0 and rewards[1] > 0 and rewards[2] == 0 and rewards[3] > 0


def test_per_keypoint_maxima_pay_a_second_keypoint_reaching_where_the_first_was():
    """Paper scope: a finger's energy is its nearest keypoint's, with one maximum per episode,
    so its second keypoint arriving where the first already was pays nothing; per keypoint
    (`cluster_keypoint`, the authors' code) that keypoint has its own maximum and is paid."""
    rewards = {}
    for scope in ("episode", "cluster_keypoint"):
        ce = explorer(use_contact=False, max_scope=scope)
        got = []
        for near in (0, 1):  # keypoint 0, then keypoint 1 (both finger 0) over the object
            kp = FAR.expand(2, 4, 3).clone()
            kp[:, near] = torch.tensor([0.0, 0, 0.02])
            r, _ = ce.compute(explore(kp, torch.zeros(2, 4)), NOT_DONE)
            got.append(r[0].item())
        rewards[scope] = got
    assert rewards["episode"][0] > 0 and rewards["episode"][1] == 0
    assert rewards["cluster_keypoint"][0] > 0 and rewards["cluster_keypoint"][1] > 0


def energy_of(ce, kp0, normal0=None, obstacles=None):
    kp = FAR.expand(1, 4, 3).clone()
    kp[0, 0] = kp0
    nrm = torch.tensor([0.0, 0, -1]).expand(1, 4, 3).clone()
    if normal0 is not None:
        nrm[0, 0] = normal0
    ex = explore(kp, torch.zeros(1, 4), nrm, obstacles)
    local = ce.to_object_frame(ex)
    l_f = torch.tensor([[0, 2]])
    pick = l_f[..., None].expand(1, 2, 3)
    return ce.energy(
        torch.zeros(1, dtype=torch.long),
        local["keypoints"].gather(1, pick),
        local["keypoint_normals"].gather(1, pick),
        ex["object_scale"],
        local.get("obstacles"),
    )[0, 0].item()


def test_energy_matches_the_formula_on_a_hand_made_case():
    ce = ContactExplorer(context(1), ContactExplorerConfig(occlusion="off"))
    kp = torch.tensor([0.005, 0.0, 0.03])
    want = 0.0
    for p in POINTS:
        d = (kp - p).norm()
        w_obj = max(0.0, float((kp - p) @ torch.tensor([0.0, 0, 1]) / d))
        want += w_obj * 1.0 * math.exp(-float(d) / 0.03)  # w_kp = 1, g(0) = 1
    assert energy_of(ce, kp) == pytest.approx(want, rel=1e-4)


@pytest.mark.parametrize("occlusion", ["region", "point"])
def test_occluded_and_back_facing_points_add_no_energy(occlusion):
    ce = ContactExplorer(context(1), ContactExplorerConfig(occlusion=occlusion))
    above = torch.tensor([0.005, 0.0, 0.03])
    assert energy_of(ce, above) > 0.1
    # Behind the surface (the points face away from the keypoint).
    assert energy_of(ce, torch.tensor([0.005, 0.0, -0.03])) == 0.0
    # Palm facing away from the surface.
    assert energy_of(ce, above, normal0=torch.tensor([0.0, 0, 1])) == 0.0
    # A thin plate between the keypoint and the surface points.
    plate = torch.cat([torch.tensor([0.1, 0, 0.015, 0.5, 0.5, 0.002]), torch.eye(3).flatten()])
    assert energy_of(ce, above, obstacles=plate.expand(1, 1, 15)) == 0.0
    # The same plate off to the side blocks nothing.
    side = plate.clone()
    side[0] = 2.0
    assert energy_of(ce, above, obstacles=side.expand(1, 1, 15)) == pytest.approx(
        energy_of(ce, above)
    )


def test_energy_prefers_less_explored_regions():
    ce = ContactExplorer(context(1), ContactExplorerConfig(occlusion="off"))
    over_region0 = torch.tensor([0.005, 0.0, 0.01])
    e0 = energy_of(ce, over_region0)
    ce.counts[0, 0, 0] = 99.0  # finger 0 has touched region 0 a lot
    assert energy_of(ce, over_region0) == pytest.approx(e0 * 0.1, rel=1e-3)


def test_segment_box_test():
    box = torch.cat([torch.zeros(3), torch.full((3,), 0.5), torch.eye(3).flatten()])
    start = torch.tensor([[-2.0, 0, 0], [-2.0, 0, 0], [-2.0, 2, 0], [0.0, 0, 2], [2.0, 2.0, 0]])
    end = torch.tensor([[2.0, 0, 0], [-1.0, 0, 0], [2.0, 0, 0], [0.0, 0, 0.5], [2.0, -2.0, 0]])
    hit = segments_hit_boxes(start, end, box.expand(5, 1, 15))
    # Through; stops short; passes by; ends on a face (an object on a table); parallel to a
    # slab and outside it.
    assert hit.tolist() == [True, False, False, False, False]
    # A rotated box: 45 degrees about z reaches x = 0.707 along the x axis.
    c, s_ = math.cos(math.pi / 4), math.sin(math.pi / 4)
    rot = torch.tensor([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
    turned = torch.cat([torch.zeros(3), torch.full((3,), 0.5), rot.flatten()])
    seg = segments_hit_boxes(
        torch.tensor([[0.6, 0, 0.0], [0.75, 0, 0]]),
        torch.tensor([[0.6, 0, 2.0], [0.75, 0, 2]]),
        turned.expand(2, 1, 15),
    )
    assert seg.tolist() == [True, False]


def test_counters_are_kept_per_state_cluster():
    ce = explorer(use_energy=False)
    ce.hash.hash = lambda states: torch.tensor([3, 7])  # copy 0 in cluster 3, copy 1 in 7
    ce.compute(touching(0), DONE)
    ce.compute(touching(0), DONE)
    assert ce.counts[3, 0, 0] == 2 and ce.counts[7, 0, 0] == 2
    assert ce.counts.sum() == 4
    single = explorer(use_energy=False, state_conditioned=False)
    single.compute(touching(0), DONE)
    assert single.counts.shape[0] == 1 and single.counts[0, 0, 0] == 2


def test_hash_gives_one_cluster_for_identical_states_and_separates_different_ones():
    torch.manual_seed(0)
    h = StateHash(12, StateHashConfig(bits=5, epochs=20, buffer_size=2048), seed=0)
    a = torch.zeros(12)
    b = torch.cat([torch.ones(6), -torch.ones(6)]) * 3.0
    states = torch.cat([a + 0.05 * torch.randn(500, 12), b + 0.05 * torch.randn(500, 12)])
    h.observe(states)
    first = h.update()
    for _ in range(10):
        last = h.update()
    assert last["loss"] < first["loss"]
    ids = h.hash(torch.stack([a, a, b, b]))
    assert ids[0] == ids[1] and ids[2] == ids[3]
    assert ids[0] != ids[2]
    # Small noise around a state stays in its cluster.
    noisy = h.hash(a + 0.01 * torch.randn(50, 12))
    assert (noisy == ids[0]).float().mean() > 0.9


def test_diagnostics_report_coverage_clusters_and_finger_rates():
    ce = explorer()
    ce.compute(touching(0), NOT_DONE)
    d = ce.update()
    assert d["coverage"] == pytest.approx(1 / (32 * 2 * 2))
    assert d["clusters_in_use"] >= 1
    assert d["contact_rate_finger0"] == 1.0 and d["contact_rate_finger1"] == 0.0


def test_points_in_box_frames_matches_the_direct_transform():
    gen = torch.Generator().manual_seed(3)
    n, b, q = 3, 4, 5
    quat = torch.nn.functional.normalize(torch.randn(n, b, 4, generator=gen), dim=-1)
    rot = quat_to_mat(quat).reshape(n, b, 9)
    boxes = torch.cat([torch.randn(n, b, 3, generator=gen), torch.rand(n, b, 3), rot], -1)
    pts = torch.randn(n, q, 3, generator=gen)
    want = to_box_frames(pts, boxes).transpose(1, 2)  # (N, Q, B, 3)
    assert torch.allclose(points_in_box_frames(pts, boxes), want, atol=1e-6)


def test_hash_ignores_millimetre_jitter_of_a_coordinate_that_hardly_varies():
    """A box sliding on the floor: its height varies by 0.3 mm (contact settling) while x
    spans metres. The normaliser's std floor (a fraction of the object's size) keeps a 1 mm
    settling from moving the state to another cluster; without it nearly every state moves."""
    gen = torch.Generator().manual_seed(1)
    pts = torch.rand(32, 3, generator=gen) * 2 - 1  # a 2 m object's hash points
    n = 2048
    x = torch.where(torch.rand(n, generator=gen) < 0.5, -3.0, 3.0) + torch.randn(n, generator=gen)
    z = 1 + 3e-4 * torch.randn(n, generator=gen)
    current = pts + torch.stack([x, torch.zeros(n), z], 1)[:, None]
    goal = (pts + torch.tensor([0.0, 0.0, 1.0])).expand(n, -1, -1)
    states = torch.cat([current, goal], 1)
    moved = states.clone()
    moved[:, :32, 2] += 0.001

    def moved_fraction(min_std: float) -> float:
        h = StateHash(192, StateHashConfig(bits=5), seed=0, min_std=min_std)
        h.observe(states.reshape(n, -1)[:1024])
        h.fold_new_states()
        a, b = (h.hash(s.reshape(n, -1)[1024:]) for s in (states, moved))
        return float((a != b).float().mean())

    assert moved_fraction(0.0) > 0.5
    assert moved_fraction(0.05 * 2.0) < 0.1
    with BatchedSim("box_push", num_envs=2, threads=1) as sim:  # the floor: 5% of the 2 m box
        ce = ContactExplorer(explore_context(sim))
    assert ce.hash.norm.min_std == pytest.approx(0.05 * 2.0, rel=0.05)


def test_hash_length_is_the_tasks_unless_the_config_sets_it():
    with BatchedSim(BoxPush(BoxPushConfig(state_hash_bits=2)), num_envs=2, threads=1) as sim:
        ctx = explore_context(sim)
    assert ctx.hash_bits == 2
    assert ContactExplorer(ctx).counts.shape[0] == 4  # the task's H = 2
    cfg = ContactExplorerConfig(hash=StateHashConfig(bits=5))
    assert ContactExplorer(ctx, cfg).counts.shape[0] == 32  # an explicit H wins
    assert ContactExplorer(ctx, ContactExplorerConfig(state_conditioned=False)).num_clusters == 1


def _random_steps(t_len: int = 7, n: int = 2, seed: int = 0):
    """A rollout of hand-made explore groups: keypoints near or on the surface (some pressing),
    a box between some keypoints and the surface, episodes ending at random steps."""

    def move_goal(ex, gen):  # moves the copies between clusters
        ex["goal_pose"][:, 0] = torch.rand(n, generator=gen)

    return _rollout(POINTS, torch.tensor([0.1, 0.0, 0.03]), explore, move_goal, t_len, n, seed)


def _rollout(anchors, box_centre, make, move_goal, t_len, n, seed):
    """T explore groups from `make` with keypoints near random `anchors`, one box at
    `box_centre`, `move_goal(ex, gen)` changing the goals, and random episode ends."""
    gen = torch.Generator().manual_seed(seed)
    box = torch.cat([box_centre, torch.tensor([0.02, 0.05, 0.01])])
    boxes = torch.cat([box, torch.eye(3).reshape(9)]).expand(n, 1, 15)
    steps = []
    for _ in range(t_len):
        anchor = anchors[torch.randint(0, len(anchors), (n, 4), generator=gen)]
        lift = torch.rand(n, 4, 1, generator=gen) * torch.tensor([0.0, 0.0, 0.08])
        kp = anchor + lift + 0.002 * torch.randn(n, 4, 3, generator=gen)
        force = (torch.rand(n, 4, generator=gen) > 0.4).float()
        ex = make(kp, force, obstacles=boxes)
        move_goal(ex, gen)
        steps.append(ex)
    return steps, torch.rand(t_len, n, generator=gen) > 0.7


@pytest.mark.parametrize(
    "cfg",
    [
        {},
        {"max_scope": "cluster_finger"},
        {"max_scope": "cluster_keypoint"},
        {"max_scope": "cluster_keypoint", "occlusion": "point"},
        {"state_conditioned": False},
        {"occlusion": "point"},
        {"use_energy": False},
        {"use_contact": False},
    ],
)
def test_a_batched_rollout_equals_the_steps_one_by_one(cfg):
    steps, dones = _random_steps()
    one_by_one, batched = explorer(**cfg), explorer(**cfg)
    batched.energy_chunk = 3  # several chunks, one not full
    for ce in (one_by_one, batched):
        if ce.hash is not None:
            # A hash that cannot flip a bit on rounding (an untrained one sits at 0.5): the
            # goal's x picks one of four clusters.
            gx = ce.state_local.shape[0] * 3  # the goal cloud's first x
            ce.hash.hash = lambda states, gx=gx: (states[:, gx] * 4).long().clamp(0, 3)
    want = [one_by_one.compute(ex, dones[t]) for t, ex in enumerate(steps)]
    reward, terms = batched.compute_rollout(steps, dones)
    assert reward.shape == dones.shape
    assert torch.allclose(reward, torch.stack([r for r, _ in want]), rtol=1e-5, atol=1e-6)
    for k, v in terms.items():
        assert torch.allclose(v, torch.stack([tm[k] for _, tm in want]), rtol=1e-5, atol=1e-6)
    assert torch.equal(batched.counts, one_by_one.counts) and batched.counts.sum() > 0
    assert torch.equal(batched.best_contact, one_by_one.best_contact)
    assert torch.allclose(batched.best_energy, one_by_one.best_energy)
    assert torch.equal(batched.cluster_seen, one_by_one.cluster_seen)
    if batched.hash is not None:
        assert torch.equal(batched.hash.buffer, one_by_one.hash.buffer)
    assert batched.diagnostics() == pytest.approx(one_by_one.diagnostics())


def test_hash_buffer_keeps_the_newest_states_of_a_batch_larger_than_itself():
    h = StateHash(2, StateHashConfig(bits=2, buffer_size=4), seed=0)
    h.observe(torch.arange(6.0)[:, None].expand(6, 2))
    h.observe(torch.arange(10.0, 17.0)[:, None].expand(7, 2))
    assert sorted(h.buffer[:, 0].tolist()) == [13.0, 14.0, 15.0, 16.0]
    assert int(h.buffer_len) == 4


# The point mode's two implementations: batched torch (a GPU's) and the compiled CPU loop.
POINT_MASKS = ["_mask_occluded", "_occlude_compiled"]


@pytest.mark.parametrize("path", POINT_MASKS)
def test_point_occlusion_culling_changes_no_term_on_the_retrieval_scene(path):
    """The per-point mask clears whole regions against a box by separating planes before any
    ray test; on the authors' retrieval box (walls and floor hugging the object) and keypoints
    all around it, the result must equal a slab test of every (keypoint, point, box)."""
    with BatchedSim("retrieval", num_envs=6, seed=0, threads=1) as sim:
        ex = sim.reset().explore
        ctx = explore_context(sim)
    ce = ContactExplorer(ctx, ContactExplorerConfig(occlusion="point", occlusion_skip=0.0))
    local = ce.to_object_frame(ex)
    boxes = local["obstacles"]  # (N, 5, 15) floor and walls, object frame
    gen = torch.Generator().manual_seed(0)
    n, f = 6, 4
    # Keypoints above, beside, inside the gaps of and under the rim of the box.
    kp = (torch.rand(n, f, 3, generator=gen) - 0.5) * torch.tensor([0.3, 0.3, 0.4])
    kp[:, 0] = torch.tensor([0.04, 0.0, 0.02])  # in the far gap, level with the rim
    ends = ce.points0[None].expand(n, -1, -1)
    w = torch.rand(n, f, ends.shape[1], generator=gen) + 0.1
    got = getattr(ce, path)(w, kp, ends, boxes, groups=ce._region_corners0[None])
    o = to_box_frames(kp.reshape(n, f, 3), boxes)  # (N, B, F, 3)
    e = to_box_frames(ends, boxes)  # (N, B, Q, 3)
    half = boxes[..., 3:6]
    hit = slab_hits(
        o.permute(0, 2, 1, 3)[:, :, None].expand(-1, -1, e.shape[2], -1, -1),
        e.permute(0, 2, 1, 3)[:, None].expand(-1, f, -1, -1, -1),
        half[:, None, None].expand(-1, f, e.shape[2], -1, -1),
    )  # (N, F, Q)
    want = torch.where(hit, 0.0, w)
    assert torch.equal(got, want)
    assert 0.05 < hit.float().mean() < 0.95  # the case tests something both ways


@pytest.mark.parametrize("path", POINT_MASKS)
def test_point_occlusion_skips_only_terms_below_the_floor_and_stays_within_its_bound(path):
    """Terms whose weight is under `occlusion_floor` keep their value untested; every other
    term is tested, so a finger's energy is off the every-term value by at most Q x floor."""
    with BatchedSim("retrieval", num_envs=4, seed=0, threads=1) as sim:
        ex = sim.reset().explore
        ctx = explore_context(sim)
    floor = 1e-3
    ce = ContactExplorer(ctx, ContactExplorerConfig(occlusion="point", occlusion_floor=floor))
    exact = ContactExplorer(
        ctx, ContactExplorerConfig(occlusion="point", occlusion_floor=0.0, occlusion_skip=0.0)
    )
    boxes = ce.to_object_frame(ex)["obstacles"]
    gen = torch.Generator().manual_seed(1)
    n, f = 4, 4
    kp = (torch.rand(n, f, 3, generator=gen) - 0.5) * torch.tensor([0.3, 0.3, 0.4])
    ends = ce.points0[None].expand(n, -1, -1)
    # Weights spanning the floor: half of the terms far below it, half well above.
    w = torch.rand(n, f, ends.shape[1], generator=gen)
    w[..., ::2] *= 1e-2 * floor
    groups = ce._region_corners0[None]
    got = getattr(ce, path)(w, kp, ends, boxes, groups=groups)
    want = exact._mask_occluded(w, kp, ends, boxes, groups=groups)
    small = w <= floor
    assert torch.equal(got[small], w[small])  # untested: kept as they are
    assert torch.equal(got[~small], want[~small])  # tested: as the every-term test
    assert (want[small] == 0).any()  # some of the untested were in fact blocked
    assert ((got - want).sum(-1).abs() <= w.shape[-1] * floor).all()


def test_the_compiled_point_test_is_the_batched_one_among_turned_boxes():
    """Boxes at random poses, sizes and places around and through the object, keypoints all
    about: the CPU loop and the batched test zero the same terms."""
    with BatchedSim("retrieval", num_envs=2, seed=0, threads=1) as sim:
        ctx = explore_context(sim)
    ce = ContactExplorer(ctx, ContactExplorerConfig(occlusion="point", occlusion_floor=0.0))
    gen = torch.Generator().manual_seed(3)
    n, f, b = 16, 4, 6
    quat = torch.nn.functional.normalize(torch.randn(n, b, 4, generator=gen), dim=-1)
    boxes = torch.cat(
        [
            (torch.rand(n, b, 3, generator=gen) - 0.5) * 0.3,
            0.005 + 0.06 * torch.rand(n, b, 3, generator=gen),
            quat_to_mat(quat).reshape(n, b, 9),
        ],
        -1,
    )
    kp = (torch.rand(n, f, 3, generator=gen) - 0.5) * 0.4
    ends = ce.points0[None].expand(n, -1, -1)
    w = torch.rand(n, f, ends.shape[1], generator=gen) + 0.1
    groups = ce._region_corners0[None]
    want = ce._mask_occluded(w, kp, ends, boxes, groups=groups)
    got = ce._occlude_compiled(w, kp, ends, boxes, groups=groups)
    blocked = want == 0
    assert 0.05 < blocked.float().mean() < 0.95  # the case tests something both ways
    assert torch.equal(got, want)


# ----- several target parts (the opening tasks' lid and base) ----------------------------------
# A second part: four points on its own z = 0 plane (normals +z), regions 2 and 3 of the
# object's, standing 1 m along x from the first and turned a quarter turn about z.
BASE_POINTS = torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.0, 0.2, 0], [0.0, 0.21, 0]])
BASE_POSE = torch.tensor([1.0, 0.0, 0.0, math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
BASE_ROT = quat_to_mat(BASE_POSE[3:])
BASE_WORLD = BASE_POINTS @ BASE_ROT.T + BASE_POSE[:3]


def two_part_context(n: int = 2) -> ExploreContext:
    return dataclasses.replace(
        context(n),
        surface_points=torch.cat([POINTS, BASE_POINTS]),
        surface_normals=torch.cat([NORMALS, NORMALS]),
        surface_regions=torch.tensor([0, 0, 1, 1, 2, 2, 3, 3]),
        num_regions=4,
        surface_part=torch.tensor([0, 0, 0, 0, 1, 1, 1, 1]),
    )


def two_part_explore(kp, force, obstacles=None, base_shift=0.0) -> dict:
    """An explore group for keypoints kp (N, 4, 3): the first part at the origin, the second
    at BASE_POSE (moved `base_shift` along y); distances the nearest over both parts."""
    n = kp.shape[0]
    base = BASE_POSE.clone()
    base[1] += base_shift
    world = torch.cat([POINTS, BASE_POINTS @ BASE_ROT.T + base[:3]])
    ex = explore(kp, force, obstacles=obstacles)
    ex["keypoint_distance"] = torch.cdist(kp, world[None].expand(n, -1, -1)).amin(-1)
    ex["part_pose"] = torch.stack([ex["object_pose"], base.expand(n, 7)], 1)
    ex["part_rot"] = torch.stack([ex["object_rot"], BASE_ROT.expand(n, 3, 3)], 1)
    start = BASE_POSE.expand(n, 7)  # the second part's goal: where it started
    ex["part_goal"] = torch.stack([ex["goal_pose"], start], 1)
    return ex


def test_a_contact_on_a_second_part_counts_in_its_regions():
    ce = ContactExplorer(
        two_part_context(), ContactExplorerConfig(use_energy=False, state_conditioned=False)
    )
    kp = FAR.expand(2, 4, 3).clone()
    force = torch.zeros(2, 4)
    kp[:, 0] = BASE_WORLD[2] + torch.tensor([0.0, 0, 0.002])  # finger 0 on the base's region 3
    kp[:, 2] = POINTS[0] + torch.tensor([0.0, 0, 0.002])  # finger 1 on the lid's region 0
    force[:, [0, 2]] = 1.0
    ex = two_part_explore(kp, force)
    local = ce.local_frames(ex)
    assert local["keypoints"].shape == (2, 2, 4, 3)  # (N, parts, L, 3)
    # In the second part's frame the keypoint sits on its point 2.
    assert torch.allclose(local["keypoints"][0, 1, 0], BASE_POINTS[2] + torch.tensor([0, 0, 0.002]))
    contact, k_f, _ = ce.contact_query(
        ex["keypoint_distance"], ex["keypoint_force"], local["keypoints"], ex["object_scale"]
    )
    assert contact.all() and k_f[:, 0].tolist() == [3, 3] and k_f[:, 1].tolist() == [0, 0]
    reward, _ = ce.compute(ex, DONE)
    assert (reward > 0).all()
    assert ce.counts[0, 0].tolist() == [0.0, 0.0, 0.0, 2.0]  # both copies, the base's region
    assert ce.counts[0, 1].tolist() == [2.0, 0.0, 0.0, 0.0]


def test_energy_near_a_second_part_is_that_parts_and_equals_the_part_alone():
    """A keypoint 3 cm above the base: the energy lies in the base's regions (the lid, a
    metre away, adds nothing), and each part's terms are those of an explorer of that part
    alone, given the keypoints in its frame; a plate over the base blocks them."""
    cfg = ContactExplorerConfig(occlusion="off")
    ce = ContactExplorer(two_part_context(1), cfg)
    kp = FAR.expand(1, 4, 3).clone()
    kp[0, 0] = BASE_WORLD[0] + torch.tensor([0.005, 0.0, 0.03])
    kp[0, 2] = POINTS[2] + torch.tensor([0.0, 0.0, 0.05])
    ex = two_part_explore(kp, torch.zeros(1, 4))
    local = ce.local_frames(ex)
    l_f = torch.tensor([[0, 2]])
    pick = l_f[:, None, :, None].expand(1, 2, 2, 3)
    kp_f = local["keypoints"].gather(2, pick)
    kpn_f = local["keypoint_normals"].gather(2, pick)
    per_region = ce.region_energy(kp_f, kpn_f, ex["object_scale"], None)  # (1, F, 4)
    assert per_region[0, 0, 2:].sum() > 0.1 and per_region[0, 0, :2].sum() < 1e-9
    assert per_region[0, 1, :2].sum() > 0.1 and per_region[0, 1, 2:].sum() < 1e-9
    lid = ContactExplorer(context(1), cfg)
    base_ctx = dataclasses.replace(context(1), surface_points=BASE_POINTS)
    base = ContactExplorer(base_ctx, cfg)
    s = ex["object_scale"]
    assert torch.equal(per_region[..., :2], lid.region_energy(kp_f[:, 0], kpn_f[:, 0], s, None))
    assert torch.equal(per_region[..., 2:], base.region_energy(kp_f[:, 1], kpn_f[:, 1], s, None))
    # The formula in the base's frame (w_kp = 1, g(0) = 1).
    q = local["keypoints"][0, 1, 0]
    want = sum(
        max(0.0, float(q[2] / (q - p).norm())) * math.exp(-float((q - p).norm()) / 0.03)
        for p in BASE_POINTS
    )
    assert float(per_region[0, 0, 2:].sum()) == pytest.approx(want, rel=1e-4)
    r, terms = ContactExplorer(two_part_context(1), cfg).compute(ex, DONE[:1])
    assert terms["energy_score"][0] > 0.05 and r[0] > 0
    # A thin plate (world frame) between the keypoint and the base blocks the base's terms.
    centre = BASE_WORLD[0] + torch.tensor([0.0, 0.0, 0.015])
    plate = torch.cat([centre, torch.tensor([0.5, 0.5, 0.002]), torch.eye(3).flatten()])
    occluded = ContactExplorer(two_part_context(1), ContactExplorerConfig(occlusion="region"))
    ex_b = two_part_explore(kp, torch.zeros(1, 4), obstacles=plate.expand(1, 1, 15))
    local_b = occluded.local_frames(ex_b)
    assert local_b["obstacles"].shape == (1, 2, 1, 15)
    blocked = occluded.region_energy(
        local_b["keypoints"].gather(2, pick),
        local_b["keypoint_normals"].gather(2, pick),
        s,
        local_b["obstacles"],
    )
    assert blocked[0, 0, 2:].sum() == 0.0 and blocked[0, 1, :2].sum() > 0.1


def test_the_state_hash_sees_every_parts_pose_and_goal():
    ce = ContactExplorer(two_part_context(1), ContactExplorerConfig(state_points=3))
    kp, force = FAR.expand(1, 4, 3).clone(), torch.zeros(1, 4)
    still, moved = two_part_explore(kp, force), two_part_explore(kp, force, base_shift=0.1)

    def state(ex):
        return ce.object_state(ex["part_pose"], ex["part_goal"], ex["part_rot"]).reshape(2, 6, 3)

    a, b = state(still), state(moved)
    assert ce.hash.encoder[0].in_features == 2 * 3 * 6  # 3 points of each part, two clouds
    assert torch.equal(a[0, :3], b[0, :3])  # the lid's current points did not move
    assert torch.allclose(b[0, 3:] - a[0, 3:], torch.tensor([0.0, 0.1, 0.0]), atol=1e-6)
    assert torch.equal(a[1], b[1])  # the goal cloud: the base's start pose, unchanged
    assert torch.allclose(a[0], a[1], atol=1e-6)  # at the start the base is at its goal


def test_a_single_part_context_is_the_same_with_or_without_part_labels():
    """A context labelling every point part 0 is the one-part explorer, to the bit (the
    one-part code path; the reference trajectories pin it against the stored outputs)."""
    steps, dones = _random_steps(t_len=5)
    outs = []
    for part in (None, torch.zeros(4, dtype=torch.long)):
        torch.manual_seed(0)
        ce = ContactExplorer(dataclasses.replace(context(), surface_part=part), seed=0)
        assert ce.num_parts == 1
        outs.append((ce.compute_rollout(steps, dones), ce.counts.clone(), ce.state_dict()))
    (r0, t0), c0, sd0 = outs[0]
    (r1, t1), c1, sd1 = outs[1]
    assert torch.equal(r0, r1) and torch.equal(c0, c1)
    assert all(torch.equal(t0[k], t1[k]) for k in t0)
    assert sd0.keys() == sd1.keys() and all(torch.equal(sd0[k], sd1[k]) for k in sd0)


def _two_part_random_steps(t_len: int = 6, n: int = 2, seed: int = 0):
    """`_random_steps` over both parts: keypoints near either part's points."""

    def move_goal(ex, gen):
        ex["part_goal"][:, 0, 0] = torch.rand(n, generator=gen)

    world = torch.cat([POINTS, BASE_WORLD])
    centre = BASE_WORLD[0] + torch.tensor([0.0, 0.0, 0.03])
    return _rollout(world, centre, two_part_explore, move_goal, t_len, n, seed)


@pytest.mark.parametrize(
    "cfg",
    [{}, {"max_scope": "cluster_keypoint"}, {"occlusion": "point"}, {"use_energy": False}],
)
def test_a_batched_two_part_rollout_equals_the_steps_one_by_one(cfg):
    steps, dones = _two_part_random_steps()
    one_by_one = ContactExplorer(two_part_context(), ContactExplorerConfig(**cfg))
    batched = ContactExplorer(two_part_context(), ContactExplorerConfig(**cfg))
    batched.energy_chunk = 5
    for ce in (one_by_one, batched):
        gx = ce.state_local.shape[0] * 3  # the goal cloud's first x: the lid's goal
        ce.hash.hash = lambda states, gx=gx: (states[:, gx] * 4).long().clamp(0, 3)
    want = [one_by_one.compute(ex, dones[t]) for t, ex in enumerate(steps)]
    reward, terms = batched.compute_rollout(steps, dones)
    assert torch.allclose(reward, torch.stack([r for r, _ in want]), rtol=1e-5, atol=1e-6)
    for k, v in terms.items():
        assert torch.allclose(v, torch.stack([tm[k] for _, tm in want]), rtol=1e-5, atol=1e-6)
    assert torch.equal(batched.counts, one_by_one.counts)
    assert batched.counts[..., 2:].sum() > 0 and batched.counts[..., :2].sum() > 0  # both parts
