"""rlblocks.imitation: LeRobot datasets as TorchRL replay buffers, behavioural cloning, DAgger, experts and their
demonstrations, maximum-entropy IRL."""

from .bc import BCLoss, bc_actor, success_of, train_bc
from .dagger import MixturePolicy, aggregate, beta_schedule, dagger, evaluate_policy
from .demos import GOAL_ENV_KEY_MAP, record_demos
from .experts import fetch_reach_expert, pointmaze_expert
from .lerobot import (
    LeRobotFormatError,
    LeRobotMeta,
    LeRobotReplayBuffer,
    LeRobotWriter,
    load_lerobot,
    record,
    stats_transform,
    write_lerobot,
)
from .maxent_irl import expert_feature_expectations, maxent_irl, maxent_irl_objective
from .maxent_irl_continuous import feature_expectations, maxent_irl_continuous
from .maxent_irl_features import (
    ConcatFeatures,
    LinearReward,
    QuadraticFeatures,
    RBFFeatures,
    StateActionFeatures,
    feature_gap_noise_floor,
)

__all__ = [
    "ConcatFeatures",
    "feature_gap_noise_floor",
    "LinearReward",
    "QuadraticFeatures",
    "RBFFeatures",
    "StateActionFeatures",
    "feature_expectations",
    "maxent_irl_continuous",
    "BCLoss",
    "GOAL_ENV_KEY_MAP",
    "bc_actor",
    "record_demos",
    "success_of",
    "LeRobotFormatError",
    "LeRobotMeta",
    "LeRobotReplayBuffer",
    "LeRobotWriter",
    "MixturePolicy",
    "aggregate",
    "beta_schedule",
    "dagger",
    "evaluate_policy",
    "expert_feature_expectations",
    "fetch_reach_expert",
    "load_lerobot",
    "maxent_irl",
    "maxent_irl_objective",
    "pointmaze_expert",
    "record",
    "stats_transform",
    "train_bc",
    "write_lerobot",
]
