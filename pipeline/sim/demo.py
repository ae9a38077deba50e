"""`pipeline sim-demo`: a short rollout of a task that shows the robot, the scene and contacts."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from pipeline.sim.batch import BatchedSim
from pipeline.sim.render import render, save_png
from pipeline.sim.tasks import DEFAULT_TASK, get_task_class
from pipeline.sim.tasks.singulation import Singulation


@dataclass(frozen=True)
class SimDemoConfig:
    """Options of `pipeline sim-demo`."""

    task: str = DEFAULT_TASK  # a registered task name (`pipeline tasks` lists them)
    num_envs: int = 4  # copies stepped together
    steps: int = 60  # control steps (6 s at 10 Hz)
    seed: int = 0
    threads: int = 2  # worker threads stepping the copies (this machine has 2 cores)
    out: Path = Path("data/sim_demo")  # where the picture and the summary go

    def __post_init__(self) -> None:
        get_task_class(self.task)  # fails early, naming the registered tasks
        if self.num_envs < 1 or self.steps < 1:
            raise ValueError("num_envs and steps must be >= 1")


def run_sim_demo(cfg: SimDemoConfig) -> dict:
    """Roll out (scripted approach on singulation, random actions elsewhere); write PNG + JSON."""
    from pipeline.sim.scripted import approach_actions

    sim = BatchedSim(cfg.task, num_envs=cfg.num_envs, seed=cfg.seed, threads=cfg.threads)
    scripted = isinstance(sim.task, Singulation)
    gen = torch.Generator().manual_seed(cfg.seed)
    res = sim.reset()
    frames = [_try_render(sim)]
    thr_d, thr_f = sim.cfg.contact_distance, sim.cfg.contact_force
    touched = torch.zeros(cfg.num_envs, dtype=torch.bool)
    total_reward = torch.zeros(cfg.num_envs)
    unstable = 0
    t0 = time.perf_counter()
    bar = tqdm(range(cfg.steps), desc=f"sim-demo {cfg.task}", unit="step")
    for _ in bar:
        if scripted:
            act = approach_actions(sim)
        else:
            act = torch.rand(cfg.num_envs, sim.task.action_dim, generator=gen) * 2 - 1
        res = sim.step(act)
        ex = res.explore
        contact = (ex["keypoint_distance"] < thr_d) & (ex["keypoint_force"] > thr_f)
        touched |= contact.any(dim=1)
        total_reward += res.reward
        unstable += res.info["unstable_resets"]
        bar.set_postfix(touching=f"{int(contact.any(dim=1).sum())}/{cfg.num_envs}", refresh=False)
    elapsed = time.perf_counter() - t0
    frames.append(_try_render(sim))
    cfg.out.mkdir(parents=True, exist_ok=True)
    summary = {
        "task": cfg.task,
        "policy": "scripted approach" if scripted else "uniform random actions",
        "num_envs": cfg.num_envs,
        "steps": cfg.steps,
        "env_steps_per_s": cfg.num_envs * cfg.steps / elapsed,
        "copies_with_keypoint_contact": int(touched.sum()),
        "mean_return": float(total_reward.mean()),
        "unstable_resets": unstable,
        "config": {k: str(v) for k, v in asdict(cfg).items()},
    }
    paths = {}
    if all(f is not None for f in frames):
        paths["picture"] = str(save_png(np.concatenate(frames, axis=1), cfg.out / "scene.png"))
    else:
        summary["picture"] = "skipped: no OpenGL (install libegl1 or set MUJOCO_GL=egl)"
    tmp = cfg.out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    tmp.replace(cfg.out / "summary.json")
    paths["summary"] = str(cfg.out / "summary.json")
    sim.close()
    print(
        f"sim-demo {cfg.task}: {cfg.num_envs}x{cfg.steps} steps at "
        f"{summary['env_steps_per_s']:.0f} env-steps/s, keypoint contact in "
        f"{summary['copies_with_keypoint_contact']}/{cfg.num_envs} copies, "
        f"mean return {summary['mean_return']:.1f}, unstable resets {unstable}"
    )
    for k, p in paths.items():
        print(f"  {k}: {p}")
    summary["paths"] = paths
    return summary


def _try_render(sim: BatchedSim) -> np.ndarray | None:
    task = sim.task
    kw = {}
    if task.name == "box_push":
        kw = dict(lookat=(0.0, 0.0, 0.0), distance=12.0, azimuth=90.0, elevation=-55.0)
    try:
        return render(sim.models[0], sim.datas[0], **kw)
    except RuntimeError as e:
        print(f"warning: {e}")
        return None
