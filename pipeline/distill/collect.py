"""`pipeline collect`: teacher rollouts with domain randomisation -> a LeRobot dataset.

Each control step renders both simulated depth cameras of the rig for every copy, builds the
fused masked point cloud with the same perception code the real rig uses, and buffers the
frame; an episode that ends in success is queued for the dataset, any other is dropped.
Episodes are written in crash-safe batches (see `dataset.EpisodeWriter`), so a killed run
resumes where its last batch ended and the dataset loads at every point.
"""

from __future__ import annotations

import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.config import check_finite, check_range, output_folder, task_folder
from pipeline.distill.dataset import DatasetError, DatasetSpec, EpisodeWriter
from pipeline.interrupt import Interrupted, resume_command
from pipeline.sim.tasks import DEFAULT_TASK, Task, get_task_class

MAX_COLLECT_ENVS = 256


@dataclass(frozen=True)
class CollectConfig:
    """Roll a teacher out and keep its successful episodes as a LeRobot dataset."""

    teacher: Path | None = None  # checkpoint; default: the newest teacher of --task
    task: str = DEFAULT_TASK
    episodes: int = 1000  # successful episodes to keep (the paper's count)
    num_envs: int = 8  # copies rolled out together
    threads: int = 2
    out: Path | None = None  # default: data/datasets/<task>
    teachers_root: Path = Path("data/teachers")
    seed: int = 0
    max_attempts: int = 0  # give up after this many episodes; 0: 20 x --episodes
    give_up_after: int = 200  # ... or after this many without a single success
    flush_every: int = 10  # successful episodes per dataset write
    camera_noise: bool = True  # depth noise, edge dropout and extrinsic jitter
    deterministic: bool = True  # the teacher's mean action (False: sampled)
    progress: bool = True

    def __post_init__(self) -> None:
        check_finite(self)
        check_range("episodes", self.episodes, 1, 1_000_000)
        # Each copy holds its simulation and two ray-cast cameras (4.3 MB measured on
        # singulation) and an episode of 16 KB clouds: 256 copies stay near 2 GB.
        check_range("num-envs", self.num_envs, 1, MAX_COLLECT_ENVS)
        check_range("threads", self.threads, 1, 256)
        check_range("max-attempts", self.max_attempts, 0)
        check_range("give-up-after", self.give_up_after, 1)
        check_range("flush-every", self.flush_every, 1, 10_000)

    def out_dir(self) -> Path:
        return (
            Path(self.out)
            if self.out is not None
            else Path("data/datasets") / task_folder(self.task)
        )


class TeacherTooWeak(DatasetError):
    """The teacher succeeds too rarely to fill the dataset (a user error: train it further)."""


class RigObserver:
    """Both cameras of the rig on one simulated copy -> (1024, 4) point cloud x, y, z, mask.

    One per copy: a camera reuses its ray buffers, and each copy's cameras get their own
    extrinsic jitter per episode.
    """

    def __init__(self, model, noise: bool, rng: np.random.Generator):
        from pipeline.perception.calibration import default_rig
        from pipeline.perception.cameras import DepthNoise, SimDepthCamera
        from pipeline.perception.masks import SimMask, target_geom_ids
        from pipeline.perception.pointcloud import PointCloudBuilder

        self.rig = default_rig()
        depth_noise = DepthNoise() if noise else None
        self.rng = rng
        self.cameras = [SimDepthCamera(c, noise=depth_noise) for c in self.rig.cameras]
        self.mask = SimMask(target_geom_ids(model))
        self.builder = PointCloudBuilder(self.rig)
        self.new_episode()

    def new_episode(self) -> None:
        """Fresh extrinsic jitter for the next episode (no-op without noise)."""
        for cam in self.cameras:
            cam.randomize_pose(self.rng)

    def __call__(self, model, data, timestamp: float) -> np.ndarray:
        frames = [cam.capture(model, data, timestamp, rng=self.rng) for cam in self.cameras]
        return self.builder(frames, [self.mask(f) for f in frames])


def run_collect(cfg: CollectConfig, task: Task | None = None) -> dict[str, Any]:
    """Collect; prints a one-line summary and the dataset path. `task` overrides --task
    with a configured Task object (tests use easy success thresholds this way)."""
    if task is None:
        get_task_class(cfg.task)
    with output_folder(cfg.out_dir()):  # checked writable before any rollout
        return _collect(cfg, task)


def _collect(cfg: CollectConfig, task: Task | None) -> dict[str, Any]:
    from pipeline.sim.batch import BatchedSim
    from pipeline.teacher.train import latest_teacher, load_teacher

    name = task.name if task is not None else cfg.task
    path = Path(cfg.teacher) if cfg.teacher is not None else latest_teacher(name, cfg.teachers_root)
    policy, _ = load_teacher(path, name)
    out = cfg.out_dir()
    sim = BatchedSim(
        task or name, num_envs=cfg.num_envs, seed=cfg.seed, threads=cfg.threads,
        domain_randomization=True,
    )  # fmt: skip
    t = sim.task
    res = sim.reset()
    m0 = sim.models[0]
    spec = DatasetSpec(
        1024, res.proprio.shape[1], t.privileged_dim, t.action_dim, m0.nq, m0.nv,
        t.randomized_params(m0).size,
    )  # fmt: skip
    fps = int(t.cfg.control_hz)
    dt = 1.0 / fps
    writer = EpisodeWriter(
        out, f"local/{out.name}", spec, fps, task=name,
        meta={"teacher": str(path), "task": name, "attempted": 0},
    )  # fmt: skip
    done_before = writer.episodes
    if writer.state.get("task", name) != name:
        raise ValueError(f"{out} holds {writer.state['task']!r} episodes, not {name!r}")
    max_attempts = cfg.max_attempts or 20 * cfg.episodes
    attempted = int(writer.state.get("attempted", 0))
    if done_before >= cfg.episodes:
        sim.close()
        print(f"{out} already holds {done_before} episodes (asked for {cfg.episodes})")
        return {"episodes": done_before, "attempted": attempted, "dataset": str(out)}
    if done_before:  # a resumed run must not replay the episodes it already kept
        sim.close()
        sim = BatchedSim(
            task or name, num_envs=cfg.num_envs, seed=cfg.seed + 1009 * attempted,
            threads=cfg.threads, domain_randomization=True,
        )  # fmt: skip
        res = sim.reset()
    rngs = [np.random.default_rng([cfg.seed, attempted, i]) for i in range(cfg.num_envs)]
    observers = [RigObserver(sim.models[i], cfg.camera_noise, rngs[i]) for i in range(cfg.num_envs)]
    buffers: list[dict[str, list]] = [_empty() for _ in range(cfg.num_envs)]
    kept = done_before
    frames_total, t0 = 0, time.perf_counter()
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.episodes, initial=kept, unit="episode", dynamic_ncols=True)
    try:
        while kept + len(writer.pending) < cfg.episodes:
            ok_so_far = kept + len(writer.pending) - done_before
            if attempted >= max_attempts or (attempted >= cfg.give_up_after and ok_so_far == 0):
                raise TeacherTooWeak(
                    f"the teacher {path} succeeded in {ok_so_far} of {attempted} episodes, "
                    "too few to go on. "
                    "Train it further (`pipeline teacher --resume`) or lower --episodes."
                )
            obs = res.privileged
            with torch.no_grad():
                action = policy.act(obs, deterministic=cfg.deterministic)
            for i in range(cfg.num_envs):
                b = buffers[i]
                b["observation.point_cloud"].append(
                    observers[i](sim.models[i], sim.datas[i], float(sim.steps[i]) * dt)
                )
                b["observation.state"].append(res.proprio[i].numpy())
                b["observation.privileged"].append(obs[i].numpy())
                b["action"].append(action[i].numpy())
                b["sim.qpos"].append(sim.datas[i].qpos.copy())
                b["sim.qvel"].append(sim.datas[i].qvel.copy())
                b["sim.model"].append(t.randomized_params(sim.models[i]))
            res = sim.step(action)
            frames_total += cfg.num_envs
            for i in np.flatnonzero((res.terminated | res.truncated).numpy()):
                attempted += 1
                if bool(res.success[i]) and kept + len(writer.pending) < cfg.episodes:
                    ep = {
                        k: np.stack(v).astype(np.float64 if k == "sim.model" else np.float32)
                        for k, v in buffers[i].items()
                    }
                    ep["episode_success"] = np.ones((len(ep["action"]), 1), dtype=bool)
                    writer.add_episode(ep)
                    if bar is not None:
                        bar.update(1)
                buffers[i] = _empty()
                observers[i].new_episode()
            if len(writer.pending) >= cfg.flush_every:
                kept = writer.flush()
                writer.update_meta(attempted=attempted)
            if bar is not None:
                n_ok = kept + len(writer.pending) - done_before
                fps_now = frames_total / (time.perf_counter() - t0)
                bar.set_postfix(
                    attempted=attempted, sr=f"{n_ok / max(attempted, 1):.2f}", fps=f"{fps_now:.0f}"
                )
        kept = writer.flush()
        writer.update_meta(attempted=attempted)
    except KeyboardInterrupt as e:  # Ctrl-C or SIGTERM: the committed batches are the dataset
        signum = getattr(e, "signum", signal.SIGINT)
        raise Interrupted(
            signum,
            f"{signal.Signals(signum).name}: stopped; {out} holds {writer.episodes} episodes "
            f"(the unfinished batch is dropped); go on with: {resume_command(add=False)}",
        ) from None
    finally:
        if bar is not None:
            bar.close()
        sim.close()
    wall = time.perf_counter() - t0
    new = kept - done_before
    print(
        f"collect {name}: kept {kept} successful episodes ({new} new, {attempted} attempted in "
        f"all, {frames_total / max(wall, 1e-9):.0f} frames/s over {wall:.0f} s)"
    )
    print(f"  dataset  {out}  (LeRobotDataset root; teacher {path})")
    return {"episodes": kept, "attempted": attempted, "dataset": str(out), "wall_s": wall}


def _empty() -> dict[str, list]:
    return {
        "observation.point_cloud": [],
        "observation.state": [],
        "observation.privileged": [],
        "action": [],
        "sim.qpos": [],
        "sim.qvel": [],
        "sim.model": [],
    }
