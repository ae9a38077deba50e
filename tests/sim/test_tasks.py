from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from pipeline.sim.batch import BatchedSim
from pipeline.sim.scripted import PressAndDrag, approach_actions
from pipeline.sim.tasks import TASKS, get_task_class, make_task
from pipeline.sim.tasks.base import RewardState, TaskConfig, reward_terms


@pytest.mark.parametrize("name", sorted(TASKS))
def test_task_steps_with_random_actions_and_keeps_declared_shapes(name):
    sim = BatchedSim(name, num_envs=2, seed=0, threads=2)
    task = sim.task
    res = sim.reset()
    gen = torch.Generator().manual_seed(0)
    n, L, M = 2, task.num_keypoints, len(sim.surface_points)  # every target part's points
    assert sim.num_parts > 1 or task.cfg.surface_points == M
    for _ in range(200):
        res = sim.step(torch.rand(n, task.action_dim, generator=gen) * 2 - 1)
        assert res.privileged.shape == (n, task.privileged_dim)
        assert torch.isfinite(res.privileged).all() and torch.isfinite(res.proprio).all()
        assert torch.isfinite(res.reward).all()
    assert res.proprio.shape == (n, task.proprio_dim)
    ex = res.explore
    assert ex["keypoints"].shape == ex["keypoint_normals"].shape == (n, L, 3)
    assert ex["keypoint_force"].shape == ex["keypoint_distance"].shape == (n, L)
    assert ex["surface_points"].shape == (n, M, 3)
    assert ex["object_pose"].shape == ex["goal_pose"].shape == (n, 7)
    assert ex["obstacles"].shape[-1] == 15
    for v in ex.values():
        assert torch.isfinite(v.float()).all()
    assert torch.allclose(ex["keypoint_normals"].norm(dim=-1), torch.ones(n, L), atol=1e-4)
    if name == "inhand":  # the appendix's in-hand equation, not the template
        assert set(res.reward_terms) >= {"position", "rotation", "action", "at_goal", "success"}
    else:
        assert set(res.reward_terms) >= {"reach", "target", "maintain", "success"}
    # Episodes ran past their limit, so auto-reset happened: counters restarted.
    assert int(sim.steps.max()) <= task.cfg.episode_steps
    sim.close()


def test_surface_points_follow_the_object_pose():
    sim = BatchedSim("retrieval", num_envs=1, seed=0, threads=1)
    sim.reset()
    ex = sim.explore
    centroid = ex["surface_points"][0].mean(0)
    assert torch.allclose(centroid, ex["object_pose"][0, :3], atol=3e-3)
    d = ex["keypoint_distance"][0]
    brute = torch.cdist(ex["keypoints"][0], ex["surface_points"][0]).min(1)
    assert torch.allclose(d, brute.values, atol=1e-5)
    assert torch.equal(ex["keypoint_nearest"][0], brute.indices)


def test_explore_group_keeps_its_own_step_values():
    from pipeline.sim.tasks.base import quat_to_mat

    sim = BatchedSim("box_push", num_envs=2, seed=0, threads=1)
    sim.reset()
    kept = sim.step(torch.zeros(2, 2)).explore  # nothing read yet: lazy entries pending
    pose = kept["object_pose"].clone()
    # What the runner keeps for the rollout's bonus: none of it may alias a reused buffer.
    from pipeline.teacher.explorer import explore_rows

    copies = {k: v.clone() for k, v in explore_rows(kept).items()}
    for d in sim.datas:  # move the boxes before the next steps
        d.qpos[sim.task.target_qpos] += 1.0
    for _ in range(3):
        sim.step(torch.zeros(2, 2))
    assert not torch.allclose(sim.explore["object_pose"], pose)
    for k in copies:
        assert torch.equal(kept[k], copies[k]), k
    expected = torch.einsum("nij,mj->nmi", quat_to_mat(pose[:, 3:]), sim.surface_points)
    assert torch.allclose(kept["surface_points"], expected + pose[:, None, :3], atol=1e-5)
    assert set(kept) >= {"surface_points", "keypoint_nearest", "keypoints"}


def test_scripted_approach_registers_keypoint_contact_with_the_target():
    sim = BatchedSim("singulation", num_envs=2, seed=1, threads=2)
    sim.reset()
    cfg = sim.cfg
    touched = torch.zeros(2, dtype=torch.bool)
    for _ in range(60):
        res = sim.step(approach_actions(sim))
        ex = res.explore
        contact = (ex["keypoint_distance"] < cfg.contact_distance) & (
            ex["keypoint_force"] > cfg.contact_force
        )
        touched |= contact.any(1)
    assert touched.all(), "every copy's palmar keypoints should touch the book"
    sim.close()


def test_same_seed_same_trajectory_and_other_seed_differs():
    def rollout(seed):
        sim = BatchedSim("box_push", num_envs=3, seed=seed, threads=2)
        sim.reset()
        gen = torch.Generator().manual_seed(7)
        out = []
        for _ in range(30):
            res = sim.step(torch.rand(3, 2, generator=gen) * 2 - 1)
            out.append(res.privileged)
        sim.close()
        return torch.stack(out)

    a, b, c = rollout(0), rollout(0), rollout(1)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_thread_count_does_not_change_results():
    outs = []
    for threads in (1, 2):
        sim = BatchedSim("retrieval", num_envs=3, seed=3, threads=threads)
        sim.reset()
        gen = torch.Generator().manual_seed(1)
        for _ in range(5):
            res = sim.step(torch.rand(3, 22, generator=gen) * 2 - 1)
        outs.append(res.privileged)
        sim.close()
    assert torch.equal(outs[0], outs[1])


def test_injected_nan_resets_one_copy_only():
    sim = BatchedSim("retrieval", num_envs=3, seed=0, threads=2)
    sim.reset()
    zero = torch.zeros(3, 22)
    for _ in range(3):
        sim.step(zero)
    before = sim.steps.clone()
    sim.datas[1].qvel[:] = np.nan
    res = sim.step(zero)
    assert res.info["unstable_resets"] == 1
    assert res.truncated.tolist() == [False, True, False]
    assert sim.steps.tolist() == [int(before[0]) + 1, 0, int(before[2]) + 1]
    assert torch.isfinite(res.privileged).all() and float(res.reward[1]) == 0.0
    res = sim.step(zero)  # and the batch goes on
    assert res.info["unstable_resets"] == 0


def test_huge_but_finite_accelerations_reset_that_copy_only():
    sim = BatchedSim("box_push", num_envs=3, seed=0, threads=2)
    sim.reset()
    zero = torch.zeros(3, 2)
    sim.step(zero)
    # 1e9 N on the 10 kg box: finite (MuJoCo does not flag it) but far beyond max_qacc.
    sim.datas[2].xfrc_applied[sim.task.target_body, 0] = 1e9
    res = sim.step(zero)
    assert res.info["unstable_resets"] == 1
    assert res.truncated.tolist() == [False, False, True]
    assert float(res.reward[2]) == 0.0 and torch.isfinite(res.privileged).all()
    assert not sim.datas[2].xfrc_applied.any()  # the reset cleared the push
    assert sim.step(zero).info["unstable_resets"] == 0


def test_action_shape_is_checked():
    sim = BatchedSim("box_push", num_envs=2, seed=0, threads=1)
    sim.reset()
    with pytest.raises(ValueError, match="action shape"):
        sim.step(torch.zeros(2, 5))


def test_unknown_task_names_the_registered_ones():
    names = (
        "board_lifting, box_opening, box_push, grasping, inhand, retrieval, singulation, "
        "tiled_retrieval, waffle_opening"
    )
    with pytest.raises(ValueError, match=f"registered tasks: {names}"):
        get_task_class("pick_place")


def test_domain_randomization_varies_copies_within_ranges():
    task = make_task("retrieval")
    sim = BatchedSim(task, num_envs=4, seed=0, threads=1, domain_randomization=True)
    sim.reset()
    dr = task.cfg.dr
    base_f = task.model.geom_friction[0, 0]
    fr = [m.geom_friction[0, 0] / base_f for m in sim.models]
    assert len(set(np.round(fr, 6))) == 4
    assert all(dr.friction_scale.low <= f <= dr.friction_scale.high for f in fr)
    assert all(dr.size_scale.low <= s <= dr.size_scale.high for s in sim.size_scale)
    # Surface points scale with the randomised object size.
    ex = sim.explore
    spread = (ex["surface_points"] - ex["object_pose"][:, None, :3]).norm(dim=-1).max(dim=1).values
    ratio = spread / spread[0]
    assert torch.allclose(
        ratio, torch.as_tensor(sim.size_scale / sim.size_scale[0]).float(), atol=1e-3
    )


def test_timestep_must_divide_the_control_period():
    with pytest.raises(ValueError, match="whole number of timesteps"):
        TaskConfig(control_hz=10.0, timestep=0.003)


def test_solver_options_come_from_the_task_spec():
    default = make_task("box_push").model.opt
    assert default.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and default.impratio == 5.0
    assert (default.iterations, default.ls_iterations, default.tolerance) == (100, 50, 1e-8)
    spec = "box_push:cone=pyramidal,impratio=1,solver_iterations=10,ls_iterations=7,"
    spec += "solver_tolerance=1e-6,timestep=0.01"
    opt = make_task(spec).model.opt
    assert opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL and opt.impratio == 1.0
    assert (opt.iterations, opt.ls_iterations, opt.tolerance) == (10, 7, 1e-6)
    assert opt.timestep == 0.01 and make_task(spec).cfg.substeps == 10
    with pytest.raises(ValueError, match="cone"):
        TaskConfig(cone="round")
    with pytest.raises(ValueError, match="solver_iterations"):
        TaskConfig(solver_iterations=0)


# ----- the appendix's reward template on hand-made inputs ---------------------------------


def _state(n=1, L=2):
    return RewardState.create(n, L, TaskConfig())


def test_reach_delta_pays_only_new_progress():
    cfg, st = TaskConfig(), _state()
    goal, obj = torch.zeros(1, 3), torch.ones(1, 3)
    no = torch.zeros(1, dtype=torch.bool)
    t1, _ = reward_terms(torch.tensor([[0.2, 0.3]]), obj, goal, no, st, cfg)
    assert float(t1["reach"]) == pytest.approx((0.1 + 0.0) / 2)
    t2, _ = reward_terms(torch.tensor([[0.25, 0.3]]), obj, goal, no, st, cfg)  # moved away
    assert float(t2["reach"]) == 0.0
    t3, _ = reward_terms(torch.tensor([[0.1, 0.3]]), obj, goal, no, st, cfg)  # beyond best
    assert float(t3["reach"]) == pytest.approx(0.05)


def test_goal_progress_is_gated_on_contact_and_success_needs_a_hold():
    cfg, st = TaskConfig(), _state()
    d = torch.full((1, 2), 0.01)
    goal = torch.zeros(1, 3)
    yes, no = torch.ones(1, dtype=torch.bool), torch.zeros(1, dtype=torch.bool)
    t, _ = reward_terms(d, torch.tensor([[0.5, 0, 0]]), goal, no, st, cfg)
    assert float(t["target"]) == 0.0 and float(st.goal_min) == pytest.approx(cfg.goal_init)
    t, _ = reward_terms(d, torch.tensor([[0.5, 0, 0]]), goal, yes, st, cfg)
    assert float(t["target"]) == pytest.approx(0.1)
    succ = []
    for _ in range(cfg.success_hold_steps):
        t, s = reward_terms(d, torch.tensor([[0.05, 0, 0]]), goal, yes, st, cfg)
        succ.append(bool(s))
        assert float(t["maintain"]) == 1.0
    assert succ == [False] * (cfg.success_hold_steps - 1) + [True]
    st.reset(torch.ones(1, dtype=torch.bool), cfg)
    assert int(st.hold) == 0 and float(st.goal_min) == pytest.approx(cfg.goal_init)


def test_sensor_reads_agree_with_mjdata():
    sim = BatchedSim("singulation", num_envs=2, seed=0, threads=1)
    sim.reset()
    r = sim._obs["reads"]
    task, d = sim.task, sim.datas[1]
    # Right after a reset (mj_forward) every read matches MjData exactly.
    assert np.allclose(r["arm_q"][1], d.qpos[task.robot.arm_qpos], atol=1e-5)
    assert np.allclose(r["hand_q"][1], d.qpos[task.robot.hand_qpos], atol=1e-5)
    sim.step(torch.rand(2, 22) * 2 - 1)
    r = sim._obs["reads"]
    # After a step, positions come from the same forward pass as MjData's kinematics.
    assert np.allclose(r["kp_pos"][1], d.site_xpos[task.kp_sites], atol=1e-5)
    assert np.allclose(r["kp_normal"][1], d.site_xmat[task.kp_sites][:, [2, 5, 8]], atol=1e-5)
    assert np.allclose(r["obj_pos"][1], d.xpos[task.target_body], atol=1e-5)
    assert np.allclose(r["tip_pos"][1], d.xpos[task.robot.fingertip_bodies], atol=1e-5)


@pytest.mark.parametrize("threads,dr", [(1, False), (3, True)])
def test_observations_after_auto_reset_match_a_full_recompute(threads, dr):
    from pipeline.sim.tasks.box_push import BoxPush, BoxPushConfig

    task = BoxPush(BoxPushConfig(episode_steps=3))
    sim = BatchedSim(task, num_envs=3, seed=0, threads=threads, domain_randomization=dr)
    sim.reset()
    sim.steps[1] = 1  # copy 1 finishes one step before the others
    for _ in range(2):
        res = sim.step(torch.rand(3, 2) * 2 - 1)
    assert res.truncated.tolist() == [False, True, False]
    partial = {k: sim._obs[k].clone() for k in ("kp_dist", "nearest", "rot")}
    sim._observe()
    for k, v in partial.items():
        assert torch.allclose(v, sim._obs[k], atol=1e-6), k


def test_singulation_is_solvable_by_a_scripted_press_and_drag():
    # Guards the scene against changes that put the books out of the robot's reach (the
    # first shelf placement did: no policy could have succeeded).
    sim = BatchedSim("singulation", num_envs=6, seed=1, threads=2)
    sim.reset()
    policy = PressAndDrag(sim)
    succeeded = torch.zeros(6, dtype=torch.bool)
    for _ in range(sim.cfg.episode_steps):
        res = sim.step(policy())
        succeeded |= res.success
    assert succeeded.float().mean() >= 0.5, f"only {int(succeeded.sum())} of 6 pulled out"
    sim.close()


def test_box_push_starts_need_the_same_face_of_the_box():
    """Both starts are solved by pushing the box's outer face; the +x start turns the box so
    that this is the same face (the same surface regions) on both sides, the situation in
    which one global contact counter interferes across object states."""
    from pipeline.sim.tasks.base import quat_to_mat
    from pipeline.sim.tasks.box_push import BoxPush, BoxPushConfig

    for mirrored in (True, False):
        sim = BatchedSim(BoxPush(BoxPushConfig(mirrored_start=mirrored)), 16, seed=4, threads=1)
        pose = sim.reset().explore["object_pose"]
        x = pose[:, 0]
        assert (x > 0).any() and (x < 0).any()  # both starts drawn
        outward = torch.zeros(16, 3)
        outward[:, 0] = torch.sign(x)  # the face to push looks away from the goal
        local = torch.einsum("nji,nj->ni", quat_to_mat(pose[:, 3:]), outward)  # R^T d
        faces = {tuple(v.round().int().tolist()) for v in local}
        assert len(faces) == (1 if mirrored else 2), faces
        sim.close()


def _contact_reads_from_mjdata(task, model, data):
    """Reference: the contact reads computed from MjData's contact list, one contact at a time.

    As the sensors do, a keypoint body's force is that of its CONTACT_SLOTS strongest contacts
    with the target (a box finger link on a box face can make 8; the weaker ones only ever add
    to a force that is already far past the contact threshold).
    """
    from pipeline.sim.tasks.base import CONTACT_SLOTS

    kp_force = np.zeros(task.num_keypoints)
    per_body: dict[int, list[tuple[float, np.ndarray]]] = {}
    groups = np.zeros(len(task.contact_groups))
    links = task.tactile_geom_links(model)
    tactile = np.zeros(0 if links is None else int(links.max()) + 1)
    target = set(task.target_geoms.tolist())
    f6 = np.zeros(6)
    for c in range(data.ncon):
        g1, g2 = (int(g) for g in data.contact.geom[c])
        mujoco.mj_contactForce(model, data, c, f6)
        for k, ids in enumerate(task.contact_groups.values()):
            if (g1 in target and g2 in ids) or (g2 in target and g1 in ids):
                groups[k] = 1
        if links is not None:
            for g in (g1, g2):
                if links[g] >= 0:
                    tactile[links[g]] = 1
        if (g1 in target) == (g2 in target):
            continue
        other = g2 if g1 in target else g1
        body = int(model.geom_bodyid[other])
        per_body.setdefault(body, []).append((np.linalg.norm(f6[:3]), data.contact.pos[c].copy()))
    for body, contacts in per_body.items():
        kps = np.flatnonzero(task.kp_bodies == body)
        if not len(kps):
            continue
        for f, pos in sorted(contacts, key=lambda fc: -fc[0])[:CONTACT_SLOTS]:
            d = data.site_xpos[task.kp_sites[kps]] - pos
            kp_force[kps[np.argmin((d * d).sum(1))]] += f
    return kp_force, groups, tactile


@pytest.mark.parametrize("name", ["box_push", "singulation", "retrieval"])
def test_contact_sensor_reads_match_the_contact_list(name):
    # The reads come from MuJoCo's contact sensors; they must agree with a pass over
    # data.contact after the same step: forces per keypoint, group bits and tactile bits.
    n = 4
    sim = BatchedSim(name, num_envs=n, seed=3, threads=1)
    sim.reset()
    gen = torch.Generator().manual_seed(0)
    policy = PressAndDrag(sim) if name == "singulation" else None
    seen_force = seen_group = 0
    for step in range(40):
        if policy is not None:
            a = policy()
        elif name == "box_push":
            # Drive the ball into the box (it starts 3 m to either side, 3 m below).
            box = sim._obs["reads"]["obj_pos"][:, :2]
            ball = sim._obs["reads"]["ball_q"]
            a = (box - ball).clamp(-1, 1)
        else:  # retrieval: lower the hand into the bin, fingers at random
            a = torch.rand(n, sim.task.action_dim, generator=gen) * 2 - 1
            a[:, :6] = torch.tensor([0.0, 0.0, -1.0, 0.0, 0.0, 0.0])
        sim.step(a)
        for i in range(n):
            m, d = sim.models[i], sim.datas[i]
            kp_force, groups, tactile = _contact_reads_from_mjdata(sim.task, m, d)
            if sim.steps[i] == 0:
                continue  # just reset: the reads are the new episode's, the data too, skip
            assert np.allclose(sim.buf["kp_force"][i], kp_force, rtol=1e-6, atol=1e-6), (step, i)
            assert np.array_equal(sim.buf["target_contact"][i] > 0, groups > 0), (step, i)
            if len(tactile):
                assert np.array_equal(sim.buf["tactile"][i] > 0, tactile > 0), (step, i)
            seen_force += int((kp_force > 0).any())
            seen_group += int(groups.any())
    assert seen_force > 0, "the rollout never made a keypoint contact: the test checks nothing"
    assert seen_group > 0
    sim.close()


def test_sensors_computed_once_per_control_step_change_nothing():
    # The batch turns sensors off for all but the last physics step of a control step. The
    # trajectory and the reads must be those of stepping with sensors on throughout.
    sim = BatchedSim("retrieval", num_envs=2, seed=4, threads=1)
    sim.reset()
    m, d = sim.models[0], sim.datas[0]
    ref = mujoco.MjData(m)
    mujoco.mj_copyData(ref, m, d)
    gen = torch.Generator().manual_seed(1)
    for _ in range(5):
        sim.step(torch.rand(2, sim.task.action_dim, generator=gen) * 2 - 1)
        ref.ctrl[:] = d.ctrl
        mujoco.mj_step(m, ref, nstep=sim.cfg.substeps)
        assert np.array_equal(ref.qpos, d.qpos)
        assert np.array_equal(ref.sensordata, d.sensordata)
    assert m.opt.disableflags == sim.task.model.opt.disableflags  # restored after the step
    sim.close()


def test_a_failing_copy_raises_only_after_every_worker_is_done():
    import threading
    import time

    sim = BatchedSim("box_push", num_envs=8, seed=0, threads=3)
    running, lock = [0], threading.Lock()
    failed = threading.Event()

    def fn(i: int) -> None:
        with lock:
            running[0] += 1
        try:
            # The first copy a pool worker takes fails; the others keep stepping a while. Which
            # of the two workers fails varies, so repeat: waiting on the futures in order would
            # raise early whenever the first one failed.
            if threading.current_thread() is not threading.main_thread() and not failed.is_set():
                failed.set()
                raise RuntimeError(f"copy {i} failed")
            time.sleep(0.02)
        finally:
            with lock:
                running[0] -= 1

    try:
        for _ in range(10):
            failed.clear()
            with pytest.raises(RuntimeError, match="failed"):
                sim._map(fn)
            assert running[0] == 0  # no worker still touching a copy
    finally:
        sim.close()


def test_arm_joints_must_match_the_link_frames_the_jacobian_reads():
    task = make_task("retrieval")
    task.arm_names.links.reverse()
    with pytest.raises(ValueError, match=r"ArmNames\.links"):
        task._resolve(task.model)
