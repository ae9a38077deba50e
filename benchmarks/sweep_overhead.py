"""What scheduling a teacher run through `pipeline sweep` (Ray) costs against starting it directly.

The same Box Push teacher (about 3 minutes alone on this machine) runs twice back to back,
once as `pipeline teacher` and once as a one-run `pipeline sweep`, then the two wall-clock
times are printed as a ratio (target: the sweep within 5%). Then the same for two runs at once
on the 2 cores (seeds 0 and 1, one thread each): two `pipeline teacher` processes started
together against one two-run sweep (Ray runs both at once). Run it on an idle machine.

    .venv/bin/python benchmarks/sweep_overhead.py [--total-steps 400000] [--no-pair]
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


def timed(*cmds: list[str]) -> float:
    """Wall-clock seconds until every command, all started together, has finished."""
    t0 = time.perf_counter()
    procs = [subprocess.Popen(c, stdout=subprocess.DEVNULL) for c in cmds]
    codes = [p.wait() for p in procs]
    if any(codes):
        raise SystemExit(f"a run failed (exit codes {codes})")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--total-steps", type=int, default=400_000)
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-pair", action="store_true", help="skip the two-runs-at-once case")
    args = ap.parse_args()
    opts = ["--num-envs", str(args.num_envs), "--total-steps", str(args.total_steps)]
    sets = [f"num-envs={args.num_envs}", f"total-steps={args.total_steps}"]
    py = [sys.executable, "-m", "pipeline.cli"]

    def direct(tmp: str, seed: int) -> list[str]:
        return [
            *py, "teacher", "--task", "box_push", "--seed", str(seed), "--threads",
            str(args.threads), "--out", f"{tmp}/direct", "--no-progress", *opts,
        ]  # fmt: skip

    def sweep(tmp: str, seeds: list[int]) -> list[str]:
        return [
            *py, "sweep", "--tasks", "box_push", "--methods", "contact_explorer", "--seeds",
            *map(str, seeds), "--threads", str(args.threads), "--out", f"{tmp}/sweep",
            "--no-progress", "--no-report", "--set", *sets,
        ]  # fmt: skip

    result = {}
    cases = [("one run", [0])] + ([] if args.no_pair else [("two runs at once", [0, 1])])
    for name, seeds in cases:
        with tempfile.TemporaryDirectory() as tmp:
            alone = timed(*[direct(tmp, s) for s in seeds])
            swept = timed(sweep(tmp, seeds))
        ratio = swept / alone
        result[name] = {"direct_s": alone, "sweep_s": swept, "ratio": ratio}
        print(
            f"box_push teacher, {args.total_steps:,} steps, {name}: direct {alone:.1f} s, "
            f"through the sweep {swept:.1f} s (ratio {ratio:.3f}; target <= 1.05)"
        )
    out = Path("data/benchmarks/sweep_overhead.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_suffix(".tmp")
    tmp_out.write_text(json.dumps(result, indent=2))
    tmp_out.replace(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
