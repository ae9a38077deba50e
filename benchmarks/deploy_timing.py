"""Deploy loop timing: a dry run of `pipeline deploy` on the real-time simulated rig.

Runs the full path (camera threads rendering at 30 Hz, physics in real time, poller, cloud
building, student inference, safety layer, ROS 2 bag recording) for --seconds and prints
the tick period (mean, p99 deviation from 100 ms), the sensor-to-action latency (capture of
the newest frame used -> send, p50 / p99), what the loop itself adds (frame arrival -> send,
tick -> send), overruns and holds. Writes data/benchmarks/deploy_timing.json.

Targets (issue 21) on the 2-core dev machine: the loop's own work (tick -> send) p99 <= 10 ms,
p99 period deviation <= 1 ms, no overruns. The sensor-to-action latency also includes the
simulated cameras' transport delay (15-35 ms by default, `--camera-delay-ms`), which no loop
can remove; it is reported, split into camera delay, wait and loop work. The rig runs in its
own process as in the dry run (`--variants default,in_process_rig` compares the old threads).
The loop's phase lock (default) ticks just after the slowest delivery; `--variants
default,free_phase` compares it with a free-running phase (which adds up to one 33 ms frame
period of waiting): see `floor`. The fused cloud is built in the polling thread when its frames
arrive, which wakes it (`--variants default,no_prebuild` builds it in the tick, `poll_only`
polls every 5 ms without the cameras' wake-up); the printout gives the share of ticks that
found it built.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import os
import tempfile
from pathlib import Path

import torch

from pipeline.deploy import CameraTiming, DeployConfig, LoopTuning, SimRigConfig, run_deploy
from pipeline.distill.student import Student, latest_student, save_student
from pipeline.sim.tasks import DEFAULT_TASK
from pipeline.teacher.checkpoint import CheckpointError

# Issue 21's targets: on the loop's own part of the latency (its work from tick to send), not
# the camera's delivery delay, which is a property of the rig.
COMMITTED = Path(__file__).resolve().parents[1] / "data" / "checkpoints"
TARGETS = {"period_p99_dev_ms": 1.0, "tick_to_send_p99_ms": 10.0, "overruns": 0}


def student_path(arg: str | None, tmp: Path) -> tuple[Path, str]:
    """The student to run: --student, else the newest trained one, else the committed one
    (data/checkpoints/, what a fresh clone has), else a random-init one."""
    if arg:
        return Path(arg), "given"
    try:
        return latest_student(DEFAULT_TASK), "newest trained"
    except CheckpointError:
        committed = COMMITTED / f"{DEFAULT_TASK}_student.safetensors"
        if committed.is_file():
            return committed, f"committed ({committed})"
        torch.manual_seed(0)
        path = tmp / "student.safetensors"
        save_student(path, Student(), {"task": DEFAULT_TASK})
        return path, "random init (no trained student found)"


# What --variants can compare against the defaults (LoopTuning fields).
VARIANTS = {
    "default": {},  # SCHED_FIFO priority 10 for the tick thread where permitted
    "normal_sched": {"realtime_priority": None},  # the tick thread scheduled like the rest
    "poller_normal": {"poller_priority": None},  # the polling thread scheduled like the rest
    "py_switch": {"switch_interval_s": 0.005},  # Python's default GIL hand-off interval
    "no_spin": {"spin_s": 0.0},  # sleep only, no busy-wait before the deadline
    "free_phase": {"phase_lock": False},  # ticks at a random phase of the camera stream
    "lock_late": {"phase_margin_s": 0.008},  # phase-locked 6 ms later than the default
    "gc_unfrozen": {"freeze_gc": False},  # Python's garbage collector as it comes
    # The rig's physics and camera threads inside the loop's process (before issue 21's
    # separate rig process): they then share its interpreter lock.
    "in_process_rig": {"sim": {"separate_process": False}},
    # Masks and cropped views made in the tick that uses a frame, not when it arrives.
    "no_prepare": {"prepare_frames": False},
    # The fused cloud built in the tick, not ahead in the polling thread when its frames arrive.
    "no_prebuild": {"prebuild_cloud": False},
    # A tick whose prebuild is still in progress: builds at once / waits up to a period for it.
    "prebuild_no_wait": {"prebuild_wait_s": 0.0},
    "prebuild_wait_3ms": {"prebuild_wait_s": 0.003},  # the default before the poller's priority
    "prebuild_wait_period": {"prebuild_wait_s": 0.1},
    # The student's per-frame encoder run ahead on each prebuilt cloud, not in the tick.
    "precompute": {"precompute_features": True},
    # The polling thread polls every 1 / poll_hz only, not also when a camera announces a frame.
    "poll_only": {"wake_on_frame": False},
    # The student's per-frame encoder as torch's module, not the in-memory ONNX graph.
    "torch_encoder": {"deploy": {"encoder": "torch"}},
    # Both: the loop as it was before issue 21's last changes.
    "before": {
        "sim": {"separate_process": False},
        "deploy": {"encoder": "torch"},
        "prepare_frames": False,
        "prebuild_cloud": False,
        "wake_on_frame": False,
    },
}


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def run(seconds: float, student: Path, tmp: Path, key: str, args: argparse.Namespace) -> dict:
    lo, hi = args.camera_delay_ms
    name = key.split("#")[0]
    cfg = DeployConfig(
        dry_run=True,
        student=student,
        duration_s=seconds,
        stop_on_success=False,
        out=tmp / key.replace("#", "_run"),
        record=not args.no_record,
        sim=SimRigConfig(
            camera=CameraTiming(delay_min_s=lo * 1e-3, delay_max_s=hi * 1e-3),
            **VARIANTS[name].get("sim", {}),
        ),
        tuning=LoopTuning(
            **{k: v for k, v in VARIANTS[name].items() if k not in ("sim", "deploy")}
        ),
        **VARIANTS[name].get("deploy", {}),
    )
    return run_deploy(cfg)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--student", default=None, help="checkpoint (default: newest, else random)")
    ap.add_argument("--camera-delay-ms", type=float, nargs=2, default=(15.0, 35.0))
    ap.add_argument(
        "--variants", default="default", help=f"comma-separated, of: {', '.join(VARIANTS)}"
    )
    ap.add_argument("--no-record", action="store_true", help="skip the ROS 2 bag")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each variant, alternating")
    ap.add_argument("--out", default="data/benchmarks/deploy_timing.json")
    args = ap.parse_args()

    load_before = os.getloadavg()
    results = {}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        path, origin = student_path(args.student, tmp)
        names = [v.strip() for v in args.variants.split(",") if v.strip()]
        unknown = [n for n in names if n not in VARIANTS]
        if unknown:
            raise SystemExit(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
        # Repeats alternate the variants, so that a noisy spell of the host falls on all.
        for rep in range(args.repeats):
            for name in names:
                key = name if args.repeats == 1 else f"{name}#{rep + 1}"
                summary = run(args.seconds, path, tmp, key, args)
                results[key] = {
                    "timing": summary["timing"],
                    "bag_messages": summary["bag_messages"],
                    "outcome": summary["outcome"],
                }
    load_after = os.getloadavg()

    lo, hi = args.camera_delay_ms
    t = results[next(iter(results))]["timing"]
    met = {k: bool(t[k] is not None and t[k] <= v) for k, v in TARGETS.items()}
    report = {
        "seconds": args.seconds,
        "student": origin,
        "camera_delay_ms": [lo, hi],
        "machine": {
            "cpus": os.cpu_count(),
            "loadavg_before": load_before,
            "loadavg_after": load_after,
        },
        # Newest-frame age at a tick: at least the transport delay; phase-locked ticks see
        # at most the largest delay (+ margin) every tick, a free phase up to one more period.
        "floor": {
            "min_delay_ms": lo,
            "phase_locked_ms": hi + 1e3 * LoopTuning().phase_margin_s,
            "free_phase_max_delay_plus_frame_period_ms": hi + 1000 / 30,
        },
        "targets": TARGETS,
        "targets_met": met,
        "tuning": {n: VARIANTS[n] for n in names},
        "runs": results,
    }
    print(
        f"deploy timing, {args.seconds:g} s dry run ({origin} student), load {load_before[0]:.2f}"
    )
    for name, r in results.items():
        s = r["timing"]
        print(
            f"  {name:12s} period {s['period_mean_ms']:.3f} ms mean, p99 dev "
            f"{s['period_p99_dev_ms']:.2f} ms | sensor-to-action p50 {s['latency_p50_ms']:.1f} / "
            f"p99 {s['latency_p99_ms']:.1f} ms (newest frame's age at the tick p50 "
            f"{s['frame_age_at_tick_p50_ms']:.1f} / p99 {s['frame_age_at_tick_p99_ms']:.1f}) | "
            f"split p50 / p99: camera delay {s['camera_delay_p50_ms']:.1f} / "
            f"{s['camera_delay_p99_ms']:.1f}, wait {s['wait_p50_ms']:.1f} / "
            f"{s['wait_p99_ms']:.1f}, loop work {s['tick_to_send_p50_ms']:.1f} / "
            f"{s['tick_to_send_p99_ms']:.1f} ms | overruns {s['overruns']} | holds {s['holds']}"
        )
        if s.get("observe_p50_ms") is not None:
            print(
                f"  {'':12s} loop work p50 / p99: observation (poll, fused cloud, history) "
                f"{s['observe_p50_ms']:.1f} / {s['observe_p99_ms']:.1f}, student "
                f"{s['decide_p50_ms']:.1f} / {s['decide_p99_ms']:.1f}, send (controller, "
                f"safety) {s['send_p50_ms']:.1f} / {s['send_p99_ms']:.1f} ms | cloud prebuilt "
                f"in {100 * s['cloud_prebuilt_share']:.0f}% of ticks"
            )
            misses = ", ".join(f"{k} {v}" for k, v in sorted(s["prebuild_misses"].items()))
            print(
                f"  {'':12s} loop work p50 / p99 of ticks with a prebuilt cloud "
                f"{_f(s['tick_to_send_prebuilt_p50_ms'])} / {_f(s['tick_to_send_prebuilt_p99_ms'])}"
                f", building their own {_f(s['tick_to_send_built_p50_ms'])} / "
                f"{_f(s['tick_to_send_built_p99_ms'])} ms (why they built: {misses or '-'}) | "
                f"student features ahead in {100 * s['features_ahead_share']:.0f}% of ticks | "
                f"{s['prebuilds_per_tick']:.2f} prebuilds per tick"
            )
    print("  targets: " + ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in met.items()))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"  json     {out}")


if __name__ == "__main__":
    main()
