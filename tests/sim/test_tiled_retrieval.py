"""Tiled Object Retrieval: the scene, its moving clutter's reads, its gate, a scripted solution,
and every stage of the chain on it."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import json

import mujoco
import numpy as np
import pytest
import torch

from pipeline.sim.batch import BatchedSim
from pipeline.sim.scripted import HookAndLift
from pipeline.sim.tasks import get_task_class, make_task
from pipeline.sim.tasks.tiled_retrieval import TiledRetrievalConfig


def test_eight_cubes_tile_the_bin_with_gaps_narrower_than_a_fingertip():
    task = make_task("tiled_retrieval")
    cfg, m = task.cfg, task.model
    slots = task.slots()
    assert len(slots) == 8 and task.num_non_targets == 7
    # Neighbours one pitch apart: the gaps are `gap`, and a LEAP fingertip is wider than that.
    pitch = cfg.cube_side + cfg.gap
    d = np.linalg.norm(slots[:, None, :2] - slots[None, :, :2], axis=-1)
    assert np.isclose(np.sort(d, axis=1)[:, 1], pitch).all()
    pad = m.geom_size[m.geom("rh_middle_pad").id]
    assert 2 * pad.min() > cfg.gap
    # Walls higher than the cubes; the outer cubes `gap` from the walls.
    assert cfg.rim > cfg.floor_top + cfg.cube_side
    ix, iy = cfg.inner
    lo = np.array(cfg.bin_center) - [ix / 2, iy / 2]
    assert np.isclose(slots[:, :2].min(0) - cfg.cube_side / 2, lo + cfg.gap).all()
    with pytest.raises(ValueError, match="narrower than a fingertip"):
        TiledRetrievalConfig(gap=0.03)
    with pytest.raises(ValueError, match="target_slot"):
        make_task("tiled_retrieval:target_slot=8")


def test_every_episode_picks_a_slot_for_the_target_and_fills_the_others():
    sim = BatchedSim("tiled_retrieval", num_envs=16, seed=0, threads=1)
    task = sim.task
    sim.reset()
    slots = task.slots()
    seen = set()
    for i in range(sim.num_envs):
        d = sim.datas[i]
        target = d.xpos[task.target_body]
        cubes = np.array([d.xpos[sim.models[i].body(n).id] for n in task.cube_names()])
        taken = np.vstack([target, cubes])
        # Every slot holds exactly one cube (they have not moved: at rest on the floor).
        dist = np.linalg.norm(taken[:, None, :2] - slots[None, :, :2], axis=-1)
        assert (dist.min(1) < 1e-3).all() and len(set(dist.argmin(1))) == 8
        k = int(dist[0].argmin())
        seen.add(k)
        # The goal is 0.3 m above the table over the target's slot.
        np.testing.assert_allclose(sim.goal[i, :3], [*slots[k, :2], task.cfg.table_top + 0.3])
    assert len(seen) >= 6  # random slots (16 draws from 8)
    sim.close()


def test_the_moving_cubes_are_read_every_step():
    # The other cubes are free bodies: their positions (observation) and boxes (the explorer's
    # occlusion) follow them; the bin's walls are read once, at the reset.
    sim = BatchedSim("tiled_retrieval", num_envs=2, seed=1, threads=1)
    task = sim.task
    sim.reset()
    for i in range(2):  # knock one cube over, by hand
        q = sim.models[i].jnt_qposadr[sim.models[i].body_jntadr[sim.models[i].body("cube0").id]]
        sim.datas[i].qpos[q : q + 7] = [0.40, 0.0, 0.35, 0.9, 0.3, 0.2, 0.1]
        sim.datas[i].qpos[q + 3 : q + 7] /= np.linalg.norm(sim.datas[i].qpos[q + 3 : q + 7])
    res = sim.step(torch.zeros(2, task.action_dim))
    for _ in range(2):
        res = sim.step(torch.zeros(2, task.action_dim))
    ob = task.obstacle_geom_ids
    for i in range(2):
        d = sim.datas[i]
        boxes = res.explore["obstacles"][i].double().numpy()
        np.testing.assert_allclose(boxes[:, :3], d.geom_xpos[ob], atol=1e-6)
        np.testing.assert_allclose(boxes[:, 6:], d.geom_xmat[ob], atol=1e-6)
        np.testing.assert_allclose(boxes[:, 3:6], sim.models[i].geom_size[ob], atol=1e-7)
        cubes = np.array([d.xpos[sim.models[i].body(n).id] for n in task.cube_names()])
        np.testing.assert_allclose(sim._obs["reads"]["non_target"][i].numpy(), cubes, atol=1e-6)
    # The knocked cube is falling: its box is not where it was placed.
    assert res.explore["obstacles"][0, task.moving_obstacle_index[0], 2] < 0.35 - 1e-3
    sim.close()


def test_the_gate_is_a_fingertip_or_the_floor():
    sim = BatchedSim("tiled_retrieval", num_envs=2, seed=2, threads=1)
    task = sim.task
    sim.reset()
    res = sim.step(torch.zeros(2, task.action_dim))
    assert res.reward_terms["gate"].all()  # at rest on the bin's floor: table_t
    # Up in the air and touched by nothing: no gate, so no progress reward however near.
    q = task.target_qpos
    for i in range(2):
        sim.datas[i].qpos[q : q + 3] = sim.goal[i, :3]
        sim.datas[i].qvel[task.target_dof : task.target_dof + 6] = 0.0
        mujoco.mj_forward(sim.models[i], sim.datas[i])
    res = sim.step(torch.zeros(2, task.action_dim))
    assert not res.reward_terms["gate"].any()
    assert (res.reward_terms["goal_distance"] < task.cfg.success_threshold).all()
    assert not res.success.any() and (res.reward_terms["target"] == 0).all()
    sim.close()


@pytest.mark.parametrize("slot, seed", [(0, 1), (1, 2)])
def test_a_near_row_cube_is_solvable_by_a_scripted_hook_and_lift(slot, seed):
    # Retrieval's hook-and-lift, on a tiled cube: press its top and drag it onto the near wall
    # (the gaps behind it add up to room for a finger), hook the middle finger behind it, press
    # it onto the smooth wall and lift, pinch it with the thumb above the rim, carry it up (over
    # seeds 1-2 and the near row's four slots, 16 of 96 copies; benchmarks/scripted_solutions.py).
    sim = BatchedSim(f"tiled_retrieval:target_slot={slot}", num_envs=12, seed=seed, threads=2)
    sim.reset()
    policy = HookAndLift(sim)
    succeeded = torch.zeros(12, dtype=torch.bool)
    out = torch.zeros(12, dtype=torch.bool)
    unstable = 0
    for _ in range(sim.cfg.episode_steps):
        res = sim.step(policy())
        succeeded |= res.success
        bottom = res.explore["object_pose"][:, 2] - sim.task.cfg.cube_side / 2
        out |= bottom > sim.task.cfg.rim + 0.1
        unstable += res.info["unstable_resets"]
    assert int(succeeded.sum()) >= 3, f"only {int(succeeded.sum())} of 12 retrieved"
    assert (out | ~succeeded).all()  # every success lifted the cube well out of the bin
    assert unstable == 0
    sim.close()


@pytest.mark.parametrize("name", ["tiled_retrieval", "grasping"])
def test_every_stage_runs_on_the_new_tasks(name, tmp_path, capsys):
    """teacher -> collect -> distill -> deploy --dry-run, tiny budgets, the student's sizes taken
    from the task (tiled: seven moving cubes in the teacher's observation; grasping: a target
    of several geoms for the point-cloud mask)."""
    from pipeline.cli import main
    from pipeline.distill.collect import CollectConfig, run_collect
    from pipeline.distill.student import load_student

    teachers, data, students = tmp_path / "teachers", tmp_path / "data", tmp_path / "students"
    main(
        [
            "teacher", "--task", name, "--num-envs", "2", "--total-steps", "32",
            "--eval-envs", "1", "--threads", "1", "--out", str(teachers), "--no-progress",
            "--ppo.hidden", "32", "32", "--ppo.epochs", "1", "--ppo.minibatches", "1",
        ]
    )  # fmt: skip
    ckpt = teachers / name / "contact_explorer" / "seed0" / "last.safetensors"
    assert ckpt.is_file()
    # Every episode succeeds after a few steps (no contact needed): a tiny dataset.
    cls = get_task_class(name)
    easy = cls(
        cls.Config(success_threshold=10.0, success_needs_contact=False, success_hold_steps=3)
    )
    cfg = CollectConfig(
        teacher=ckpt, task=name, num_envs=2, threads=1, out=data, progress=False,
        episodes=2, flush_every=2,
    )  # fmt: skip
    run_collect(cfg, task=easy)
    info = json.loads((data / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 2
    assert info["features"]["observation.privileged"]["shape"] == [easy.privileged_dim]
    main(
        [
            "distill", "--dataset", str(data), "--out", str(students), "--epochs", "1",
            "--eval-episodes", "1", "--eval-envs", "1", "--no-progress", "--threads", "1",
        ]
    )  # fmt: skip
    _, meta = load_student(students / "student.safetensors")
    assert meta["task"] == name
    main(
        [
            "deploy", "--dry-run", "--student",
            str(students / "student.safetensors"), "--max-steps", "5", "--out",
            str(tmp_path / "deploy"),
        ]
    )  # fmt: skip
    timing = json.loads((tmp_path / "deploy" / "timing.json").read_text())
    assert timing["timing"]["ticks"] == 5
    assert f"deploy {name}" in capsys.readouterr().out
