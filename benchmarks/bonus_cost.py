"""Cost of the ContactExplorer bonus against the simulation step it rides on (one run).

On `retrieval` at N = 64 (the issue's setting): per control step, the time of
`BatchedSim.step` and of `ContactExplorer.compute` on that step's explore group, interleaved
so both see the same machine load; plus the hash training of `update()` spread over the
16 steps of a rollout. As in the runner: the step with --threads torch threads, the bonus
and its training with one (its small tensors and networks run faster so).
Target: compute / step <= 0.15.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads OpenMP)
import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from pipeline.sim.batch import BatchedSim
from pipeline.teacher.bonuses import explore_context, make_bonus


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="retrieval")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=160)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--methods", nargs="+", default=["contact_explorer", "single_state"])
    ap.add_argument("--out", default="data/benchmarks/bonus_cost.json")
    args = ap.parse_args()
    results = {}
    for method in args.methods:
        sim = BatchedSim(args.task, num_envs=args.num_envs, seed=0, threads=args.threads)
        bonus = make_bonus(method, explore_context(sim), seed=0)
        res = sim.reset()
        gen = torch.Generator().manual_seed(0)
        t_step, t_bonus, t_update = [], [], []
        for k in range(args.steps + 4):
            a = torch.rand(args.num_envs, sim.task.action_dim, generator=gen) * 2 - 1
            torch.set_num_threads(args.threads)
            t0 = time.perf_counter()
            res = sim.step(a)
            t1 = time.perf_counter()
            torch.set_num_threads(1)
            bonus.compute(res.explore, res.terminated | res.truncated, res.privileged, a)
            t2 = time.perf_counter()
            if k >= 4:
                t_step.append(t1 - t0)
                t_bonus.append(t2 - t1)
            if k % 16 == 15:
                t3 = time.perf_counter()
                bonus.update()
                t_update.append(time.perf_counter() - t3)
        sim.close()
        step, comp = statistics.median(t_step), statistics.median(t_bonus)
        upd = statistics.median(t_update) / 16
        results[method] = {
            "step_ms": 1e3 * step,
            "compute_ms": 1e3 * comp,
            "update_ms_per_step": 1e3 * upd,
            "compute_ratio": comp / step,
            "with_update_ratio": (comp + upd) / step,
        }
        r = results[method]
        print(
            f"{args.task} N={args.num_envs} {method:<17} step {r['step_ms']:6.2f} ms  "
            f"bonus {r['compute_ms']:5.2f} ms ({100 * r['compute_ratio']:4.1f}% of a step)  "
            f"+ hash training {r['update_ms_per_step']:5.2f} ms/step "
            f"({100 * r['with_update_ratio']:4.1f}% in all)"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"args": vars(args), "results": results}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
