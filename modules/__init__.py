"""rlblocks.modules (components land here issue by issue; see README)."""

from .bandits import UCB1, BanditAgent, EpsilonGreedy
from .controllers import LinearFeedbackPolicy, MPCPolicy
from .gaussian_sampler import GaussianSampler
from .linucb import LinUCB, sherman_morrison
from .tabular import TabularPolicy
from .thompson import ThompsonSampling, sample_beta, sample_gamma

__all__ = [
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
