"""`pipeline deploy` end to end: a short dry run writes a complete bag; replay reproduces an
episode; bad configurations fail with a message that says what to do."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from pipeline.deploy.recorder import TIMING_FIELDS, cloud_array, depth_topics, read_bag
from pipeline.deploy.replay import load_episode
from pipeline.deploy.robot import SimRigConfig
from pipeline.deploy.run import DeployConfig, main, run_deploy
from pipeline.distill.dataset import DatasetSpec, EpisodeWriter
from pipeline.distill.student import Student, save_student
from pipeline.perception.cameras import BagCamera
from pipeline.sim.batch import BatchedSim
from pipeline.sim.scripted import approach_actions
from pipeline.teacher.checkpoint import CheckpointError


@pytest.fixture(scope="module")
def student_path(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("students") / "student.safetensors"
    save_student(path, Student(), {"task": "singulation"})
    return path


def test_a_short_dry_run_writes_a_bag_with_every_topic(student_path, tmp_path, capsys):
    out = tmp_path / "run"
    n = 15
    cfg = DeployConfig(
        dry_run=True, student=student_path, max_steps=n, out=out, record_frames=True,
        stop_on_success=False,
    )  # fmt: skip
    summary = run_deploy(cfg)
    printed = capsys.readouterr().out
    assert str(out / "bag") in printed and str(out / "timing.json") in printed
    assert "success no" in printed and "p99" in printed
    timing = summary["timing"]
    assert timing["ticks"] == n and summary["stop_reason"] == "max steps reached"
    sent, holds = timing["sent"], timing["holds"]
    # On a loaded machine the rig's camera threads starve and the loop holds for stale frames;
    # every hold is then reported (the events below), never silent.
    assert sent + holds == n and sent >= 1
    # Loop timing is measured by benchmarks/deploy_timing.py; here only that the loop mostly
    # keeps its period (a loaded test machine overran 2 of 15 ticks once).
    assert timing["overruns"] <= n // 3
    saved = json.loads((out / "timing.json").read_text())
    assert saved["timing"]["ticks"] == n and saved["outcome"]["success"] is False

    bag = read_bag(out / "bag")
    counts = {topic: len(msgs) for topic, msgs in bag.items()}
    assert counts["/joint_states"] == n
    assert counts["/deploy/timing"] == n
    assert counts["/deploy/joint_targets"] == n
    for topic in ("/deploy/cloud", "/deploy/action", "/deploy/policy_action"):
        assert counts[topic] == sent, topic
    events = [m.data for _, m in bag["/deploy/events"]]
    assert events[-1] == "stop: max steps reached"
    assert sum(": hold: " in e for e in events) == holds, events  # each with its reason
    for cam in ("front_left", "front_right"):
        image, info = depth_topics(cam)
        assert 1 <= counts[image] == counts[info] <= n
    _, js = bag["/joint_states"][0]
    assert len(js.name) == 23 and js.position.shape == (23,)
    _, cloud = bag["/deploy/cloud"][-1]
    pts = cloud_array(cloud)
    assert pts.shape == (1024, 4) and set(np.unique(pts[:, 3])) <= {0.0, 1.0}
    assert pts[:, 3].any()  # the target book is in view and masked
    _, act = bag["/deploy/action"][-1]
    assert act.data.shape == (22,) and np.all(np.abs(act.data) <= 1)
    _, row = bag["/deploy/timing"][-1]
    assert row.layout.dim[0].label.split(",") == list(TIMING_FIELDS)
    stamps = [t for t, _ in bag["/deploy/timing"]]
    assert stamps == sorted(stamps)
    # The recorded depth frames replay through the perception code's bag camera.
    image, info = depth_topics("front_left")
    frames = list(BagCamera(out / "bag", image, info, name="front_left"))
    assert frames and frames[0].depth.shape == (120, 160)


def test_no_dry_run_and_no_hardware_is_a_clear_error():
    with pytest.raises(ValueError, match="--dry-run"):
        DeployConfig()
    with pytest.raises(ValueError, match="exclude"):
        DeployConfig(dry_run=True, hardware=Path("rig.yaml"))
    with pytest.raises(ValueError, match="needs --dry-run"):
        DeployConfig(hardware=Path("rig.yaml"), replay=Path("ds"))
    with pytest.raises((ValueError, SystemExit)):
        main([])


def test_a_student_of_another_task_is_refused(tmp_path):
    path = tmp_path / "student.safetensors"
    save_student(path, Student(), {"task": "retrieval"})
    with pytest.raises(CheckpointError, match="retrieval"):
        run_deploy(
            DeployConfig(
                dry_run=True, task="singulation", student=path, max_steps=2, out=tmp_path / "r"
            )
        )
    # Without --task the student's own task is the one deployed.
    summary = run_deploy(
        DeployConfig(dry_run=True, student=path, max_steps=2, out=tmp_path / "own")
    )
    assert summary["task"] == "retrieval"
    with pytest.raises(CheckpointError, match="no student"):
        run_deploy(DeployConfig(dry_run=True, students_root=tmp_path / "none", out=tmp_path / "s"))


# ----- replay ---------------------------------------------------------------------------------


def rollout(steps: int, drop_book: bool, seed: int, dr: bool = False) -> dict[str, np.ndarray]:
    """One episode of the scripted approach in the batched simulation (domain randomisation
    with `dr`), recorded as `pipeline collect` records it (state before each action)."""
    sim = BatchedSim("singulation", 1, seed=seed, threads=1, domain_randomization=dr)
    res = sim.reset()
    d, a = sim.datas[0], sim.task.target_qpos
    if drop_book:  # the book starts tilted in the air: it falls and settles on the shelf
        d.qpos[a : a + 3] += [-0.03, 0.0, 0.02]
        ang = math.radians(25)
        d.qpos[a + 3 : a + 7] = [math.cos(ang / 2), 0.0, -math.sin(ang / 2), 0.0]
        mujoco.mj_forward(sim.models[0], d)
    frames: dict[str, list] = {k: [] for k in ("action", "sim.qpos", "sim.qvel", "priv", "state")}
    for _ in range(steps):
        act = approach_actions(sim)
        frames["action"].append(act[0].numpy())
        frames["sim.qpos"].append(d.qpos.copy())
        frames["sim.qvel"].append(d.qvel.copy())
        frames["priv"].append(res.privileged[0].numpy())
        frames["state"].append(res.proprio[0].numpy())
        res = sim.step(act)
    params = sim.task.randomized_params(sim.models[0])
    sim.close()
    ep = {k: np.stack(v).astype(np.float32) for k, v in frames.items()}
    return {
        "observation.point_cloud": np.zeros((steps, 1024, 4), np.float32),
        "observation.state": ep["state"],
        "observation.privileged": ep["priv"],
        "action": ep["action"],
        "episode_success": np.ones((steps, 1), bool),
        "sim.qpos": ep["sim.qpos"],
        "sim.qvel": ep["sim.qvel"],
        "sim.model": np.repeat(params[None], steps, axis=0),
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Two recorded episodes: 6 quiet frames, then 16 with a falling book."""
    root = tmp_path_factory.mktemp("datasets") / "singulation"
    eps = [rollout(6, False, seed=1), rollout(16, True, seed=3)]
    spec = DatasetSpec(
        1024, 23, eps[0]["observation.privileged"].shape[1], 22,
        eps[0]["sim.qpos"].shape[1], eps[0]["sim.qvel"].shape[1],
    )  # fmt: skip
    writer = EpisodeWriter(
        root, "local/singulation", spec, 10, "singulation", {"task": "singulation"}
    )
    for ep in eps:
        writer.add_episode(ep)
    writer.flush()
    return root


def test_replay_reproduces_a_recorded_episode(dataset, tmp_path, capsys):
    episode = load_episode(dataset, 1)
    assert len(episode) == 16
    cfg = DeployConfig(
        dry_run=True, replay=dataset, episode=1, out=tmp_path / "replay",
        sim=SimRigConfig(camera_noise=False),
    )  # fmt: skip
    summary = run_deploy(cfg)
    rep = summary["replay"]
    assert summary["stop_reason"] == "replay finished" and summary["timing"]["sent"] == 15
    assert rep["object_moved_m"] > 0.01 and rep["robot_moved_rad"] > 0.2  # not a still scene
    out = capsys.readouterr().out
    assert "final object pose off by" in out
    # On schedule, the action path reproduces the recorded joints and the object. A busy
    # machine can stall the loop past a control boundary (the rig runs in wall-clock time);
    # the report then says so (a test of that: test_robot.py's command-step test).
    if rep["commands_off_schedule"] == 0:
        assert rep["final_position_error_m"] < 0.002
        assert rep["final_angle_error_deg"] < 1.0
        assert rep["max_joint_error_rad"] < 0.03
    else:
        assert "landed off their control boundary" in out and rep["max_command_offset_ms"] > 0
    bag = read_bag(tmp_path / "replay" / "bag")
    sent = np.stack([m.data for _, m in bag["/deploy/action"]])
    np.testing.assert_allclose(sent, episode.actions[:-1], atol=1e-6)


def test_a_randomised_episode_replays_with_its_recorded_physics(tmp_path):
    """Collection randomises friction, masses, sizes and gains; the dataset records the draw
    (`sim.model`) and the replay rebuilds it. Without it the same episode replays with the
    nominal physics, and the falling book lands elsewhere."""
    ep = rollout(16, True, seed=3, dr=True)
    errors = {}
    for recorded in (True, False):
        root = tmp_path / f"dr-{recorded}"
        spec = DatasetSpec(
            1024, 23, ep["observation.privileged"].shape[1], 22, ep["sim.qpos"].shape[1],
            ep["sim.qvel"].shape[1], ep["sim.model"].shape[1] if recorded else 0,
        )  # fmt: skip
        writer = EpisodeWriter(
            root, f"local/{root.name}", spec, 10, "singulation", {"task": "singulation"}
        )
        writer.add_episode(ep)
        writer.flush()
        episode = load_episode(root, 0)
        assert (episode.model_params is not None) == recorded
        if recorded:
            np.testing.assert_array_equal(episode.model_params, ep["sim.model"][0])  # float64
            # The rig the replay runs on gets exactly the collection copy's physics.
            from pipeline.deploy.replay import prepare_rig
            from pipeline.deploy.robot import SimRig
            from pipeline.deploy.safety import SafetyConfig
            from pipeline.sim.tasks import make_task

            rig = SimRig(make_task("singulation"), SimRigConfig(camera_noise=False), SafetyConfig())
            nominal = rig.task.randomized_params(rig.model)
            assert not np.array_equal(nominal, ep["sim.model"][0])
            prepare_rig(rig, episode)
            np.testing.assert_array_equal(rig.task.randomized_params(rig.model), ep["sim.model"][0])
        cfg = DeployConfig(
            dry_run=True, replay=root, out=tmp_path / f"replay-{recorded}",
            sim=SimRigConfig(camera_noise=False),
        )  # fmt: skip
        rep = run_deploy(cfg)["replay"]
        assert rep["physics"] == ("recorded" if recorded else "nominal (not recorded)")
        if rep["commands_off_schedule"] == 0:  # a late loop cannot replay exactly
            errors[recorded] = rep["final_position_error_m"]
    if True in errors:
        assert errors[True] < 0.002  # as close as an unrandomised replay
    if len(errors) == 2:
        assert errors[False] > 2 * errors[True]


def test_replay_of_a_missing_episode_says_what_exists(dataset, tmp_path):
    from pipeline.distill.dataset import DatasetError

    with pytest.raises(DatasetError, match="has 2"):
        load_episode(dataset, 5)
    with pytest.raises(DatasetError, match="no LeRobot dataset"):
        run_deploy(DeployConfig(dry_run=True, replay=tmp_path / "nothing", out=tmp_path / "x"))


def test_a_signal_before_the_loop_starts_still_ends_with_a_bag(student_path, tmp_path, monkeypatch):
    """SIGTERM while the rig is being built: the loop stops at its first tick, the robot is
    held, and the bag and timing.json are written; the run ends as stopped (143)."""
    import os
    import signal

    import pipeline.deploy.run as run_mod
    from pipeline.interrupt import Interrupted

    class SignalledRig(run_mod.RemoteSimRig):  # the dry run's default rig
        def __init__(self, *a, **kw):
            os.kill(os.getpid(), signal.SIGTERM)
            super().__init__(*a, **kw)

    monkeypatch.setattr(run_mod, "RemoteSimRig", SignalledRig)
    out = tmp_path / "run"
    cfg = DeployConfig(dry_run=True, student=student_path, max_steps=50, out=out)
    with pytest.raises(Interrupted, match="SIGTERM: deploy stopped after") as e:
        run_deploy(cfg)
    assert e.value.exit_code == 143
    saved = json.loads((out / "timing.json").read_text())
    assert saved["stop_reason"] == "signal SIGTERM" and saved["timing"]["ticks"] <= 1
    events = [m.data for _, m in read_bag(out / "bag")["/deploy/events"]]
    assert events[-1] == "stop: signal SIGTERM"


def test_sigterm_mid_run_exits_143_in_one_line_with_a_readable_bag(student_path, tmp_path):
    import signal
    import subprocess
    import sys
    import threading
    import time

    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "deploy", "--dry-run", "--student",
         str(student_path), "--out", str(out), "--max-steps", "100000",
         "--no-stop-on-success"],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    lines: list[str] = []
    ticking = threading.Event()  # the loop prints its phase lock just before the first tick

    def read_stdout() -> None:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("phase lock"):
                ticking.set()

    reader = threading.Thread(target=read_stdout, daemon=True)
    reader.start()
    assert ticking.wait(120) and proc.poll() is None, "".join(lines)
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    err = proc.stderr.read()
    proc.wait(timeout=120)
    reader.join(timeout=10)
    stdout = "".join(lines)
    assert proc.returncode == 143, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("pipeline: SIGTERM: deploy stopped after")
    assert "signal SIGTERM" in stdout and str(out / "bag") in stdout
    bag = read_bag(out / "bag")
    assert bag["/deploy/events"][-1][1].data == "stop: signal SIGTERM"
    assert len(bag["/joint_states"]) >= 1, stdout
