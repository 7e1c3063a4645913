"""rlblocks.modules: policies and networks (MLP actor-critic, tabular policies, the collection-time Gaussian
sampler), exploration bonuses (counts, hashed counts, RND), bandit agents, and LQR / iLQR controllers as TorchRL
policies."""

from .actor_critic import mlp_actor_critic, orthogonal_init_
from .bandits import (
    UCB1,
    BanditAgent,
    EpsilonGreedy,
    LinUCB,
    ThompsonSampling,
)
from .bonuses import CountBonus, HashCountBonus, RNDBonus
from .controllers import LinearFeedbackPolicy, MPCPolicy
from .conv_encoder import ConvEncoder, ImageStateMLP, SpatialSoftmax
from .gaussian_sampler import GaussianSampler, collection_policy
from .tabular_policy import TabularPolicy

__all__ = [
    "CountBonus",
    "HashCountBonus",
    "RNDBonus",
    "BanditAgent",
    "ConvEncoder",
    "ImageStateMLP",
    "SpatialSoftmax",
    "EpsilonGreedy",
    "GaussianSampler",
    "LinUCB",
    "LinearFeedbackPolicy",
    "MPCPolicy",
    "TabularPolicy",
    "ThompsonSampling",
    "UCB1",
    "collection_policy",
    "mlp_actor_critic",
    "orthogonal_init_",
]
