"""PPO learns on a tiny problem; GAE on a hand-computed case."""

import pytest
import torch

from pipeline.teacher.ppo import PPO, PPOConfig, gae, normalise_by_group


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


@pytest.mark.parametrize("std", ["shared", "state"])
def test_ppo_improves_the_return_on_a_tiny_budget(std):
    torch.manual_seed(0)
    n, d, a = 64, 4, 2
    w = torch.randn(d, a) * 0.5
    ppo = PPO(d, a, n, PPOConfig(hidden=(64, 64), std=std))

    def reward(o, act):
        return -((act.clamp(-1, 1) - torch.tanh(o @ w)) ** 2).sum(-1)

    probe = torch.randn(512, d)
    before = reward(probe, ppo.model.act(probe, deterministic=True)).mean()
    obs = torch.randn(n, d)
    for _ in range(30):
        for _ in range(ppo.cfg.rollout_steps):
            act, logp, value, mu, log_std = ppo.act(obs)
            r = reward(obs, act)
            ppo.buffer.add(obs, act, logp, value, r, torch.rand(n) < 0.1, mu, log_std)
            obs = torch.randn(n, d)
        stats = ppo.update(obs)
    after = reward(probe, ppo.model.act(probe, deterministic=True)).mean()
    assert after > before + 0.5 * abs(before)  # the error shrinks by more than half
    assert stats["action_std"] < 1.0 and all(map(torch.isfinite, map(torch.tensor, stats.values())))


def test_a_state_dependent_std_keeps_exploring_where_the_action_does_not_matter_yet():
    # Two states: in the first the reward asks for a precise action, in the second it ignores
    # the action. One shared std shrinks for both; a std per state shrinks only where it pays.
    def train(std: str) -> torch.Tensor:
        torch.manual_seed(1)
        n = 128
        ppo = PPO(2, 1, n, PPOConfig(hidden=(32, 32), std=std, rollout_steps=8))
        first = torch.arange(n) % 2 == 0
        obs = torch.stack([first.float(), (~first).float()], 1)
        for _ in range(60):
            for _ in range(ppo.cfg.rollout_steps):
                act, logp, value, mu, log_std = ppo.act(obs)
                r = torch.where(first, -((act[:, 0].clamp(-1, 1) - 0.5) ** 2), torch.zeros(n))
                done = torch.ones(n, dtype=torch.bool)
                ppo.buffer.add(obs, act, logp, value, r, done, mu, log_std)
            ppo.update(obs)
        with torch.no_grad():
            _, log_std, _ = ppo.model.forward_all(torch.eye(2))
        return log_std[:, 0].exp()

    shared, state = train("shared"), train("state")
    assert shared[0] == shared[1] and shared[0] < 0.7
    assert state[0] < 0.7 and state[1] > 0.85 and state[1] > 1.5 * state[0]


def test_policy_rejects_a_wrong_observation_size():
    ppo = PPO(4, 2, 8, PPOConfig(hidden=(16,)))
    with pytest.raises(ValueError, match="4"):
        ppo.model.act(torch.zeros(3, 5))


def test_group_normalisation_standardises_each_group_and_pools_small_ones():
    torch.manual_seed(0)
    adv = torch.cat([torch.randn(300) * 100 + 40, torch.randn(200) * 0.5 - 1, torch.randn(6)])
    groups = torch.cat([torch.full((300,), 3), torch.full((200,), 17), torch.full((6,), 5)])
    z = normalise_by_group(adv, groups, min_size=64)
    for sl in (slice(0, 300), slice(300, 500)):
        assert abs(float(z[sl].mean())) < 1e-5 and float(z[sl].std()) == pytest.approx(1, abs=1e-4)
    # The six-member group is standardised with the statistics of all 506.
    assert torch.allclose(z[500:], (adv[500:] - adv.mean()) / (adv.std() + 1e-8), atol=1e-5)


def test_group_normalisation_is_used_only_when_asked_for():
    # "batch" ignores the groups (the update is bit-exact with the one without them); "group"
    # changes the update when the groups' advantage scales differ.
    def params_after(adv_norm: str, with_groups: bool) -> torch.Tensor:
        torch.manual_seed(3)
        n = 32
        cfg = PPOConfig(hidden=(16,), rollout_steps=4, adv_norm=adv_norm)
        ppo = PPO(3, 1, n, cfg)
        big = torch.arange(n) % 2 == 0
        for _ in range(cfg.rollout_steps):
            obs = torch.randn(n, 3)
            act, logp, value, mu, log_std = ppo.act(obs)
            r = torch.where(big, 100.0, 1.0) * act[:, 0]
            ppo.buffer.add(obs, act, logp, value, r, torch.zeros(n, dtype=torch.bool), mu, log_std)
        groups = big.long().expand(cfg.rollout_steps, n) if with_groups else None
        ppo.update(torch.randn(n, 3), groups)
        return torch.cat([p.detach().flatten() for p in ppo.model.parameters()])

    plain = params_after("batch", False)
    assert torch.equal(params_after("batch", True), plain)
    assert torch.equal(params_after("group", False), plain)  # no groups: the usual
    assert not torch.allclose(params_after("group", True), plain)
