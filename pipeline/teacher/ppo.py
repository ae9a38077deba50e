"""PPO for continuous actions over N batched copies (privileged-state teachers).

A Gaussian MLP actor (its log std one learnt vector, or a second output of the actor: `std`)
and a separate MLP critic, observation normalisation with running
statistics, value normalisation, GAE, the clipped surrogate, clipped value loss, an entropy
bonus and a KL-adaptive learning rate; rollouts of `rollout_steps` steps over all copies.
Everything is batched torch: the same code runs on CPU or GPU tensors.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from pipeline.teacher.state_hash import RunningNorm


@dataclass(frozen=True)
class PPOConfig:
    """PPO settings (defaults follow the usual Isaac Gym dexterous-hand teachers)."""

    hidden: tuple[int, ...] = (512, 256, 128)
    rollout_steps: int = 16
    epochs: int = 5
    minibatches: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    value_clip: float = 0.2
    value_coef: float = 1.0
    # Entropy bonus weight; None: the task's (`Task.ppo_entropy_coef`: 0 but on Box Push).
    entropy_coef: float | None = None
    lr: float = 5e-4
    lr_min: float = 1e-5
    lr_max: float = 2e-3
    kl_target: float = 0.016  # after each epoch: lr / 1.5 above 2x this KL, x 1.5 below 1/2
    max_grad_norm: float = 1.0
    init_log_std: float = 0.0
    # The policy's log std: one learnt vector for every state ("shared", the usual Isaac Gym
    # teachers'), or an output of the actor per state ("state", log std in [-5, 0.5]), so a
    # state the policy has not solved keeps exploring while a solved one becomes deterministic.
    # None: the task's (`Task.ppo_std`).
    std: Literal["shared", "state"] | None = None
    # Advantage normalisation: over each minibatch ("batch", the usual), or over the rollout
    # per group of transitions ("group": the bonus's object-state cluster of each step, where
    # it has one), so that a state the policy has already solved, with its large returns,
    # does not shrink the signal of one it has not (Box Push: one start's advantages are 8x
    # the other's once it is solved). Groups smaller than `group_min` use the whole
    # rollout's statistics. None: the task's (`Task.ppo_adv_norm`).
    adv_norm: Literal["batch", "group"] | None = None
    group_min: int = 64
    bootstrap_truncated: bool = True  # time-limit ends pay gamma * V(s) instead of zero
    # Exploration noise's correlation from one control step to the next. 0: drawn afresh every
    # step (white, the usual). rho in (0, 1): per copy an AR(1) (discrete Ornstein-Uhlenbeck)
    # process of unit variance, eps_t = rho eps_(t-1) + sqrt(1 - rho^2) xi_t, drawn afresh at
    # every episode start, so the noise moves the agent along coherent paths (about
    # (1 + rho) / (1 - rho) steps long) instead of a random walk that stays where it started.
    # Each action's marginal over the noise's past is still N(mu, std^2), the density PPO's
    # ratio uses; given the previous step's noise it is N(mu + rho std eps, (1 - rho^2) std^2),
    # so the ratio is an approximation, as in colored-noise PPO (Hollenstein et al., AAAI
    # 2024). None: the task's (`Task.ppo_noise_correlation`).
    noise_correlation: float | None = None


def ar1_step(eps: torch.Tensor, xi: torch.Tensor, rho: float) -> torch.Tensor:
    """The next value of a unit-variance AR(1) noise: rho eps + sqrt(1 - rho^2) xi, with xi a
    fresh standard normal draw (`PPOConfig.noise_correlation`)."""
    return rho * eps + math.sqrt(1.0 - rho * rho) * xi


# Log std range of a state-dependent std (above 1.65, actions in [-1, 1] mostly saturate).
LOG_STD_RANGE = (-5.0, 0.5)


def _mlp(sizes: list[int], out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip([*sizes[:-1]], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.ELU()]
    layers.append(nn.Linear(sizes[-1], out))
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    """Gaussian policy, a separate value network, and the observation and value normalisers
    (so one state dict holds everything a policy needs). The log std is a learnt vector
    (`std="shared"`) or the actor's second half of outputs (`std="state"`)."""

    def __init__(self, obs_dim: int, action_dim: int, cfg: PPOConfig):
        super().__init__()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.state_std = cfg.std == "state"
        self.init_log_std = float(cfg.init_log_std)
        self.actor = _mlp([obs_dim, *cfg.hidden], action_dim * (2 if self.state_std else 1))
        self.critic = _mlp([obs_dim, *cfg.hidden], 1)
        if not self.state_std:
            self.log_std = nn.Parameter(torch.full((action_dim,), cfg.init_log_std))
        self.obs_norm = RunningNorm(obs_dim, clip=5.0)
        self.value_norm = RunningNorm(1, clip=1e6)
        with torch.no_grad():  # small last layer: near-zero actions, log std near its init
            self.actor[-1].weight.mul_(0.01)
            self.actor[-1].bias.zero_()

    def _policy(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log std), both (B, A), of normalised observations."""
        out = self.actor(x)
        if not self.state_std:
            return out, self.log_std.expand_as(out)
        mu, raw = out.split(self.action_dim, dim=-1)
        return mu, (raw + self.init_log_std).clamp(*LOG_STD_RANGE)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean action, normalised value) of raw observations."""
        mu, _, v = self.forward_all(obs)
        return mu, v

    def forward_all(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(mean action, log std, normalised value) of raw observations."""
        x = self.obs_norm(obs)
        mu, log_std = self._policy(x)
        return mu, log_std, self.critic(x).squeeze(-1)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """Actions in [-1, 1] for raw observations (N, obs_dim)."""
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"observation has {obs.shape[-1]} features, policy expects {self.obs_dim}"
            )
        mu, log_std = self._policy(self.obs_norm(obs))
        if not deterministic:
            mu = mu + torch.randn_like(mu) * log_std.exp()
        return mu.clamp(-1.0, 1.0)

    def log_prob(self, mu: torch.Tensor, log_std: torch.Tensor, action: torch.Tensor):
        """(B,) log density of actions under N(mu, exp(log_std)^2)."""
        if not self.state_std:  # the vector itself, broadcast (its gradient summed as ever)
            log_std = self.log_std
        z = (action - mu) / log_std.exp()
        return (-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)

    def entropy(self, log_std: torch.Tensor) -> torch.Tensor:
        """The policy's entropy: the mean over the batch's states of their log stds (B, A)."""
        c = 0.5 * math.log(2 * math.pi * math.e)
        if not self.state_std:  # one std for all: the same as every row
            return (self.log_std + c).sum()
        return (log_std + c).sum(-1).mean()

    def denorm_value(self, v: torch.Tensor) -> torch.Tensor:
        return v * torch.sqrt(self.value_norm.var.float() + 1e-8) + self.value_norm.mean.float()

    def norm_value(self, v: torch.Tensor) -> torch.Tensor:
        return (v - self.value_norm.mean.float()) / torch.sqrt(self.value_norm.var.float() + 1e-8)


class RolloutBuffer:
    """T x N transitions of one rollout."""

    def __init__(self, t: int, n: int, obs_dim: int, action_dim: int):
        self.obs = torch.zeros(t, n, obs_dim)
        self.actions = torch.zeros(t, n, action_dim)
        self.logp = torch.zeros(t, n)
        self.mu = torch.zeros(t, n, action_dim)  # the policy mean the action was drawn around
        self.log_std = torch.zeros(t, n, action_dim)  # ... and its log std
        self.values = torch.zeros(t, n)  # denormalised
        self.rewards = torch.zeros(t, n)
        self.dones = torch.zeros(t, n)
        self.t = 0

    def add(self, obs, action, logp, value, reward, done, mu, log_std) -> None:
        i = self.t
        self.obs[i], self.actions[i], self.logp[i], self.mu[i] = obs, action, logp, mu
        self.log_std[i] = log_std
        self.values[i], self.rewards[i], self.dones[i] = value, reward, done.float()
        self.t += 1

    def full(self) -> bool:
        return self.t == self.obs.shape[0]


def gae(rewards, values, dones, last_value, gamma: float, lam: float):
    """(advantages, returns), both (T, N); `dones[t]` ends the episode after step t."""
    t_len = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(last_value)
    for t in reversed(range(t_len)):
        next_v = last_value if t == t_len - 1 else values[t + 1]
        keep = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_v * keep - values[t]
        last = delta + gamma * lam * keep * last
        adv[t] = last
    return adv, adv + values


def normalise_by_group(adv: torch.Tensor, groups: torch.Tensor, min_size: int) -> torch.Tensor:
    """(B,) advantages standardised within each group of `groups` (B,) ints; groups of fewer
    than `min_size` members take the statistics of all B."""
    ids, inv, counts = torch.unique(groups, return_inverse=True, return_counts=True)
    n = counts.to(adv.dtype)
    mean = torch.zeros(len(ids), dtype=adv.dtype).index_add_(0, inv, adv) / n
    sq = torch.zeros(len(ids), dtype=adv.dtype).index_add_(0, inv, (adv - mean[inv]) ** 2)
    std = torch.sqrt(sq / (n - 1).clamp(min=1))
    small = counts < max(min_size, 2)
    mean = torch.where(small, adv.mean(), mean)
    std = torch.where(small, adv.std(), std)
    return (adv - mean[inv]) / (std[inv] + 1e-8)


class PPO:
    """The learner: owns the actor-critic, its optimiser and the adaptive learning rate."""

    def __init__(self, obs_dim: int, action_dim: int, num_envs: int, cfg: PPOConfig | None = None):
        cfg = cfg or PPOConfig()
        if cfg.entropy_coef is None:  # no task to ask: none
            cfg = dataclasses.replace(cfg, entropy_coef=0.0)
        if cfg.std is None:
            cfg = dataclasses.replace(cfg, std="shared")
        if cfg.adv_norm is None:
            cfg = dataclasses.replace(cfg, adv_norm="batch")
        if cfg.noise_correlation is None:
            cfg = dataclasses.replace(cfg, noise_correlation=0.0)
        if not 0.0 <= cfg.noise_correlation < 1.0:
            raise ValueError(f"noise_correlation must be in [0, 1), got {cfg.noise_correlation}")
        self.cfg = cfg
        self.model = ActorCritic(obs_dim, action_dim, cfg)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.lr = cfg.lr
        self.buffer = RolloutBuffer(cfg.rollout_steps, num_envs, obs_dim, action_dim)
        self.noise: torch.Tensor | None = None  # (N, A) correlated noise; None: none drawn yet

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Sampled (unclipped) action, its log prob, the denormalised value, the mean and the
        log std."""
        mu, log_std, v = self.model.forward_all(obs)
        xi = torch.randn_like(mu)
        rho = self.cfg.noise_correlation
        if rho > 0.0:
            fresh = self.noise is None or self.noise.shape != xi.shape
            self.noise = xi if fresh else ar1_step(self.noise, xi, rho)
            xi = self.noise
        action = mu + xi * log_std.exp()
        logp = self.model.log_prob(mu, log_std, action)
        return action, logp, self.model.denorm_value(v), mu, log_std

    def episodes_ended(self, done: torch.Tensor) -> None:
        """Copies whose episode ended (N,) bool: their correlated noise starts afresh."""
        if self.noise is not None and bool(done.any()):
            # A fresh unit-variance draw: the next step's rho * eps + sqrt(1 - rho^2) xi is then
            # N(0, 1) and independent of the episode before.
            self.noise[done] = torch.randn_like(self.noise[done])

    @torch.no_grad()
    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model.denorm_value(self.model(obs)[1])

    def update(
        self, last_obs: torch.Tensor, groups: torch.Tensor | None = None
    ) -> dict[str, float]:
        """One PPO update on the full buffer; clears it. Returns the losses and statistics.

        `groups` (T, N) integer group of every transition (the bonus's state cluster), used
        by `adv_norm="group"`; without it advantages are normalised per minibatch."""
        cfg, m, buf = self.cfg, self.model, self.buffer
        adv, ret = gae(
            buf.rewards, buf.values, buf.dones, self.value(last_obs), cfg.gamma, cfg.gae_lambda
        )
        # Value targets and old values under the statistics updated with this rollout.
        m.value_norm.update(ret.reshape(-1, 1))
        ret_n = m.norm_value(ret).reshape(-1)
        old_v = m.norm_value(buf.values).reshape(-1)
        obs = buf.obs.reshape(-1, m.obs_dim)
        actions = buf.actions.reshape(-1, m.action_dim)
        old_logp = buf.logp.reshape(-1)
        old_mu = buf.mu.reshape(-1, m.action_dim)
        old_log_std = buf.log_std.reshape(-1, m.action_dim)
        adv = adv.reshape(-1)
        by_group = cfg.adv_norm == "group" and groups is not None
        if by_group:
            adv = normalise_by_group(adv, groups.reshape(-1), cfg.group_min)
        total = obs.shape[0]
        mb = max(1, total // cfg.minibatches)
        stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "kl": 0.0, "clip_frac": 0.0}
        steps = 0
        for _ in range(cfg.epochs):
            epoch_kl, epoch_steps = 0.0, 0
            perm = torch.randperm(total)
            for start in range(0, total, mb):
                idx = perm[start : start + mb]
                a = adv[idx]
                if not by_group:
                    a = (a - a.mean()) / (a.std() + 1e-8)
                mu, log_std, v = m.forward_all(obs[idx])
                logp = m.log_prob(mu, log_std, actions[idx])
                ratio = torch.exp(logp - old_logp[idx])
                pg = -torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a).mean()
                v_old = old_v[idx]
                v_clipped = v_old + (v - v_old).clamp(-cfg.value_clip, cfg.value_clip)
                vl = torch.max((v - ret_n[idx]) ** 2, (v_clipped - ret_n[idx]) ** 2).mean()
                ent = m.entropy(log_std)
                loss = pg + cfg.value_coef * vl - cfg.entropy_coef * ent
                self.optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(m.parameters(), cfg.max_grad_norm)
                self.optimizer.step()
                with torch.no_grad():
                    # Exact KL(old || new) of the two diagonal Gaussians: far less noisy
                    # than a sample estimate, so the learning rate does not oscillate.
                    old_ls = old_log_std[idx]
                    var_new = torch.exp(2 * log_std)
                    kl = (
                        (
                            log_std
                            - old_ls
                            + (torch.exp(2 * old_ls) + (old_mu[idx] - mu) ** 2) / (2 * var_new)
                            - 0.5
                        )
                        .sum(-1)
                        .mean()
                    )
                stats["policy_loss"] += float(pg.detach())
                stats["value_loss"] += float(vl.detach())
                stats["entropy"] += float(ent.detach())
                stats["kl"] += float(kl)
                epoch_kl += float(kl)
                epoch_steps += 1
                stats["clip_frac"] += float(((ratio - 1).abs() > cfg.clip).float().mean())
                steps += 1
            # KL-adaptive learning rate from the epoch's mean KL (per minibatch, the
            # multiplicative rule overshoots both ways within one update).
            epoch_kl /= max(epoch_steps, 1)
            if epoch_kl > 2.0 * cfg.kl_target:
                self.lr = max(self.lr / 1.5, cfg.lr_min)
            elif epoch_kl < 0.5 * cfg.kl_target:
                self.lr = min(self.lr * 1.5, cfg.lr_max)
            for g in self.optimizer.param_groups:
                g["lr"] = self.lr
        # Observation statistics move after the epochs, so every ratio starts at exactly 1.
        m.obs_norm.update(obs)
        buf.t = 0
        out = {k: v / steps for k, v in stats.items()}
        out["lr"] = self.lr
        if m.state_std:  # over the rollout's states
            out["action_std"] = float(buf.log_std.exp().mean())
        else:
            out["action_std"] = float(m.log_std.detach().exp().mean())
        out["value_mean"] = float(buf.values.mean())
        out["return_mean"] = float(ret.mean())
        return out
