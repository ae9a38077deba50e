"""Scripted solutions on the current robot model: how often each reaches its goal.

A change to the robot or a scene is checked against these before anything is trained on it:
singulation's press-and-drag, retrieval's hook-and-lift from both of its starts and the same
hook-and-lift on tiled retrieval's near-row cubes, grasping's mug handle pinch, board lifting's
squeeze-and-lift, box opening's lid lift and the same lift on the waffle iron (success rates
over seeded copies) and the scripted approach (share of copies whose palmar keypoints touch
the target, with the paper's distance and force thresholds). Run it on two checkouts to compare
robot models: the figures are the same commands on the same seeds.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
from pathlib import Path

import torch

from pipeline.sim.batch import BatchedSim
from pipeline.sim.scripted import (
    HandlePinch,
    HookAndLift,
    LiftLid,
    PressAndDrag,
    SqueezeAndLift,
    approach_actions,
)


def solved(task: str, policy_cls, num_envs: int, seed: int, threads: int) -> dict[str, float]:
    """Success rate of a scripted policy over one episode of seeded copies."""
    sim = BatchedSim(task, num_envs=num_envs, seed=seed, threads=threads)
    sim.reset()
    policy = policy_cls(sim)
    succeeded = torch.zeros(num_envs, dtype=torch.bool)
    first = torch.full((num_envs,), -1)
    for t in range(sim.cfg.episode_steps):
        res = sim.step(policy())
        new = res.success & ~succeeded
        first[new] = t + 1
        succeeded |= res.success
    sim.close()
    steps = first[succeeded].float()
    return {
        "success": float(succeeded.float().mean()),
        "mean_steps_to_success": float(steps.mean()) if len(steps) else float("nan"),
    }


def approach(num_envs: int, seed: int, threads: int, steps: int = 60) -> dict[str, float]:
    sim = BatchedSim("singulation", num_envs=num_envs, seed=seed, threads=threads)
    sim.reset()
    cfg = sim.cfg
    touched = torch.zeros(num_envs, dtype=torch.bool)
    for _ in range(steps):
        ex = sim.step(approach_actions(sim)).explore
        contact = (ex["keypoint_distance"] < cfg.contact_distance) & (
            ex["keypoint_force"] > cfg.contact_force
        )
        touched |= contact.any(1)
    sim.close()
    return {"touched": float(touched.float().mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=24)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="data/benchmarks/scripted_solutions.json")
    args = ap.parse_args()
    rows = {}
    for seed in args.seeds:
        rows[f"press_and_drag/seed{seed}"] = solved(
            "singulation", PressAndDrag, args.num_envs, seed, args.threads
        )
        for spec in ("retrieval", "retrieval:start=pre_contact"):
            rows[f"hook_and_lift/{spec.partition(':')[2] or 'default'}/seed{seed}"] = solved(
                spec, HookAndLift, args.num_envs, seed, args.threads
            )
        for slot in range(4):  # tiled retrieval, each near-row slot
            spec = f"tiled_retrieval:target_slot={slot}"
            rows[f"hook_and_lift/tiled_slot{slot}/seed{seed}"] = solved(
                spec, HookAndLift, args.num_envs, seed, args.threads
            )
        rows[f"handle_pinch/mug/seed{seed}"] = solved(
            "grasping:object=mug", HandlePinch, args.num_envs, seed, args.threads
        )
        rows[f"squeeze_and_lift/board/seed{seed}"] = solved(
            "board_lifting", SqueezeAndLift, args.num_envs, seed, args.threads
        )
        rows[f"lift_lid/box/seed{seed}"] = solved(
            "box_opening", LiftLid, args.num_envs, seed, args.threads
        )
        rows[f"lift_lid/waffle_iron/seed{seed}"] = solved(
            "waffle_opening", LiftLid, args.num_envs, seed, args.threads
        )
        rows[f"approach/seed{seed}"] = approach(args.num_envs, seed, args.threads)
    for name, r in rows.items():
        print(f"{name:34s} " + "  ".join(f"{k} {v:.3f}" for k, v in r.items()))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"num_envs": args.num_envs, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
