"""Model-based planning with a generative model: P-hat is unbiased, Q-hat converges at the N^{-1/2} rate of Azar et
al. (2013), and the greedy policy is optimal on RiverSwim once N is large enough."""

import math

import pytest
import torch

from rlblocks.envs.tabular_mdps import random_mdp, river_swim
from rlblocks.planning import TabularMDP, value_iteration
from rlblocks.planning.generative_model import (
    empirical_mdp,
    generative_model_curve,
    loglog_slope,
    plan_with_generative_model,
    sample_transitions,
)

F64 = torch.float64


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def repeated(mdp: TabularMDP, repeats: int) -> TabularMDP:
    return TabularMDP(mdp.P.expand(repeats, *mdp.P.shape), mdp.R.expand(repeats, *mdp.R.shape), mdp.gamma.item(),
                      mdp.initial.expand(repeats, -1))


def test_deterministic_mdp_is_recovered_exactly_from_one_sample():
    # a 3-state cycle: action a moves to (s + a + 1) mod 3; one sample per pair already is the true model
    S, A = 3, 2
    P = torch.zeros(S, A, S, dtype=F64)
    for s in range(S):
        for a in range(A):
            P[s, a, (s + a + 1) % S] = 1.0
    R = torch.arange(S * A, dtype=F64).reshape(S, A)
    mdp = TabularMDP(P, R, 0.5)
    samples = sample_transitions(mdp, 1, generator=gen(0))
    assert samples.batch_size == (S, A) and samples["next_state"].shape == (S, A, 1)
    assert samples["next_state"].squeeze(-1).tolist() == [[1, 2], [2, 0], [0, 1]]
    hat = empirical_mdp(samples, num_states=S, gamma=0.5)
    torch.testing.assert_close(hat.P, P, rtol=0, atol=0)
    torch.testing.assert_close(hat.R, R, rtol=0, atol=0)
    mdp_hat, sol = plan_with_generative_model(mdp, 4, generator=gen(1))
    torch.testing.assert_close(sol["q"], value_iteration(mdp)["q"], rtol=0, atol=1e-7)


def test_p_hat_rows_are_distributions_and_unbiased():
    mdp = river_swim(5, gamma=0.9, dtype=F64)
    R, N = 400, 25
    samples = sample_transitions(repeated(mdp, R), N, generator=gen(0), reward_noise=0.5)
    hat = empirical_mdp(samples, num_states=5, gamma=0.9)
    assert (hat.P >= 0).all()
    torch.testing.assert_close(hat.P.sum(-1), torch.ones(R, 5, 2, dtype=F64), rtol=0, atol=1e-12)
    # E[P-hat] = P: the mean of R independent estimates is within 5 standard errors sqrt(P(1-P)/(N R)) of P
    se = (mdp.P * (1 - mdp.P) / (N * R)).sqrt()
    err = (hat.P.mean(0) - mdp.P).abs()
    assert (err <= 5 * se + 1e-12).all(), err.max()
    assert (err[mdp.P == 0] == 0).all() and (err[mdp.P == 1] == 0).all()  # impossible successors never appear
    # R-hat: the mean of N noisy rewards, unbiased with standard error 0.5 / sqrt(N R)
    assert ((hat.R.mean(0) - mdp.R).abs() <= 5 * 0.5 / math.sqrt(N * R)).all()
    # each P-hat entry varies like a binomial proportion: Var = P(1-P)/N (Azar et al.'s variance term)
    var = hat.P.var(0)
    mask = (mdp.P > 0.2) & (mdp.P < 0.8)
    torch.testing.assert_close(var[mask], (mdp.P * (1 - mdp.P) / N)[mask], rtol=0.3, atol=0)


def test_batched_mdps_and_reproducible_draws():
    mdp = random_mdp(4, 3, batch_shape=(2, 3), gamma=0.8, seed=0, dtype=F64)
    a_hat, a_sol = plan_with_generative_model(mdp, 30, generator=gen(7))
    b_hat, b_sol = plan_with_generative_model(mdp, 30, generator=gen(7))
    assert a_hat.P.shape == (2, 3, 4, 3, 4) and a_sol["q"].shape == (2, 3, 4, 3)
    assert torch.equal(a_hat.P, b_hat.P) and torch.equal(a_sol["action"], b_sol["action"])
    torch.testing.assert_close(a_hat.initial, mdp.initial)


def test_generative_model_planner_finds_the_optimal_riverswim_policy():
    mdp = river_swim(6, gamma=0.95, dtype=F64)
    truth = value_iteration(mdp)
    assert truth["action"].tolist() == [1] * 6  # swimming right everywhere is optimal
    _, sol = plan_with_generative_model(repeated(mdp, 8), 300, generator=gen(0))
    assert torch.equal(sol["action"], truth["action"].expand(8, -1))


def test_q_error_shrinks_like_one_over_sqrt_n_and_the_policy_becomes_optimal():
    mdp = river_swim(6, gamma=0.9, dtype=F64)
    ns = [4, 16, 64, 256, 1024]
    curve = generative_model_curve(mdp, ns, repeats=16, generator=gen(0))
    assert curve.batch_size == (5,) and curve["q_error"].shape == (5, 16)
    err = curve["q_error"].mean(1)
    assert (err[1:] < err[:-1]).all(), err
    slope = loglog_slope(ns, err)
    assert -0.75 < slope < -0.35, slope  # Azar et al. 2013: ||Q-hat - Q*|| = O(N^{-1/2})
    # Singh & Yee 1994: ||V* - V^{pi-hat}|| <= 2 ||Q-hat - Q*|| / (1 - gamma), for every run
    assert (curve["suboptimality_sup"] <= curve["bound"] + 1e-9).all()
    assert (curve["suboptimality"] >= -1e-9).all()
    optimal = curve["optimal"].double().mean(1)
    assert optimal[0] < 1 and optimal[-1] == 1, optimal
    assert curve["suboptimality"][-1].abs().max() < 1e-9


def test_argument_errors():
    mdp = river_swim(3, dtype=F64)
    with pytest.raises(ValueError, match="num_samples must be >= 1"):
        sample_transitions(mdp, 0)
    with pytest.raises(ValueError, match="reward_noise"):
        sample_transitions(mdp, 2, reward_noise=-1.0)
    with pytest.raises(ValueError, match="repeats"):
        generative_model_curve(mdp, [2], repeats=0)
    samples = sample_transitions(mdp, 2, generator=gen(0))
    with pytest.raises(ValueError, match="num_states"):
        empirical_mdp(samples, num_states=4, gamma=0.9)
    assert loglog_slope([1, 10, 100], [3.0, 0.3, 0.03]) == pytest.approx(-1.0)
