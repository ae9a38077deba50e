"""Constrained Object Retrieval: the authors' scene, its starts, and a scripted solution."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from pipeline.sim.batch import BatchedSim
from pipeline.sim.reference import replay_spin
from pipeline.sim.scripted import HookAndLift
from pipeline.sim.tasks import get_task_class, make_task, parse_task, task_config
from pipeline.sim.tasks.retrieval import HOOK_KEYPOINT, WALLS, RetrievalConfig


def test_scene_has_the_authors_sizes_in_our_frame():
    task = make_task("retrieval")
    m, cfg = task.model, task.cfg
    size = lambda name: 2 * m.geom_size[m.geom(name).id]  # noqa: E731
    pos = lambda name: m.geom_pos[m.geom(name).id]  # noqa: E731
    assert np.allclose(size("target_geom"), [0.06, 0.08, 0.16])
    assert m.body_mass[task.target_body] == pytest.approx(0.08 * 0.06 * 0.16 * 250)
    # Inner box 0.10 x 0.09, walls 0.16 high and 12 mm thick on a 12 mm floor: rim at 0.282.
    inner_x = pos("wall_far")[0] - pos("wall_exit")[0] - size("wall_exit")[0]
    inner_y = pos("wall_left")[1] - pos("wall_right")[1] - size("wall_left")[1]
    assert (inner_x, inner_y) == pytest.approx((0.10, 0.09))
    rim = pos("wall_exit")[2] + size("wall_exit")[2] / 2
    assert rim == pytest.approx(0.282) and cfg.rim == pytest.approx(0.282)
    # The exit wall is the robot-side one; the goal 0.30 m towards the robot, 0.70 m up.
    assert pos("wall_exit")[0] < cfg.box_center[0] < pos("wall_far")[0]
    assert np.allclose(np.array(cfg.goal) - [*cfg.box_center, 0], [-0.30, 0.0, 0.70])
    # Slippery box: its friction (0.01) wins every pair it is in.
    for name in (*WALLS, "bin_floor"):
        g = m.geom(name).id
        assert m.geom_friction[g, 0] == 0.01 and m.geom_priority[g] > 0
    # The object stands on the floor, its top flush with the rim: 20 mm clear in x, 5 mm in y.
    sim = BatchedSim("retrieval", num_envs=4, seed=0, threads=1)
    ex = sim.reset().explore
    top = ex["object_pose"][:, 2] + 0.08
    assert torch.allclose(top, torch.full((4,), 0.282), atol=2e-4)
    sim.close()


def test_object_mass_is_scaled_per_copy_as_the_authors_set_it_up():
    task = make_task("retrieval")
    base = task.model.body_mass[task.target_body]
    sim = BatchedSim(task, num_envs=16, seed=0, threads=1)
    for _ in range(2):  # every reset draws again, from the base mass (no compounding)
        sim.reset()
        scale = np.array([m.body_mass[task.target_body] for m in sim.models]) / base
        assert ((scale >= 0.01) & (scale <= 0.5)).all() and len(set(scale.round(6))) == 16
    sim.close()


def test_default_start_is_theirs_palm_down_above_the_box():
    sim = BatchedSim("retrieval", num_envs=8, seed=0, threads=1)
    res = sim.reset()
    task, reads = sim.task, sim._obs["reads"]
    q = reads["arm_q"].numpy()
    base = np.array(task.cfg.start_arm_q)
    assert (np.abs(q - base) <= 0.2 + 1e-6).all() and not np.allclose(q, base)
    # Palm down: the palm frame's z axis (its back) points up; fingers above the rim.
    mat = sim.datas[0].xmat[task.model.body(task.hand_names.root_body).id].reshape(3, 3)
    assert mat[2, 2] > 0.9
    assert (res.explore["keypoints"][..., 2] > task.cfg.rim + 0.05).all()
    sim.close()


def test_pre_contact_start_puts_the_middle_fingertip_over_the_far_edge():
    sim = BatchedSim("retrieval:start=pre_contact", num_envs=4, seed=0, threads=1)
    ex = sim.reset().explore
    cfg = sim.task.cfg
    kp = ex["keypoints"][:, sim.task.hand_names.keypoint_sites.index(HOOK_KEYPOINT)]
    far = cfg.box_center[0] + cfg.object_size[0] / 2
    want = torch.tensor([far - cfg.pre_contact_inset, 0.0, cfg.rim + cfg.pre_contact_height])
    assert ((kp - want).norm(dim=1) < 0.012).all()
    assert (ex["keypoint_force"] == 0).all()  # near the object, not yet on it
    sim.close()


def test_task_spec_options_select_a_start_and_fail_clearly():
    assert parse_task("retrieval:start=pre_contact") == ("retrieval", {"start": "pre_contact"})
    assert task_config("retrieval:start=pre_contact,episode_steps=50").episode_steps == 50
    with pytest.raises(ValueError, match="no option 'strat'"):
        get_task_class("retrieval:strat=pre_contact")
    with pytest.raises(ValueError, match="start 'pre' is not one of default, pre_contact"):
        get_task_class("retrieval:start=pre")
    with pytest.raises(ValueError, match="is not a int"):
        get_task_class("retrieval:episode_steps=long")
    with pytest.raises(ValueError, match="not key=value"):
        parse_task("retrieval:start")
    assert isinstance(make_task("retrieval:start=pre_contact").cfg, RetrievalConfig)


@pytest.mark.parametrize("spec, seed", [("retrieval", 3), ("retrieval:start=pre_contact", 1)])
def test_retrieval_is_solvable_by_a_scripted_hook_and_lift(spec, seed):
    # Shows that the authors' scene can be solved by this hand and arm (over seeds 1-6 the
    # default start succeeds in 21 of 48 copies; `benchmarks/scripted_solutions.py`), and
    # guards it against changes that make it unsolvable.
    sim = BatchedSim(spec, num_envs=8, seed=seed, threads=2)
    sim.reset()
    policy = HookAndLift(sim)
    succeeded = torch.zeros(8, dtype=torch.bool)
    lifted = torch.zeros(8, dtype=torch.bool)
    unstable = 0
    for _ in range(sim.cfg.episode_steps):
        res = sim.step(policy())
        succeeded |= res.success
        lifted |= res.explore["object_pose"][:, 2] > sim.task.cfg.rim + 0.08
        unstable += res.info["unstable_resets"]
    assert int(succeeded.sum()) >= 3, f"only {int(succeeded.sum())} of 8 retrieved"
    assert (lifted | ~succeeded).all()  # every success carried the object out of the box
    assert unstable == 0
    sim.close()


def test_an_object_flung_out_of_the_scene_counts_as_unstable():
    # MuJoCo does not flag a light object squeezed out at hundreds of m/s: velocities do.
    sim = BatchedSim("retrieval", num_envs=2, seed=0, threads=1)
    sim.reset()
    zero = torch.zeros(2, 22)
    sim.step(zero)
    dof = sim.task.target_dof
    sim.datas[0].qvel[dof : dof + 3] = [700.0, 0.0, 0.0]
    res = sim.step(zero)
    assert res.info["unstable_resets"] == 1 and res.truncated.tolist() == [True, False]
    assert sim.step(zero).info["unstable_resets"] == 0
    sim.close()


def test_a_light_object_pressed_on_the_wall_does_not_spin_up():
    # The recorded state: a 78 g cuboid held against the exit wall by the hook-and-lift. Under
    # `implicitfast` (Coriolis forces explicit) it spins up to hundreds of rad/s and is thrown
    # out; retrieval's default integrator keeps it at a few tens.
    assert task_config("retrieval").integrator == "implicit"
    with np.load(Path(__file__).parent / "reference" / "retrieval_spin.npz") as f:
        fixture = {k: f[k] for k in f.files}
    spin, flagged = replay_spin("retrieval", fixture)
    assert spin < 60.0 and not flagged
    spin_fast, flagged_fast = replay_spin("retrieval:integrator=implicitfast", fixture)
    assert spin_fast > 300.0 or flagged_fast


def test_the_arm_pressing_on_the_scene_ends_the_episode():
    # Theirs: the arm (not the hand) touching anything with more than 1 N terminates.
    sim = BatchedSim("retrieval", num_envs=2, seed=0, threads=1)
    sim.reset()
    task, m = sim.task, sim.task.model
    watched = [s for s in task._contact_plan if "arm" in s]
    assert [s["objname"] for s in watched] == ["xarm_link5", "xarm_link6", "xarm_link7"]
    for s in watched:  # on the arm link's own geoms only: the hand's bodies are others
        sensor = m.sensor(s["name"])
        assert m.sensor_objtype[sensor.id] == mujoco.mjtObj.mjOBJ_BODY
        assert m.body(int(m.sensor_objid[sensor.id])).name == s["objname"]
    zero = torch.zeros(2, 22)
    res = sim.step(zero)
    assert (sim._obs["reads"]["arm_force"] == 0).all() and not res.terminated.any()
    # A 2 N contact on the wrist link of copy 1, as its sensor would report it.
    buf = sim.buf
    buf["sensors"][1, task._arm_force_idx[2]] = [0.0, 2.0, 0.0]
    task.contact_reads(buf)
    assert buf["arm_force"][:, 0].tolist() == [0.0, 2.0]
    reads = {"obj_pose": torch.zeros(2, 7) + 0.2, "arm_force": torch.as_tensor(buf["arm_force"])}
    assert task.failed(reads).tolist() == [False, True]
    sim.close()
