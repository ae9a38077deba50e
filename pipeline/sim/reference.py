"""Reference trajectories: what a step returns under a scripted, contact-making policy, pinned.

A change to the simulation, the robot or the bonus that alters what a step returns shows up as
a difference from the stored trajectory (`tests/sim/test_reference_trajectories.py`). When the
change is meant (a new robot model, a fixed bug), record the trajectories again in the same
commit and say why in its message:

    .venv/bin/python -m pipeline.sim.reference            # writes tests/sim/reference/*.npz

Recorded per step, for 2 copies: every observation group (privileged, proprio), the weighted
reward and each raw reward term, success / terminated / truncated, the explore group
(keypoints, normals, forces, distances, nearest surface points, object and goal poses, obstacle
boxes), the contact reads (per-group target contacts, tactile bits) and ContactExplorer's bonus
with all its terms (its counters and running maxima evolve along the trajectory).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
import torch

from pipeline.sim.batch import _HEALTH_WARNINGS, BatchedSim

EXPLORE_READS = (
    "keypoints",
    "keypoint_normals",
    "keypoint_force",
    "keypoint_distance",
    "keypoint_nearest",
    "object_pose",
    "goal_pose",
    "obstacles",
)
CONTACT_READS = ("target_contact", "tactile")
STEPS = {"box_push": 40, "singulation": 40, "retrieval": 45}  # retrieval: through the lift
DEFAULT_DIR = Path(__file__).resolve().parents[2] / "tests" / "sim" / "reference"


def _box_push_policy(sim: BatchedSim) -> Callable[[], torch.Tensor]:
    """The ball goes behind the box (away from the goal) and pushes it towards the goal."""

    def act() -> torch.Tensor:
        ex = sim.explore
        ball = ex["keypoints"][:, 0, :2]
        box = ex["object_pose"][:, :2]
        goal = ex["goal_pose"][:, :2]
        away = box - goal
        away = away / away.norm(dim=1, keepdim=True).clamp_min(1e-6)
        behind = box + 1.4 * away
        push = (box - ball).norm(dim=1) < 1.3
        target = torch.where(push[:, None], goal, behind)
        return ((target - ball) / sim.task.cfg.step_scale).clamp(-1, 1)

    return act


def scripted_policy(sim: BatchedSim) -> Callable[[], torch.Tensor]:
    """The contact-making policy a task's reference trajectory is recorded with."""
    name = sim.task.name
    if name == "box_push":
        return _box_push_policy(sim)
    if name == "singulation":
        from pipeline.sim.scripted import PressAndDrag

        return PressAndDrag(sim)
    if name == "retrieval":
        from pipeline.sim.scripted import HookAndLift

        return HookAndLift(sim)
    raise KeyError(f"no reference policy for task {name!r}")


def record(task: str, steps: int | None = None, num_envs: int = 2, seed: int = 0):
    """{name: (T, N, ...) array} of every step output along the task's scripted trajectory."""
    from pipeline.teacher.bonuses import explore_context, make_bonus

    torch.manual_seed(seed)
    sim = BatchedSim(task, num_envs=num_envs, seed=seed, threads=1)
    try:
        res0 = sim.reset()
        bonus = make_bonus("contact_explorer", explore_context(sim), seed=seed)
        policy = scripted_policy(sim)
        out: dict[str, list[np.ndarray]] = {}

        def put(key: str, value: torch.Tensor) -> None:
            out.setdefault(key, []).append(value.detach().double().numpy().copy())

        put("obs/privileged", res0.privileged)
        for _ in range(steps or STEPS[task]):
            action = policy()
            res = sim.step(action)
            put("action", action)
            put("obs/privileged", res.privileged)
            put("obs/proprio", res.proprio)
            put("reward", res.reward)
            for k, v in res.reward_terms.items():
                put(f"reward_terms/{k}", v)
            for k in ("success", "terminated", "truncated"):
                put(k, getattr(res, k))
            for k in EXPLORE_READS:
                put(f"explore/{k}", res.explore[k])
            reads = sim._obs["reads"]
            for k in CONTACT_READS:
                if k in reads:
                    put(f"reads/{k}", reads[k])
            done = res.terminated | res.truncated
            with torch.no_grad():
                r, terms = bonus.compute(res.explore, done, res.privileged, action)
            put("bonus/reward", r)
            for k, v in terms.items():
                put(f"bonus/{k}", v)
        return {k: np.stack(v) for k, v in out.items()}
    finally:
        sim.close()


# ContactExplorer's energy score sums kernel terms behind an occlusion mask, a step function
# of the finger's position: a float-level difference upstream (another host's SIMD path: on an
# AMD EPYC host everything else agrees to 1e-6 while one copy's score moves by 8.8e-4 relative
# at Box Push's step 22, on f02ec7f as on later commits) flips single points. A behaviour change
# moves it by far more.
TOLERANCES = {"bonus/energy_score": (5e-3, 1e-4)}


def compare(
    ref: dict[str, np.ndarray], new: dict[str, np.ndarray], rtol: float = 1e-4, atol: float = 1e-5
) -> list[str]:
    """Human-readable differences (empty when the trajectories agree); `TOLERANCES` widen
    the bounds of the outputs that are step functions of the state."""
    problems = []
    for k in sorted(set(ref) | set(new)):
        if k not in new or k not in ref:
            problems.append(f"{k}: only in the {'reference' if k in ref else 'new run'}")
            continue
        a, b = ref[k], new[k]
        if a.shape != b.shape:
            problems.append(f"{k}: shape {b.shape}, reference {a.shape}")
            continue
        rt, at = TOLERANCES.get(k, (rtol, atol))
        bad = ~np.isclose(b, a, rtol=rt, atol=at, equal_nan=True)
        if bad.any():
            t = int(np.argwhere(bad)[0][0])
            err = float(np.nanmax(np.abs(b - a)))
            problems.append(f"{k}: differs from step {t} on (max abs difference {err:.3g})")
    return problems


def replay_spin(spec: str, fixture: dict[str, np.ndarray]) -> tuple[float, bool]:
    """Replay recorded control steps of the retrieval object (`scripts/record_spin_fixture.py`:
    its mass, inertia, MuJoCo's integration state before the first step and each step's
    actuator targets) on a fresh model of task `spec`: the largest angular speed of the object
    (rad/s) and whether MuJoCo flagged a bad qpos, qvel or qacc on the way."""
    from pipeline.sim.tasks import make_task

    task = make_task(spec)
    m = task.model
    m.body_mass[task.target_body] = fixture["mass"]
    m.body_inertia[task.target_body] = fixture["inertia"]
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, fixture["states"][0], mujoco.mjtState.mjSTATE_INTEGRATION)
    dof = task.target_dof
    spin, flagged = 0.0, False
    for ctrl in fixture["ctrls"]:
        d.ctrl[:] = ctrl
        for _ in range(task.cfg.substeps):
            mujoco.mj_step(m, d)
            spin = max(spin, float(np.linalg.norm(d.qvel[dof + 3 : dof + 6])))
            flagged |= any(d.warning[w].number for w in _HEALTH_WARNINGS)
            if flagged or not np.isfinite(spin):
                return float("inf"), True
    return spin, flagged


def main() -> None:
    ap = argparse.ArgumentParser(description="Record the reference trajectories again.")
    ap.add_argument("--tasks", nargs="+", default=list(STEPS))
    ap.add_argument("--out", type=Path, default=DEFAULT_DIR)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for task in args.tasks:
        traj = record(task)
        path = args.out / f"{task}.npz"
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **{k: v.astype(np.float32) for k, v in traj.items()})
        tmp.replace(path)
        contact = traj["explore/keypoint_force"].max(axis=(0, 1))
        print(f"{task}: {len(traj['reward'])} steps, {len(traj)} arrays, peak keypoint force "
              f"{contact.max():.2f} N -> {path}")  # fmt: skip


if __name__ == "__main__":
    main()
