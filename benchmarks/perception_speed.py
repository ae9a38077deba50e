"""Perception speed on one core: two 640x480 depth views -> 1024 masked points, and sim rendering.

The point-cloud path is timed on ray-cast depth of the singulation scene seen by the default rig
at 640x480 (several resets, with the D435 noise model, as a real rig would deliver them), target
masks precomputed: `PointCloudBuilder(frames, masks)` only. Target (issue): median <= 15 ms.
The same path is timed on the deploy loop's 160x120 views, and its voxel stage against Open3D's
`voxel_down_sample` on the same cropped points (the builder's `voxel.py` finds Open3D's voxels
and means; the ratio is measured in the same run). The sim camera's render time per view is
timed at the default simulation resolution and at 640x480. The process is pinned to one CPU and
torch to one thread.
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
import open3d as o3d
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
from pipeline.perception.voxel import voxel_means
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

    # Phase: the deploy loop's 160x120 views, and the voxel stage against Open3D's.
    small_cams = [SimDepthCamera(c, noise=DepthNoise()) for c in rig.cameras]
    small = []
    for data in datas:
        frames = [cam.capture(model, data, rng=rng) for cam in small_cams]
        small.append((frames, [mask_fn(f) for f in frames]))
    small_ms = timings_ms(lambda: builder(*small[next(counter) % len(small)]), args.repeats)
    voxel = {}
    for name, views in (("640x480", inputs), ("160x120", small)):
        crops = [builder.crop_points(f, m) for f, m in views]
        crops = [(p.astype(np.float64), m.astype(np.float64)) for p, m in crops]

        def open3d_voxels(crops=crops) -> None:
            p, m = crops[next(counter) % len(crops)]
            pc = o3d.geometry.PointCloud()
            pc.points = o3d.utility.Vector3dVector(p)
            colours = np.zeros((len(p), 3))
            colours[:, 0] = m
            pc.colors = o3d.utility.Vector3dVector(colours)
            out = pc.voxel_down_sample(builder.voxel_size)
            np.asarray(out.points), np.asarray(out.colors)

        def our_voxels(crops=crops) -> None:
            voxel_means(*crops[next(counter) % len(crops)], builder.voxel_size)

        # Alternating blocks, so that machine noise falls on both alike.
        o3d_ms, ours_ms = [], []
        for _ in range(5):
            o3d_ms.append(timings_ms(open3d_voxels, args.repeats // 10))
            ours_ms.append(timings_ms(our_voxels, args.repeats // 10))
        o, u = summary(np.concatenate(o3d_ms)), summary(np.concatenate(ours_ms))
        voxel[name] = {
            "open3d": o,
            "voxel_py": u,
            "speedup_median": o["median_ms"] / u["median_ms"],
            "cropped_points": [len(p) for p, _ in crops],
        }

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
        "cloud_two_views_160x120": summary(small_ms),
        "voxel_stage": voxel,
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
    sm = result["cloud_two_views_160x120"]
    print(f"two 160x120 views (the deploy loop's): median {sm['median_ms']:.2f} ms, p99 "
          f"{sm['p99_ms']:.2f} ms")  # fmt: skip
    for name, v in voxel.items():
        print(
            f"voxel stage, {name} views ({v['cropped_points'][0]} points): Open3D "
            f"{v['open3d']['median_ms']:.2f} ms, voxel.py {v['voxel_py']['median_ms']:.2f} ms "
            f"median ({v['speedup_median']:.1f}x)"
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
