"""The energy term's occlusion test, per surface point (the paper's) against per region centre.

On retrieval, where the box walls stand between the hand and most of the object, states come
from the scripted hook-and-lift (`HookAndLift`) with noise on its actions: hands above, beside
and inside the box, touching the object and not. Per step and finger the energy Phi_f is
computed with `occlusion="point"` (exact) and `"region"` (one ray per region centre) on the same
inputs and counts; printed: the share of finger-steps that matter (Phi_f above 1% of the run's
mean) whose region value is more than 1% off, the mean relative error there, and the time of
each mode's energy against the simulation step (all interleaved in one run, so the ratios see
the same machine load). Counts are those of a ContactExplorer that has seen the rollout so far,
so g(C) varies over regions as in training.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import torch

from pipeline.sim.batch import BatchedSim
from pipeline.sim.scripted import HookAndLift
from pipeline.teacher.bonuses import explore_context, make_bonus
from pipeline.teacher.explorer import EXPLORE_KEYS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="retrieval")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--noise", type=float, default=0.3, help="uniform action noise")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="data/benchmarks/occlusion_modes.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sim = BatchedSim(args.task, num_envs=args.num_envs, seed=args.seed, threads=args.threads)
    ctx = explore_context(sim)
    bonus = make_bonus("contact_explorer", ctx, seed=args.seed)
    res = sim.reset()
    policy = HookAndLift(sim)
    gen = torch.Generator().manual_seed(args.seed)
    phis = {"point": [], "region": []}
    times = {"step": [], "point": [], "region": []}
    for t in range(args.steps):
        a = policy()
        a = (a + args.noise * (2 * torch.rand(a.shape, generator=gen) - 1)).clamp(-1, 1)
        t0 = time.perf_counter()
        res = sim.step(a)
        times["step"].append(time.perf_counter() - t0)
        ex = {k: res.explore[k] for k in EXPLORE_KEYS}
        s, local, scale, contact, _, l_f = bonus._clusters_and_contacts(ex, False)
        n, f = contact.shape
        kp = local["keypoints"].gather(1, l_f[..., None].expand(n, f, 3))
        kpn = local["keypoint_normals"].gather(1, l_f[..., None].expand(n, f, 3))
        for mode in ("point", "region"):
            bonus.cfg = dataclasses.replace(bonus.cfg, occlusion=mode)
            t0 = time.perf_counter()
            phi = bonus.energy(s, kp, kpn, scale, local.get("obstacles"))
            times[mode].append(time.perf_counter() - t0)
            phis[mode].append(phi)
        bonus.compute(ex, res.terminated | res.truncated)  # counts evolve as in training
        if t % 16 == 15:
            bonus.update()
    sim.close()
    point, region = torch.stack(phis["point"]), torch.stack(phis["region"])
    matters = point > 0.01 * point.mean()
    rel = (region - point).abs() / point.clamp_min(1e-12)
    off = (rel > 0.01) & matters
    step = statistics.median(times["step"])
    r = {
        "finger_steps_that_matter": int(matters.sum()),
        "share_off_by_more_than_1pct": float(off.sum() / matters.sum().clamp_min(1)),
        "mean_rel_error_where_it_matters": float(rel[matters].mean()) if matters.any() else 0.0,
        "region_zeroes_a_live_finger": float(((region == 0) & matters).sum() / matters.sum()),
        "total_energy_ratio_region_over_point": float(region.sum() / point.sum()),
        "step_ms": 1e3 * step,
        "point_ms": 1e3 * statistics.median(times["point"]),
        "region_ms": 1e3 * statistics.median(times["region"]),
    }
    r["point_over_step"] = r["point_ms"] / r["step_ms"]
    r["region_over_step"] = r["region_ms"] / r["step_ms"]
    print(
        f"{args.task} N={args.num_envs}, {args.steps} steps of noisy hook-and-lift: "
        f"{r['finger_steps_that_matter']} finger-steps with energy; region centres are >1% off "
        f"the per-point value on {100 * r['share_off_by_more_than_1pct']:.1f}% of them "
        f"(mean error {100 * r['mean_rel_error_where_it_matters']:.1f}%, "
        f"{100 * r['region_zeroes_a_live_finger']:.1f}% zeroed; total energy ratio "
        f"{r['total_energy_ratio_region_over_point']:.3f})"
    )
    print(
        f"energy per step: point {r['point_ms']:.2f} ms ({100 * r['point_over_step']:.1f}% of the "
        f"{r['step_ms']:.1f} ms step), region {r['region_ms']:.2f} ms "
        f"({100 * r['region_over_step']:.1f}%)"
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"args": vars(args), "results": r}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
