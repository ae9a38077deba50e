"""Learned hashing of states into discrete clusters (paper Sec. 3.3, after #Exploration).

An autoencoder maps a state to a code z in (0, 1)^D, trained with reconstruction plus the
binarisation regulariser of Eq. 1:
    L = ||s_hat - s||^2 + lambda / D * sum_i min((1 - z_i)^2, z_i^2).
The code is thresholded at 0.5 and projected by a fixed random matrix (SimHash) to H bits,
giving a cluster index s in [0, 2^H). Inputs are normalised with running statistics.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class StateHashConfig:
    """Autoencoder and SimHash settings."""

    bits: int | None = None  # H: at most 2^H clusters; None: the task's (paper default 5)
    binarize_weight: float = 1.0  # lambda of Eq. 1 (paper default 1.0)
    code_dim: int = 64  # D; the authors' code uses 256 (slower on a CPU, same idea)
    hidden: int = 128  # width of the two hidden layers each side (authors: 512)
    lr: float = 1e-3
    epochs: int = 1  # passes over the buffer at each update
    batch_size: int = 512
    # Most recent states kept for training (the authors' code trains on each new num_envs x 16
    # batch: 1024 states at N = 64).
    buffer_size: int = 1024
    # U(-a, a) added to the code before binarising in training (the authors' implementation
    # uses 0.3; the paper gives none).
    code_noise: float = 0.0
    # Floor of the input normaliser's std, as a fraction of the object's size (ContactExplorer
    # sets the absolute floor from its object). Without it a coordinate that hardly varies
    # (a box's height while it slides: 0.3 mm std on Box Push) is divided by its own jitter,
    # and a 1 mm settling of the box under a push moves the state to another cluster: fresh
    # counts for every contact, whatever the box's real state.
    min_std_fraction: float = 0.05

    def __post_init__(self) -> None:
        if self.bits is not None and not 1 <= self.bits <= 24:
            raise ValueError(f"bits must be in [1, 24], got {self.bits}")
        if self.min_std_fraction < 0:
            raise ValueError(f"min_std_fraction must be >= 0, got {self.min_std_fraction}")


class RunningNorm(nn.Module):
    """Running mean and variance (Chan's parallel update); normalises to zero mean, unit std.

    `min_std`: features are divided by at least this (their variation below it is noise)."""

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-4, min_std: float = 0.0):
        super().__init__()
        self.min_std = float(min_std)
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(eps, dtype=torch.float64))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Fold a batch (B, dim) into the statistics."""
        x = x.detach().double().reshape(-1, self.mean.shape[0])
        b = x.shape[0]
        if b == 0:
            return
        # Two passes (mean, then the centred squares): as exact in float64 as torch.var and
        # several times faster on a CPU (its column-wise var is a slow per-element Welford).
        m = x.mean(0)
        d = x - m
        v = (d * d).mean(0)
        total = self.count + b
        delta = m - self.mean
        self.mean += delta * b / total
        self.var = (self.var * self.count + v * b + delta**2 * self.count * b / total) / total
        self.count = total

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        std = torch.sqrt(self.var.to(x.dtype) + 1e-8)
        if self.min_std > 0:
            std = std.clamp_min(self.min_std)
        y = (x - self.mean.to(x.dtype)) / std
        return y.clamp(-self.clip, self.clip)


class StateHash(nn.Module):
    """Autoencoder + SimHash: states (B, in_dim) -> cluster ids (B,) in [0, 2^bits)."""

    def __init__(
        self, in_dim: int, cfg: StateHashConfig | None = None, seed: int = 0, min_std: float = 0.0
    ):
        """`min_std`: the input normaliser's std floor, in the states' units."""
        super().__init__()
        cfg = cfg or StateHashConfig()
        if cfg.bits is None:  # left open and not resolved by the caller: the paper's 5
            cfg = dataclasses.replace(cfg, bits=5)
        self.cfg = cfg
        h, d = cfg.hidden, cfg.code_dim
        self.norm = RunningNorm(in_dim, min_std=min_std)
        self.encoder = nn.Sequential(
            nn.Linear(in_dim, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, d)
        )
        self.decoder = nn.Sequential(
            nn.Linear(d, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, in_dim)
        )
        gen = torch.Generator().manual_seed(seed)
        # SimHash: a fixed Gaussian projection of the +-1 code; never trained.
        self.register_buffer("projection", torch.randn(cfg.bits, d, generator=gen))
        self.register_buffer("powers", 2 ** torch.arange(cfg.bits))
        self.register_buffer("buffer", torch.zeros(cfg.buffer_size, in_dim))
        self.register_buffer("buffer_len", torch.zeros((), dtype=torch.long))
        self.register_buffer("buffer_pos", torch.zeros((), dtype=torch.long))
        # States observed since the normaliser last took them in (folded in at `update`).
        self.register_buffer("buffer_new", torch.zeros((), dtype=torch.long))
        # fused: one kernel for the whole update (1 ms less per hash update on a CPU).
        self.optimizer = torch.optim.Adam(
            [*self.encoder.parameters(), *self.decoder.parameters()], lr=cfg.lr, fused=True
        )

    def code(self, states: torch.Tensor) -> torch.Tensor:
        """(B, D) code in (0, 1)."""
        return torch.sigmoid(self.encoder(self.norm(states)))

    @torch.no_grad()
    def hash(self, states: torch.Tensor) -> torch.Tensor:
        """(B,) cluster ids of states (B, in_dim)."""
        binary = (self.code(states) > 0.5).float() * 2.0 - 1.0
        bits = (binary @ self.projection.T) > 0
        return (bits.long() * self.powers).sum(-1)

    @torch.no_grad()
    def observe(self, states: torch.Tensor) -> None:
        """Remember states (B, in_dim) for the next `update` (ring buffer). The input
        normaliser takes them in at that update, not per step (cheaper; same statistics)."""
        states = states.detach().float()
        n, size = states.shape[0], self.buffer.shape[0]
        # More states than the buffer holds: only the newest `size` would survive anyway.
        skip = max(0, n - size)
        idx = (self.buffer_pos + skip + torch.arange(n - skip)) % size
        self.buffer[idx] = states[skip:]
        self.buffer_pos.copy_((self.buffer_pos + n) % size)
        self.buffer_len.copy_(torch.clamp(self.buffer_len + n, max=size))
        self.buffer_new.copy_(torch.clamp(self.buffer_new + n, max=size))

    @torch.no_grad()
    def fold_new_states(self) -> None:
        """Update the input normaliser with the states observed since the last call."""
        new, size = int(self.buffer_new), self.buffer.shape[0]
        if new:
            idx = (self.buffer_pos - new + torch.arange(new)) % size
            self.norm.update(self.buffer[idx])
            self.buffer_new.zero_()

    def loss(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Eq. 1: (total, reconstruction, binarisation) on a batch of raw states."""
        x = self.norm(states)
        z = torch.sigmoid(self.encoder(x))
        if self.cfg.code_noise > 0 and self.training:
            z_dec = z + (torch.rand_like(z) * 2 - 1) * self.cfg.code_noise
        else:
            z_dec = z
        recon = ((self.decoder(z_dec) - x) ** 2).sum(-1).mean()
        binar = torch.minimum((1 - z) ** 2, z**2).sum(-1).mean() / z.shape[-1]
        return recon + self.cfg.binarize_weight * binar, recon, binar

    def update(self, generator: torch.Generator | None = None) -> dict[str, float]:
        """Train the autoencoder on the buffered states; returns the mean losses."""
        self.fold_new_states()
        n = int(self.buffer_len)
        if n < 2:
            return {}
        data = self.buffer[:n]
        totals = {"loss": 0.0, "recon": 0.0, "binarize": 0.0}
        steps = 0
        for _ in range(self.cfg.epochs):
            perm = torch.randperm(n, generator=generator)
            for start in range(0, n, self.cfg.batch_size):
                batch = data[perm[start : start + self.cfg.batch_size]]
                loss, recon, binar = self.loss(batch)
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                totals["loss"] += float(loss.detach())
                totals["recon"] += float(recon.detach())
                totals["binarize"] += float(binar.detach())
                steps += 1
        return {k: v / steps for k, v in totals.items()}
