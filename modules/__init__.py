"""rlblocks.modules: policies and networks (MLP actor-critic, tabular policies, the collection-time Gaussian
sampler), exploration bonuses (counts, hashed counts, RND), bandit agents, and LQR / iLQR controllers as TorchRL
policies."""

from .actor_critic import POLICIES, mlp_actor_critic, orthogonal_init_
from .bandits import (
    UCB1,
    BanditAgent,
    EpsilonGreedy,
    LinUCB,
    ThompsonSampling,
    sample_beta,
    sample_gamma,
    sherman_morrison,
)
from .bonuses import CountBonus, HashCountBonus, RNDBonus, count_bonus, simhash_bits, simhash_code
from .controllers import LinearFeedbackPolicy, MPCPolicy
from .gaussian_sampler import GaussianSampler, collection_policy
from .tabular_policy import TabularPolicy

__all__ = [
    "CountBonus",
    "HashCountBonus",
    "RNDBonus",
    "count_bonus",
    "simhash_bits",
    "simhash_code",
    "BanditAgent",
    "EpsilonGreedy",
    "GaussianSampler",
    "LinUCB",
    "LinearFeedbackPolicy",
    "MPCPolicy",
    "TabularPolicy",
    "ThompsonSampling",
    "UCB1",
    "POLICIES",
    "collection_policy",
    "mlp_actor_critic",
    "orthogonal_init_",
    "sample_beta",
    "sample_gamma",
    "sherman_morrison",
]
