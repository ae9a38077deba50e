"""Short learning check: one seeded Box Push teacher run against its recorded curve.

Run it before a change to the simulation or the runner lands (together with the reference
trajectories of `tests/sim/test_reference_trajectories.py`). A run is deterministic for a given
seed and thread count, so on an unchanged simulation and runner the evaluation curve repeats to
the last digit; a change shows up here as a different curve, and the printed figures say whether
the new one still learns (best success, success per start, steps to 70%).

    .venv/bin/python benchmarks/learning_check.py             # compare with the recorded curve
    .venv/bin/python benchmarks/learning_check.py --record    # after an intended change

The default is ContactExplorer, seed 7, N=256, 1M steps, 1 thread (about 15 minutes alone).

"To the last digit" holds on one kind of machine: another CPU (or MuJoCo / torch build) rounds a
few floats differently, and over hundreds of PPO updates the curve drifts apart (as the reference
trajectories' energy score does by 8.8e-4 between an Intel and an AMD host). So the expected
curves are kept per machine signature (CPU model, MuJoCo and torch versions); on a machine with
none recorded, record one from the unchanged code first (`git stash; ... --record; git stash
pop`), then check the change against it.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EXPECTED = Path(__file__).with_name("learning_check_expected.json")
KEYS = ("eval_success", "eval_return")


def machine() -> str:
    """What the curve's last digits depend on: CPU model, MuJoCo and torch versions."""
    import mujoco
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    names = [ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")]
    cpu = names[0] if names else cpu
    return f"{cpu}; mujoco {mujoco.__version__}; torch {torch.__version__}"


def load_records() -> list[dict]:
    """The recorded curves; the first file format held one curve of an unnoted machine."""
    if not EXPECTED.is_file():
        return []
    data = json.loads(EXPECTED.read_text())
    if "records" in data:
        return data["records"]
    return [{"machine": "unknown (recorded before machines were noted)", **data}]


def run(args: argparse.Namespace, out: Path) -> tuple[list[dict], dict[str, float]]:
    cmd = [
        sys.executable, "-m", "pipeline.cli", "teacher", "--task", "box_push",
        "--method", args.method, "--num-envs", str(args.num_envs), "--seed", str(args.seed),
        "--total-steps", str(args.total_steps), "--threads", str(args.threads),
        "--out", str(out), "--no-progress",
    ]  # fmt: skip
    subprocess.run(cmd, check=True)
    run_dir = out / "box_push" / args.method / f"seed{args.seed}"
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    curve = [{k: r[k] for k in ("step", *KEYS)} for r in rows if KEYS[0] in r]
    from pipeline.teacher.report import box_push_success_by_start

    left, right = box_push_success_by_start(run_dir / "best.safetensors")
    return curve, {"-x": left, "+x": right}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="contact_explorer")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--total-steps", type=int, default=1_000_000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--record", action="store_true", help="store this run as the expected curve")
    args = ap.parse_args()
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        curve, by_start = run(args, Path(tmp))
    minutes = (time.time() - t0) / 60
    key = KEYS[0]
    best = max(c[key] for c in curve)
    reached = [c["step"] for c in curve if c[key] >= 0.7]
    print(f"{'step':>9s}  success  return")
    for c in curve:
        print(f"{c['step']:9d}  {c[key]:7.3f}  {c['eval_return']:8.1f}")
    print(
        f"best {best:.3f}; steps to 70%: {reached[0] if reached else 'not reached'}; best "
        f"policy by start: -x {by_start['-x']:.2f}, +x {by_start['+x']:.2f}; {minutes:.1f} min"
    )
    settings = {
        k: getattr(args, k) for k in ("method", "seed", "num_envs", "total_steps", "threads")
    }
    here = machine()
    records = load_records()
    if args.record:
        records = [r for r in records if (r["machine"], r["settings"]) != (here, settings)]
        records.append(
            {"machine": here, "settings": settings, "curve": curve, "best_by_start": by_start}
        )
        tmp = EXPECTED.with_suffix(".tmp")
        tmp.write_text(json.dumps({"records": records}, indent=1) + "\n")
        tmp.replace(EXPECTED)
        print(f"recorded {EXPECTED} for {here}")
        return
    same_settings = [r for r in records if r["settings"] == settings]
    mine = [r for r in same_settings if r["machine"] == here]
    if not mine:
        print(f"no curve recorded on this machine ({here}) with these settings; recorded on:")
        for r in same_settings or records:
            best_r = max(c[key] for c in r["curve"])
            print(f"  {r['machine']}: best {best_r:.3f}")
        print("record one from the unchanged code first (--record), then check the change")
        sys.exit(2)
    expected = mine[0]
    ref = {c["step"]: c[key] for c in expected["curve"]}
    diffs = [(c["step"], c[key], ref.get(c["step"])) for c in curve]
    same = all(r is not None and abs(v - r) < 1e-9 for _, v, r in diffs)
    ref_best = max(ref.values())
    verdict = "repeats it exactly" if same else "differs"
    print(f"recorded curve: best {ref_best:.3f}; this run {verdict}")
    if not same:
        first = next(s for s, v, r in diffs if r is None or abs(v - r) >= 1e-9)
        print(f"  first difference at step {first}; best {best:.3f} against {ref_best:.3f}")
        sys.exit(1)


if __name__ == "__main__":
    main()
