"""Runnable scripts that compose the library's parts; ``rlblocks list`` / ``rlblocks run NAME``.

Each recipe module defines a ``Config`` dataclass and ``main(argv=None, prog=..., defaults=None)``. The
registry maps the command-line name to the module, a one-line description and the recipe's own defaults
(several recipes share one script), so listing imports nothing heavy.
"""

_PG = "rlblocks.recipes.policy_gradient"
_HOPPER = {"env": "Hopper-v5", "total_frames": 200_000, "frames_per_batch": 2048, "gamma": 0.99, "lr": 3e-4}
# sb3-contrib TRPO's critic set-up: 10 epochs of 128-sample MSE steps, no gradient clipping, 15 CG iterations
_TRPO = {"loss": "trpo", "minibatch_size": 128, "critic_coeff": 1.0, "max_grad_norm": 0.0, "cg_iters": 15}

RECIPES: dict[str, tuple[str, str, dict]] = {
    "gridworld-planning": (
        "rlblocks.recipes.gridworld_planning",
        "Solve a slippery gridworld with value and policy iteration; PNG of the value map with policy arrows.",
        {},
    ),
    "reinforce-cartpole": (
        _PG,
        "REINFORCE with a learned baseline on CartPole-v1.",
        {"env": "CartPole-v1", "loss": "reinforce", "gamma": 0.99, "lr": 3e-3, "frames_per_batch": 2000,
         "total_frames": 100_000},
    ),
    "ppo-pendulum": (_PG, "PPO (clip) on Pendulum-v1 (the first run: ~2 min on 2 cores); --loss torchrl-ppo runs "
                     "TorchRL's ClipPPOLoss instead; --backend process|ray --workers N scales collection out.",
                     {"loss": "ppo"}),
    "trpo-pendulum": (_PG, "TRPO (CG natural gradient + KL line search) on Pendulum-v1.", _TRPO),
    "npg-pendulum": (_PG, "Natural policy gradient (normalised step) on Pendulum-v1.", {**_TRPO, "loss": "npg"}),
    "bc-fetchreach": (
        "rlblocks.recipes.bc_fetchreach",
        "Behavioural cloning from LeRobot demonstrations, then the success rate on FetchReach-v4.",
        {},
    ),
    "dagger-fetchreach": (
        "rlblocks.recipes.dagger_fetchreach",
        "Success vs expert labels on FetchReach-v4: BC on growing demo sets against DAgger rounds (PNG).",
        {},
    ),
    "dagger-pointmaze": (
        "rlblocks.recipes.dagger_pointmaze",
        "Compounding errors on PointMaze Medium: success vs expert labels for BC, DAgger, short-prefix BC (PNG).",
        {},
    ),
    "maxent-irl-gridworld": (
        "rlblocks.recipes.maxent_irl_gridworld",
        "Tabular MaxEnt IRL on the 4x7 cliff world; true vs recovered reward heatmaps (PNG).",
        {},
    ),
    "maxent-irl-pointmaze": (
        "rlblocks.recipes.maxent_irl_pointmaze",
        "Continuous MaxEnt IRL from LeRobot demos on PointMaze (U-maze): learned reward map, success vs expert (PNG).",
        {},
    ),
    "record": (
        "rlblocks.recipes.record",
        "Roll a scripted expert out on FetchReach / PointMaze and write a LeRobot v3.0 dataset.",
        {},
    ),
    "cpi-gridworld": (
        "rlblocks.recipes.cpi_gridworld",
        "Conservative vs greedy policy iteration (exact, noisy, Monte Carlo advantages) on a slippery gridworld.",
        {},
    ),
    "exploration-riverswim": (
        "rlblocks.recipes.exploration_riverswim",
        "Regret curves of PSRL, UCRL2 and epsilon-greedy Q-learning on RiverSwim (H=20, 1e5 steps); PNG + CSV.",
        {},
    ),
    "fitted-q-cartpole": (
        "rlblocks.recipes.fitted_q_cartpole",
        "Fitted Q-learning (target network, replay, epsilon-greedy) on CartPole-v1; --loss torchrl-dqn runs "
        "TorchRL's DQNLoss in the same loop.",
        {},
    ),
    "ppo-bonus": (
        "rlblocks.recipes.ppo_bonus",
        "PPO with and without a count bonus (beta / sqrt(N(s))) on a 20-state chain with a distractor; PNG + CSV.",
        {},
    ),
    "ppo-hopper": (_PG, "PPO (clip) on MuJoCo Hopper-v5.", {"loss": "ppo", **_HOPPER}),
    "trpo-hopper": (_PG, "TRPO on MuJoCo Hopper-v5.", {**_TRPO, **_HOPPER, "lr": 1e-3}),
}

__all__ = ["RECIPES"]
