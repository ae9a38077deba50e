"""`pipeline distill`: behaviour cloning of the PointNet student on a collected dataset.

Opens the LeRobot dataset with LeRobot's loader and holds its columns in memory
(`dataset.FrameArrays`: LeRobot's two-step history gathered by index, 1000x cheaper than its
per-frame queries), splits train / validation by episode, augments point clouds (jitter,
point drop, a small rigid perturbation standing in for extrinsic error), trains with an L1
loss on normalised actions, and writes under <out> (default data/students/<task>/):
    student.safetensors   the best student by validation loss (weights, normalisation, config)
    last.safetensors      the latest epoch with its optimiser (for --resume)
    metrics.jsonl         per-epoch losses (and the closed-loop evaluation)
    loss_curve.png        train and validation loss
Then it evaluates teacher and student closed-loop in simulation (see `evaluate.py`).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.config import check_finite, check_range, output_folder, task_folder
from pipeline.distill.dataset import STATE_FILE, DatasetError, FrameArrays, load_dataset
from pipeline.distill.student import Student, StudentConfig, load_student, save_student
from pipeline.interrupt import Interrupted, StopRequests, resume_command
from pipeline.teacher.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_optimizer,
    load_state,
    optimizer_tensors,
    save_checkpoint,
    state_tensors,
)


@dataclass(frozen=True)
class DistillConfig:
    """Train the point-cloud student by behaviour cloning, then evaluate it closed-loop."""

    dataset: Path | None = None  # LeRobot dataset root; default: the newest under data/datasets
    out: Path | None = None  # default: data/students/<task>
    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.1  # of the episodes (at least one)
    max_batches_per_epoch: int = 0  # 0: the whole training split each epoch
    seed: int = 0
    jitter: float = 0.002  # m, Gaussian noise on every point
    drop: float = 0.1  # up to this fraction of points replaced by copies of others
    rigid_deg: float = 2.0  # random rotation about z (deg) and ...
    rigid_m: float = 0.01  # ... translation (m) of the whole cloud, per sample
    eval_episodes: int = 16  # closed-loop episodes for teacher and student (0: skip)
    eval_envs: int = 8
    eval_only: bool = False  # evaluate --student (default: the one in --out) without training
    student: Path | None = None
    teacher: Path | None = None  # default: the teacher the dataset was collected with
    resume: bool = False
    dagger_rounds: int = 0  # after BC: the student acts, the teacher labels, retrain on both
    dagger_episodes: int = 16  # student episodes per DAgger round
    dagger_epochs: int = 3  # fine-tuning epochs per round
    threads: int = 2
    progress: bool = True

    def __post_init__(self) -> None:
        check_finite(self)
        check_range("epochs", self.epochs, 1, 100_000)
        check_range("batch-size", self.batch_size, 1, 65_536)
        check_range("lr", self.lr, 1e-12, 1.0)
        check_range("weight-decay", self.weight_decay, 0)
        check_range("val-fraction", self.val_fraction, 1e-6, 0.5)
        check_range("max-batches-per-epoch", self.max_batches_per_epoch, 0)
        check_range("jitter", self.jitter, 0, 0.1)
        check_range("drop", self.drop, 0, 0.9)
        check_range("rigid-deg", self.rigid_deg, 0, 180)
        check_range("rigid-m", self.rigid_m, 0, 1)
        check_range("eval-episodes", self.eval_episodes, 0, 100_000)
        check_range("eval-envs", self.eval_envs, 1, 256)
        check_range("dagger-rounds", self.dagger_rounds, 0, 100)
        check_range("dagger-episodes", self.dagger_episodes, 1, 100_000)
        check_range("dagger-epochs", self.dagger_epochs, 1, 100_000)
        check_range("threads", self.threads, 1, 256)


def latest_dataset(root: Path = Path("data/datasets")) -> Path:
    found = [p.parent.parent for p in Path(root).glob("*/meta/info.json")]
    if not found:
        raise DatasetError(f"no dataset under {root}; collect one with `pipeline collect`")
    return max(found, key=lambda p: (p / "meta" / "info.json").stat().st_mtime)


def dataset_task(root: Path) -> tuple[str, str | None]:
    """(task, teacher path) recorded by `pipeline collect`."""
    state = Path(root) / STATE_FILE
    if not state.is_file():
        raise DatasetError(f"{root} was not written by `pipeline collect` (no {STATE_FILE})")
    s = json.loads(state.read_text())
    return s["task"], s.get("teacher")


def check_features(ds, cfg: StudentConfig) -> None:
    """Refuse a dataset whose frames do not fit the student, naming the mismatch."""
    want = {
        "observation.point_cloud": (cfg.num_points, 4),
        "observation.state": (cfg.proprio_dim,),
        "action": (cfg.action_dim,),
    }
    feats = ds.meta.features
    for key, shape in want.items():
        if key not in feats:
            raise DatasetError(f"dataset {ds.root} has no {key!r} feature")
        got = tuple(feats[key]["shape"])
        if got != shape:
            raise DatasetError(
                f"dataset {ds.root}: {key} has shape {got}, the student expects {shape}"
            )


def normalization(ds) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """xyz, proprio and action statistics from the dataset's own stats (mask excluded)."""
    st = ds.meta.stats

    def ms(key, sl=slice(None)):
        mean = torch.as_tensor(np.asarray(st[key]["mean"]), dtype=torch.float32).reshape(-1)[sl]
        std = torch.as_tensor(np.asarray(st[key]["std"]), dtype=torch.float32).reshape(-1)[sl]
        return mean, std

    return {
        "xyz": ms("observation.point_cloud", slice(0, 3)),
        "proprio": ms("observation.state"),
        "action": ms("action"),
    }


def augment(points: torch.Tensor, cfg: DistillConfig, gen: torch.Generator) -> torch.Tensor:
    """(B, H, P, 4) -> augmented copy; the same rigid motion for all frames of a sample."""
    b, h, p, _ = points.shape
    out = points.clone()
    xyz = out[..., :3]
    # Small rigid perturbation about the cloud's centre: extrinsic calibration error.
    ang = (torch.rand(b, generator=gen) * 2 - 1) * math.radians(cfg.rigid_deg)
    c, s = torch.cos(ang), torch.sin(ang)
    rot = torch.zeros(b, 3, 3)
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1
    shift = (torch.rand(b, 1, 1, 3, generator=gen) * 2 - 1) * cfg.rigid_m
    centre = xyz.mean(dim=(1, 2), keepdim=True)
    xyz = torch.einsum("bij,bhpj->bhpi", rot, xyz - centre) + centre + shift
    xyz = xyz + torch.randn(xyz.shape, generator=gen) * cfg.jitter
    out[..., :3] = xyz
    # Point drop: a random fraction of points becomes copies of random kept points.
    if cfg.drop > 0:
        frac = torch.rand(b, 1, 1, generator=gen) * cfg.drop
        dropped = torch.rand(b, h, p, generator=gen) < frac
        src = torch.randint(0, p, (b, h, p), generator=gen)
        copies = out.gather(2, src[..., None].expand(b, h, p, 4))
        out = torch.where(dropped[..., None], copies, out)
    return out


_OBS = ("observation.point_cloud", "observation.state")


def _batches(frames: FrameArrays, pairs: np.ndarray, batch_size: int):
    """Stacked (points (B, H, P, 4), proprio (B, H, J), action (B, A)) from the in-memory
    frames; pairs (K, 2) name (source dataset, frame index)."""
    rows = frames.index(pairs[:, 0], pairs[:, 1])
    for i in range(0, len(rows), batch_size):
        b = frames.batch(rows[i : i + batch_size])
        yield (
            b["observation.point_cloud"].float(),
            b["observation.state"].float(),
            b["action"].float(),
        )


def _plot(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ep = [r["epoch"] for r in records if "train_l1" in r]
    ax.plot(ep, [r["train_l1"] for r in records if "train_l1" in r], "o-", label="train")
    ax.plot(ep, [r["val_l1"] for r in records if "train_l1" in r], "o-", label="validation")
    ax.set(xlabel="epoch", ylabel="L1 (normalised actions)", yscale="log", title="student BC")
    ax.legend()
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


def train_student(
    cfg: DistillConfig, extra: tuple[Path, ...] = (), start_from: Student | None = None
) -> dict[str, Any]:
    """Fit the student; returns the summary (losses, paths).

    `extra` datasets (DAgger's teacher-labelled student rollouts) join the training split
    whole; validation stays on the collected dataset's held-out episodes. `start_from`
    fine-tunes a student (and its normalisation) instead of starting afresh.
    """
    root = Path(cfg.dataset) if cfg.dataset is not None else latest_dataset()
    task, _ = dataset_task(root)
    out = Path(cfg.out) if cfg.out is not None else Path("data/students") / task_folder(task)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(max(1, cfg.threads))
    plain = load_dataset(root)
    # The student's sizes are the task's: its action (22 on the arm-and-hand tasks, 16 on the
    # hand-only ones) and the robot's joint positions (what the rig reports: 23).
    from pipeline.sim.tasks import make_task

    spec_task = make_task(task)
    student_cfg = StudentConfig(
        proprio_dim=spec_task.proprio_dim,
        action_dim=spec_task.action_dim,
    )
    check_features(plain, student_cfg)
    n_ep = plain.num_episodes
    if n_ep < 2:
        raise DatasetError(f"{root} holds {n_ep} episode(s); train/validation need at least 2")
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(n_ep)
    n_val = max(1, round(cfg.val_fraction * n_ep))
    val_eps, train_eps = sorted(order[:n_val].tolist()), sorted(order[n_val:].tolist())
    ep_index = np.asarray(plain.hf_dataset["episode_index"]).reshape(-1)
    train_idx = np.flatnonzero(np.isin(ep_index, train_eps))
    val_idx = np.flatnonzero(np.isin(ep_index, val_eps))
    sources = [plain] + [load_dataset(x) for x in extra]  # history: FrameArrays gathers it
    for x in sources[1:]:
        check_features(x, student_cfg)
    frames = FrameArrays(sources, (*_OBS, "action"), student_cfg.history, history_keys=_OBS)
    train_pairs = np.concatenate(
        [np.stack([np.zeros_like(train_idx), train_idx], 1)]
        + [
            np.stack([np.full(len(x), k + 1), np.arange(len(x))], 1)
            for k, x in enumerate(sources[1:])
        ]
    )
    val_pairs = np.stack([np.zeros_like(val_idx), val_idx], 1)
    model = Student(student_cfg)
    model.set_normalization(normalization(plain))
    if start_from is not None:
        model.load_state_dict(start_from.state_dict())
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start_epoch, best, records = 0, math.inf, []
    last = out / "last.safetensors"
    if start_from is not None:
        pass  # a DAgger round continues the run in the same folder
    elif cfg.resume:
        tensors, meta = load_checkpoint(last)
        load_state(model, tensors, "student")
        load_optimizer(opt, tensors, meta["opt"], "opt")
        start_epoch, best = int(meta["epoch"]), float(meta["best"])
        records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
        records = [r for r in records if r.get("epoch", 0) <= start_epoch]
    elif last.exists():
        raise FileExistsError(f"{out} already holds a student; pass --resume or another --out")
    gen = torch.Generator().manual_seed(cfg.seed)
    steps_per_epoch = math.ceil(len(train_pairs) / cfg.batch_size)
    if cfg.max_batches_per_epoch:
        steps_per_epoch = min(steps_per_epoch, cfg.max_batches_per_epoch)
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs * steps_per_epoch, initial=start_epoch * steps_per_epoch,
                   unit="batch", dynamic_ncols=True)  # fmt: skip
    t0, samples = time.perf_counter(), 0
    stop = StopRequests()
    try:
        stop.__enter__()
        for epoch in range(start_epoch, cfg.epochs):
            if stop.signum is not None:  # Ctrl-C / SIGTERM: the last epoch is saved
                done = f"epoch {epoch}" if epoch else "no epoch yet"
                raise Interrupted(
                    stop.signum,
                    f"{stop.name}: stopped after {done} ({last}); resume with: {resume_command()}",
                )
            model.train()
            perm = train_pairs[rng.permutation(len(train_pairs))][
                : steps_per_epoch * cfg.batch_size
            ]
            tl, tn = 0.0, 0
            for pts, q, act in _batches(frames, perm, cfg.batch_size):
                target = (act - model.action_mean) / model.action_std
                loss = (model(augment(pts, cfg, gen), q) - target).abs().mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                tl += float(loss.detach()) * len(act)
                tn += len(act)
                samples += len(act)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(
                        epoch=epoch + 1, train_l1=f"{tl / tn:.4f}", val_l1=f"{best:.4f}"
                    )
            model.eval()
            vl, vn = 0.0, 0
            with torch.no_grad():
                for pts, q, act in _batches(frames, val_pairs, cfg.batch_size):
                    target = (act - model.action_mean) / model.action_std
                    vl += float((model(pts, q) - target).abs().mean()) * len(act)
                    vn += len(act)
            rec = {"epoch": epoch + 1, "train_l1": tl / tn, "val_l1": vl / vn}
            records.append(rec)
            meta = {"task": task, "dataset": str(root), "epoch": epoch + 1, "val_l1": rec["val_l1"]}
            if rec["val_l1"] < best:
                best = rec["val_l1"]
                save_student(out / "student.safetensors", model, meta)
            t, om = optimizer_tensors(opt, "opt")
            save_checkpoint(last, state_tensors(model, "student") | t,
                            {**meta, "opt": om, "best": best,
                             "config": vars(student_cfg) | {}})  # fmt: skip
            (out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
            if (epoch + 1) % max(1, cfg.epochs // 10) == 0 or epoch + 1 == cfg.epochs:
                _plot(records, out / "loss_curve.png")
            if bar is not None:
                bar.set_postfix(
                    epoch=epoch + 1, train_l1=f"{rec['train_l1']:.4f}", val_l1=f"{best:.4f}"
                )
    finally:
        stop.__exit__()
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    return {
        "task": task,
        "dataset": str(root),
        "out": str(out),
        "train_episodes": len(train_eps),
        "val_episodes": len(val_eps),
        "best_val_l1": best,
        "first": records[0] if records else None,
        "last": records[-1] if records else None,
        "samples_per_s": samples / max(wall, 1e-9),
    }


def run_distill(cfg: DistillConfig) -> dict[str, Any]:
    """Train (unless --eval-only), evaluate closed-loop, print the summary and paths."""
    if cfg.eval_only and cfg.dataset is None and cfg.student is not None:
        # Evaluating a given student needs no dataset: its task is in its checkpoint.
        if cfg.teacher is None:
            raise ValueError("--eval-only --student without --dataset needs --teacher PATH")
        _, meta = load_student(Path(cfg.student))
        task = str(meta["task"])
        out = Path(cfg.out) if cfg.out is not None else Path("data/students") / task_folder(task)
        with output_folder(out):
            return _distill(cfg, Path(str(meta.get("dataset", ""))), task, cfg.teacher, out)
    root = Path(cfg.dataset) if cfg.dataset is not None else latest_dataset()
    task, teacher = dataset_task(root)
    out = Path(cfg.out) if cfg.out is not None else Path("data/students") / task_folder(task)
    load_dataset(root)  # a missing, empty or corrupt dataset fails here, before any folder
    with output_folder(out):  # checked writable before any work; removed again if left empty
        return _distill(cfg, root, task, teacher, out)


def _distill(cfg: DistillConfig, root: Path, task: str, teacher: str | None, out: Path):
    from pipeline.distill.evaluate import evaluate_closed_loop

    summary: dict[str, Any] = {"task": task, "dataset": str(root)}
    if not cfg.eval_only:
        summary |= train_student(
            cfg if cfg.dataset else DistillConfig(**{**vars(cfg), "dataset": root})
        )
        first, last = summary["first"]["val_l1"], summary["best_val_l1"]
        speed = summary["samples_per_s"]
        print(
            f"distill {task}: val L1 {first:.4f} -> {last:.4f} (best) over "
            f"{summary['last']['epoch']} epochs, "
            + (f"{speed:.0f} samples/s" if speed > 0 else "all trained before (resumed)")
        )
    student_path = Path(cfg.student) if cfg.student is not None else out / "student.safetensors"
    if cfg.dagger_rounds and not cfg.eval_only:
        from pipeline.distill.evaluate import dagger_round

        teacher_path = Path(cfg.teacher) if cfg.teacher is not None else Path(teacher or "")
        extra: list[Path] = []
        for r in range(cfg.dagger_rounds):
            student, _ = load_student(student_path)
            root_r = out / "dagger" / f"round{r + 1}"
            info = dagger_round(
                task, teacher_path, student, root_r, episodes=cfg.dagger_episodes,
                num_envs=cfg.eval_envs, seed=20_000 + 101 * r + cfg.seed, threads=cfg.threads,
            )  # fmt: skip
            extra.append(root_r)
            ft = DistillConfig(**{**vars(cfg), "dataset": root, "epochs": cfg.dagger_epochs})
            fit = train_student(ft, extra=tuple(extra), start_from=student)
            summary.setdefault("dagger", []).append({**info, "best_val_l1": fit["best_val_l1"]})
            print(
                f"DAgger round {r + 1}: student succeeded in {100 * info['student_success']:.0f}% "
                f"of {info['episodes']} episodes while the teacher labelled {info['frames']} "
                f"frames; retrained, val L1 {fit['best_val_l1']:.4f}"
            )
    if not student_path.is_file():
        raise CheckpointError(f"no student at {student_path}; train one first (drop --eval-only)")
    if cfg.eval_episodes > 0:
        student, _ = load_student(student_path)
        teacher_path = Path(cfg.teacher) if cfg.teacher is not None else Path(teacher or "")
        ev = evaluate_closed_loop(
            task, teacher_path, student, episodes=cfg.eval_episodes, num_envs=cfg.eval_envs,
            seed=10_000 + cfg.seed, threads=cfg.threads, progress=cfg.progress,
        )  # fmt: skip
        summary |= ev
        ratio = "n/a" if ev["ratio"] is None else f"{100 * ev['ratio']:.0f}%"
        t_sr, s_sr = 100 * ev["teacher_success"], 100 * ev["student_success"]
        print(
            f"closed loop on {ev['episodes']} seeded episodes: teacher {t_sr:.0f}%, "
            f"student {s_sr:.0f}% (student/teacher {ratio})"
        )
        (out / "eval.json").write_text(json.dumps(ev, indent=2))
    print(f"  student   {student_path}")
    print(f"  curves    {out / 'loss_curve.png'}  metrics {out / 'metrics.jsonl'}")
    return summary
