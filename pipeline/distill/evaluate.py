"""Closed-loop evaluation of teacher and student on the same seeded episodes in simulation.

Both run on copies reset from the same seeds with domain randomisation on; the teacher reads
the privileged state, the student the fused masked point cloud of the simulated rig (depth
noise, edge dropout and extrinsic jitter on) through the same perception code as the real
rig, plus proprioception, with its two-step history.
"""

from __future__ import annotations

from pathlib import Path

import torch

from pipeline.distill.collect import RigObserver
from pipeline.distill.student import ObservationHistory, Student


def _first_episode_success(sim, act, progress_label: str | None = None) -> torch.Tensor:
    """(N,) success of each copy's first episode under `act(result) -> actions (N, A)`."""
    res = sim.reset()
    n = sim.num_envs
    finished = torch.zeros(n, dtype=torch.bool)
    success = torch.zeros(n, dtype=torch.bool)
    for _ in range(sim.cfg.episode_steps + 1):
        res = sim.step(act(res))
        success |= res.success & ~finished
        finished |= res.terminated | res.truncated
        if finished.all():
            break
    return success


@torch.no_grad()
def evaluate_closed_loop(
    task: str,
    teacher_path: Path | None,
    student: Student,
    episodes: int = 16,
    num_envs: int = 8,
    seed: int = 10_000,
    threads: int = 2,
    progress: bool = True,
) -> dict:
    """Success rates of teacher and student over `episodes` seeded episodes, and their ratio."""
    import numpy as np

    from pipeline.sim.batch import BatchedSim
    from pipeline.teacher.train import load_teacher

    teacher = None
    if teacher_path is not None and Path(teacher_path).is_file():
        teacher, _ = load_teacher(Path(teacher_path), task)
    t_ok, s_ok = [], []
    rounds = -(-episodes // num_envs)
    for r in range(rounds):
        n = min(num_envs, episodes - r * num_envs)
        round_seed = seed + 7_919 * r
        if teacher is not None:
            with BatchedSim(
                task, n, seed=round_seed, threads=threads, domain_randomization=True
            ) as sim:
                t_ok.append(
                    _first_episode_success(sim, lambda res: teacher.act(res.privileged, True))
                )
        with BatchedSim(
            task, n, seed=round_seed, threads=threads, domain_randomization=True
        ) as sim:
            observers = [
                RigObserver(sim.models[i], True, np.random.default_rng([round_seed, i]))
                for i in range(n)
            ]
            hist = [ObservationHistory(student.cfg.history) for _ in range(n)]

            def act(res, sim=sim, observers=observers, hist=hist):
                pts, qs = [], []
                for i in range(len(observers)):
                    if int(sim.steps[i]) == 0:  # a fresh episode
                        hist[i].reset()
                    p, q = hist[i].push(
                        observers[i](sim.models[i], sim.datas[i], 0.0), res.proprio[i]
                    )
                    pts.append(p)
                    qs.append(q)
                return student.act(torch.stack(pts), torch.stack(qs))

            s_ok.append(_first_episode_success(sim, act))
    s_rate = float(torch.cat(s_ok).float().mean())
    t_rate = float(torch.cat(t_ok).float().mean()) if t_ok else None
    return {
        "episodes": episodes,
        "teacher": str(teacher_path) if teacher is not None else None,
        "teacher_success": t_rate if t_rate is not None else float("nan"),
        "student_success": s_rate,
        "ratio": (s_rate / t_rate) if t_rate else None,
    }
