"""Collection throughput end to end: physics, two ray-cast depth cameras per copy with noise,
fused masked point clouds and LeRobot writing, in frames per second.

Uses a randomly initialised singulation teacher and a success rule that every episode meets
after `--frames-per-episode` steps, so every rendered frame is kept and written (the speed of
collection does not depend on the teacher's skill, only the yield does).
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import shutil
import tempfile
from pathlib import Path

from pipeline.distill.collect import CollectConfig, run_collect
from pipeline.sim.tasks.singulation import Singulation, SingulationConfig
from pipeline.teacher.ppo import PPOConfig
from pipeline.teacher.train import TeacherConfig, TeacherRun


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--frames-per-episode", type=int, default=20)
    ap.add_argument("--out", default="data/benchmarks/collect_speed.json")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    try:
        tcfg = TeacherConfig(task="singulation", num_envs=2, total_steps=32, eval_envs=1,
                             out=tmp / "t", progress=False, ppo=PPOConfig(epochs=1))  # fmt: skip
        TeacherRun(tcfg).run()
        task = Singulation(
            SingulationConfig(
                success_threshold=10.0,
                success_needs_contact=False,
                success_hold_steps=args.frames_per_episode,
            )
        )
        cfg = CollectConfig(teacher=tcfg.run_dir() / "last.safetensors", episodes=args.episodes,
                            num_envs=args.num_envs, out=tmp / "ds", progress=False)  # fmt: skip
        s = run_collect(cfg, task=task)
        frames = args.episodes * args.frames_per_episode
        res = {"frames": frames, "wall_s": s["wall_s"], "frames_per_s": frames / s["wall_s"]}
        print(f"collect: {res['frames_per_s']:.1f} frames/s end to end ({frames} frames, "
              f"{args.num_envs} copies, 2 cameras each)")  # fmt: skip
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
