"""Grasping: the three objects built from primitives, the gate, and a scripted solution."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import mujoco
import numpy as np
import pytest
import torch

from pipeline.sim.batch import BatchedSim
from pipeline.sim.objects import build_surface
from pipeline.sim.scripted import HandlePinch
from pipeline.sim.tasks import make_task
from pipeline.sim.tasks.grasping import OBJECTS, GraspingConfig


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_each_object_is_one_body_whose_surface_is_the_union_of_its_parts(name):
    shape, mass = OBJECTS[name]
    task = make_task(f"grasping:object={name}")
    m = task.model
    assert len(task.target_geoms) == len(shape.parts) >= 3
    assert np.isclose(m.body_mass[task.target_body], mass)
    surf = build_surface(shape, num_points=2048)
    pts = surf.points.astype(np.float64)
    # Every point is on some part's boundary and inside none (so a finger aimed at a surface
    # region can touch it), and the normals point away from the part the point is on.
    inside = np.zeros(len(pts), dtype=bool)
    for part in shape.parts:
        inside |= part.contains(pts, margin=1e-4)
    assert not inside.any()
    on = np.zeros(len(pts), dtype=bool)
    for part in shape.parts:
        on |= part.contains(pts, margin=-1e-4)  # within 0.1 mm of a part
    assert on.all()
    # MuJoCo's geoms are the parts: every surface point is within 0.5 mm of one of them.
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    world = pts @ d.xmat[task.target_body].reshape(3, 3).T + d.xpos[task.target_body]
    dist = np.full(len(world), np.inf)
    for g in task.target_geoms:
        local = (world - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)
        s = m.geom_size[g]
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            out = np.abs(local) - s
            gap = np.linalg.norm(np.maximum(out, 0), axis=1) + np.minimum(out.max(1), 0)
        else:  # cylinder
            radial = np.linalg.norm(local[:, :2], axis=1) - s[0]
            axial = np.abs(local[:, 2]) - s[1]
            gap = np.hypot(np.maximum(radial, 0), np.maximum(axial, 0)) + np.minimum(
                np.maximum(radial, axial), 0
            )
        dist = np.minimum(dist, np.abs(gap))
    assert dist.max() < 5e-4


def test_the_mug_handle_has_a_hole_a_finger_can_hook():
    shape, _ = OBJECTS["mug"]
    # A column of points through the middle of the hole, along y: in no part.
    hole = np.array([[0.06, y, 0.05] for y in np.linspace(-0.05, 0.05, 21)])
    assert not any(p.contains(hole).any() for p in shape.parts)


def test_object_option_and_a_wrong_name():
    assert make_task("grasping").cfg.object == "mug"
    with pytest.raises(ValueError, match="camera, drill, mug"):
        GraspingConfig(object="teapot")


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_each_object_rests_on_the_table_and_off_it_the_gate_is_a_fingertip(name):
    sim = BatchedSim(f"grasping:object={name}", num_envs=2, seed=0, threads=1)
    task = sim.task
    sim.reset()
    for _ in range(5):
        res = sim.step(torch.zeros(2, task.action_dim))
    assert res.info["unstable_resets"] == 0
    assert np.allclose(res.explore["object_pose"][:, 2], task.cfg.table_top, atol=2e-3)
    assert res.reward_terms["gate"].all()  # on the table: table_t
    q, cfg = task.target_qpos, task.cfg

    def place(offset) -> object:
        for i in range(2):  # lifted by hand (and let go)
            sim.datas[i].qpos[q : q + 3] = sim.goal[i, :3] + offset
            sim.datas[i].qvel[task.target_dof : task.target_dof + 6] = 0.0
            mujoco.mj_forward(sim.models[i], sim.datas[i])
        res = sim.step(torch.zeros(2, task.action_dim))
        tip = ((res.explore["keypoint_force"] > cfg.contact_force) & sim.keypoint_is_tip).any(1)
        return res, tip

    # In the air beside the hand, touching nothing: no gate.
    res, tip = place(np.array([0.0, 0.3, 0.0]))
    assert not tip.any() and not res.reward_terms["gate"].any()
    # At the goal, where the hand hangs: the gate is a fingertip's touch, success not yet (the
    # goal must hold for 5 steps).
    res, tip = place(np.zeros(3))
    assert torch.equal(res.reward_terms["gate"].bool(), tip) and not res.success.any()
    sim.close()


def test_the_mug_is_solvable_by_a_scripted_handle_pinch():
    # The index and middle fingers pinch the handle's bar and lift (over seeds 0-3, 14 of 48
    # copies; benchmarks/scripted_solutions.py).
    sim = BatchedSim("grasping:object=mug", num_envs=12, seed=0, threads=2)
    sim.reset()
    policy = HandlePinch(sim)
    succeeded = torch.zeros(12, dtype=torch.bool)
    high = torch.zeros(12, dtype=torch.bool)
    for _ in range(sim.cfg.episode_steps):
        res = sim.step(policy())
        succeeded |= res.success
        high |= res.explore["object_pose"][:, 2] > sim.task.cfg.table_top + 0.12
        assert res.info["unstable_resets"] == 0
    assert int(succeeded.sum()) >= 2, f"only {int(succeeded.sum())} of 12 lifted"
    assert (high | ~succeeded).all()
    sim.close()
