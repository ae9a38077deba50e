"""Cost of the ContactExplorer bonus against the simulation step it rides on (one run).

On `retrieval` at N = 64 (the issue's setting): per control step, the time of
`BatchedSim.step`, and of the bonus as the runner computes it: `compute_rollout` once per
16-step rollout (divided by 16), plus the hash training of `update()` once per rollout.
For comparison, the same steps also go through the per-step `compute` of a second, identical
bonus. All interleaved, so every figure sees the same machine load. As in the runner, all of
it runs with --threads torch threads.
Target: bonus / step <= 0.15.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from pipeline.sim.batch import BatchedSim
from pipeline.teacher.bonuses import explore_context, make_bonus
from pipeline.teacher.explorer import ContactExplorerConfig, explore_rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="retrieval")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=160)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--methods", nargs="+", default=["contact_explorer", "single_state"])
    ap.add_argument(
        "--occlusion", choices=["region", "point", "off"], default=None,
        help="ContactExplorer's occlusion test (default: the config's)",
    )  # fmt: skip
    ap.add_argument("--out", default="data/benchmarks/bonus_cost.json")
    args = ap.parse_args()
    results = {}
    rollout = 16
    torch.set_num_threads(args.threads)
    for method in args.methods:
        sim = BatchedSim(args.task, num_envs=args.num_envs, seed=0, threads=args.threads)
        explorer = (
            None if args.occlusion is None else ContactExplorerConfig(occlusion=args.occlusion)
        )
        batched = make_bonus(method, explore_context(sim), seed=0, explorer=explorer)
        per_step = make_bonus(method, explore_context(sim), seed=0, explorer=explorer)
        res = sim.reset()
        gen = torch.Generator().manual_seed(0)
        t_step, t_batch, t_single, t_update = [], [], [], []
        for k in range(args.steps // rollout + 1):
            explores, dones, obs, acts = [], [], [], []
            for _ in range(rollout):
                a = torch.rand(args.num_envs, sim.task.action_dim, generator=gen) * 2 - 1
                obs.append(res.privileged)
                t0 = time.perf_counter()
                res = sim.step(a)
                t1 = time.perf_counter()
                done = res.terminated | res.truncated
                ex = explore_rows(res.explore)
                t2 = time.perf_counter()
                per_step.compute(ex, done, obs[-1], a)
                t3 = time.perf_counter()
                explores.append(ex)
                dones.append(done)
                acts.append(a)
                if k:  # the first rollout warms up
                    t_step.append(t1 - t0)
                    t_single.append(t3 - t2)
            t0 = time.perf_counter()
            batched.compute_rollout(
                explores, torch.stack(dones), torch.stack(obs), torch.stack(acts)
            )
            t1 = time.perf_counter()
            batched.update()
            t2 = time.perf_counter()
            per_step.update()
            if k:
                t_batch.append((t1 - t0) / rollout)
                t_update.append((t2 - t1) / rollout)
        sim.close()
        step = statistics.median(t_step)
        comp, upd = statistics.median(t_batch), statistics.median(t_update)
        single = statistics.median(t_single)
        results[method] = {
            "step_ms": 1e3 * step,
            "compute_ms": 1e3 * comp,
            "update_ms_per_step": 1e3 * upd,
            "per_step_compute_ms": 1e3 * single,
            "compute_ratio": comp / step,
            "with_update_ratio": (comp + upd) / step,
            "per_step_compute_ratio": single / step,
        }
        r = results[method]
        print(
            f"{args.task} N={args.num_envs} {method:<17} step {r['step_ms']:6.2f} ms  "
            f"bonus {r['compute_ms']:5.2f} ms ({100 * r['compute_ratio']:4.1f}% of a step)  "
            f"+ hash training {r['update_ms_per_step']:5.2f} ms/step "
            f"({100 * r['with_update_ratio']:4.1f}% in all)  "
            f"[per-step compute {r['per_step_compute_ms']:5.2f} ms, "
            f"{100 * r['per_step_compute_ratio']:4.1f}%]"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"args": vars(args), "results": results}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
