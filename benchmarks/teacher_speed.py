"""Teacher training speed: `pipeline teacher` steps per second under two OpenMP settings.

Short runs of the real runner (rollout with the bonus, PPO update, hash training) on one task,
each in a fresh process: the package's default (OpenMP workers spin briefly, GOMP_SPINCOUNT=
10000) against OMP_WAIT_POLICY=PASSIVE (workers never spin; this package's setting before).
The two alternate, so a slow spell of this noisy machine hits both alike; the figures are
medians over the iterations after two warm-up ones, and the speed-up is the ratio of the two.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

SETTINGS = {
    "short_spin (default)": {},
    "passive": {"OMP_WAIT_POLICY": "PASSIVE"},
}


def run_once(task: str, num_envs: int, steps: int, threads: int, extra_env: dict) -> dict:
    """Median steps/s, rollout and update seconds of one short run in a fresh process."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    env |= extra_env
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "pipeline.cli", "teacher", "--task", task]
        cmd += ["--num-envs", str(num_envs), "--total-steps", str(steps)]
        cmd += ["--threads", str(threads), "--eval-every", str(10 * steps)]
        cmd += ["--out", out, "--no-progress"]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
        (metrics,) = Path(out).glob("*/*/seed0/metrics.jsonl")
        rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    rows = [r for r in rows if "steps_per_s" in r][2:]  # after two warm-up iterations
    if not rows:
        raise SystemExit(f"--steps {steps} is too few: raise it to get 3+ PPO iterations")
    return {
        k: statistics.median(r[k] for r in rows) for k in ("steps_per_s", "rollout_s", "update_s")
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="retrieval")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=16384, help="environment steps per run")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("data/benchmarks/teacher_speed.json"))
    args = p.parse_args()
    runs: dict[str, list[dict]] = {name: [] for name in SETTINGS}
    for _ in range(args.repeats):
        for name, env in SETTINGS.items():
            runs[name].append(run_once(args.task, args.num_envs, args.steps, args.threads, env))
    print(f"{args.task}, N={args.num_envs}, {args.threads} threads, {args.steps} steps per run")
    print(f"{'OpenMP':<22} {'steps/s':>8} {'rollout s':>10} {'update s':>9}")
    summary = {}
    for name, rs in runs.items():
        summary[name] = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
        s = summary[name]
        print(f"{name:<22} {s['steps_per_s']:>8.0f} {s['rollout_s']:>10.3f} {s['update_s']:>9.3f}")
    fast, slow = runs["short_spin (default)"], runs["passive"]
    speedup = statistics.median(
        a["steps_per_s"] / b["steps_per_s"] for a, b in zip(fast, slow, strict=True)
    )
    print(f"speed-up of the default over passive: {speedup:.2f}x")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(
        json.dumps(
            {"args": vars(args) | {"out": str(args.out)}, "settings": summary, "speedup": speedup},
            indent=2,
        )
    )
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
