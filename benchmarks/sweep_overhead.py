"""What scheduling a teacher run through `pipeline sweep` (Ray) costs against starting it directly.

The same Box Push teacher (about 3 minutes alone on this machine) runs twice back to back,
once as `pipeline teacher` and once as a one-run `pipeline sweep`, then the two wall-clock
times are printed as a ratio (target: the sweep within 5%). Run it on an idle machine.

    .venv/bin/python benchmarks/sweep_overhead.py [--total-steps 400000]
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--total-steps", type=int, default=400_000)
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    opts = ["--num-envs", str(args.num_envs), "--total-steps", str(args.total_steps)]
    py = [sys.executable, "-m", "pipeline.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        direct = timed([
            *py, "teacher", "--task", "box_push", "--seed", "0", "--threads", str(args.threads),
            "--out", f"{tmp}/direct", "--no-progress", *opts,
        ])  # fmt: skip
        sets = [f"num-envs={args.num_envs}", f"total-steps={args.total_steps}"]
        swept = timed([
            *py, "sweep", "--tasks", "box_push", "--methods", "contact_explorer", "--seeds", "0",
            "--threads", str(args.threads), "--out", f"{tmp}/sweep", "--no-progress",
            "--no-report", "--set", *sets,
        ])  # fmt: skip
    ratio = swept / direct
    print(
        f"box_push teacher, {args.total_steps:,} steps: direct {direct:.1f} s, through the sweep "
        f"{swept:.1f} s (ratio {ratio:.3f}; target <= 1.05)"
    )
    out = Path("data/benchmarks/sweep_overhead.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"direct_s": direct, "sweep_s": swept, "ratio": ratio}, indent=2))


if __name__ == "__main__":
    main()
