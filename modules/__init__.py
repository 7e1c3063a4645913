"""rlblocks.modules: policies and networks (tabular policies, the collection-time Gaussian sampler), exploration
bonuses (counts, hashed counts, RND), bandit agents, and LQR / iLQR controllers as TorchRL policies."""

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
from .gaussian_sampler import GaussianSampler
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
    "sample_beta",
    "sample_gamma",
    "sherman_morrison",
]
