"""Teacher speed under two MuJoCo releases: the installed one against another, in one run.

A pin decision needs the speed of both on the same machine at the same time. Install the
other release beside the venv's (no dependencies, its own folder) and point this at it:

    .venv/bin/pip install --no-deps --target /tmp/mujoco-4.0.0 mujoco==4.0.0 mujoco-core==4.0.0
    .venv/bin/python benchmarks/mujoco_versions.py --other /tmp/mujoco-4.0.0

Short `pipeline teacher` runs in fresh processes (the other release first on PYTHONPATH),
alternating, so a slow spell of this noisy machine hits both alike; medians over the PPO
iterations after two warm-up ones. Prints steps/s, rollout and update seconds of each and
the ratios installed / other. The task runs with its own physics settings unless `--task`
names others (e.g. `retrieval:integrator=implicitfast`).
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from teacher_speed import run_once


def version(path: Path | None) -> str:
    """The MuJoCo version a fresh process imports with `path` first on PYTHONPATH."""
    env = dict(os.environ)
    if path is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(path), env.get("PYTHONPATH", "")]).rstrip(
            os.pathsep
        )
    cmd = [sys.executable, "-c", "import mujoco; print(mujoco.__version__)"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"MuJoCo does not import from {path}:\n{proc.stderr[-2000:]}")
    return proc.stdout.strip()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--other", type=Path, required=True, help="folder holding the other MuJoCo")
    p.add_argument("--tasks", nargs="+", default=["retrieval", "singulation"])
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=16384, help="environment steps per run")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("data/benchmarks/mujoco_versions.json"))
    args = p.parse_args()
    if not (args.other / "mujoco").is_dir():
        raise SystemExit(f"--other {args.other}: no mujoco package in it (see the docstring)")
    base = os.environ.get("PYTHONPATH", "")
    other_path = os.pathsep.join([str(args.other.resolve()), base]).rstrip(os.pathsep)
    releases = {f"installed {version(None)}": {}, f"other {version(args.other)}": {}}
    envs = [{}, {"PYTHONPATH": other_path}]
    summary: dict[str, dict] = {}
    for task in args.tasks:
        runs: dict[str, list[dict]] = {name: [] for name in releases}
        for _ in range(args.repeats):
            for name, env in zip(releases, envs, strict=True):
                runs[name].append(run_once(task, args.num_envs, args.steps, args.threads, env))
        print(f"{task}, N={args.num_envs}, {args.threads} threads, {args.steps} steps per run")
        print(f"{'MuJoCo':<20} {'steps/s':>8} {'rollout s':>10} {'update s':>9}")
        rows = {}
        for name, rs in runs.items():
            rows[name] = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
            r = rows[name]
            print(
                f"{name:<20} {r['steps_per_s']:>8.0f} {r['rollout_s']:>10.3f} {r['update_s']:>9.3f}"
            )
        a, b = rows.values()
        ratio = {
            "steps_per_s": a["steps_per_s"] / b["steps_per_s"],
            "rollout_s": b["rollout_s"] / a["rollout_s"],
        }
        print(
            f"installed / other: teacher {ratio['steps_per_s']:.2f}x, "
            f"rollout {ratio['rollout_s']:.2f}x faster\n"
        )
        summary[task] = {"releases": rows, "speedup": ratio, "runs": runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(summary, indent=1))
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
