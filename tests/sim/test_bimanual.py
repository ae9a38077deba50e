"""Two robots: the scene, the 44-d action, both hands in ContactExplorer's inputs, the bimanual
reward, and Board Lifting shown solvable by a scripted squeeze-and-lift."""

import dataclasses
import json
import time

import mujoco
import numpy as np
import pytest
import torch

from pipeline.sim.batch import BatchedSim
from pipeline.sim.objects import shape_area
from pipeline.sim.scripted import LiftLid, SqueezeAndLift
from pipeline.sim.tasks import make_task
from pipeline.sim.tasks.bimanual import (
    BoardLiftConfig,
    BoardLifting,
    BoxOpening,
    BoxOpeningConfig,
    WaffleOpening,
    WaffleOpeningConfig,
)


@pytest.fixture(scope="module")
def task():
    return make_task("board_lifting")


def test_two_robots_placed_as_published_with_names_that_say_which(task):
    m = task.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    right, left = (d.xpos[m.body(f"{s}_xarm_base").id] for s in "rl")
    assert np.allclose(left - right, [0.0, 0.60, 0.0])
    board = d.xpos[task.target_body]
    assert np.isclose(board[0] - right[0], 0.50)  # 0.50 m ahead of the bases
    for prefix in ("rh_", "lh_"):
        assert m.body(f"{prefix}palm").id >= 0 and m.site(f"{prefix}index_tip").id >= 0
    assert task.action_dim == 44 and task.proprio_dim == 46
    assert task.num_keypoints == 24 and task.num_fingers == 8
    names = task.keypoint_site_names()
    assert all(n.startswith("rh_") for n in names[:12]) and all(
        n.startswith("lh_") for n in names[12:]
    )
    # The left hand is the right one mirrored: its keypoints mirror the right's through y = 0
    # when both arms stand at their (mirrored) starts.
    d.qpos[:] = 0.0
    for s in "rl":
        d.qpos[task.robots[s].arm_qpos] = task._start_q[s]
    mujoco.mj_forward(m, d)
    kp = d.site_xpos[task.kp_sites]
    mirrored = kp[12:] * [1.0, -1.0, 1.0]
    assert np.abs(mirrored - kp[:12]).max() < 0.01


def test_each_half_of_the_action_moves_its_own_arm(task):
    sim = BatchedSim(task, num_envs=1, seed=0, threads=1)
    sim.reset()
    start = {s: sim.buf["sensors"][0, task.sensor_index[f"{s}_flange_pos"][0]].copy() for s in "rl"}
    a = torch.zeros(1, 44)
    a[0, 2] = 1.0  # the right arm up
    a[0, 22 + 1] = 1.0  # the left arm towards +y
    for _ in range(5):
        sim.step(a)
    now = {s: sim.buf["sensors"][0, task.sensor_index[f"{s}_flange_pos"][0]] for s in "rl"}
    dr, dl = now["r"] - start["r"], now["l"] - start["l"]
    assert dr[2] > 0.05 and abs(dr[1]) < 0.01
    assert dl[1] > 0.05 and abs(dl[2]) < 0.01


def test_a_scripted_squeeze_and_lift_solves_board_lifting(task):
    """Feasibility: both palms press the board's ends and lift it until its lowest point holds
    within 5 cm of 0.5 m for 17 steps, under the gate (each hand touches it)."""
    sim = BatchedSim(task, num_envs=4, seed=0, threads=1)
    sim.reset()
    policy = SqueezeAndLift(sim)
    done = np.zeros(4, dtype=bool)
    won = np.zeros(4, dtype=bool)
    paid = np.zeros(4, dtype=bool)  # a gated rise of the running maximum was paid
    for _ in range(110):
        res = sim.step(policy())
        won |= res.success.numpy() & ~done
        if bool(res.success.any()):
            assert bool((res.reward_terms["progress"][res.success] > 0.45).all())
        paid |= (res.reward_terms["target"] > 0).numpy()
        done |= (res.terminated | res.truncated).numpy()
        if done.all():
            break
    assert int(won.sum()) >= 3, f"{int(won.sum())} of 4 lifted"
    assert paid[won].all()
    assert res.info["unstable_resets"] == 0


def test_the_reward_pays_gated_rises_of_the_running_maximum_only():
    task = BoardLifting(BoardLiftConfig(start_joint_noise=0.0))
    sim = BatchedSim(task, num_envs=1, seed=0, threads=1)
    sim.reset()
    res = sim.step(torch.zeros(1, 44))
    assert float(res.reward_terms["target"][0]) == 0.0
    assert float(res.reward_terms["gate"][0]) == 1.0  # the board rests on the table
    q = task.target_qpos
    d = sim.datas[0]

    def lift_to(z: float):
        d.qpos[q + 2] = z
        d.qvel[:] = 0.0
        mujoco.mj_forward(sim.models[0], d)
        return sim.step(torch.zeros(1, 44))

    # In the air without either hand: no gate, no progress paid (the maximum stays).
    res = lift_to(0.40)
    assert float(res.reward_terms["gate"][0]) == 0.0
    assert float(res.reward_terms["target"][0]) == 0.0
    # phi is the board's lowest point (its centre less half the 6 cm, after 0.1 s of falling).
    assert 0.25 < float(res.reward_terms["progress"][0]) < 0.37
    assert float(sim.reward_state.progress_max[0]) == pytest.approx(0.20, abs=0.01)


def test_the_two_arm_rig_drives_each_arm_through_its_own_controller_and_safety(task):
    """The dry-run rig of a two-robot task: 46 joints, 44-d actions split between the arms
    (each half moves its own arm only), each arm's safety layer in its own base frame."""
    from pipeline.deploy.robot import BimanualRobot, SimRig

    rig = SimRig(task)
    robot = rig.robot
    assert isinstance(robot, BimanualRobot)
    assert robot.action_dim == 44 and len(robot.joint_names) == 46
    assert robot.joint_names[0].startswith("r_") and robot.joint_names[23].startswith("l_")
    with rig:
        q0 = robot.joint_state().positions.copy()
        assert q0.shape == (46,)
        a = np.zeros(44)
        a[2] = 1.0  # the right flange up
        for _ in range(5):
            sent = robot.send_action(a)
            time.sleep(0.1)
        assert sent.shape == (44,)
        q1 = robot.joint_state().positions
        assert np.abs(q1[:7] - q0[:7]).max() > 0.02  # the right arm moved
        assert np.abs(q1[23:30] - q0[23:30]).max() < 0.01  # the left one held
        cmd = robot.last_command
        assert cmd.targets.shape == (46,) and cmd.action.shape == (44,)
        # Each arm's flange, in its own base frame, inside the default workspace box: the
        # safety layer changed nothing.
        assert not cmd.limited, cmd.limited
        with pytest.raises(ValueError, match="44"):
            robot.send_action(np.zeros(22))
    pos = rig.robot.parts[1].converter.flange_position(task._start_q["l"])
    assert abs(pos[1]) < 0.15  # base frame: the left flange is near its own base's x axis


def test_a_two_robot_replay_on_the_dry_run_rig_and_hardware_needing_both_robots(tmp_path):
    from pipeline.deploy.replay import RecordedEpisode
    from pipeline.deploy.run import DeployConfig, run_deploy

    task = make_task("board_lifting")
    one = tmp_path / "one_robot.yaml"
    one.write_text("xarm: {ip: 10.0.0.2}\ncameras: [{name: front_left, serial: '1'}]\n")
    from pipeline.distill.student import Student, StudentConfig, save_student

    student = tmp_path / "student.safetensors"
    save_student(
        student, Student(StudentConfig(proprio_dim=46, action_dim=44)), {"task": "board_lifting"}
    )
    with pytest.raises(ValueError, match="needs two robots"):
        run_deploy(DeployConfig(hardware=one, student=student, out=tmp_path / "x"), task=task)
    assert not (tmp_path / "x").exists()
    # An open-loop replay of a scripted squeeze-and-lift, recorded from the batched simulation.
    sim = BatchedSim(task, num_envs=1, seed=0, threads=1)
    sim.reset()
    policy = SqueezeAndLift(sim)
    acts, qpos, qvel = [], [sim.datas[0].qpos.copy()], [sim.datas[0].qvel.copy()]
    for _ in range(40):
        a = policy()
        sim.step(a)
        acts.append(a[0].numpy())
        qpos.append(sim.datas[0].qpos.copy())
        qvel.append(sim.datas[0].qvel.copy())
    acts.append(np.zeros(44, dtype=np.float32))
    episode = RecordedEpisode(np.array(acts), np.array(qpos), np.array(qvel))
    from pipeline.deploy.replay import ReplaySource, prepare_rig, replay_report
    from pipeline.deploy.robot import SimRig

    rig = SimRig(task)
    with rig:
        prepare_rig(rig, episode)
        src = ReplaySource(episode)
        t0 = time.monotonic()
        for k in range(len(episode) - 1):
            rig.robot.send_action(src.act(k, None, None))
            time.sleep(max(0.0, t0 + 0.1 * (k + 1) - time.monotonic()))
        report = replay_report(rig, episode)
    # The board rose with the hands, and the rig followed the recorded joints.
    assert report["object_moved_m"] > 0.05
    assert report["max_joint_error_rad"] < 0.2


EASY = {  # variants in which any gated episode succeeds quickly (collection needs successes)
    "board_lifting": lambda: BoardLifting(
        BoardLiftConfig(target_height=0.2, height_tolerance=1.0, success_hold_steps=3)
    ),
    "box_opening": lambda: BoxOpening(BoxOpeningConfig(angle_tolerance=10.0, success_hold_steps=3)),
    "waffle_opening": lambda: WaffleOpening(
        WaffleOpeningConfig(angle_tolerance=10.0, success_hold_steps=3)
    ),
}


@pytest.mark.parametrize("name", sorted(EASY))
def test_every_stage_takes_the_two_robot_task(tmp_path, name):
    from pipeline.cli import main
    from pipeline.distill.collect import CollectConfig, run_collect
    from pipeline.distill.student import load_student

    teachers, data, students = tmp_path / "t", tmp_path / "d", tmp_path / "s"
    main(
        [
            "teacher", "--task", name, "--num-envs", "2", "--total-steps", "32",
            "--eval-envs", "1", "--threads", "1", "--out", str(teachers), "--no-progress",
            "--ppo.hidden", "32", "32", "--ppo.epochs", "1", "--ppo.minibatches", "1",
        ]
    )  # fmt: skip
    ckpt = teachers / name / "contact_explorer" / "seed0" / "last.safetensors"
    easy = EASY[name]()
    cfg = CollectConfig(
        teacher=ckpt, task=name, num_envs=2, threads=1, out=data, progress=False,
        episodes=2, flush_every=2,
    )  # fmt: skip
    run_collect(cfg, task=easy)
    info = json.loads((data / "meta" / "info.json").read_text())
    assert info["features"]["action"]["shape"] == [44]
    assert info["features"]["observation.state"]["shape"] == [46]
    main(
        [
            "distill", "--dataset", str(data), "--out", str(students), "--epochs", "1",
            "--eval-episodes", "1", "--eval-envs", "1", "--no-progress", "--threads", "1",
        ]
    )  # fmt: skip
    student, meta = load_student(students / "student.safetensors")
    assert meta["task"] == name
    assert (student.cfg.proprio_dim, student.cfg.action_dim) == (46, 44)
    # ... and deploy: the student on the two-arm dry-run rig, then a collected episode replayed.
    main(
        [
            "deploy", "--dry-run", "--student", str(students / "student.safetensors"),
            "--max-steps", "5", "--out", str(tmp_path / "deploy"),
        ]
    )  # fmt: skip
    timing = json.loads((tmp_path / "deploy" / "timing.json").read_text())
    assert timing["timing"]["ticks"] == 5
    main(["deploy", "--dry-run", "--replay", str(data), "--out", str(tmp_path / "replay")])


# ----- Bimanual Object Opening ----------------------------------------------------------------
@pytest.fixture(scope="module")
def box():
    return make_task("box_opening")


def _set_lid(task, d, angle: float) -> None:
    """Put the lid `angle` open about the hinge of the base where it stands now."""
    b = task.base_qpos
    centre, quat = d.qpos[b : b + 3].copy(), d.qpos[b + 3 : b + 7].copy()
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, quat)
    rot = rot.reshape(3, 3)
    axis = rot @ np.array([-1.0, 0.0, 0.0])
    turn_q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(turn_q, axis, angle)
    turn = np.zeros(9)
    mujoco.mju_quat2Mat(turn, turn_q)
    turn = turn.reshape(3, 3)
    hinge = centre + rot @ task.hinge_offset()
    lid = hinge + turn @ (rot @ (task.lid_offset() - task.hinge_offset()))
    q = task.target_qpos
    d.qpos[q : q + 3] = lid
    mujoco.mju_mulQuat(d.qpos[q + 3 : q + 7], turn_q, quat)
    d.qvel[:] = 0.0


@pytest.fixture(scope="module", params=["box_opening", "waffle_opening"])
def opening(request):
    return make_task(request.param)


def test_the_lid_turns_on_its_hinge_and_the_angle_reads_it(opening):
    """The lid is a free body held on the base's edge by two connect constraints: closed it
    rests on the base, turned by hand it keeps its hinge line, the read angle is the turn,
    and at the goal angle its pose is the goal pose the reset returned (the box's and the
    waffle iron's)."""
    box = opening
    sim = BatchedSim(box, num_envs=1, seed=0, threads=1)
    sim.reset()
    goal = sim.goal[0].copy()
    for _ in range(10):
        res = sim.step(torch.zeros(1, 44))
    r = sim._obs["reads"]
    assert abs(float(box.lid_angle(r)[0])) < 0.01 and bool(res.reward_terms["gate"][0])
    m, d = sim.models[0], sim.datas[0]
    for angle in (0.5, 1.2, box.cfg.target_angle):
        _set_lid(box, d, angle)
        mujoco.mj_forward(m, d)
        r = box.sensors(d.sensordata[None])
        r = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in r.items()}
        assert float(box.lid_angle(r)[0]) == pytest.approx(angle, abs=1e-3)
        # The constraints hold where the lid was put: no violation of the hinge.
        assert np.abs(d.efc_pos[d.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY]).max() < 1e-3
    q = box.target_qpos
    assert np.allclose(d.qpos[q : q + 3], goal[:3], atol=0.01)  # the goal: where it stands now
    # Beyond the goal the lid rests on the stops, inside the goal's tolerance (the waffle
    # iron's heavy lid, put far into its stops, would spring off them past its balance).
    _set_lid(box, d, 1.7 if box.name == "box_opening" else box.cfg.stop_angle + 0.04)
    mujoco.mj_forward(m, d)
    for _ in range(200):
        mujoco.mj_step(m, d)
    r = {
        k: torch.as_tensor(v, dtype=torch.float32)
        for k, v in box.sensors(d.sensordata[None]).items()
    }
    rest = float(box.lid_angle(r)[0])
    assert abs(rest - box.cfg.stop_angle) < 0.05
    assert abs(rest - box.cfg.target_angle) < box.cfg.angle_tolerance


def test_a_scripted_lift_opens_the_box(box):
    """Feasibility: the left hand presses the base's ledge, the right hand's pads go under the
    lid's overhang and turn it open to the stops; success only with the lid within 0.1 rad of
    a quarter turn and the base upright on the table for 17 steps."""
    sim = BatchedSim(box, num_envs=4, seed=0, threads=1)
    sim.reset()
    won = _openings(sim, LiftLid(sim))
    assert won >= 3, f"{won} of 4 opened"


def _openings(sim, policy) -> int:
    """Copies a scripted lift opens in one episode; every success has the lid within the
    tolerance of the target angle under the gate, and no copy goes unstable."""
    task, n = sim.task, sim.num_envs
    done = np.zeros(n, dtype=bool)
    won = np.zeros(n, dtype=bool)
    for _ in range(task.cfg.episode_steps):
        res = sim.step(policy())
        new = res.success.numpy() & ~done
        if new.any():
            theta = res.reward_terms["progress"].numpy()[new] * task.cfg.target_angle
            assert (np.abs(theta - task.cfg.target_angle) < task.cfg.angle_tolerance).all()
            assert res.reward_terms["gate"].numpy()[new].all()
        won |= new
        done |= (res.terminated | res.truncated).numpy()
        if done.all():
            break
    assert res.info["unstable_resets"] == 0
    return int(won.sum())


def test_the_opening_gate_and_each_hands_reach(box):
    """The gate is the base on the table and upright; the left hand's reach is measured to
    the base, the right hand's to the lid."""
    sim = BatchedSim(box, num_envs=1, seed=0, threads=1)
    sim.reset()
    sim.step(torch.zeros(1, 44))
    r = sim._obs["reads"]
    assert bool(box.contact_gate(r, None)[0])
    left = ~box._right_kp
    to_base = box.base_distance(r, r["kp_pos"][:, left])
    assert (to_base > 0.05).all()  # the left hand starts above the ledge
    # A tipped base closes the gate.
    tipped = dict(r)
    c, s = np.cos(0.3), np.sin(0.3)
    tipped["base_axes"] = torch.tensor([[[1.0, 0, 0], [0, c, s], [0, -s, c]]], dtype=torch.float32)
    assert not bool(box.contact_gate(tipped, None)[0])
    lifted = dict(r)
    lifted["base_pos"] = r["base_pos"] + torch.tensor([0.0, 0.0, 0.05])
    assert not bool(box.contact_gate(lifted, None)[0])
    # The displacement counts from each episode's own start: collection's randomised yaw
    # (up to 0.15 rad) leaves the gate's 0.2 rad whole.
    import dataclasses

    cfg = BoxOpeningConfig()
    wide = BoxOpening(dataclasses.replace(cfg, dr=dataclasses.replace(cfg.dr, enabled=True)))
    sim = BatchedSim(wide, num_envs=4, seed=0, threads=1)
    sim.reset()
    sim.step(torch.zeros(4, 44))
    r = sim._obs["reads"]
    yaw = torch.atan2(r["base_axes"][:, 0, 1], r["base_axes"][:, 0, 0]).abs()
    assert float(yaw.max()) > 0.06  # wider than the default noise
    assert float(wide.base_tilt(r).max()) < 0.01


def test_the_opening_tasks_object_is_the_lid_and_the_base(opening):
    """ContactExplorer's target parts: the lid's surface points and regions, then the base's
    (at the lid's density), each in its own frame. A keypoint's explore distance is its
    nearest over both parts' surfaces (the reward's reach stays the lid's), its nearest point
    indexes the concatenated surface, and the base's goal is its start pose."""
    task = opening
    sim = BatchedSim(task, num_envs=2, seed=0, threads=1)
    start = sim.reset().explore
    lid, base = task.part_surfaces
    assert sim.num_parts == 2 and sim.surface_part.bincount().tolist() == [1024, base.num_points]
    parts = zip((lid, base), task.object_parts, strict=True)
    density = [s.num_points / shape_area(p.shape) for s, p in parts]
    assert density[1] == pytest.approx(density[0], rel=0.01)
    k_lid = lid.num_regions
    assert sim.surface_regions[:1024].max() == k_lid - 1
    assert sim.surface_regions[1024:].min() == k_lid
    assert sim.surface_regions.max() == k_lid + base.num_regions - 1
    # The parts' goals: the lid's the task's goal, the base's where it was put at the reset.
    assert torch.equal(start["part_goal"][:, 0], start["goal_pose"])
    assert torch.allclose(start["part_goal"][:, 1], start["part_pose"][:, 1], atol=1e-6)
    assert torch.equal(start["part_pose"][:, 0], start["object_pose"])
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        ex = sim.step(torch.rand(2, 44, generator=gen) * 2 - 1).explore
    world = ex["surface_points"]  # (N, M, 3): both parts moved by their poses
    d = torch.cdist(ex["keypoints"], world)  # (N, L, M)
    to_lid, to_base = d[..., :1024].amin(-1), d[..., 1024:].amin(-1)
    assert torch.allclose(ex["keypoint_distance"], torch.minimum(to_lid, to_base), atol=1e-5)
    assert torch.equal(ex["keypoint_nearest"], d.argmin(-1))
    assert torch.allclose(sim._obs["kp_dist"], to_lid, atol=1e-5)  # the reward's reach
    assert (to_base < to_lid).any()  # the left hand starts above the base
    assert ex["part_pose"].shape == (2, 2, 7) and ex["part_rot"].shape == (2, 2, 3, 3)
    # The copies' first episode ends after 3 steps: the rows of the reset copies alone are
    # recomputed, as a full recompute gives.
    short = type(task)(dataclasses.replace(task.cfg, episode_steps=3))
    sim = BatchedSim(short, num_envs=3, seed=0, threads=1)
    sim.reset()
    sim.steps[1] = 1
    for _ in range(2):
        res = sim.step(torch.rand(3, 44, generator=gen) * 2 - 1)
    assert res.truncated.tolist() == [False, True, False]
    partial = {k: sim._obs[k].clone() for k in ("obj_dist", "obj_nearest", "part_rot")}
    sim._observe()
    for k, v in partial.items():
        assert torch.allclose(v, sim._obs[k], atol=1e-6), k


def test_the_left_hands_press_on_the_base_is_a_keypoint_force(box):
    """The keypoint forces are with the whole object: the scripted lift's left hand, holding
    the base's ledge and touching nothing else of the object, presses with keypoint force."""
    sim = BatchedSim(box, num_envs=1, seed=0, threads=1)
    sim.reset()
    policy = LiftLid(sim)
    left = ~box._right_kp
    m, d = sim.models[0], sim.datas[0]
    hand = set(box.kp_bodies[left.numpy()].tolist())  # the left hand's keypoint bodies
    base, lid = int(box.part_body_ids[1]), box.target_body
    pressed = False
    for _ in range(30):
        ex = sim.step(policy()).explore
        pairs = [(int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])) for c in d.contact]
        touched = {b for pair in pairs if hand & set(pair) for b in pair} - hand
        if base in touched and lid not in touched:
            pressed |= bool((ex["keypoint_force"][0, left] > 1.0).any())
    assert pressed


# ----- the waffle iron -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def waffle():
    return make_task("waffle_opening")


def test_the_waffle_iron_is_built_to_size_with_both_handles(waffle):
    """Base plate 26 x 22 x 7 cm (1.0 kg with its handle and foot), lid plate 22 x 20 x 4 cm
    (0.35 kg with its handle); the target shape is the lid and its handle, whose surface
    points reach 5 cm out from the lid's free edge; the left hand's reach counts to the base's
    handle."""
    assert isinstance(waffle, BoxOpening) and waffle.name == "waffle_opening"
    m, cfg = waffle.model, waffle.cfg
    base = m.body(waffle.base_body).id
    assert m.body_mass[base] == pytest.approx(1.0, abs=0.01)  # and the stops: 8 g
    assert cfg.base_size == (0.26, 0.22, 0.07)
    assert m.body_mass[waffle.target_body] == pytest.approx(0.35)
    assert cfg.lid_size == (0.22, 0.20, 0.04)
    shape = waffle.target_shape
    assert shape.kind == "composite" and len(shape.parts) == 2
    assert shape.size == pytest.approx((0.22, 0.25, 0.04))  # plate + 5 cm of handle
    pts = np.asarray(waffle.surface.points)
    assert pts[:, 1].min() == pytest.approx(-0.10 - 0.05, abs=2e-3)
    # Closed, the handle sticks 3 cm out past the base's -y face, 1 cm above the base's top.
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    handle = m.geom("target_geom1").id
    lo = d.geom_xpos[handle] - m.geom_size[handle]
    face = waffle.base_centre()[1] - cfg.base_size[1] / 2
    assert lo[1] == pytest.approx(face - 0.03, abs=1e-6)
    assert lo[2] - (waffle.base_centre()[2] + cfg.base_size[2] / 2) == pytest.approx(0.01)
    # The base's handle's end stands on a foot: its bottom on the table, as the plate's.
    foot = m.geom(f"{waffle.base_body}_geom2").id
    assert d.geom_xpos[foot][2] - m.geom_size[foot][2] == pytest.approx(cfg.table_top)
    r = {"base_pos": torch.tensor([[0.0, 0.0, 0.0]]), "base_axes": torch.eye(3)[None]}
    on_handle = torch.tensor([[[0.16, 0.0, 0.036]]])  # just above the handle, off the plate
    assert float(waffle.base_distance(r, on_handle)[0, 0]) == pytest.approx(0.001, abs=1e-5)


def test_a_scripted_lift_opens_the_waffle_iron(waffle):
    """Feasibility: the box's scripted lift on the waffle iron (the left hand presses the
    base's handle, the right pads go under the lid's handle, then slide along the lid as it
    turns): the lid within 0.1 rad of a quarter turn with the base on the table and upright
    for 17 steps (16 of 16 seeded copies on seed 0, 48 of 48 on seeds 1-2)."""
    n = 8
    sim = BatchedSim(waffle, num_envs=n, seed=0, threads=1)
    sim.reset()
    policy = LiftLid(sim)
    assert policy.inward == WaffleOpening.lift_lid["inward"] > 0 and policy.hold_left
    won = _openings(sim, policy)
    assert won >= 7, f"{won} of {n} opened"
