"""rlblocks.collectors: building collectors for every backend (direct, process, ray), and the glue that plugs expert
relabelling, bonuses, learned rewards and bandit loops into collection and replay."""

from .bandits import run_bandit
from .bonus_transforms import BonusRelabel, IntrinsicBonus
from .build import BACKENDS, make_collector, reseed_collector
from .dagger import ExpertRelabel, expert_action
from .learned_reward import LearnedReward
from .vector_gym_env import VectorGymEnv

__all__ = [
    "BACKENDS",
    "BonusRelabel",
    "IntrinsicBonus",
    "ExpertRelabel",
    "LearnedReward",
    "VectorGymEnv",
    "expert_action",
    "make_collector",
    "reseed_collector",
    "run_bandit",
]
