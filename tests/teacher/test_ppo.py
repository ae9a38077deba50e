"""PPO learns on a tiny problem; GAE on a hand-computed case."""

import pytest
import torch

from pipeline.teacher.ppo import PPO, PPOConfig, gae


def test_gae_matches_a_hand_computed_case():
    rewards = torch.tensor([[1.0], [1.0], [1.0]])
    values = torch.tensor([[0.5], [0.5], [0.5]])
    dones = torch.tensor([[0.0], [1.0], [0.0]])  # the episode ends after step 1
    adv, ret = gae(rewards, values, dones, torch.tensor([2.0]), gamma=0.9, lam=0.5)
    d2 = 1 + 0.9 * 2.0 - 0.5
    d1 = 1 - 0.5  # no bootstrap across the end
    d0 = 1 + 0.9 * 0.5 - 0.5
    assert adv[:, 0].tolist() == pytest.approx([d0 + 0.45 * d1, d1, d2])
    assert torch.allclose(ret, adv + values)


def test_ppo_improves_the_return_on_a_tiny_budget():
    torch.manual_seed(0)
    n, d, a = 64, 4, 2
    w = torch.randn(d, a) * 0.5
    ppo = PPO(d, a, n, PPOConfig(hidden=(64, 64)))

    def reward(o, act):
        return -((act.clamp(-1, 1) - torch.tanh(o @ w)) ** 2).sum(-1)

    probe = torch.randn(512, d)
    before = reward(probe, ppo.model.act(probe, deterministic=True)).mean()
    obs = torch.randn(n, d)
    for _ in range(30):
        for _ in range(ppo.cfg.rollout_steps):
            act, logp, value, mu = ppo.act(obs)
            ppo.buffer.add(obs, act, logp, value, reward(obs, act), torch.rand(n) < 0.1, mu)
            obs = torch.randn(n, d)
        stats = ppo.update(obs)
    after = reward(probe, ppo.model.act(probe, deterministic=True)).mean()
    assert after > before + 0.5 * abs(before)  # the error shrinks by more than half
    assert stats["action_std"] < 1.0 and all(map(torch.isfinite, map(torch.tensor, stats.values())))


def test_policy_rejects_a_wrong_observation_size():
    ppo = PPO(4, 2, 8, PPOConfig(hidden=(16,)))
    with pytest.raises(ValueError, match="4"):
        ppo.model.act(torch.zeros(3, 5))
