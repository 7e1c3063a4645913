"""rlblocks.collectors: glue that plugs expert relabelling, bonuses and bandit loops into TorchRL collectors."""

from .bandit_loop import run_bandit
from .bonus_transforms import BonusRelabel, IntrinsicBonus
from .dagger import ExpertRelabel, expert_action
from .fast_rollout import VectorGymEnv, epoch_minibatches, loss_data_keys
from .learned_reward import LearnedReward

__all__ = [
    "BonusRelabel",
    "IntrinsicBonus",
    "ExpertRelabel",
    "LearnedReward",
    "VectorGymEnv",
    "epoch_minibatches",
    "expert_action",
    "loss_data_keys",
    "run_bandit",
]
