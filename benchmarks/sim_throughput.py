"""Simulation throughput: the batched step against raw physics, and 1 against 2 threads.

For each task at N copies: control steps per second (all copies together) of
`BatchedSim.step` (controller + physics + reads + observations + rewards) and of raw
`mj_step` on the same copies (physics only, sensors off), with 1 and 2 worker threads, in one
run, the two stepping alternately.
Targets on the 2-core machine: batched/raw >= 0.8, and 2 threads >= 1.7x one thread.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.sim.batch import BatchedSim
from pipeline.sim.tasks import TASKS


def measure(task: str, num_envs: int, threads: int, steps: int) -> tuple[float, float]:
    """(batched, raw) control steps per second over all copies, on identical physics.

    Two batches with the same seed: one runs `BatchedSim.step` (controller + physics + reads +
    observations + rewards), the other `raw_step` with the actuator targets the first one's
    controllers just computed (the same contacts and solver work, physics only, sensors off).
    The two alternate step by step, so a slow spell of this noisy machine hits both alike.
    """
    gen = torch.Generator().manual_seed(0)
    actions = [torch.rand(num_envs, 64, generator=gen) * 2 - 1 for _ in range(steps + 2)]
    sim = BatchedSim(task, num_envs=num_envs, seed=0, threads=threads)
    raw = BatchedSim(task, num_envs=num_envs, seed=0, threads=threads)
    a_dim = sim.task.action_dim
    sim.reset()
    raw.reset()
    t_batched = t_raw = 0.0
    for k, a in enumerate(actions):
        t0 = time.perf_counter()
        sim.step(a[:, :a_dim])
        t1 = time.perf_counter()
        ctrl = np.stack([d.ctrl for d in sim.datas])
        t2 = time.perf_counter()
        raw.raw_step(ctrl)
        t3 = time.perf_counter()
        if k >= 2:  # after two warm-up steps
            t_batched += t1 - t0
            t_raw += t3 - t2
    sim.close()
    raw.close()
    return num_envs * steps / t_batched, num_envs * steps / t_raw


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=40, help="batched steps per measurement")
    p.add_argument("--repeats", type=int, default=5, help="median over this many runs")
    p.add_argument("--tasks", nargs="*", default=sorted(TASKS))
    p.add_argument("--out", type=Path, default=Path("data/benchmarks/sim_throughput.json"))
    args = p.parse_args()
    results = {}
    print(
        f"N={args.num_envs}, {args.steps} control steps per measurement (steps/s over all copies)"
    )
    print(f"{'task':<12} {'thr':>3} {'batched':>9} {'raw':>9} {'batched/raw':>11}")
    for name in args.tasks:
        row = {}
        # This machine is noisy: repeat, 1 and 2 threads back to back in each repeat, and keep
        # the median of each figure (the speed-ups from pairs measured close together).
        runs = {1: [], 2: []}
        for _ in range(args.repeats):
            for threads in (1, 2):
                runs[threads].append(measure(name, args.num_envs, threads, args.steps))
        for threads in (1, 2):
            batched = float(np.median([b for b, _ in runs[threads]]))
            raw = float(np.median([r for _, r in runs[threads]]))
            ratio = float(np.median([b / r for b, r in runs[threads]]))
            row[f"threads{threads}"] = {"batched": batched, "raw": raw, "ratio": ratio}
            print(f"{name:<12} {threads:>3} {batched:>9.0f} {raw:>9.0f} {ratio:>11.2f}")
        pairs = list(zip(runs[1], runs[2], strict=True))
        row["thread_speedup_batched"] = float(np.median([b2 / b1 for (b1, _), (b2, _) in pairs]))
        row["thread_speedup_raw"] = float(np.median([r2 / r1 for (_, r1), (_, r2) in pairs]))
        print(
            f"{name:<12} 2-thread speed-up: batched {row['thread_speedup_batched']:.2f}x, "
            f"raw {row['thread_speedup_raw']:.2f}x"
        )
        results[name] = row
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(
        json.dumps({"num_envs": args.num_envs, "steps": args.steps, "tasks": results}, indent=2)
    )
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
