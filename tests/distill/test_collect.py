"""`pipeline collect`: a tiny dataset from a tiny teacher, only successes, resume, bad input."""

import json

import numpy as np
import pytest

from pipeline.distill.collect import CollectConfig, run_collect
from pipeline.distill.dataset import STATE_FILE, DatasetError, load_dataset
from pipeline.interrupt import Interrupted
from pipeline.teacher.checkpoint import CheckpointError
from pipeline.teacher.ppo import PPOConfig
from pipeline.teacher.train import TeacherConfig, TeacherRun
from tests.distill.conftest import easy


def collect(teacher, out, task, **kw):
    cfg = CollectConfig(
        teacher=teacher, task="singulation", num_envs=2, threads=1, out=out, progress=False,
        **kw,
    )  # fmt: skip
    return run_collect(cfg, task=task)


def test_collect_writes_a_loadable_lerobot_dataset(teacher, tmp_path, capsys):
    out = tmp_path / "ds"
    summary = collect(teacher, out, easy(), episodes=3, flush_every=2)
    assert summary["episodes"] == 3
    ds = load_dataset(out)
    assert ds.num_episodes == 3 and ds.num_frames == 6
    item = ds[0]
    assert tuple(item["observation.point_cloud"].shape) == (1024, 4)
    assert tuple(item["observation.state"].shape) == (23,)
    assert tuple(item["action"].shape) == (22,)
    pc = item["observation.point_cloud"].numpy()
    assert set(np.unique(pc[:, 3])) <= {0.0, 1.0} and pc[:, 3].any()  # target points masked
    assert all(bool(ds[i]["episode_success"]) for i in range(ds.num_frames))
    hist = load_dataset(out, history=2)
    assert tuple(hist[1]["observation.point_cloud"].shape) == (2, 1024, 4)
    assert str(out) in capsys.readouterr().out


def test_failed_episodes_are_not_kept(teacher, tmp_path):
    out = tmp_path / "ds"
    never = easy(success_threshold=-1.0, episode_steps=3)
    with pytest.raises(RuntimeError, match="succeeded in 0 of"):
        collect(teacher, out, never, episodes=2, max_attempts=4)
    assert not (out / "meta" / "info.json").exists()


def test_collect_resumes_and_survives_a_kill_mid_write(teacher, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    collect(teacher, out, easy(), episodes=2, flush_every=2)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    def killed(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(LeRobotDataset, "finalize", killed)
    with pytest.raises(Interrupted, match=r"holds 2 episodes .*go on with: pipeline") as e:
        collect(teacher, out, easy(), episodes=4, flush_every=2)
    assert e.value.exit_code == 130
    monkeypatch.undo()
    # The killed batch was written beside the dataset, which is untouched and loads as it is.
    assert (tmp_path / ".ds.staging").is_dir()
    assert json.loads((out / STATE_FILE).read_text())["episodes"] == 2
    assert LeRobotDataset("local/ds", root=out).num_episodes == 2
    summary = collect(teacher, out, easy(), episodes=4, flush_every=2)  # redoes the lost batch
    assert summary["episodes"] == 4
    assert load_dataset(out).num_episodes == 4
    assert not (tmp_path / ".ds.staging").exists()


def test_teacher_of_another_task_is_refused(tmp_path):
    cfg = TeacherConfig(
        task="box_push", num_envs=2, total_steps=32, eval_envs=1, threads=1, out=tmp_path,
        progress=False, ppo=PPOConfig(hidden=(16,), epochs=1, minibatches=1),
    )  # fmt: skip
    TeacherRun(cfg).run()
    with pytest.raises(CheckpointError, match="box_push"):
        collect(cfg.run_dir() / "last.safetensors", tmp_path / "ds", easy(), episodes=1)
    with pytest.raises(CheckpointError, match="no teacher"):
        run_collect(
            CollectConfig(task="retrieval", teachers_root=tmp_path / "none", progress=False)
        )


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(DatasetError, match="no LeRobot dataset"):
        load_dataset(tmp_path / "nothing")
