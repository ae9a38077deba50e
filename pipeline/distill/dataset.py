"""LeRobot datasets of teacher rollouts: features, crash-safe writing, reading with history.

Frames hold `observation.point_cloud` (1024, 4) x, y, z, mask from the two fused depth
cameras, `observation.state` (the robot's joint positions), `observation.privileged` (the
teacher's state), `action`, `episode_success` and, from simulation, `sim.qpos` / `sim.qvel`
(the full simulator state, so `pipeline deploy --replay` can restart an episode exactly).
Only LeRobot writes the files (`LeRobotDataset.create` / `resume`, `add_frame`,
`save_episode`, `finalize`).

Crash safety: episodes are written in batches. A batch is a transaction: before it, the
dataset's file list and `meta/` are recorded in `collect_state.json`; after `finalize` the
state is marked committed. A run killed mid-batch leaves the state uncommitted, and the next
open rolls the folder back to the last committed batch, so the dataset on disk loads at every
point and a resumed run only redoes the lost batch.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# LeRobot prints a page-long traceback when torchcodec finds no FFmpeg; datasets without
# videos never need it (PyAV is the fallback), so keep the log to real problems.
logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)


def _quiet_hf() -> None:
    """HF datasets prints a progress bar per saved episode; ours already shows progress."""
    try:
        import datasets

        datasets.disable_progress_bars()
    except ImportError:  # pragma: no cover - comes with lerobot
        pass


STATE_FILE = "collect_state.json"


class DatasetError(RuntimeError):
    """A dataset is missing, unreadable or does not match what is asked of it."""


@dataclass(frozen=True)
class DatasetSpec:
    """The shapes of one task's frames."""

    num_points: int
    state_dim: int
    privileged_dim: int
    action_dim: int
    qpos_dim: int = 0  # the simulator's full state, for exact open-loop replay (0: none)
    qvel_dim: int = 0

    def features(self) -> dict[str, dict]:
        def f32(*shape):
            return {"dtype": "float32", "shape": shape, "names": None}

        return {
            "observation.point_cloud": f32(self.num_points, 4),
            "observation.state": f32(self.state_dim),
            "observation.privileged": f32(self.privileged_dim),
            "action": f32(self.action_dim),
            "episode_success": {"dtype": "bool", "shape": (1,), "names": None},
        } | (
            {"sim.qpos": f32(self.qpos_dim), "sim.qvel": f32(self.qvel_dim)}
            if self.qpos_dim
            else {}
        )


def _atomic_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


class EpisodeWriter:
    """Appends whole episodes to a LeRobot dataset in crash-safe batches."""

    def __init__(
        self, root: Path, repo_id: str, spec: DatasetSpec, fps: int, task: str, meta: dict
    ):
        self.root, self.repo_id, self.spec, self.fps, self.task = (
            Path(root),
            repo_id,
            spec,
            fps,
            task,
        )
        self.meta = meta
        self.pending: list[dict[str, np.ndarray]] = []
        state_path = self.root / STATE_FILE
        aside = self.root.parent / f".{self.root.name}.{STATE_FILE}"
        if aside.exists():  # killed while LeRobot created the dataset: nothing was committed
            shutil.rmtree(self.root, ignore_errors=True)
            aside.unlink()
        if state_path.exists():
            state = json.loads(state_path.read_text())
            if not state.get("committed", False):
                self._rollback(state)
                state = json.loads(state_path.read_text())
            self._check_compatible(state)
            self.state = state
        elif self.root.exists() and any(self.root.iterdir()):
            raise DatasetError(
                f"{self.root} exists and is not a dataset written by `pipeline collect`; "
                "choose another --out"
            )
        else:
            self.state = {"committed": True, "episodes": 0, "spec": vars(spec), **meta}

    @property
    def episodes(self) -> int:
        return int(self.state["episodes"])

    def _check_compatible(self, state: dict) -> None:
        if state.get("spec") != vars(self.spec):
            raise DatasetError(
                f"{self.root} holds frames of shape {state.get('spec')}, not {vars(self.spec)} "
                "(another task or teacher?); choose another --out"
            )

    def _rollback(self, state: dict) -> None:
        """Undo an interrupted batch: drop its new files, restore the metadata copy."""
        keep = set(state.get("files", []))
        for rel in _files(self.root):
            if rel not in keep and not rel.startswith(".meta_backup") and rel != STATE_FILE:
                (self.root / rel).unlink()
        backup = self.root / ".meta_backup"
        if backup.exists():
            shutil.rmtree(self.root / "meta", ignore_errors=True)
            shutil.copytree(backup, self.root / "meta")
        elif state.get("episodes", 0) == 0:
            for p in list(self.root.iterdir()):
                if p.name != STATE_FILE:
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
        state["committed"] = True
        state.pop("files", None)
        _atomic_json(self.root / STATE_FILE, state)

    def add_episode(self, frames: dict[str, np.ndarray]) -> None:
        """Queue one episode: each key maps to an array with the frame count first."""
        n = len(frames["action"])
        for key, feat in self.spec.features().items():
            arr = frames[key]
            if tuple(arr.shape) != (n, *feat["shape"]):
                raise DatasetError(f"{key} has shape {arr.shape}, expected {(n, *feat['shape'])}")
        self.pending.append(frames)

    def flush(self) -> int:
        """Write the queued episodes as one transaction; returns the dataset's episode count."""
        if not self.pending:
            return self.episodes
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        _quiet_hf()
        self.root.parent.mkdir(parents=True, exist_ok=True)
        exists = (self.root / "meta" / "info.json").exists()
        backup = self.root / ".meta_backup"
        shutil.rmtree(backup, ignore_errors=True)
        if exists:
            shutil.copytree(self.root / "meta", backup)
        self.root.mkdir(parents=True, exist_ok=True)
        begin = {**self.state, "committed": False, "files": _files(self.root)}
        _atomic_json(self.root / STATE_FILE, begin)
        if exists:
            ds = LeRobotDataset.resume(self.repo_id, root=self.root)
        else:
            # LeRobot creates the folder itself: move our state file aside meanwhile.
            tmp_state = self.root.parent / f".{self.root.name}.{STATE_FILE}"  # see __init__
            os.replace(self.root / STATE_FILE, tmp_state)
            self.root.rmdir()
            ds = LeRobotDataset.create(
                self.repo_id, fps=self.fps, features=self.spec.features(), root=self.root,
                use_videos=False,
            )  # fmt: skip
            os.replace(tmp_state, self.root / STATE_FILE)
        _quiet_hf()  # again: LeRobot's create / resume turn the bars back on when they return
        for ep in self.pending:
            for i in range(len(ep["action"])):
                frame = {k: ep[k][i] for k in self.spec.features()}
                frame["task"] = self.task
                ds.add_frame(frame)
            ds.save_episode()
        ds.finalize()
        self.state = {
            **self.state,
            "committed": True,
            "episodes": self.episodes + len(self.pending),
        }
        self.state.pop("files", None)
        _atomic_json(self.root / STATE_FILE, self.state)
        shutil.rmtree(backup, ignore_errors=True)
        self.pending.clear()
        return self.episodes

    def update_meta(self, **kw) -> None:
        self.state.update(kw)
        _atomic_json(self.root / STATE_FILE, self.state)


def load_dataset(root: Path, history: int = 1, fps: int | None = None):
    """A LeRobotDataset at `root`; history > 1 stacks the last `history` frames of the
    observations (padding at an episode's start, as LeRobot does)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    info = root / "meta" / "info.json"
    if not info.is_file():
        raise DatasetError(f"no LeRobot dataset at {root} (missing meta/info.json)")
    fps = fps or json.loads(info.read_text())["fps"]
    delta = None
    if history > 1:
        steps = [-(history - 1 - k) / fps for k in range(history)]
        delta = {"observation.point_cloud": steps, "observation.state": steps}
    try:
        return LeRobotDataset(f"local/{root.name}", root=root, delta_timestamps=delta)
    except Exception as e:  # LeRobot raises many kinds; name the folder and the cause
        raise DatasetError(f"cannot load the dataset at {root}: {e}") from e
