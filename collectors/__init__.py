"""rlblocks.collectors: building collectors for every backend (direct, process, ray), and the glue that plugs expert
relabelling, bonuses, learned rewards and bandit loops into collection and replay."""

from .bandits import run_bandit
from .bonus_transforms import BonusRelabel, IntrinsicBonus
from .build import BACKENDS, make_collector, reseed_collector
from .dagger import ExpertRelabel, expert_action
from .fast_rollout import VectorGymEnv, epoch_minibatches, loss_data_keys
from .learned_reward import LearnedReward

__all__ = [
    "BACKENDS",
    "BonusRelabel",
    "IntrinsicBonus",
    "ExpertRelabel",
    "LearnedReward",
    "VectorGymEnv",
    "epoch_minibatches",
    "expert_action",
    "loss_data_keys",
    "make_collector",
    "reseed_collector",
    "run_bandit",
]
