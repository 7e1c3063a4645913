"""rlblocks.collectors: building collectors for every backend (direct, process, ray), and the glue that plugs expert
relabelling, bonuses, learned rewards and bandit loops into collection and replay."""

from .bandits import run_bandit
from .bonus_transforms import BonusRelabel, IntrinsicBonus
from .build import make_collector, reseed_collector
from .dagger import ExpertRelabel
from .learned_reward import LearnedReward
from .vector_gym_env import VectorGymCollector, VectorGymEnv

__all__ = [
    "BonusRelabel",
    "IntrinsicBonus",
    "ExpertRelabel",
    "LearnedReward",
    "VectorGymCollector",
    "VectorGymEnv",
    "make_collector",
    "reseed_collector",
    "run_bandit",
]
