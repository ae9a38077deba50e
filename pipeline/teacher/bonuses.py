"""Exploration bonuses behind one interface: ContactExplorer, its ablations and the baselines.

Every bonus is a `Bonus` (a torch Module: its counters, networks and normalisers are buffers
or parameters, so they are saved with the checkpoint) with:
    compute(explore, done, obs, action) -> (reward (N,), terms)       # one step
    compute_rollout(explores, dones, obs, actions) -> ((T, N), terms)  # a rollout, batched
    update() -> dict[str, float]                                       # once per PPO iteration
The runner calls `compute_rollout` once per rollout (rewards are only needed for the update).
Each owns its optimiser. `obs` is the privileged observation the action was taken from.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import torch
from torch import nn

from pipeline.teacher.explorer import (
    Bonus,
    ContactExplorer,
    ContactExplorerConfig,
    ExploreContext,
)
from pipeline.teacher.state_hash import RunningNorm, StateHash, StateHashConfig


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class NoBonus(Bonus):
    """TR: task reward only."""

    name = "tr"

    def compute(self, explore, done, obs, action):
        return torch.zeros(done.shape[0]), {}

    def compute_rollout(self, explores, dones, obs=None, actions=None):
        return torch.zeros(dones.shape), {}

    def update(self) -> dict[str, float]:
        return {}


@dataclass(frozen=True)
class LHCCConfig:
    """Counts over learned hash codes of the privileged state (#Exploration)."""

    scale: float = 1.0  # bonus = scale / sqrt(n(phi(s)))
    hash: StateHashConfig = field(default_factory=lambda: StateHashConfig(bits=16))


class LHCC(Bonus):
    """LHCC baseline: SimHash of an autoencoder code of the whole state, count-based bonus."""

    name = "lhcc"

    def __init__(self, ctx: ExploreContext, cfg: LHCCConfig | None = None, seed: int = 0):
        super().__init__()
        self.cfg = cfg or LHCCConfig()
        self.hash = StateHash(ctx.privileged_dim, self.cfg.hash, seed=seed)
        self.register_buffer("counts", torch.zeros(2**self.cfg.hash.bits, dtype=torch.float64))

    def compute(self, explore, done, obs, action):
        codes = self.hash.hash(obs)
        self.hash.observe(obs)
        self.counts.index_put_((codes,), torch.ones_like(codes, dtype=torch.float64), True)
        bonus = self.cfg.scale * torch.rsqrt(self.counts[codes]).float()
        return bonus, {"lhcc_bonus": bonus}

    def update(self) -> dict[str, float]:
        out = {f"hash_{k}": v for k, v in self.hash.update().items()}
        out["codes_in_use"] = float((self.counts > 0).sum())
        return out


@dataclass(frozen=True)
class PredictionBonusConfig:
    """A bonus from the error of a learned predictor (HaC, RND-Dist)."""

    scale: float = 1.0
    hidden: int = 128
    lr: float = 1e-3
    epochs: int = 2
    batch_size: int = 256
    buffer_size: int = 8192


class _PredictionBonus(Bonus):
    """Shared machinery: buffer the (input, target) pairs, train at update, pay the error."""

    def __init__(self, in_dim: int, out_dim: int, cfg: PredictionBonusConfig):
        super().__init__()
        self.cfg = cfg
        self.in_norm = RunningNorm(in_dim)
        self.err_norm = RunningNorm(1)
        self.predictor = _mlp([in_dim, cfg.hidden, cfg.hidden, out_dim])
        self.optimizer = torch.optim.Adam(self.predictor.parameters(), lr=cfg.lr)
        self._x: list[torch.Tensor] = []
        self._y: list[torch.Tensor] = []

    def target(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _bonus(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        self.in_norm.update(x)
        with torch.no_grad():
            err = ((self.predictor(self.in_norm(x)) - y) ** 2).mean(-1)
        self.err_norm.update(err[:, None])
        self._x.append(x.detach())
        self._y.append(y.detach())
        # Errors are divided by their running std so one scale fits every task.
        return self.cfg.scale * err / torch.sqrt(self.err_norm.var.float() + 1e-8)

    def update(self) -> dict[str, float]:
        if not self._x:
            return {}
        x = self.in_norm(torch.cat(self._x)[-self.cfg.buffer_size :])
        y = torch.cat(self._y)[-self.cfg.buffer_size :]
        self._x.clear()
        self._y.clear()
        total, steps = 0.0, 0
        for _ in range(self.cfg.epochs):
            perm = torch.randperm(x.shape[0])
            for i in range(0, x.shape[0], self.cfg.batch_size):
                b = perm[i : i + self.cfg.batch_size]
                loss = ((self.predictor(x[b]) - y[b]) ** 2).mean()
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                total += float(loss.detach())
                steps += 1
        return {f"{self.name}_loss": total / max(steps, 1)}


class HaC(_PredictionBonus):
    """HaC: curiosity from the prediction error of the next per-keypoint contact forces."""

    name = "hac"

    def __init__(self, ctx: ExploreContext, cfg: PredictionBonusConfig | None = None, seed=0):
        torch.manual_seed(seed)
        num_kp = len(ctx.keypoint_finger)
        super().__init__(
            ctx.privileged_dim + ctx.action_dim, num_kp, cfg or PredictionBonusConfig()
        )

    def compute(self, explore, done, obs, action):
        # log1p keeps impact spikes from dominating the squared error.
        y = torch.log1p(explore["keypoint_force"])
        bonus = self._bonus(torch.cat([obs, action], dim=1), y)
        return bonus, {"hac_bonus": bonus}


class RNDDist(_PredictionBonus):
    """RND-Dist: random network distillation over hand-object distance features."""

    name = "rnd_dist"

    def __init__(self, ctx: ExploreContext, cfg: PredictionBonusConfig | None = None, seed=0):
        torch.manual_seed(seed)
        cfg = cfg or PredictionBonusConfig()
        num_kp = len(ctx.keypoint_finger)
        super().__init__(num_kp, 64, cfg)
        self.random_target = _mlp([num_kp, cfg.hidden, 64])
        for p in self.random_target.parameters():
            p.requires_grad_(False)

    def compute(self, explore, done, obs, action):
        d = explore["keypoint_distance"]
        self.in_norm.update(d)
        with torch.no_grad():
            y = self.random_target(self.in_norm(d))
        bonus = self._bonus(d, y)
        return bonus, {"rnd_bonus": bonus}


def _ce(**overrides) -> Callable[..., nn.Module]:
    """A ContactExplorer variant: the user's settings with the variant's overrides on top."""

    def make(ctx: ExploreContext, seed: int, cfg: ContactExplorerConfig | None = None):
        return ContactExplorer(ctx, replace(cfg or ContactExplorerConfig(), **overrides), seed=seed)

    return make


# --method name -> factory(context, seed, ContactExplorerConfig | None). One registry: tests
# and the CLI iterate over it. The ContactExplorer settings only concern its variants.
METHODS: dict[str, Callable[..., nn.Module]] = {
    "contact_explorer": _ce(),
    "tr": lambda ctx, seed, cfg=None: NoBonus(),
    "lhcc": lambda ctx, seed, cfg=None: LHCC(ctx, seed=seed),
    "hac": lambda ctx, seed, cfg=None: HaC(ctx, seed=seed),
    "rnd_dist": lambda ctx, seed, cfg=None: RNDDist(ctx, seed=seed),
    "energy_only": _ce(use_contact=False),
    "contact_only": _ce(use_energy=False),
    "single_state": _ce(state_conditioned=False),
}


def make_bonus(
    method: str, ctx: ExploreContext, seed: int = 0, explorer: ContactExplorerConfig | None = None
) -> nn.Module:
    """The bonus for `--method`, or a ValueError listing the known ones."""
    try:
        factory = METHODS[method]
    except KeyError:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}") from None
    return factory(ctx, seed, explorer)


def explore_context(sim) -> ExploreContext:
    """The bonus context of a BatchedSim."""
    cfg = sim.cfg
    return ExploreContext(
        num_envs=sim.num_envs,
        keypoint_finger=sim.keypoint_finger,
        surface_points=sim.surface_points,
        surface_normals=sim.surface_normals,
        surface_regions=sim.surface_regions,
        num_regions=int(sim.surface_regions.max()) + 1,
        contact_distance=cfg.contact_distance,
        contact_force=cfg.contact_force,
        privileged_dim=sim.task.privileged_dim,
        action_dim=sim.task.action_dim,
        kernel_scale=cfg.kernel_scale,
        hash_bits=cfg.state_hash_bits,
        surface_part=sim.surface_part if sim.num_parts > 1 else None,
    )


__all__ = ["METHODS", "Bonus", "explore_context", "make_bonus"]
