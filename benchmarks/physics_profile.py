"""Where a hand task's physics step goes: MuJoCo's own timers, contacts and solver iterations.

The first measurement of the physics-speed work: per task, copies driven by the task's scripted
solution (singulation's press-and-drag, retrieval's hook-and-lift: contact-rich, as a trained
policy is) are stepped one physics step at a time with MuJoCo's timers on. Printed per task:
the share of `mj_step` in collision detection (broad and narrow phase), building and solving
the constraints, and the rest; contacts per physics step and the geom pairs that make them
(by kind: hand-object, hand-scene, object-scene, arm-scene, ...); solver iterations used
against the cap. Shares and counts, not absolute times: they hold under load, where timings
do not.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import collections
import json
from pathlib import Path

import mujoco
import numpy as np

from pipeline.sim.batch import BatchedSim
from pipeline.sim.scripted import HookAndLift, PressAndDrag

POLICIES = {"singulation": PressAndDrag, "retrieval": HookAndLift}
T = mujoco.mjtTimer


def kind_of(task, model: mujoco.MjModel, geom: int) -> str:
    """'hand', 'arm', 'object' or 'scene' for a geom."""
    body = int(model.geom_bodyid[geom])
    if body == task.target_body:
        return "object"
    if task.robot.geom_link[geom] >= 0:
        return "hand"
    if model.body(body).name.startswith("xarm"):
        return "arm"
    return "scene"


def profile(task_name: str, num_envs: int, steps: int, seed: int) -> dict:
    sim = BatchedSim(task_name, num_envs=num_envs, seed=seed, threads=1)
    sim.reset()
    policy = POLICIES[task_name](sim)
    task = sim.task
    pairs: collections.Counter = collections.Counter()
    ncon, niter = [], []
    timers = collections.Counter()
    kinds: dict[int, str] = {}
    names = ("mjTIMER_STEP", "mjTIMER_POS_COLLISION", "mjTIMER_POS_MAKE", "mjTIMER_CONSTRAINT",
             "mjTIMER_COL_BROAD", "mjTIMER_COL_NARROW")  # fmt: skip
    for _ in range(steps):
        sim.step(policy())
        for m, d in zip(sim.models, sim.datas, strict=True):
            # The timers sum over the control step's physics steps; contacts and iterations
            # are those of its last physics step (a fair sample of them).
            for t in names:
                timer = d.timer[int(getattr(T, t))]
                timers[t] += timer.duration
                timer.duration, timer.number = 0.0, 0
            ncon.append(d.ncon)
            niter.append(int(d.solver_niter[0]))
            for c in d.contact[: d.ncon]:
                key = []
                for g in (int(c.geom1), int(c.geom2)):
                    if g not in kinds:
                        kinds[g] = kind_of(task, m, g)
                    key.append(kinds[g])
                pairs["-".join(sorted(key))] += 1
    sim.close()
    step_t = timers["mjTIMER_STEP"]
    share = {
        "collision": timers["mjTIMER_POS_COLLISION"] / step_t,
        "  broad phase": timers["mjTIMER_COL_BROAD"] / step_t,
        "  narrow phase": timers["mjTIMER_COL_NARROW"] / step_t,
        "make constraints": timers["mjTIMER_POS_MAKE"] / step_t,
        "solve constraints": timers["mjTIMER_CONSTRAINT"] / step_t,
    }
    share["other"] = (
        1.0 - share["collision"] - share["make constraints"] - share["solve constraints"]
    )
    total = sum(pairs.values())
    return {
        "share_of_mj_step": share,
        "contacts_per_physics_step": float(np.mean(ncon)),
        "contacts_p95": float(np.percentile(ncon, 95)),
        "contact_pairs": {k: v / total for k, v in pairs.most_common()},
        "solver_iterations_mean": float(np.mean(niter)),
        "solver_iterations_p95": float(np.percentile(niter, 95)),
        "solver_iteration_cap": int(sim.models[0].opt.iterations),
        "control_steps": len(ncon),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["retrieval", "singulation"])
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=100, help="control steps (one episode)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--out", default="data/benchmarks/physics_profile.json")
    args = ap.parse_args()
    rows = {}
    for name in args.tasks:
        r = rows[name] = profile(name, args.num_envs, args.steps, args.seed)
        print(f"{name}: {r['control_steps']} copy-steps of scripted, contact-rich rollouts")
        print(
            "  share of mj_step: "
            + ", ".join(f"{k.strip()} {100 * v:.0f}%" for k, v in r["share_of_mj_step"].items())
        )
        print(
            f"  contacts per physics step {r['contacts_per_physics_step']:.1f} "
            f"(p95 {r['contacts_p95']:.0f}); solver iterations {r['solver_iterations_mean']:.1f} "
            f"(p95 {r['solver_iterations_p95']:.0f}, cap {r['solver_iteration_cap']})"
        )
        print(
            "  contacts by pair: "
            + ", ".join(f"{k} {100 * v:.0f}%" for k, v in r["contact_pairs"].items())
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"args": vars(args), "tasks": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
