"""The dataset on disk loads at every instant: `kill -9` at random points of the batch writes,
and LeRobot itself (no repair by `pipeline collect` first) loads what is left after each kill."""

import json
import os
import random
import signal
import time

import numpy as np

from pipeline.distill.dataset import STATE_FILE, DatasetSpec, EpisodeWriter

SPEC = DatasetSpec(
    num_points=16, state_dim=3, privileged_dim=5, action_dim=2, qpos_dim=4, qvel_dim=4
)


def episode(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    f = {
        key: rng.standard_normal((n, *feat["shape"])).astype(np.float32)
        for key, feat in SPEC.features().items()
        if feat["dtype"] == "float32"
    }
    f["episode_success"] = np.ones((n, 1), dtype=bool)
    return f


def test_a_resume_leaves_the_old_data_files_alone(tmp_path):
    """The staged copy hard-links the data files: that is only safe while LeRobot's resume
    writes new data files and never reopens old ones. If an upgrade changes that, this fails."""
    root = tmp_path / "ds"
    w = EpisodeWriter(root, "local/ds", SPEC, 10, task="t", meta={"task": "t"})
    rng = np.random.default_rng(0)
    w.add_episode(episode(rng, 3))
    w.flush()
    before = {p: (p.stat().st_ino, p.read_bytes()) for p in (root / "data").rglob("*.parquet")}
    w.add_episode(episode(rng, 5))
    w.flush()
    for p, (ino, data) in before.items():
        assert p.stat().st_ino == ino and p.read_bytes() == data
    assert len(list((root / "data").rglob("*.parquet"))) == len(before) + 1


def _write_forever(root) -> None:
    """In a forked child: flush batches of two short episodes as fast as it can, forever."""
    w = EpisodeWriter(root, "local/ds", SPEC, 10, task="t", meta={"task": "t"})
    rng = np.random.default_rng(w.episodes)
    while True:
        w.add_episode(episode(rng, 3))
        w.add_episode(episode(rng, 4))
        w.flush()


def test_kill_9_at_random_points_of_the_writes_never_leaves_an_unloadable_dataset(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "ds"
    rnd = random.Random(0)
    seen = []
    for _ in range(10):
        pid = os.fork()  # the child inherits the imports: a kill costs no start-up
        if pid == 0:
            try:
                _write_forever(root)
            finally:
                os._exit(1)
        time.sleep(rnd.uniform(0.2, 2.5))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        if not (root / "meta" / "info.json").exists():  # killed before its first batch landed
            assert not root.exists() or not any(root.iterdir())
            continue
        # Straight after the kill: no writer has opened the folder since.
        episodes = json.loads((root / STATE_FILE).read_text())["episodes"]
        ds = LeRobotDataset("local/ds", root=root)
        assert ds.num_episodes == episodes
        assert ds.num_frames == 7 * (episodes // 2)
        for i in (0, ds.num_frames - 1):
            assert tuple(ds[i]["observation.point_cloud"].shape) == (16, 4)
        seen.append(episodes)
    assert len(seen) >= 4 and seen == sorted(seen) and seen[-1] > seen[0]
