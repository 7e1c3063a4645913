"""The pure math of rlblocks.losses.functional: hand-computed values, TorchRL equivalences, shape errors."""

import math

import pytest
import torch
from torch import distributions as D
from torchrl.modules import TanhNormal
from torchrl.objectives.value.functional import reward2go

from rlblocks.losses.functional import (
    clipped_surrogate,
    explained_variance,
    kl_divergence,
    likelihood_ratio,
    reward_to_go,
    standardize,
)


def test_likelihood_ratio_values_and_gradient():
    old = torch.tensor([math.log(0.5), math.log(0.2)])
    new = torch.tensor([math.log(0.25), math.log(0.4)], requires_grad=True)
    r = likelihood_ratio(new, old)
    torch.testing.assert_close(r, torch.tensor([0.5, 2.0]))
    r.sum().backward()  # d exp(l - l_old) / dl = r
    torch.testing.assert_close(new.grad, torch.tensor([0.5, 2.0]))


def test_likelihood_ratio_errors_name_the_fix():
    with pytest.raises(ValueError, match="unsqueeze"):
        likelihood_ratio(torch.zeros(3), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="detach"):
        likelihood_ratio(torch.zeros(3), torch.zeros(3, requires_grad=True))


def test_clipped_surrogate_hand_computed():
    ratio = torch.tensor([0.5, 0.5, 1.0, 1.5, 1.5, 1.1])
    adv = torch.tensor([1.0, -1.0, 2.0, 1.0, -1.0, -3.0])
    obj, clipped = clipped_surrogate(ratio, adv, 0.2)
    # min(r A, clip(r) A): (0.5, 0.8) -> 0.5; (-0.5, -0.8) -> -0.8; 2; (1.5, 1.2) -> 1.2; (-1.5, -1.2) -> -1.5; -3.3
    torch.testing.assert_close(obj, torch.tensor([0.5, -0.8, 2.0, 1.2, -1.5, -3.3]))
    assert clipped.tolist() == [True, True, False, True, True, False]


def test_clipped_surrogate_gradient_vanishes_only_where_clipping_binds():
    ratio = torch.tensor([0.5, 0.5, 1.5, 1.5], requires_grad=True)
    adv = torch.tensor([1.0, -1.0, 1.0, -1.0])
    obj, _ = clipped_surrogate(ratio, adv, 0.2)
    obj.sum().backward()
    # r < 1-eps with A > 0: unclipped term is the min -> gradient A; with A < 0 the clipped constant binds -> 0
    torch.testing.assert_close(ratio.grad, torch.tensor([1.0, 0.0, 0.0, -1.0]))


def test_clipped_surrogate_validates_epsilon():
    with pytest.raises(ValueError, match="0.2"):
        clipped_surrogate(torch.ones(2), torch.ones(2), 1.5)


def test_reward_to_go_hand_computed_with_episode_boundaries():
    reward = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]).unsqueeze(-1)
    done = torch.tensor([False, True, False, False, True]).unsqueeze(-1)
    g = reward_to_go(reward, done, 0.5)
    # episode 1: G1 = 2, G0 = 1 + 0.5*2 = 2; episode 2: G4 = 5, G3 = 4 + 2.5 = 6.5, G2 = 3 + 3.25 = 6.25
    torch.testing.assert_close(g.squeeze(-1), torch.tensor([2.0, 2.0, 6.25, 6.5, 5.0]))


def test_reward_to_go_cut_episode_is_not_bootstrapped():
    g = reward_to_go(torch.ones(3, 1), torch.zeros(3, 1, dtype=torch.bool), 1.0)
    torch.testing.assert_close(g.squeeze(-1), torch.tensor([3.0, 2.0, 1.0]))


def test_reward_to_go_matches_torchrl_reward2go_on_batched_trajectories():
    g = torch.Generator().manual_seed(0)
    reward = torch.randn(4, 20, 1, generator=g, dtype=torch.float64)
    done = torch.rand(4, 20, 1, generator=g) < 0.2
    done[:, -1] = True  # reward2go needs every trajectory to end inside the batch
    ours = reward_to_go(reward, done, 0.9, time_dim=-2)
    torch.testing.assert_close(ours, reward2go(reward, done, 0.9, time_dim=-2))


def test_reward_to_go_errors():
    with pytest.raises(ValueError, match="same shape"):
        reward_to_go(torch.ones(3, 1), torch.ones(3), 0.9)
    with pytest.raises(ValueError, match="gamma"):
        reward_to_go(torch.ones(3, 1), torch.ones(3, 1), 1.5)


def test_kl_categorical_hand_computed():
    p = D.Categorical(probs=torch.tensor([0.5, 0.5]))
    q = D.Categorical(probs=torch.tensor([0.25, 0.75]))
    expected = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)
    torch.testing.assert_close(kl_divergence(p, q), torch.tensor(expected))
    torch.testing.assert_close(kl_divergence(p, q, method="sample", num_samples=100_000), torch.tensor(expected),
                               atol=0.01, rtol=0)  # fmt: skip


def test_kl_tanh_normal_is_the_base_normal_kl():
    loc0, scale0 = torch.tensor([[0.0, 0.5]]), torch.tensor([[1.0, 0.5]])
    loc1, scale1 = torch.tensor([[0.3, 0.0]]), torch.tensor([[0.8, 0.6]])
    exact = sum(
        math.log(s1 / s0) + (s0**2 + (m0 - m1) ** 2) / (2 * s1**2) - 0.5
        for m0, s0, m1, s1 in zip(
            loc0[0].tolist(), scale0[0].tolist(), loc1[0].tolist(), scale1[0].tolist(), strict=True
        )  # fmt: skip
    )
    p, q = TanhNormal(loc0, scale0), TanhNormal(loc1, scale1)
    torch.testing.assert_close(kl_divergence(p, q), torch.tensor([exact]))
    torch.manual_seed(0)
    n = 200_000
    mc = kl_divergence(p, q, method="sample", num_samples=n)
    # the per-sample log-ratio has a standard deviation below 2 here: 5 standard errors
    assert abs(mc.item() - exact) < 5 * 2 / math.sqrt(n)


def test_kl_falls_back_to_sampling_where_torch_has_no_closed_form():
    # TanhNormals with different bounds are different bijections: no closed form is registered for the pair
    p = TanhNormal(torch.zeros(1), torch.ones(1), low=-1.0, high=1.0)
    q = TanhNormal(torch.zeros(1), torch.ones(1), low=-1.0, high=1.5)
    with pytest.raises(NotImplementedError, match="method='sample'"):
        kl_divergence(p, q, method="analytic")
    samples = p.sample((64,))
    auto = kl_divergence(p, q, samples=samples)
    torch.testing.assert_close(auto, (p.log_prob(samples) - q.log_prob(samples)).mean(0))


def test_kl_given_samples_is_deterministic_and_differentiable_in_q():
    p = D.Normal(torch.zeros(3), torch.ones(3))
    loc = torch.zeros(3, requires_grad=True)
    x = p.sample((10,))
    kl = kl_divergence(p, D.Normal(loc, torch.ones(3)), method="sample", samples=x)
    torch.testing.assert_close(kl, kl_divergence(p, D.Normal(loc, torch.ones(3)), method="sample", samples=x))
    kl.sum().backward()  # d/dloc mean_k (x_k - loc)^2 / 2 = -(mean_k x_k - loc)
    torch.testing.assert_close(loc.grad, -x.mean(0))


def test_standardize_and_explained_variance():
    x = torch.tensor([1.0, 2.0, 3.0, 4.0])
    z = standardize(x)
    torch.testing.assert_close(z.mean(), torch.tensor(0.0))
    torch.testing.assert_close(z.std(), torch.tensor(1.0))
    target = torch.tensor([[1.0], [2.0], [3.0], [4.0]])
    torch.testing.assert_close(explained_variance(target, target), torch.tensor([1.0]))
    # predicting the mean explains nothing; residual variance = 1.25 = Var(target) -> 0
    torch.testing.assert_close(explained_variance(torch.full_like(target, 2.5), target), torch.tensor([0.0]))
    with pytest.raises(ValueError, match="two elements"):
        standardize(torch.ones(1))


def test_clipped_surrogate_asymmetric_range_clips_each_side_by_its_own_epsilon():
    ratio = torch.tensor([0.5, 0.95, 1.2, 1.5])
    obj, clipped = clipped_surrogate(ratio, torch.ones(4), (0.1, 0.3))  # A > 0: min(r, clip(r, 0.9, 1.3))
    torch.testing.assert_close(obj, torch.tensor([0.5, 0.95, 1.2, 1.3]))
    assert clipped.tolist() == [True, False, False, True]
    obj, _ = clipped_surrogate(ratio, -torch.ones(4), (0.1, 0.3))  # A < 0: min(-r, -clip(r)) = -max(r, clip(r))
    torch.testing.assert_close(obj, -torch.tensor([0.9, 0.95, 1.2, 1.5]))
    bounds = (torch.tensor(0.1), torch.tensor(0.3))  # a loss's buffers
    torch.testing.assert_close(clipped_surrogate(ratio, torch.ones(4), bounds)[0], torch.tensor([0.5, 0.95, 1.2, 1.3]))
    with pytest.raises(ValueError, match="eps_low"):
        clipped_surrogate(ratio, torch.ones(4), (1.0, 0.2))
    with pytest.raises(ValueError, match="pair"):
        clipped_surrogate(ratio, torch.ones(4), (0.1, 0.2, 0.3))
