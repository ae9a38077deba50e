"""Physics settings side by side: speed and fidelity of each against today's, in one run.

Each setting is a set of task options (`TaskConfig`: timestep, integrator, cone, impratio,
solver caps),
so a teacher can train on any of them (`--task "retrieval:timestep=0.01"`). Per task and
setting this prints:

- raw physics: MuJoCo steps per second from MuJoCo's own step timer, summed over the
  copies of the fidelity rollouts below (one core's worth of `mj_step`; a timer, so another
  job on the machine inflates it: run on an idle one), and the control steps per second of
  physics alone that follow from it (substeps per control step differ between settings);
- `pipeline teacher` env-steps/s at N = 64 and N = 256 on 2 threads (median over the PPO
  iterations after two warm-up ones; fresh processes, settings alternating), as ratios
  against the current setting measured in the same run;
- fidelity, from the task's scripted solution run with auto-resets over `--copy-steps` copy
  steps (contact-rich, as a trained policy is): success rate over the episodes that ended,
  unstable resets, penetration of contacts on the object (p99 and max, mm), the force the
  hand's keypoints press the object with while touching it (median, N), and how far the
  object's path strays from the current setting's over each copy's first episode (same
  seeds, same starts; mean over copies of the largest distance, m).

Tasks: singulation (press-and-drag) and retrieval (hook-and-lift) by default.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import math
from pathlib import Path

import mujoco
import numpy as np
import torch
from teacher_speed import run_once

from pipeline.sim.batch import BatchedSim
from pipeline.sim.scripted import HandlePinch, HookAndLift, PressAndDrag

# Setting name -> task options. The first is the reference the others are compared with.
SETTINGS = {
    "current (5 ms, 20 substeps)": {},
    "timestep 1/150 s (15 substeps)": {"timestep": 1 / 150},
    "timestep 10 ms (10 substeps)": {"timestep": 0.01},
    "solver iterations cap 10": {"solver_iterations": 10},
    "solver tolerance 1e-6": {"solver_tolerance": 1e-6},
    "line-search cap 10": {"ls_iterations": 10},
    "pyramidal cones": {"cone": "pyramidal"},
    "impratio 1": {"impratio": 1.0},
    "implicit integrator": {"integrator": "implicit"},
    "implicit, timestep 1/150 s": {"integrator": "implicit", "timestep": 1 / 150},
    "implicit, timestep 10 ms": {"integrator": "implicit", "timestep": 0.01},
}
POLICIES = {"singulation": PressAndDrag, "retrieval": HookAndLift, "grasping": HandlePinch}
STEP_TIMER = int(mujoco.mjtTimer.mjTIMER_STEP)


def spec_of(task: str, options: dict) -> str:
    if not options:
        return task
    return task + ":" + ",".join(f"{k}={v}" for k, v in options.items())


def fidelity(spec: str, num_envs: int, copy_steps: int, seed: int, threads: int) -> dict:
    """Scripted rollouts with auto-resets: success, stability, contacts, object path."""
    sim = BatchedSim(spec, num_envs=num_envs, seed=seed, threads=threads)
    sim.reset()
    policy = POLICIES[spec.partition(":")[0]](sim)
    model = sim.task.model
    obj_geoms = np.flatnonzero(model.geom_bodyid == sim.task.target_body)
    for d in sim.datas:
        d.timer[STEP_TIMER].duration, d.timer[STEP_TIMER].number = 0.0, 0
    episodes = successes = unstable = 0
    pen: list[np.ndarray] = []
    press: list[np.ndarray] = []
    path = []  # object positions over the first episode
    first_episode = torch.ones(num_envs, dtype=torch.bool)
    steps = math.ceil(copy_steps / num_envs)
    for t in range(steps):
        r = sim.step(policy())
        done = r.terminated | r.truncated
        episodes += int(done.sum())
        successes += int(r.success.sum())
        unstable += r.info["unstable_resets"]
        force = r.explore["keypoint_force"].sum(1)
        press.append(force[force > sim.cfg.contact_force].numpy())
        if t < sim.cfg.episode_steps:
            pos = r.explore["object_pose"][:, :3].clone()
            pos[~first_episode] = float("nan")  # a copy that ended early: path stops there
            path.append(pos)
            first_episode &= ~done
        for d in sim.datas:
            c = d.contact
            n = d.ncon
            if n:
                on_obj = np.isin(c.geom1[:n], obj_geoms) | np.isin(c.geom2[:n], obj_geoms)
                pen.append(-np.minimum(c.dist[:n][on_obj], 0.0))
    physics_s = sum(d.timer[STEP_TIMER].duration for d in sim.datas)
    physics_n = sum(d.timer[STEP_TIMER].number for d in sim.datas)
    substeps = sim.cfg.substeps
    sim.close()
    pen_all = np.concatenate(pen) if pen else np.zeros(1)
    press_all = np.concatenate(press) if press else np.zeros(1)
    return {
        "physics_steps_per_s": physics_n / physics_s,
        "physics_control_steps_per_s": physics_n / physics_s / substeps,
        "substeps": substeps,
        "episodes": episodes,
        "success": successes / max(episodes, 1),
        "unstable_resets": unstable,
        "copy_steps": steps * num_envs,
        "penetration_p99_mm": 1e3 * float(np.percentile(pen_all, 99)),
        "penetration_max_mm": 1e3 * float(pen_all.max()),
        "press_force_median_n": float(np.median(press_all)),
        "_path": torch.stack(path).numpy(),
    }


def path_deviation(path: np.ndarray, ref: np.ndarray) -> float:
    """Mean over copies of the largest distance between two first-episode object paths."""
    d = np.linalg.norm(path - ref, axis=-1)  # (T, N); NaN once either copy's episode ended
    with np.errstate(invalid="ignore"):
        worst = np.nanmax(np.where(np.isnan(d), -1.0, d), axis=0)
    return float(np.mean(worst[worst >= 0])) if (worst >= 0).any() else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["singulation", "retrieval"])
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), help="names in SETTINGS")
    ap.add_argument("--num-envs", type=int, default=32, help="copies of the fidelity rollouts")
    ap.add_argument("--copy-steps", type=int, default=100_000, help="fidelity copy-steps")
    ap.add_argument("--teacher-envs", type=int, nargs="*", default=[64, 256])
    ap.add_argument("--teacher-iterations", type=int, default=6, help="PPO iterations per run")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("data/benchmarks/physics_settings.json"))
    args = ap.parse_args()
    unknown = set(args.settings) - set(SETTINGS)
    if unknown:
        raise SystemExit(f"unknown settings {sorted(unknown)}; known: {list(SETTINGS)}")
    names = [n for n in SETTINGS if n in args.settings]
    ref_name = names[0]
    results: dict = {}
    for task in args.tasks:
        rows = results[task] = {}
        ref_path = None
        for name in names:
            spec = spec_of(task, SETTINGS[name])
            r = fidelity(spec, args.num_envs, args.copy_steps, args.seed, args.threads)
            path = r.pop("_path")
            if ref_path is None:
                ref_path = path
            r["path_deviation_m"] = path_deviation(path, ref_path)
            rows[name] = r
            print(
                f"{task:12s} {name:38s} physics {r['physics_steps_per_s']:7.0f} steps/s "
                f"({r['physics_control_steps_per_s']:5.0f} control/s)  success "
                f"{r['success']:.3f} of {r['episodes']}  unstable {r['unstable_resets']}  "
                f"pen p99 {r['penetration_p99_mm']:.1f} max {r['penetration_max_mm']:.1f} mm  "
                f"press {r['press_force_median_n']:.2f} N  path dev {r['path_deviation_m']:.3f} m",
                flush=True,
            )
        # Teacher speed: settings alternate within each N, so a slow spell hits all alike.
        for n in args.teacher_envs:
            steps = args.teacher_iterations * 16 * n  # PPO's rollout is 16 steps per copy
            for name in names:
                r = run_once(spec_of(task, SETTINGS[name]), n, steps, args.threads, {})
                rows[name][f"teacher_steps_per_s_n{n}"] = r["steps_per_s"]
            base = rows[ref_name][f"teacher_steps_per_s_n{n}"]
            for name in names:
                v = rows[name][f"teacher_steps_per_s_n{n}"]
                rows[name][f"teacher_ratio_n{n}"] = v / base
                print(f"{task:12s} {name:38s} teacher N={n}: {v:6.0f} steps/s ({v / base:.2f}x)")
    print("\n| task | setting | physics x | teacher x (N=64 / 256) | success | unstable | "
          "pen p99 / max (mm) | press (N) | path dev (m) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for task, rows in results.items():
        base = rows[ref_name]["physics_control_steps_per_s"]
        for name, r in rows.items():
            teacher = (
                " / ".join(f"{r[f'teacher_ratio_n{n}']:.2f}" for n in args.teacher_envs) or "-"
            )
            print(
                f"| {task} | {name} | {r['physics_control_steps_per_s'] / base:.2f} | {teacher} | "
                f"{r['success']:.2f} ({r['episodes']} ep.) | {r['unstable_resets']} | "
                f"{r['penetration_p99_mm']:.1f} / {r['penetration_max_mm']:.1f} | "
                f"{r['press_force_median_n']:.2f} | {r['path_deviation_m']:.3f} |"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    args.out.write_text(json.dumps({"args": meta, "results": results}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
