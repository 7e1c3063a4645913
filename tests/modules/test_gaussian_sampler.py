"""GaussianSampler draws from the actor's own distribution: its log-prob is the actor's ``get_dist`` log-prob of the
same action, its mean action is the actor's deterministic one, its samples have the actor's moments, and it sees
the actor's weight updates (shared parameters)."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal

from rlblocks.modules import GaussianSampler


def _actor(dim=2, dist=IndependentNormal, extractor=None):
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 16), nn.Tanh(), nn.Linear(16, dim * (2 if extractor else 1)))
    head = extractor or AddStateIndependentNormalScale(dim)
    module = TensorDictModule(nn.Sequential(net, head), in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=dist, return_log_prob=True)


def test_log_prob_equals_the_actors_distribution_and_moments_match():
    actor = _actor()
    with torch.no_grad():
        actor.module[0].module[1].state_independent_scale.copy_(torch.tensor([0.3, -0.5]))  # distinct scales
    sampler = GaussianSampler(actor)
    td = TensorDict({"observation": torch.randn(5, 3)}, [5])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        out = sampler(td.clone())
        dist = actor.get_dist(td.clone())
        torch.testing.assert_close(out["action_log_prob"], dist.log_prob(out["action"]))
        torch.testing.assert_close(out["loc"], dist.mean)
        big = TensorDict({"observation": td["observation"][:1].expand(40_000, 3)}, [40_000])
        draws = sampler(big)["action"]
    torch.testing.assert_close(draws.mean(0), dist.mean[0], atol=0.02, rtol=0)  # s.e. ~ 1.6 / 200
    torch.testing.assert_close(draws.std(0), dist.stddev[0], atol=0.02, rtol=0)


def test_mean_action_under_deterministic_exploration_equals_the_actors():
    actor = _actor()
    sampler = GaussianSampler(actor)
    td = TensorDict({"observation": torch.randn(4, 3)}, [4])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        ours, theirs = sampler(td.clone()), actor(td.clone())
    torch.testing.assert_close(ours["action"], theirs["action"])
    torch.testing.assert_close(ours["action_log_prob"], theirs["action_log_prob"])


def test_parameters_are_shared_with_the_actor():
    actor = _actor()
    sampler = GaussianSampler(actor)
    assert {id(p) for p in sampler.parameters()} == {id(p) for p in actor.parameters()}
    td = TensorDict({"observation": torch.randn(4, 3)}, [4])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        before = sampler(td.clone())["action"]
        for p in actor.parameters():
            p.add_(0.1)
        after, theirs = sampler(td.clone())["action"], actor(td.clone())["action"]
    assert (after - before).abs().min() > 0
    torch.testing.assert_close(after, theirs)


def test_other_distributions_are_rejected_with_the_fix():
    with pytest.raises(TypeError, match="use the ProbabilisticActor itself"):
        GaussianSampler(_actor(dist=TanhNormal, extractor=NormalParamExtractor()))
    with pytest.raises(TypeError, match="ProbabilisticActor"):
        GaussianSampler(nn.Linear(2, 2))
