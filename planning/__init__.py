"""Planning and control on known or learned models.

The TabularMDP and its dynamic programming (evaluation, occupancy, value and policy iteration, soft value iteration),
conservative policy iteration, optimism and posterior sampling in unknown MDPs (UCRL2, PSRL and their regret),
planning with a generative model, LQR and iLQR, learned dynamics and the model-based TorchRL env with CEM.
"""

from .box_qp import box_qp
from .cpi import (
    compare_with_greedy,
    conservative_policy_iteration,
    cpi_lower_bound,
    cpi_step_size,
    estimate_policy_advantage,
    mixture,
    sample_advantage,
)
from .dynamic_programming import policy_iteration, value_iteration
from .evaluation import (
    advantage,
    as_policy,
    bellman_expectation,
    bellman_optimality,
    greedy,
    occupancy,
    performance_difference,
    policy_evaluation,
    q_values,
)
from .extended_vi import (
    backward_induction,
    evaluate_finite_horizon,
    extended_value_iteration,
    l1_optimistic_transition,
    ucrl2_confidence,
)
from .generative_model import (
    empirical_mdp,
    generative_model_curve,
    plan_with_generative_model,
    sample_transitions,
)
from .ilqr import ilqr
from .learned_model import DynamicsModel, collect_transitions, fit_dynamics
from .linalg import bicgstab
from .linearize import linearize, quadratize, quadratize_final
from .lqr import dare_residual, lqr
from .optimism import PSRL, UCRL2, EpisodicLearner, EpsilonGreedyQLearning
from .regret import run_episodic
from .soft import soft_bellman_optimality, soft_value_iteration
from .tabular_mdp import TabularMDP

_MODEL_ENV = ("ModelEnv", "cem_planner")


def __getattr__(name: str):
    """The TorchRL model-based env and CEM planner load ``torchrl.envs`` on first use, not on ``import planning``."""
    if name in _MODEL_ENV:
        from . import model_env

        return getattr(model_env, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    *_MODEL_ENV,
    "DynamicsModel",
    "EpisodicLearner",
    "EpsilonGreedyQLearning",
    "PSRL",
    "TabularMDP",
    "UCRL2",
    "advantage",
    "as_policy",
    "backward_induction",
    "bellman_expectation",
    "bellman_optimality",
    "bicgstab",
    "box_qp",
    "collect_transitions",
    "compare_with_greedy",
    "conservative_policy_iteration",
    "cpi_lower_bound",
    "cpi_step_size",
    "dare_residual",
    "empirical_mdp",
    "estimate_policy_advantage",
    "evaluate_finite_horizon",
    "extended_value_iteration",
    "fit_dynamics",
    "generative_model_curve",
    "greedy",
    "ilqr",
    "l1_optimistic_transition",
    "linearize",
    "lqr",
    "mixture",
    "occupancy",
    "performance_difference",
    "plan_with_generative_model",
    "policy_evaluation",
    "policy_iteration",
    "q_values",
    "quadratize",
    "quadratize_final",
    "run_episodic",
    "sample_advantage",
    "sample_transitions",
    "soft_bellman_optimality",
    "soft_value_iteration",
    "ucrl2_confidence",
    "value_iteration",
]
