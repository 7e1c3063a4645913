"""TorchRL environments and the tabular MDP factories of the course."""

from .bandits import BanditEnv, ContextualBanditEnv
from .control import (
    LinearQuadraticEnv,
    cartpole_cost,
    cartpole_dynamics,
    pendulum_cost,
    pendulum_dynamics,
)
from .goal_env import GoalFlatten, SuccessReader, make_goal_env
from .gridworld_plot import plot_gridworld
from .tabular_mdp_env import TabularMDPEnv
from .tabular_mdps import GRID_ACTIONS, chain, gridworld, random_mdp, river_swim

__all__ = [
    "BanditEnv",
    "ContextualBanditEnv",
    "GRID_ACTIONS",
    "GoalFlatten",
    "LinearQuadraticEnv",
    "SuccessReader",
    "TabularMDPEnv",
    "cartpole_cost",
    "cartpole_dynamics",
    "chain",
    "gridworld",
    "make_goal_env",
    "pendulum_cost",
    "pendulum_dynamics",
    "plot_gridworld",
    "random_mdp",
    "river_swim",
]
