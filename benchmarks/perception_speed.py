"""Perception speed on one core: two 640x480 depth views -> 1024 masked points, and sim rendering.

The point-cloud path is timed on ray-cast depth of the singulation scene seen by the default rig
at 640x480 (several resets, with the D435 noise model, as a real rig would deliver them), target
masks precomputed: `PointCloudBuilder(frames, masks)` only. Target (issue): median <= 15 ms.
The sim camera's render time per view is timed at the default simulation resolution and at
640x480. The process is pinned to one CPU and torch to one thread.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import os
import time
from pathlib import Path

import mujoco
import numpy as np
import torch

from pipeline.perception import (
    DEFAULT_SIM_RESOLUTION,
    DepthNoise,
    PointCloudBuilder,
    SimDepthCamera,
    SimMask,
    default_rig,
    target_geom_ids,
)
from pipeline.sim.tasks import make_task

TARGET_MEDIAN_MS = 15.0


def timings_ms(fn, repeats: int, warmup: int = 3) -> np.ndarray:
    """Wall-clock milliseconds of `repeats` calls of fn() after `warmup` untimed ones."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeats)
    for k in range(repeats):
        t0 = time.perf_counter()
        fn()
        out[k] = (time.perf_counter() - t0) * 1e3
    return out


def summary(ms: np.ndarray) -> dict[str, float]:
    return {
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "n": int(ms.size),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=300, help="timed point-cloud builds")
    p.add_argument("--render-repeats", type=int, default=20, help="timed renders per resolution")
    p.add_argument("--scenes", type=int, default=4, help="singulation resets cycled through")
    p.add_argument("--cpu", type=int, default=None, help="CPU to pin to (default: the last one)")
    p.add_argument("--out", type=Path, default=Path("data/benchmarks/perception_speed.json"))
    args = p.parse_args()

    # Phase: one core.
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    torch.set_num_threads(1)

    # Phase: scenes and frames.
    rig = default_rig()
    task = make_task("singulation")
    model = task.model
    mask_fn = SimMask(target_geom_ids(model))
    rng = np.random.default_rng(0)
    cams = [SimDepthCamera(c, resolution=(640, 480), noise=DepthNoise()) for c in rig.cameras]
    inputs, datas = [], []
    for s in range(args.scenes):
        data = mujoco.MjData(model)
        task.reset_copy(model, data, np.random.default_rng(s))
        datas.append(data)
        frames = [cam.capture(model, data, rng=rng) for cam in cams]
        inputs.append((frames, [mask_fn(f) for f in frames]))

    # Phase: the two-view 640x480 -> 1024-point path.
    builder = PointCloudBuilder(rig)
    counter = iter(range(10**9))

    def build() -> None:
        frames, masks = inputs[next(counter) % len(inputs)]
        builder(frames, masks)

    cloud_ms = timings_ms(build, args.repeats)
    stats = [builder.build(f, m) for f, m in inputs]
    crop_ms = timings_ms(
        lambda: builder.crop_points(*inputs[next(counter) % len(inputs)]), args.repeats // 3
    )

    # Phase: sim rendering per view.
    render = {}
    for res in (DEFAULT_SIM_RESOLUTION, (640, 480)):
        cam = SimDepthCamera(rig.cameras[0], resolution=res)
        noisy = SimDepthCamera(rig.cameras[0], resolution=res, noise=DepthNoise())
        clean_ms = timings_ms(lambda cam=cam: cam.capture(model, datas[0]), args.render_repeats, 1)
        noisy_ms = timings_ms(
            lambda cam=noisy: cam.capture(model, datas[0], rng=rng), args.render_repeats, 1
        )
        render[f"{res[0]}x{res[1]}"] = {"clean": summary(clean_ms), "noisy": summary(noisy_ms)}

    # Phase: report.
    cloud = summary(cloud_ms)
    result = {
        "cpu": cpu,
        "load_average": os.getloadavg(),
        "num_points": builder.num_points,
        "voxel_size": builder.voxel_size,
        "cloud_two_views_640x480": cloud,
        "crop_only_two_views_640x480": summary(crop_ms),
        "cropped_points": [s.num_cropped for s in stats],
        "voxels_before_fps": [s.num_voxels for s in stats],
        "render_per_view": render,
        "target_median_ms": TARGET_MEDIAN_MS,
        "meets_target": cloud["median_ms"] <= TARGET_MEDIAN_MS,
    }
    print(f"one core (cpu {cpu}), load average {os.getloadavg()[0]:.2f}")
    print(
        f"two 640x480 views -> {builder.num_points} points: median {cloud['median_ms']:.2f} ms, "
        f"p99 {cloud['p99_ms']:.2f} ms (target median <= {TARGET_MEDIAN_MS} ms: "
        f"{'met' if result['meets_target'] else 'MISSED'}); of which back-project + crop "
        f"{result['crop_only_two_views_640x480']['median_ms']:.2f} ms"
    )
    print(
        f"per scene: points inside the crop box {result['cropped_points']}, "
        f"voxels before FPS {result['voxels_before_fps']}"
    )
    for res, r in render.items():
        print(
            f"sim render per view at {res}: median {r['clean']['median_ms']:.1f} ms "
            f"(with noise {r['noisy']['median_ms']:.1f} ms)"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
