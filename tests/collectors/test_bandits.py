"""run_bandit: regret bookkeeping, the Collector path, and the regret theorems / comparisons of the bandit lecture."""

import math

import pytest
import torch

from rlblocks.collectors.bandits import run_bandit
from rlblocks.envs.bandits import BanditEnv, ContextualBanditEnv
from rlblocks.modules.bandits import UCB1, BanditAgent, EpsilonGreedy
from rlblocks.modules.bandits.linucb import LinUCB
from rlblocks.modules.bandits.thompson import ThompsonSampling


class UniformContextual(BanditAgent):
    """The random policy on a contextual bandit (the baseline LinUCB must beat)."""

    uses_context = True

    def scores(self, context=None):
        return torch.rand((*self.batch_size, self.num_arms), generator=self.generator)


def test_regret_bookkeeping_by_hand():
    env = BanditEnv.with_gap(4, 0.3, (5,), seed=0)
    agent = UCB1(4, (5,), seed=0)
    m = run_bandit(env, agent, 60, record_every=20)
    assert m.batch_size == (5, 3) and m["step"][0].tolist() == [20, 40, 60]
    # Expected regret = sum_a n_a Delta_a; realized regret = T mu* - sum of rewards.
    assert torch.allclose(m["regret"][:, -1], (agent.counts * env.gaps).sum(-1).double())
    assert torch.allclose(m["realized_regret"][:, -1], 60 * env.optimal_mean.double() - m["reward"][:, -1])
    assert torch.allclose(m["reward"][:, -1], agent.sums.sum(-1).double())
    assert (m["regret"].diff(dim=-1) >= 0).all()


@pytest.mark.parametrize("make", [
    lambda: (BanditEnv.with_gap(5, 0.2, (3,), seed=1), UCB1(5, (3,), seed=2)),
    lambda: (BanditEnv.with_gap(5, 0.2, (3,), seed=1), ThompsonSampling(5, (3,), seed=2)),
    lambda: (BanditEnv.with_gap(5, 0.2, (3,), seed=1), EpsilonGreedy(5, (3,), seed=2)),
    lambda: (BanditEnv(torch.linspace(0, 1, 5), distribution="gaussian", seed=1),
             ThompsonSampling(5, prior="gaussian", seed=2)),
    lambda: (ContextualBanditEnv.random(5, 3, (3,), seed=1), LinUCB(5, 3, (3,), seed=2)),
])
def test_collector_path_equals_tensor_loop(make):
    # The agent works as a torchrl Collector policy: same seeds, same actions, same metrics.
    (env_a, agent_a), (env_b, agent_b) = make(), make()
    fast = run_bandit(env_a, agent_a, 40)
    coll = run_bandit(env_b, agent_b, 40, use_collector=True)
    assert torch.equal(agent_a.counts, agent_b.counts)
    assert torch.allclose(fast["regret"], coll["regret"]) and torch.allclose(fast["reward"], coll["reward"])


@pytest.mark.parametrize("record_every", [1, 7])
def test_tensor_loop_equals_a_step_by_step_reference(record_every):
    # run_bandit folds each block of rounds into the float64 running sums with one cumulative sum: the records equal
    # a plain loop that adds (mu*, mu_a, r) every round, across block boundaries (600 rounds > the 256-round block).
    steps = 600
    fast_env, fast_agent = BanditEnv.with_gap(4, 0.2, (3,), seed=5), ThompsonSampling(4, (3,), seed=6)
    m = run_bandit(fast_env, fast_agent, steps, record_every=record_every)
    env, agent = BanditEnv.with_gap(4, 0.2, (3,), seed=5), ThompsonSampling(4, (3,), seed=6)
    env.reset()
    sums, recs = torch.zeros(3, 3, dtype=torch.float64), []
    for t in range(steps):
        a = agent.select()
        r, chosen, optimal = env.pull(a)
        agent.observe(a, r)
        sums += torch.stack((optimal, chosen, r)).double()
        if (t + 1) % record_every == 0:
            recs.append(sums.clone())
    ref = torch.stack(recs, -1)  # [3, B, N]
    assert torch.equal(fast_agent.counts, agent.counts)
    assert torch.allclose(m["regret"], ref[0] - ref[1], rtol=1e-12, atol=1e-9)
    assert torch.allclose(m["reward"], ref[2], rtol=1e-12, atol=1e-9)
    assert m["step"][0].tolist() == list(range(record_every, steps + 1, record_every))


def test_learn_false_freezes_the_agent_and_errors():
    env = BanditEnv.with_gap(3, 0.2, (2,), seed=0)
    agent = UCB1(3, (2,))
    run_bandit(env, agent, 10, learn=False)
    assert agent.counts.sum() == 0
    with pytest.raises(ValueError, match="batch_size=env.batch_size"):
        run_bandit(env, UCB1(3, (4,)), 10)
    with pytest.raises(ValueError, match="context"):
        run_bandit(ContextualBanditEnv.random(3, 2, (2,), seed=0), UCB1(3, (2,)), 10)
    with pytest.raises(ValueError, match="record_every"):
        run_bandit(env, agent, 10, record_every=20)


def _ucb1_ratios(means, horizons, batch=16):
    """UCB1's mean regret / ln T at each horizon, after checking Auer et al.'s Theorem 1 bound at each."""
    means = torch.tensor(means)
    env = BanditEnv(means.expand(batch, len(means)), seed=0)
    m = run_bandit(env, UCB1(len(means), (batch,), seed=0), horizons[-1], record_every=horizons[0])
    regret = m["regret"].mean(0)
    gaps = means.max() - means[means < means.max()]
    ratios = []
    for T in horizons:
        r = regret[T // horizons[0] - 1].item()
        auer = (8 * math.log(T) / gaps).sum().item() + (1 + math.pi**2 / 3) * gaps.sum().item()
        assert r < auer, (T, r, auer)
        ratios.append(r / math.log(T))
    return ratios, (2 / gaps).sum().item()


def test_ucb1_regret_over_log_t_is_bounded_short():
    # A policy with linear regret would multiply regret / ln T by about 8 from T = 1e3 to 1e4.
    ratios, _ = _ucb1_ratios([0.9, 0.5], [1000, 10_000])
    assert ratios[1] < 1.6 * ratios[0], ratios


@pytest.mark.slow
def test_ucb1_regret_over_log_t_is_bounded():
    # regret / ln T rises towards UCB1's asymptotic constant sum_a 2 / Delta_a (n_a ~ 2 ln T / Delta_a^2) and
    # flattens: measured 9.2, 12.6, 14.5 against 15.7 here.
    ratios, limit = _ucb1_ratios([0.9, 0.6, 0.5, 0.4], [1000, 10_000, 100_000])
    assert ratios[2] < 1.25 * ratios[1] and ratios[1] < 1.6 * ratios[0], ratios
    assert ratios[2] < 1.1 * limit, (ratios, limit)


def test_thompson_beats_ucb1_on_bernoulli_arms():
    regrets = []
    for agent in (UCB1(10, (64,), seed=0), ThompsonSampling(10, (64,), seed=0)):
        env = BanditEnv.with_gap(10, 0.1, (64,), common_random_numbers=True, seed=0)  # the same reward table
        regrets.append(run_bandit(env, agent, 2000, record_every=2000)["regret"].mean().item())
    assert regrets[1] < 0.75 * regrets[0], regrets


def test_linucb_is_sublinear_and_far_below_random():
    steps, batch = 1600, 16
    curves = {}
    for name, agent in (("linucb", LinUCB(5, 5, (batch,), seed=0)), ("random", UniformContextual(5, (batch,), seed=0))):
        env = ContextualBanditEnv.random(5, 5, (batch,), seed=0)
        curves[name] = run_bandit(env, agent, steps, record_every=steps // 4)["regret"].mean(0)
    lin, rnd = curves["linucb"], curves["random"]
    assert lin[-1] < 0.15 * rnd[-1], (lin, rnd)
    assert lin[-1] - lin[-2] < 0.5 * lin[0], lin  # the last quarter costs less than half the first one
    assert (rnd[-1] - rnd[-2]) > 0.8 * rnd[0]  # the random policy's regret is linear
