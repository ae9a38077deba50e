"""The energy term's occlusion test, per surface point (the paper's) against per region centre.

On retrieval, where the box walls stand between the hand and most of the object, states come
from the scripted hook-and-lift (`HookAndLift`) with noise on its actions: hands above, beside
and inside the box, touching the object and not. Per step and finger the energy Phi_f is
computed three ways on the same inputs and counts: the paper's test on every term (the
reference), `occlusion="point"` as configured (per surface point, terms too small to matter
skipped: `occlusion_skip`, `occlusion_floor`) and `"region"` (one ray per region centre).
Printed per mode: the share of finger-steps that matter (Phi_f above 1% of the run's mean)
whose value is more than 1% off the reference, the largest and mean relative error there, and
the time of each mode's energy against the simulation step (all interleaved in one run, so the
ratios see the same machine load). `--noise 1` is close to random actions (the hand mostly far
from the object). Counts are those of a ContactExplorer that has seen the rollout so far,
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
from pipeline.teacher.explorer import explore_rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="retrieval")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--noise", type=float, default=0.3, help="uniform action noise")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip", type=float, default=None, help="occlusion_skip of the point mode")
    ap.add_argument("--floor", type=float, default=None, help="occlusion_floor of the point mode")
    ap.add_argument("--out", default="data/benchmarks/occlusion_modes.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sim = BatchedSim(args.task, num_envs=args.num_envs, seed=args.seed, threads=args.threads)
    ctx = explore_context(sim)
    bonus = make_bonus("contact_explorer", ctx, seed=args.seed)
    res = sim.reset()
    policy = HookAndLift(sim)
    gen = torch.Generator().manual_seed(args.seed)
    base_cfg = bonus.cfg
    # The paper's test on every term (the reference), and the two modes as configured.
    configs = {
        "exact": dataclasses.replace(
            base_cfg, occlusion="point", occlusion_skip=0.0, occlusion_floor=0.0
        ),
        "point": dataclasses.replace(
            base_cfg,
            occlusion="point",
            occlusion_skip=base_cfg.occlusion_skip if args.skip is None else args.skip,
            occlusion_floor=base_cfg.occlusion_floor if args.floor is None else args.floor,
        ),
        "region": dataclasses.replace(base_cfg, occlusion="region"),
    }
    phis = {mode: [] for mode in configs}
    times = {"step": []} | {mode: [] for mode in configs}
    for t in range(args.steps):
        a = policy()
        a = (a + args.noise * (2 * torch.rand(a.shape, generator=gen) - 1)).clamp(-1, 1)
        t0 = time.perf_counter()
        res = sim.step(a)
        times["step"].append(time.perf_counter() - t0)
        ex = explore_rows(res.explore)
        s, local, scale, contact, _, l_f = bonus._clusters_and_contacts(ex, False)
        n, f = contact.shape
        kp = local["keypoints"].gather(1, l_f[..., None].expand(n, f, 3))
        kpn = local["keypoint_normals"].gather(1, l_f[..., None].expand(n, f, 3))
        for mode, cfg in configs.items():
            bonus.cfg = cfg
            t0 = time.perf_counter()
            phi = bonus.energy(s, kp, kpn, scale, local.get("obstacles"))
            times[mode].append(time.perf_counter() - t0)
            phis[mode].append(phi)
        bonus.cfg = base_cfg
        bonus.compute(ex, res.terminated | res.truncated)  # counts evolve as in training
        if t % 16 == 15:
            bonus.update()
    sim.close()
    exact = torch.stack(phis["exact"])
    matters = exact > 0.01 * exact.mean()
    step = statistics.median(times["step"])
    r = {"finger_steps_that_matter": int(matters.sum()), "step_ms": 1e3 * step}
    for mode in ("point", "region"):
        got = torch.stack(phis[mode])
        rel = (got - exact).abs() / exact.clamp_min(1e-12)
        r[mode] = {
            "share_off_by_more_than_1pct": float(((rel > 0.01) & matters).sum() / matters.sum()),
            "max_rel_error_where_it_matters": float(rel[matters].max()) if matters.any() else 0.0,
            "mean_rel_error_where_it_matters": float(rel[matters].mean()) if matters.any() else 0.0,
            "zeroes_a_live_finger": float(((got == 0) & matters).sum() / matters.sum()),
            "max_abs_error": float((got - exact).abs().max()),
            "ms": 1e3 * statistics.median(times[mode]),
        }
        r[mode]["over_step"] = r[mode]["ms"] / r["step_ms"]
    r["exact_ms"] = 1e3 * statistics.median(times["exact"])
    print(
        f"{args.task} N={args.num_envs}, {args.steps} steps of hook-and-lift with action noise "
        f"{args.noise}: {r['finger_steps_that_matter']} finger-steps with energy (above 1% of "
        f"the mean), against the paper's test on every term:"
    )
    for mode in ("point", "region"):
        m = r[mode]
        print(
            f"  {mode:6s}: >1% off on {100 * m['share_off_by_more_than_1pct']:.2f}% of them "
            f"(max {100 * m['max_rel_error_where_it_matters']:.3f}%, mean "
            f"{100 * m['mean_rel_error_where_it_matters']:.3f}%, zeroed "
            f"{100 * m['zeroes_a_live_finger']:.1f}%, largest absolute error "
            f"{m['max_abs_error']:.2e}); {m['ms']:.2f} ms a step = "
            f"{100 * m['over_step']:.1f}% of the {r['step_ms']:.1f} ms simulation step"
        )
    print(f"  (every term tested: {r['exact_ms']:.2f} ms)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"args": vars(args), "results": r}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
