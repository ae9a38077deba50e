"""LeRobot datasets of teacher rollouts: features, crash-safe writing, reading with history.

Frames hold `observation.point_cloud` (1024, 4) x, y, z, mask from the two fused depth
cameras, `observation.state` (the robot's joint positions), `observation.privileged` (the
teacher's state), `action`, `episode_success` and, from simulation, `sim.qpos` / `sim.qvel`
(the full simulator state, so `pipeline deploy --replay` can restart an episode exactly) and
`sim.model` (the episode's domain-randomisation draw as the model values it set, float64, the
same in every frame of an episode, so the replay also runs the episode's physics).
Only LeRobot writes the files (`LeRobotDataset.create` / `resume`, `add_frame`,
`save_episode`, `finalize`).

Crash safety: episodes are written in batches, and a batch never touches the dataset in place.
It is written into a staged copy beside it (`.<name>.staging`: the data files hard-linked, since
LeRobot's resume starts new data files and never reopens old ones, and `meta/` copied), which
then replaces the dataset in one atomic exchange of the two folders (Linux `renameat2`
RENAME_EXCHANGE). So whatever instant a run is killed at, even `kill -9` mid-write, the folder
holds the last committed batch and loads as it is, with LeRobot or `pipeline distill`, with no
repair; the next `pipeline collect` drops the stale staging folder and redoes the lost batch.
Where the file system cannot exchange two folders, two renames are used, and a dataset killed
between them is restored from `.<name>.previous` when the writer next opens it.
"""

from __future__ import annotations

import ctypes
import errno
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
    model_dim: int = 0  # the episode's randomised physics (Task.randomized_params; 0: none)

    def features(self) -> dict[str, dict]:
        def f32(*shape):
            return {"dtype": "float32", "shape": shape, "names": None}

        return (
            {
                "observation.point_cloud": f32(self.num_points, 4),
                "observation.state": f32(self.state_dim),
                "observation.privileged": f32(self.privileged_dim),
                "action": f32(self.action_dim),
                "episode_success": {"dtype": "bool", "shape": (1,), "names": None},
            }
            | (
                {"sim.qpos": f32(self.qpos_dim), "sim.qvel": f32(self.qvel_dim)}
                if self.qpos_dim
                else {}
            )
            | (
                # float64: a replay must rebuild the physics exactly, not to 1e-7
                {"sim.model": {"dtype": "float64", "shape": (self.model_dim,), "names": None}}
                if self.model_dim
                else {}
            )
        )


def _atomic_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def _staged_copy(src: Path, dst: Path) -> None:
    """`dst` = a copy of the dataset `src` that a LeRobot resume may write into without
    touching `src`: data files hard-linked (LeRobot appends new files, never rewrites old
    ones; `test_a_resume_leaves_the_old_data_files_alone` pins that), everything else copied."""
    for p in sorted(src.rglob("*")):
        rel = p.relative_to(src)
        q = dst / rel
        if p.is_dir():
            q.mkdir(parents=True, exist_ok=True)
        elif rel.parts[0] == "data":
            q.parent.mkdir(parents=True, exist_ok=True)
            os.link(p, q)
        else:
            q.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, q)


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two folders atomically; False where the system cannot (then nothing moved)."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):  # not Linux, or a libc without it
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(a))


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
        self.staging = self.root.parent / f".{self.root.name}.staging"
        self.previous = self.root.parent / f".{self.root.name}.previous"
        if not self.root.exists() and self.previous.exists():  # killed between two renames
            os.rename(self.previous, self.root)
        # A staging folder is a batch that did not land, or the old version after a swap.
        shutil.rmtree(self.staging, ignore_errors=True)
        shutil.rmtree(self.previous, ignore_errors=True)
        state_path = self.root / STATE_FILE
        aside = self.root.parent / f".{self.root.name}.{STATE_FILE}"
        if aside.exists():  # older versions: killed while LeRobot created the dataset
            shutil.rmtree(self.root, ignore_errors=True)
            aside.unlink()
        if state_path.exists():
            try:
                state = json.loads(state_path.read_text())
            except (OSError, ValueError) as e:
                raise DatasetError(f"{state_path} is unreadable ({e}); choose another --out") from e
            if not state.get("committed", False):  # written in place by an older version
                self._rollback(state)
                state = json.loads(state_path.read_text())
            self._check_compatible(state)
            bad = _corrupt_parquet(self.root)
            if bad is not None:  # found before any rollout, not at the first write
                raise DatasetError(
                    f"the dataset at {self.root} has a corrupt file {bad[0]} ({bad[1]}); "
                    "choose another --out"
                )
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
        """Undo a batch an older version was killed in (it wrote in place): drop its new
        files, restore its metadata copy."""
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
        """Write the queued episodes as one batch (see the module's note on crash safety);
        returns the dataset's episode count."""
        if not self.pending:
            return self.episodes
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        _quiet_hf()
        self.root.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self.staging, ignore_errors=True)
        if (self.root / "meta" / "info.json").exists():
            _staged_copy(self.root, self.staging)
            ds = LeRobotDataset.resume(self.repo_id, root=self.staging)
        else:
            ds = LeRobotDataset.create(
                self.repo_id, fps=self.fps, features=self.spec.features(), root=self.staging,
                use_videos=False,
            )  # fmt: skip
        _quiet_hf()  # again: LeRobot's create / resume turn the bars back on when they return
        for ep in self.pending:
            for i in range(len(ep["action"])):
                frame = {k: ep[k][i] for k in self.spec.features()}
                frame["task"] = self.task
                ds.add_frame(frame)
            ds.save_episode()
        ds.finalize()
        state = {**self.state, "committed": True, "episodes": self.episodes + len(self.pending)}
        _atomic_json(self.staging / STATE_FILE, state)
        self._swap_in()
        self.state = state
        self.pending.clear()
        return self.episodes

    def _swap_in(self) -> None:
        """The staged batch becomes the dataset in one step; the old version is removed."""
        if not self.root.exists() or not any(self.root.iterdir()):
            os.replace(self.staging, self.root)  # onto nothing or an empty folder: atomic
        elif _exchange(self.staging, self.root):
            shutil.rmtree(self.staging)
        else:  # two renames; __init__ restores `previous` if a kill falls between them
            os.rename(self.root, self.previous)
            os.rename(self.staging, self.root)
            shutil.rmtree(self.previous)

    def update_meta(self, **kw) -> None:
        self.state.update(kw)
        _atomic_json(self.root / STATE_FILE, self.state)


def _corrupt_parquet(root: Path) -> tuple[Path, str] | None:
    """The first parquet file under `root` whose footer cannot be read, and why."""
    import pyarrow.parquet as pq

    for f in sorted(root.rglob("*.parquet")):
        try:
            _ = pq.ParquetFile(f).metadata
        except Exception as e:  # pyarrow raises ArrowInvalid, OSError, ...
            return f, str(e).splitlines()[0] if str(e) else type(e).__name__
    return None


def load_dataset(root: Path, history: int = 1, fps: int | None = None):
    """A LeRobotDataset at `root`; history > 1 stacks the last `history` frames of the
    observations (padding at an episode's start, as LeRobot does). A missing, empty or
    corrupt dataset raises DatasetError naming the folder or the broken file."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise DatasetError(f"no LeRobot dataset at {root} (missing meta/info.json)")
    try:
        info = json.loads(info_path.read_text())
        episodes = int(info["total_episodes"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DatasetError(f"{info_path} is not a LeRobot dataset description ({e})") from e
    if episodes == 0:  # LeRobot would go looking for the episodes on the hub
        raise DatasetError(f"the dataset at {root} holds no episodes; collect some first")
    fps = fps or info["fps"]
    delta = None
    if history > 1:
        steps = [-(history - 1 - k) / fps for k in range(history)]
        delta = {"observation.point_cloud": steps, "observation.state": steps}
    bad = _corrupt_parquet(root)  # footers only: milliseconds, and LeRobot's own error
    if bad is not None:  # (logged by HF datasets, then raised) would not name the file
        raise DatasetError(
            f"the dataset at {root} has a corrupt file {bad[0]} ({bad[1]}); "
            "collect it again, or into another --out"
        )
    try:
        return LeRobotDataset(f"local/{root.name}", root=root, delta_timestamps=delta)
    except Exception as e:  # LeRobot raises many kinds; name the folder and the cause
        cause = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise DatasetError(f"cannot load the dataset at {root}: {cause}") from e


def episode_frames(root: Path, index: int, needs: tuple[str, ...], what: str):
    """(rows of episode `index` as a numpy-format HF dataset, their frame order) of the LeRobot
    dataset at `root`; DatasetError when a column of `needs` is missing (`what` says what it
    was needed for) or the episode does not exist."""
    ds = load_dataset(Path(root))
    hf = ds.hf_dataset.with_format("numpy")
    missing = [k for k in needs if k not in hf.column_names]
    if missing:
        raise DatasetError(f"{root} has no {', '.join(missing)}: {what}")
    rows = np.flatnonzero(np.asarray(hf["episode_index"]) == index)
    if len(rows) == 0:
        raise DatasetError(
            f"{root} has no episode {index} (it has {ds.num_episodes}: 0 .. {ds.num_episodes - 1})"
        )
    sub = hf.select(rows.tolist())
    return sub, np.argsort(np.asarray(sub["frame_index"]))


class FrameArrays:
    """Columns of one or more LeRobot datasets held in memory, gathered into batches by index.

    A student's epoch reads every frame with its history; through `LeRobotDataset.__getitem__`
    that is about 30 ms a frame on this machine (one query per frame and history step), more
    than the network's forward and backward pass. Here the columns are read once, straight from
    the datasets' Arrow tables, and a batch is one numpy gather. The history is LeRobot's:
    frame t stacks frames t - (history - 1) ... t of its episode, an episode's first frame
    standing in for the ones before it (tests check the two agree). Memory: about 16 KB a frame
    (1 GB per 60k frames).
    """

    def __init__(self, datasets, keys: tuple[str, ...], history: int, history_keys=()):
        import pyarrow as pa
        import pyarrow.compute as pc

        self.keys, self.history, self.history_keys = keys, history, set(history_keys)
        cols: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        starts, self.offsets = [], [0]
        for ds in datasets:
            n = len(ds.hf_dataset)
            table = ds.hf_dataset.with_format("arrow")[0:n]
            for k in keys:
                shape = tuple(ds.features[k]["shape"])
                col = table.column(k).combine_chunks()
                if isinstance(col.type, pa.ExtensionType):  # HF's ArrayND: lists underneath
                    col = col.storage
                while hasattr(col.type, "value_type"):  # (fixed-size) lists of lists ...
                    col = pc.list_flatten(col)
                cols[k].append(col.to_numpy(zero_copy_only=False).reshape(n, *shape))
            ep = table.column("episode_index").to_numpy()
            frame = table.column("frame_index").to_numpy()
            if len(ep) and (
                np.any(np.diff(ep) < 0) or np.any(np.diff(frame)[np.diff(ep) == 0] != 1)
            ):
                raise DatasetError("frames are not stored in episode order; cannot gather history")
            first = np.r_[True, np.diff(ep) != 0]  # an episode's first row
            starts.append(
                self.offsets[-1] + np.maximum.accumulate(np.where(first, np.arange(n), 0))
            )
            self.offsets.append(self.offsets[-1] + n)
        self.columns = {k: np.concatenate(v) for k, v in cols.items()}
        self.episode_start = np.concatenate(starts)

    def __len__(self) -> int:
        return self.offsets[-1]

    def index(self, source: np.ndarray, row: np.ndarray) -> np.ndarray:
        """Global rows of (dataset number, row in that dataset) pairs."""
        return np.asarray(self.offsets)[source] + row

    def batch(self, rows: np.ndarray):
        """{key: torch (B, ...)} of the global `rows`; history keys as (B, history, ...)."""
        import torch

        rows = np.asarray(rows)
        back = np.arange(-(self.history - 1), 1)
        hist = np.maximum(rows[:, None] + back, self.episode_start[rows][:, None])  # (B, H)
        out = {}
        for k in self.keys:
            idx = hist if (k in self.history_keys and self.history > 1) else rows
            out[k] = torch.from_numpy(self.columns[k][idx])
        return out
