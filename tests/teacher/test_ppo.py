"""PPO learns on a tiny problem; GAE on a hand-computed case."""

import math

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


def test_white_noise_is_the_old_sampling_bit_for_bit():
    """noise_correlation 0 (the default) draws the action exactly as before the option."""
    ppo = PPO(3, 2, 8, PPOConfig(hidden=(16,)))
    obs = torch.randn(8, 3)
    torch.manual_seed(5)
    action, *_, mu, log_std = ppo.act(obs)
    torch.manual_seed(5)
    expected = mu + torch.randn_like(mu) * log_std.exp()
    assert torch.equal(action, expected) and ppo.noise is None


def test_correlated_noise_has_unit_marginals_the_asked_correlation_and_restarts():
    torch.manual_seed(0)
    n, rho = 4000, 0.9
    ppo = PPO(3, 2, n, PPOConfig(hidden=(16,), noise_correlation=rho))
    obs = torch.zeros(n, 3)

    @torch.no_grad()
    def noise() -> torch.Tensor:
        action, logp, _, mu_, ls = ppo.act(obs)
        eps = (action - mu_) / ls.exp()
        # The log density is the marginal Gaussian's.
        expected = (-0.5 * eps * eps - ls - 0.5 * math.log(2 * math.pi)).sum(-1)
        assert torch.allclose(logp, expected, atol=1e-5)
        return eps

    first = noise()
    for _ in range(20):
        last, now = first, noise()
        first = now
    prev, cur = last.flatten(), now.flatten()
    assert cur.std() == pytest.approx(1.0, abs=0.05)  # unit variance, however long it runs
    assert torch.corrcoef(torch.stack([prev, cur]))[0, 1] == pytest.approx(rho, abs=0.02)
    ended = torch.zeros(n, dtype=torch.bool)
    ended[: n // 2] = True
    ppo.episodes_ended(ended)
    after = noise()
    before = cur.view_as(after)

    def corr(rows: torch.Tensor) -> float:
        pair = torch.stack([before[rows].flatten(), after[rows].flatten()])
        return float(torch.corrcoef(pair)[0, 1])

    assert abs(corr(ended)) < 0.06  # a new episode's noise owes nothing to the last one
    assert corr(~ended) == pytest.approx(rho, abs=0.03)
    assert after.std() == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("rho", [-0.1, 1.0])
def test_noise_correlation_outside_zero_to_one_is_refused(rho):
    with pytest.raises(ValueError, match="noise_correlation"):
        PPO(3, 2, 4, PPOConfig(hidden=(16,), noise_correlation=rho))
