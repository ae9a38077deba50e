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


@torch.no_grad()
def dagger_round(
    task: str,
    teacher_path: Path,
    student: Student,
    root: Path,
    episodes: int = 16,
    num_envs: int = 8,
    seed: int = 20_000,
    threads: int = 2,
) -> dict:
    """One DAgger round: the student acts (perception path, noise on, DR on), the teacher
    labels every visited state with its action; all episodes are written, successful or not,
    to a LeRobot dataset at `root` (the same frames as `pipeline collect` writes)."""
    import numpy as np

    from pipeline.distill.dataset import DatasetSpec, EpisodeWriter
    from pipeline.sim.batch import BatchedSim
    from pipeline.teacher.train import load_teacher

    teacher, _ = load_teacher(Path(teacher_path), task)
    writer = None
    ok, frames = [], 0
    for r in range(-(-episodes // num_envs)):
        n = min(num_envs, episodes - r * num_envs)
        with BatchedSim(
            task, n, seed=seed + 7_919 * r, threads=threads, domain_randomization=True
        ) as sim:
            res = sim.reset()
            if writer is None:
                m0 = sim.models[0]
                spec = DatasetSpec(
                    1024, res.proprio.shape[1], sim.task.privileged_dim, sim.task.action_dim,
                    m0.nq, m0.nv,
                )  # fmt: skip
                writer = EpisodeWriter(
                    root, f"local/{root.name}", spec, int(sim.cfg.control_hz), task=task,
                    meta={"task": task, "teacher": str(teacher_path), "dagger": True},
                )  # fmt: skip
            observers = [
                RigObserver(sim.models[i], True, np.random.default_rng([seed, r, i]))
                for i in range(n)
            ]
            hist = [ObservationHistory(student.cfg.history) for _ in range(n)]
            buf = [{k: [] for k in ("pc", "q", "priv", "label", "qpos", "qvel")} for _ in range(n)]
            finished = torch.zeros(n, dtype=torch.bool)
            for _ in range(sim.cfg.episode_steps + 1):
                label = teacher.act(res.privileged, True)
                pts, qs = [], []
                for i in range(n):
                    pc = observers[i](sim.models[i], sim.datas[i], 0.0)
                    p, q = hist[i].push(pc, res.proprio[i])
                    pts.append(p)
                    qs.append(q)
                    if not finished[i]:
                        b = buf[i]
                        b["pc"].append(pc)
                        b["q"].append(res.proprio[i].numpy())
                        b["priv"].append(res.privileged[i].numpy())
                        b["label"].append(label[i].numpy())
                        b["qpos"].append(sim.datas[i].qpos.copy())
                        b["qvel"].append(sim.datas[i].qvel.copy())
                res = sim.step(student.act(torch.stack(pts), torch.stack(qs)))
                for i in np.flatnonzero(((res.terminated | res.truncated) & ~finished).numpy()):
                    finished[i] = True
                    ok.append(bool(res.success[i]))
                    b = buf[i]
                    t = len(b["label"])
                    writer.add_episode(
                        {
                            "observation.point_cloud": np.stack(b["pc"]).astype(np.float32),
                            "observation.state": np.stack(b["q"]).astype(np.float32),
                            "observation.privileged": np.stack(b["priv"]).astype(np.float32),
                            "action": np.stack(b["label"]).astype(np.float32),
                            "episode_success": np.full((t, 1), ok[-1]),
                            "sim.qpos": np.stack(b["qpos"]).astype(np.float32),
                            "sim.qvel": np.stack(b["qvel"]).astype(np.float32),
                        }
                    )
                    frames += t
                if finished.all():
                    break
    writer.flush()
    return {"episodes": len(ok), "student_success": float(np.mean(ok)), "frames": frames}
