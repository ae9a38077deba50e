"""In-hand reorientation: the settled starts hold, the reward is the appendix's, success and
failure fire when they should, the hand can turn the object, and every stage runs."""

import dataclasses
import json
import math

import mujoco
import numpy as np
import pytest
import torch

from pipeline.sim.batch import BatchedSim
from pipeline.sim.tasks import make_task, task_config
from pipeline.sim.tasks.base import quat_to_mat
from pipeline.sim.tasks.inhand import (
    OBJECTS,
    InHandReorientation,
    quat_mul,
    random_quat,
    rotation_angle,
)


def _sim(spec: str, n: int = 2, **cfg) -> BatchedSim:
    task = InHandReorientation(dataclasses.replace(task_config(spec), **cfg))
    return BatchedSim(task, num_envs=n, seed=0, threads=1)


def test_rotation_angle_is_the_geodesic_angle_and_sign_free():
    rng = np.random.default_rng(0)
    q = torch.tensor(np.stack([random_quat(rng) for _ in range(64)]))
    assert torch.allclose(q.norm(dim=1), torch.ones(64, dtype=q.dtype))
    angle = torch.linspace(0.0, math.pi, 64, dtype=q.dtype)
    axis = torch.nn.functional.normalize(torch.randn(64, 3, dtype=q.dtype), dim=1)
    turn = torch.cat([torch.cos(angle / 2)[:, None], torch.sin(angle / 2)[:, None] * axis], 1)
    g = quat_mul(turn, q)
    assert torch.allclose(rotation_angle(g, q), angle, atol=1e-6)
    assert torch.allclose(rotation_angle(-g, q), angle, atol=1e-6)  # q and -q: one rotation
    # Uniform quaternions: the mean angle to a fixed one is pi/2 + 2/pi (about 2.21 rad).
    many = torch.tensor(np.stack([random_quat(rng) for _ in range(4000)]))
    mean = rotation_angle(many, many.new_tensor([[1.0, 0, 0, 0]])).mean()
    assert abs(float(mean) - (math.pi / 2 + 2 / math.pi)) < 0.05


@pytest.mark.parametrize("facing", ["up", "down"])
@pytest.mark.parametrize("obj", sorted(OBJECTS))
def test_every_object_rests_in_the_hand_for_ten_seconds_without_action(facing, obj):
    """The settled start holds: palm up it rests in the palm, palm down the grasp carries it
    against gravity; the palm or a fingertip touches it the whole time."""
    sim = _sim(f"inhand:facing={facing},object={obj}", n=1)
    res = sim.reset()
    start = res.explore["object_pose"][0].clone()
    for _ in range(100):
        res = sim.step(torch.zeros(1, 16))
        assert not bool(res.terminated[0] | res.truncated[0])
        assert float(res.reward_terms["gate"][0]) == 1.0
    pose = res.explore["object_pose"][0]
    assert float((pose[:3] - start[:3]).norm()) < 0.02
    assert float(rotation_angle(pose[None, 3:], start[None, 3:])[0]) < 0.35  # < 20 degrees
    assert res.info["unstable_resets"] == 0


def test_goals_are_random_orientations_at_the_start_position():
    sim = _sim("inhand", n=6)
    res = sim.reset()
    goal, pose = res.explore["goal_pose"], res.explore["object_pose"]
    assert torch.allclose(goal[:, :3], pose[:, :3], atol=1e-5)
    assert len({tuple(np.round(g, 4)) for g in goal[:, 3:].tolist()}) == 6
    z = _sim("inhand:goal=z", n=6).reset()
    # Turns about the vertical only: every object axis keeps its height (world z component).
    want = quat_to_mat(z.explore["object_pose"][:, 3:])[:, 2]
    got = quat_to_mat(z.explore["goal_pose"][:, 3:])[:, 2]
    assert torch.allclose(want, got, atol=1e-5)


def test_the_reward_is_the_appendix_equation():
    sim = _sim("inhand", n=3)
    sim.reset()
    gen = torch.Generator().manual_seed(0)
    a = torch.rand(3, 16, generator=gen) * 2 - 1
    res = sim.step(a)
    cfg, t = sim.cfg, res.reward_terms
    pose, goal = res.explore["object_pose"], res.explore["goal_pose"]
    theta = rotation_angle(pose[:, 3:], goal[:, 3:])
    d = (pose[:, :3] - goal[:, :3]).norm(dim=1)
    want = -10.0 * d + 1.0 / (theta + 0.1) - 2e-4 * (a * a).sum(1) + 250.0 * (theta <= 0.3).float()
    assert (cfg.w_pos, cfg.w_rot, cfg.w_action, cfg.w_at_goal) == (-10.0, 1.0, -2e-4, 250.0)
    assert torch.allclose(res.reward, want, atol=1e-5)
    assert torch.allclose(t["rotation_error"], theta)


def test_success_once_the_goal_orientation_holds_and_failure_once_the_object_drops():
    sim = _sim("inhand", n=2)
    sim.reset()
    # Goal := the object's present pose for copy 0; copy 1 keeps its random (far) goal.
    q = sim.task.target_qpos
    sim.goal[0] = sim.datas[0].qpos[q : q + 7]
    sim.refresh_static(0)
    hold = sim.cfg.success_hold_steps
    for k in range(hold):
        res = sim.step(torch.zeros(2, 16))
        assert bool(res.success[0]) == (k == hold - 1)
    assert bool(res.terminated[0]) and float(res.reward_terms["at_goal"][0]) == 1.0
    assert not bool(res.success[1] | res.terminated[1])  # its goal is far: no success
    # The object 0.25 m below its start (it fell off the hand): failed.
    d = sim.datas[1]
    d.qpos[q + 2] -= 0.25
    d.qvel[:] = 0.0
    mujoco.mj_forward(sim.models[1], d)
    res = sim.step(torch.zeros(2, 16))
    assert bool(res.terminated[1]) and not bool(res.success[1])


def test_the_fingers_can_turn_the_object():
    """Curling the three long fingers (MCP and PIP flexion) rolls the cube in the palm by tens
    of degrees and keeps it on the hand: the hand reaches and moves what the task needs."""
    sim = _sim("inhand", n=1)
    res = sim.reset()
    start = res.explore["object_pose"][0].clone()
    a = torch.zeros(1, 16)
    a[0, [1, 2, 5, 6, 9, 10]] = 1.0
    best = 0.0
    for _ in range(30):
        res = sim.step(a)
        assert not bool(res.terminated[0])
        pose = res.explore["object_pose"][0]
        best = max(best, float(rotation_angle(pose[None, 3:], start[None, 3:])[0]))
    assert best > math.radians(20), math.degrees(best)
    assert float((pose[:3] - start[:3]).norm()) < 0.05  # still on the hand
    assert float(res.reward_terms["gate"][0]) == 1.0


def test_a_scripted_turn_reaches_a_goal_and_success_fires():
    """States set by hand: the orientation a scripted curl-and-hold leaves the cube in, more
    than 25 degrees from its start (beyond the 17-degree tolerance), is made the goal; the
    same script then succeeds."""
    a = torch.zeros(1, 16)
    a[0, [1, 2, 5, 6, 9, 10]] = 1.0
    script = [a] * 20 + [torch.zeros(1, 16)] * 10
    first = _sim("inhand", n=1)
    start = first.reset().explore["object_pose"][0].clone()
    for act in script:
        res = first.step(act)
    reached = res.explore["object_pose"][0].clone()
    assert float(rotation_angle(reached[None, 3:], start[None, 3:])[0]) > math.radians(25)
    again = _sim("inhand", n=1)
    again.reset()
    again.goal[0] = reached.double().numpy()
    again.refresh_static(0)
    steps = []
    for k, act in enumerate(script):
        res = again.step(act)
        if bool(res.success[0]):
            steps.append(k)
            break
    assert steps, "the scripted turn never reached its goal"
    assert bool(res.terminated[0])


def test_options_and_wrong_names():
    assert make_task("inhand:facing=down,object=teapot").cfg.object == "teapot"
    for spec, msg in (
        ("inhand:facing=sideways", "facing"),
        ("inhand:object=bunny", "not one of"),
        ("inhand:goal=xyz", "goal"),
    ):
        with pytest.raises(ValueError, match=msg):
            make_task(spec)
    # A start that cannot hold is refused at build, not found out in training.
    with pytest.raises(ValueError, match="does not rest"):
        InHandReorientation(
            dataclasses.replace(task_config("inhand:facing=down"), start_hand=(0.0,) * 16)
        )


def test_every_stage_runs_on_the_hand_only_task(tmp_path, capsys):
    """teacher -> collect -> distill -> deploy --dry-run with 16-d hand-only actions, and an
    open-loop replay of a collected episode on the rig."""
    from pipeline.cli import main
    from pipeline.distill.collect import CollectConfig, run_collect
    from pipeline.distill.student import load_student

    teachers, data, students = tmp_path / "teachers", tmp_path / "data", tmp_path / "students"
    main(
        [
            "teacher", "--task", "inhand", "--num-envs", "2", "--total-steps", "32",
            "--eval-envs", "1", "--threads", "1", "--out", str(teachers), "--no-progress",
            "--ppo.hidden", "32", "32", "--ppo.epochs", "1", "--ppo.minibatches", "1",
        ]
    )  # fmt: skip
    ckpt = teachers / "inhand" / "contact_explorer" / "seed0" / "last.safetensors"
    assert ckpt.is_file()
    # Any orientation counts: every episode succeeds after 3 steps (a tiny dataset).
    easy = InHandReorientation(
        dataclasses.replace(task_config("inhand"), rot_tolerance=4.0, success_hold_steps=3)
    )
    cfg = CollectConfig(
        teacher=ckpt, task="inhand", num_envs=2, threads=1, out=data, progress=False,
        episodes=2, flush_every=2,
    )  # fmt: skip
    run_collect(cfg, task=easy)
    info = json.loads((data / "meta" / "info.json").read_text())
    assert info["features"]["action"]["shape"] == [16]
    assert info["features"]["observation.state"]["shape"] == [23]
    main(
        [
            "distill", "--dataset", str(data), "--out", str(students), "--epochs", "1",
            "--eval-episodes", "1", "--eval-envs", "1", "--no-progress", "--threads", "1",
        ]
    )  # fmt: skip
    student, meta = load_student(students / "student.safetensors")
    assert meta["task"] == "inhand" and student.cfg.action_dim == 16
    main(
        [
            "deploy", "--dry-run", "--student", str(students / "student.safetensors"),
            "--max-steps", "5", "--out", str(tmp_path / "deploy"),
        ]
    )  # fmt: skip
    timing = json.loads((tmp_path / "deploy" / "timing.json").read_text())
    assert timing["timing"]["ticks"] == 5
    assert "deploy inhand" in capsys.readouterr().out
    main(["deploy", "--dry-run", "--replay", str(data), "--out", str(tmp_path / "replay")])
    out = capsys.readouterr().out
    assert "replay" in out
