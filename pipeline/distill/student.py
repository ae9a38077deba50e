"""The student policy (paper appendix C): PointNet over the fused masked point cloud plus
proprioception, with a two-step observation history, predicting the teacher's action.

Shapes: B batch, H history frames (oldest first), P points, J joint positions, A actions.
The normalisation statistics (from the training dataset) live in the module as buffers, so a
checkpoint is self-contained: raw observations in, actions in [-1, 1] out.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pipeline.config import task_folder
from pipeline.teacher.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_state,
    save_checkpoint,
    state_tensors,
)


@dataclass(frozen=True)
class StudentConfig:
    """Network sizes (the defaults follow the paper's student)."""

    num_points: int = 1024
    history: int = 2
    proprio_dim: int = 23  # 7 arm + 16 hand joint positions
    action_dim: int = 22  # 6 end-effector deltas + 16 hand joint deltas
    point_features: tuple[int, ...] = (64, 128, 256)  # shared per-point MLP widths
    head: tuple[int, ...] = (256, 256)


class PointNetEncoder(nn.Module):
    """(B, P, 4) points -> (B, D): a shared per-point MLP, then a max over points, so the
    output does not depend on the points' order."""

    def __init__(self, widths: tuple[int, ...], in_dim: int = 4):
        super().__init__()
        layers: list[nn.Module] = []
        for a, b in zip((in_dim, *widths[:-1]), widths, strict=True):
            layers += [nn.Linear(a, b), nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.out_dim = widths[-1]

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.mlp(points).amax(dim=-2)


class Student(nn.Module):
    """PointNet student; `forward` gives normalised actions, `act` actions in [-1, 1]."""

    def __init__(self, cfg: StudentConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or StudentConfig()
        self.encoder = PointNetEncoder(cfg.point_features)
        width = cfg.history * (self.encoder.out_dim + cfg.proprio_dim)
        layers: list[nn.Module] = []
        for h in cfg.head:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, cfg.action_dim))
        self.head = nn.Sequential(*layers)
        # Normalisation: xyz per channel (the mask channel stays 0/1), proprio, actions.
        for name, dim in (("xyz", 3), ("proprio", cfg.proprio_dim), ("action", cfg.action_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))

    def set_normalization(self, stats: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> None:
        """stats: name -> (mean, std) for 'xyz', 'proprio' and 'action'."""
        for name, (mean, std) in stats.items():
            getattr(self, f"{name}_mean").copy_(torch.as_tensor(mean, dtype=torch.float32))
            getattr(self, f"{name}_std").copy_(
                torch.as_tensor(std, dtype=torch.float32).clamp(min=1e-3)
            )

    def check_shapes(self, points: torch.Tensor, proprio: torch.Tensor) -> None:
        c = self.cfg
        want_p, want_j = (c.history, c.num_points, 4), (c.history, c.proprio_dim)
        if tuple(points.shape[-3:]) != want_p or tuple(proprio.shape[-2:]) != want_j:
            raise ValueError(
                f"student expects point clouds (..., {want_p}) and proprio (..., {want_j}); "
                f"got {tuple(points.shape)} and {tuple(proprio.shape)}"
            )

    def forward(self, points: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """points (B, H, P, 4) and proprio (B, H, J), raw -> (B, A) normalised actions."""
        self.check_shapes(points, proprio)
        return self.decide(self.encode(points), proprio)

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        """Raw clouds (..., P, 4) -> their PointNet features (..., D); one per frame, so a
        frame's features can be kept for the next step's history."""
        xyz = (points[..., :3] - self.xyz_mean) / self.xyz_std
        return self.encoder(torch.cat([xyz, points[..., 3:]], dim=-1))

    def decide(self, features: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Features (B, H, D) and raw proprio (B, H, J) -> (B, A) normalised actions."""
        q = (proprio - self.proprio_mean) / self.proprio_std
        return self.head(torch.cat([features, q], dim=-1).flatten(1))

    def denormalize(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.action_std + self.action_mean

    @torch.no_grad()
    def act(self, points: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Actions in [-1, 1]: (B, A) for batched inputs, (A,) for one observation."""
        single = points.dim() == 3
        if single:
            points, proprio = points[None], proprio[None]
        out = self.denormalize(self(points, proprio)).clamp(-1.0, 1.0)
        return out[0] if single else out

    @torch.no_grad()
    def act_from_features(self, features: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """(A,) action in [-1, 1] from one observation's (H, D) features and (H, J) proprio."""
        return self.denormalize(self.decide(features[None], proprio[None]))[0].clamp(-1.0, 1.0)


def save_student(path: Path, model: Student, meta: dict[str, Any]) -> None:
    """Weights, normalisation and config in one safetensors file (atomic)."""
    info = {"config": dataclasses.asdict(model.cfg), **meta}
    save_checkpoint(path, state_tensors(model, "student"), info)


def load_student(path: Path) -> tuple[Student, dict[str, Any]]:
    """(Student in eval mode, metadata), or a CheckpointError naming what is wrong."""
    tensors, meta = load_checkpoint(path)
    if "config" not in meta:
        raise CheckpointError(f"{path} is not a student checkpoint (no config in it)")
    cfg = meta["config"]
    cfg = StudentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
    model = Student(cfg)
    load_state(model, tensors, "student")
    return model.eval(), meta


def latest_student(task: str, root: Path = Path("data/students")) -> Path:
    """The newest student checkpoint of `task` under `root`."""
    runs = Path(root).glob(f"{task_folder(task)}/**/student.safetensors")
    found = sorted(runs, key=lambda p: p.stat().st_mtime)
    if not found:
        raise CheckpointError(
            f"no student for {task!r} under {root}; train one with `pipeline distill` or pass "
            "--student PATH"
        )
    return found[-1]


class ObservationHistory:
    """The last `history` (point cloud, proprio) frames, oldest first, for one robot.

    At an episode's start the first frame fills the whole history, as LeRobot's
    `delta_timestamps` loader pads (it repeats the episode's first frame).
    """

    def __init__(self, history: int = 2):
        self.history = history
        self.points: list[torch.Tensor] = []
        self.proprio: list[torch.Tensor] = []

    def reset(self) -> None:
        self.points.clear()
        self.proprio.clear()

    def push(self, points, proprio) -> tuple[torch.Tensor, torch.Tensor]:
        """Add a frame ((P, 4), (J,)); returns the stacked history ((H, P, 4), (H, J))."""
        p = torch.as_tensor(points, dtype=torch.float32)
        q = torch.as_tensor(proprio, dtype=torch.float32)
        if not self.points:
            self.points = [p] * self.history
            self.proprio = [q] * self.history
        else:
            self.points = [*self.points[1:], p]
            self.proprio = [*self.proprio[1:], q]
        return torch.stack(self.points), torch.stack(self.proprio)
