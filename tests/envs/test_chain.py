"""The chain MDP: transitions and rewards by hand, the optimal policy (always right) against value iteration with the
closed-form value, and a TorchRL rollout of the right-only policy collecting the far reward after n - 1 steps."""

import pytest
import torch
from torchrl.envs import StepCounter, TransformedEnv

from rlblocks.envs import TabularMDPEnv
from rlblocks.envs.chain import chain
from rlblocks.planning import value_iteration


def test_chain_transitions_and_rewards_by_hand():
    mdp = chain(4, small_reward=0.1, large_reward=2.0, slip=0.25, dtype=torch.float64)
    P, R = mdp.P, mdp.R
    assert torch.equal(P[1, 0], torch.tensor([0.75, 0.0, 0.25, 0.0], dtype=torch.float64))  # left, slips right
    assert torch.equal(P[1, 1], torch.tensor([0.25, 0.0, 0.75, 0.0], dtype=torch.float64))
    assert torch.equal(P[0, 0], torch.tensor([0.75, 0.25, 0.0, 0.0], dtype=torch.float64))  # left bumps the end
    assert torch.equal(P[3, 1], torch.tensor([0.0, 0.0, 0.25, 0.75], dtype=torch.float64))
    assert torch.allclose(P.sum(-1), torch.ones(4, 2, dtype=torch.float64))
    assert R[0, 0] == 0.1 and R[3, 1] == 2.0 and R.sum() == pytest.approx(2.1)
    assert mdp.initial.tolist() == [1.0, 0.0, 0.0, 0.0]


def test_optimal_policy_goes_right_and_the_value_is_closed_form():
    n, gamma = 10, 0.95
    mdp = chain(n, gamma=gamma, dtype=torch.float64)
    out = value_iteration(mdp, tol=1e-12)
    assert out["action"].tolist() == [1] * n
    # V*(s) = gamma^(n-1-s) / (1 - gamma): n-1-s right moves, then the far reward every step
    expected = gamma ** (n - 1 - torch.arange(n, dtype=torch.float64)) / (1 - gamma)
    assert torch.allclose(out["value"], expected, atol=1e-8)


def test_right_only_rollout_collects_the_far_reward_after_n_minus_one_steps():
    n, horizon = 8, 12
    env = TransformedEnv(TabularMDPEnv(chain(n), num_envs=2, seed=0), StepCounter(horizon))
    rollout = env.rollout(horizon, lambda td: td.set("action", torch.ones(2, dtype=torch.long)))
    rewards = rollout["next", "reward"].squeeze(-1)
    assert torch.equal(rewards[:, : n - 1], torch.zeros(2, n - 1))
    assert torch.equal(rewards[:, n - 1:], torch.ones(2, horizon - n + 1))


def test_chain_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n >= 2"):
        chain(1)
    with pytest.raises(ValueError, match="slip"):
        chain(5, slip=1.5)
