"""Runnable scripts that compose the library's parts; ``rlblocks list`` / ``rlblocks run NAME``.

Each recipe module defines a ``Config`` dataclass and ``main(argv=None, prog=..., defaults=None)``; one module per
algorithm family, whose ``PRESETS`` (recipe name -> the defaults it changes) hold the variants it runs (e.g.
``ppo.py``: ppo-pendulum, ppo-hopper). The registry maps the command-line name to the module and a one-line
description, so listing imports nothing heavy.
"""

RECIPES: dict[str, tuple[str, str]] = {
    "gridworld-planning": (
        "rlblocks.recipes.gridworld_planning",
        "Solve a slippery gridworld with value and policy iteration; PNG of the value map with policy arrows.",
    ),
    "reinforce-cartpole": ("rlblocks.recipes.reinforce", "REINFORCE with a learned baseline on CartPole-v1."),
    "ppo-pendulum": ("rlblocks.recipes.ppo", "PPO (clip) on Pendulum-v1 (the first run: ~30 s on 2 cores); --loss "
                     "torchrl-ppo runs TorchRL's ClipPPOLoss instead; --backend process|ray --workers N scales "
                     "collection out."),
    "trpo-pendulum": ("rlblocks.recipes.trpo", "TRPO (CG natural gradient + KL line search) on Pendulum-v1."),
    "npg-pendulum": ("rlblocks.recipes.trpo", "Natural policy gradient (normalised step) on Pendulum-v1."),
    "bc-fetchreach": (
        "rlblocks.recipes.bc_fetchreach",
        "Behavioural cloning from LeRobot demonstrations, then the success rate on FetchReach-v4.",
    ),
    "bc-pixels": (
        "rlblocks.recipes.bc_pixels",
        "BC from pixels through a LeRobot h264 video dataset on PointMaze: the state lacks the goal, only the image "
        "shows it; success of expert / pixel BC / no-image BC (PNG).",
    ),
    "dagger-fetchreach": (
        "rlblocks.recipes.dagger_fetchreach",
        "Success vs expert labels on FetchReach-v4: BC on growing demo sets against DAgger rounds (PNG).",
    ),
    "dagger-pointmaze": (
        "rlblocks.recipes.dagger_pointmaze",
        "Compounding errors on PointMaze Medium: success vs expert labels, BC / DAgger / expert-driven rounds (PNG).",
    ),
    "maxent-irl-gridworld": (
        "rlblocks.recipes.maxent_irl_gridworld",
        "Tabular MaxEnt IRL on the 4x7 cliff world; true vs recovered reward heatmaps (PNG).",
    ),
    "maxent-irl-pointmaze": (
        "rlblocks.recipes.maxent_irl_pointmaze",
        "Continuous MaxEnt IRL from LeRobot demos on PointMaze (U-maze): learned reward map, success vs expert (PNG).",
    ),
    "maxent-irl-pointmaze-medium": (
        "rlblocks.recipes.maxent_irl_pointmaze",
        "The same on PointMaze Medium (a goal 7 cells and 4 turns away, behind a wall): reward map, success (PNG).",
    ),
    "record": (
        "rlblocks.recipes.record",
        "Roll a scripted expert out on FetchReach / PointMaze and write a LeRobot v3.0 dataset.",
    ),
    "cpi-gridworld": (
        "rlblocks.recipes.cpi_gridworld",
        "Conservative vs greedy policy iteration (exact, noisy, Monte Carlo advantages) on a slippery gridworld.",
    ),
    "exploration-riverswim": (
        "rlblocks.recipes.exploration_riverswim",
        "Regret curves of PSRL, UCRL2 and epsilon-greedy Q-learning on RiverSwim (H=20, 1e5 steps); PNG + CSV.",
    ),
    "fitted-q-cartpole": (
        "rlblocks.recipes.fitted_q_cartpole",
        "Fitted Q-learning (target network, replay, epsilon-greedy) on CartPole-v1; --loss torchrl-dqn runs "
        "TorchRL's DQNLoss in the same loop.",
    ),
    "ppo-bonus": (
        "rlblocks.recipes.ppo_bonus",
        "PPO with and without a count bonus (beta / sqrt(N(s))) on a 20-state chain with a distractor; PNG + CSV.",
    ),
    "ppo-hopper": ("rlblocks.recipes.ppo", "PPO (clip) on MuJoCo Hopper-v5."),
    "trpo-hopper": ("rlblocks.recipes.trpo", "TRPO on MuJoCo Hopper-v5."),
}

__all__ = ["RECIPES"]
