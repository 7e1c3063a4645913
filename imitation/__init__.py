"""rlblocks.imitation: LeRobot datasets as TorchRL replay buffers, behavioural cloning, DAgger, experts and their
demonstrations, maximum-entropy IRL."""

from .bc import BCLoss, bc_actor, bc_nll, success_of, train_bc
from .dagger import MixturePolicy, aggregate, beta_schedule, dagger, evaluate_policy
from .demos import GOAL_ENV_KEY_MAP, check_record_flags, goal_env_expert, record_demos, robot_type_of
from .experts import FetchReachController, MazePDController, fetch_reach_expert, maze_next_cells, pointmaze_expert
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
from .maxent_irl import empirical_visitation, expert_feature_expectations, maxent_irl, maxent_irl_objective
from .maxent_irl_continuous import discounted_returns, feature_expectations, maxent_irl_continuous
from .maxent_irl_features import (
    LinearReward,
    QuadraticFeatures,
    RBFFeatures,
    StateActionFeatures,
    discounted_episode_sums,
    episode_index,
    maxent_irl_loss,
    projected_ascent_step,
)

__all__ = [
    "LinearReward",
    "QuadraticFeatures",
    "RBFFeatures",
    "StateActionFeatures",
    "discounted_episode_sums",
    "discounted_returns",
    "episode_index",
    "feature_expectations",
    "maxent_irl_continuous",
    "maxent_irl_loss",
    "projected_ascent_step",
    "BCLoss",
    "GOAL_ENV_KEY_MAP",
    "bc_actor",
    "check_record_flags",
    "goal_env_expert",
    "record_demos",
    "robot_type_of",
    "success_of",
    "FetchReachController",
    "LeRobotFormatError",
    "LeRobotMeta",
    "LeRobotReplayBuffer",
    "LeRobotWriter",
    "MazePDController",
    "MixturePolicy",
    "aggregate",
    "bc_nll",
    "beta_schedule",
    "dagger",
    "empirical_visitation",
    "evaluate_policy",
    "expert_feature_expectations",
    "fetch_reach_expert",
    "load_lerobot",
    "maxent_irl",
    "maxent_irl_objective",
    "maze_next_cells",
    "pointmaze_expert",
    "record",
    "stats_transform",
    "train_bc",
    "write_lerobot",
]
