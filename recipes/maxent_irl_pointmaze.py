"""maxent-irl-pointmaze: continuous MaxEnt IRL from LeRobot demonstrations on PointMaze (U-maze, Medium), from scratch.

The scripted expert (``pointmaze_expert``: shortest-path waypoints + PD, Gaussian action noise) is recorded as a
LeRobot v3.0 dataset (or an existing one is given with ``--dataset``) and read back with ``load_lerobot``. The task
is ``PointMaze_UMaze-v3`` (``--maze umaze``; ``medium``: ``PointMaze_Medium-v3``, preset
``maxent-irl-pointmaze-medium``) with the start and goal cells fixed (``--start`` / ``--goal``, row,col of its map),
``continuing_task=True`` (the ball may stay at the goal; the env pays 1 per step within 0.45 of it, its success
test) and ``--max-steps`` steps per episode.

Continuous MaxEnt IRL (``maxent_irl_continuous``; Ziebart et al. 2008, Finn et al. 2016) fits a reward linear in
normalised RBF features (``--rbf-grid`` centres per axis over the maze's free area) of the ball's position relative
to the ``desired_goal`` in the observation (``--rbf-frame goal``: the env jitters the goal by up to 0.25 per axis
each reset and success needs the ball within 0.45 of it, so a map of (x, y) alone peaked beside it on some resets),
plus two RBFs of the ball's offset from the goal, of widths ``--goal-rbf`` and ``--goal-rbf-wide`` (the expert's
time parked there, and a slope towards it along the last corridor: without them the map was flat within a cell of
the goal and a fresh PPO maximised it without stopping there), from ``theta = 0`` and a fresh policy (no BC warm
start unless ``--bc-steps``). Each iteration collects ``--policy-steps`` batches of ``--episodes-per-batch`` whole
episodes on the current reward and takes a PPO step on each (``rlblocks.losses.PPOLoss``, advantages normalised
per minibatch: without it the inner policy collapsed mid-run; rewards divided by the running std of their
discounted sums, ``--scale-rewards``: without it the critic could not follow the growing reward, explained variance
~0), then one reward step ``theta += lr (mu_E - mu_pi)`` (``--reward-rule gradient``). The feature counts are
undiscounted by default (``--irl-gamma 1``, Ziebart's finite-horizon counts): the expert's ~70 steps at the goal
then outweigh its passage through each corridor cell, where with 0.99 they did not and the reward kept bumps along
the corridor that trapped a fresh learner. The episodes of a batch run side by side in one
``VectorGymEnv`` (one TorchRL call steps them all), with a ``LearnedReward`` transform writing ``r_theta`` as the
reward (the env's own kept as ``true_reward``, never trained on; with ``--backend process`` or ``ray`` the reward
labels each batch in this process instead).

Then the claim is checked: a fresh PPO agent is trained on the learned reward alone (``--transfer-batches``, env
reward removed; ``--transfer-restarts K``: up to K fresh agents, ending at the first that closes ``--transfer-stop``
of the way from its first batch's learned return to the demonstrations', the one of the highest learned return kept:
choices that read the learned reward alone) and evaluated with the IRL policy and the expert (success = at the goal
at the episode's end, deterministic actions). Outputs: CSV logs, ``summary.json`` and a PNG with the learned reward over
the maze (goal and argmax marked), the feature-expectation gap against its noise floor (the gap a policy equal to
the expert would show with as many episodes), and the success rates.

    rlblocks run maxent-irl-pointmaze --seed 1
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from rlblocks.collectors.build import make_collector
from rlblocks.recipes._config import BACKEND_HELP, WORKERS_HELP, check_workers, flag, parse_config, valid_backend
from rlblocks.recipes.checkpoint import load_checkpoint, save_checkpoint, seed_everything
from rlblocks.recipes.demo_folders import find_dataset
from rlblocks.recipes.figures import save_figure
from rlblocks.recipes.metrics import MetricsCSV
from rlblocks.recipes.run_dir import RunDir, default_out_dir, recipe_name

ENV_ID = "PointMaze_UMaze-v3"
FLAT_ENV_ID = "rlblocks/PointMazeFlat-v3"  # a maze's goal env with its flat observation, for VectorGymEnv
UMAZE = [[1, 1, 1, 1, 1], [1, 0, 0, 0, 1], [1, 1, 1, 0, 1], [1, 0, 0, 0, 1], [1, 1, 1, 1, 1]]
MEDIUM = [[1, 1, 1, 1, 1, 1, 1, 1], [1, 0, 0, 1, 1, 0, 0, 1], [1, 0, 0, 1, 0, 0, 0, 1], [1, 1, 0, 0, 0, 1, 1, 1],
          [1, 0, 0, 1, 0, 0, 0, 1], [1, 0, 1, 0, 0, 1, 0, 1], [1, 0, 0, 0, 1, 0, 0, 1], [1, 1, 1, 1, 1, 1, 1, 1]]
#: --maze: the gymnasium-robotics id and its map (gymnasium_robotics.envs.maze.maps; 1 = wall, cells of size 1)
MAZES = {"umaze": ("PointMaze_UMaze-v3", UMAZE), "medium": ("PointMaze_Medium-v3", MEDIUM)}
#: The recipes this file runs: name -> the defaults it changes. Medium: a goal 7 cells and 4 turns from the start,
#: 4 columns to its right behind a wall (a reward of the distance to the goal alone would trap a learner there);
#: RBFs at the U-maze's spacing (0.5) over its 6 x 6 free area; --keep-best: there the feature gap reached its
#: minimum mid-run and then rose while the reward grew a negative ring around the goal that a fresh learner did not
#: cross (seeds 1, 2: transfer 0% with the last iterate; seed 2: 100% with the smallest-gap one, iteration 17).
#: 10 seeds: transfer 100% on 8, mean 0.83; adding --reward-l2 0.2 gave 7 and 0.75 (bench/RESULTS.md), so not kept.
#: keep-best now also skips rewards that score the demos below the first batch: 20 fresh seeds, 19 at 100%, mean
#: 0.95 (bench/RESULTS.md)
PRESETS = {
    "maxent-irl-pointmaze": {},
    "maxent-irl-pointmaze-medium": {"maze": "medium", "start": "1,1", "goal": "2,5", "max_steps": 200,
                                    "rbf_grid": 13, "keep_best": True},
}
SUCCESS_RADIUS = 0.45  # gymnasium-robotics' PointMaze: success and the sparse reward within this of the goal


@dataclass
class Config:
    dataset: str = flag("", "LeRobot folder (default OUT_DIR/demos, recorded if missing)")
    record_episodes: int = flag(20, "expert episodes to record when it is missing", range="[1, inf)")
    noise: float = flag(0.1, "std of the expert's action noise when recording", range="[0, inf)")
    maze: str = flag("umaze", "the PointMaze layout", choices=tuple(MAZES))
    start: str = flag("1,1", "start cell 'row,col' of the maze's map")
    goal: str = flag("3,3", "goal cell 'row,col' of the maze's map")
    max_steps: int = flag(150, "steps per episode", range="[1, inf)")
    iterations: int = flag(40, "reward updates (outer loop)", range="[1, inf)")
    policy_steps: int = flag(2, "PPO batches per reward update (inner loop)", range="[1, inf)")
    episodes_per_batch: int = flag(16, "whole episodes per collected batch (side by side)", range="[1, inf)")
    reward_rule: str = flag("gradient", "reward step: 'adam' or 'gradient' (projected)", choices=("adam", "gradient"))
    reward_lr: float = flag(0.05, "step size of the reward weights", range="(0, inf)")
    reward_l2: float = flag(0.0, "L2 penalty on the reward weights (weight decay)", range="[0, inf)")
    reward_max_norm: float = flag(0.0, "radius of the reward-weight ball (0: none)", range="[0, inf)")
    replay: int = flag(1, "policy batches (the last ones) each reward step reads", range="[1, inf)")
    importance_weights: bool = flag(False, "weight those episodes by exp(R - log q) (guided cost learning)")
    average_last: int = flag(0, "return the mean of the last N reward iterates (0: the last one)", range="[0, inf)")
    keep_best: bool = flag(False, "return the iterate with the smallest feature gap among those whose reward scores "
                           "the demos above the first (untrained) batch (not with --average-last)")
    bc_steps: int = flag(0, "BC warm start of the actor on the demos (0: none, learn from scratch)", range="[0, inf)")
    bc_lr: float = flag(3e-3, "Adam learning rate of the BC warm start", range="(0, inf)")
    rbf_grid: int = flag(7, "RBF centres per axis over the maze's free area", range="[1, inf)")
    rbf_frame: str = flag("goal", "the RBFs read the ball's (x, y) ('maze') or its offset from desired_goal, in the "
                          "observation, placed at the goal cell ('goal')", choices=("maze", "goal"))
    goal_rbf: float = flag(0.3, "width of one more RBF, of the ball's offset from the goal (0: none)",
                           range="[0, inf)")
    goal_rbf_wide: float = flag(1.0, "width of a second RBF of that offset (0: none), e.g. a cell wide",
                                range="[0, inf)")
    irl_gamma: float = flag(1.0, "discount of the feature counts (1: Ziebart's undiscounted counts)", range="(0, 1]")
    gamma: float = flag(0.99, "PPO discount", range="(0, 1]")
    lr: float = flag(1e-3, "PPO Adam learning rate", range="(0, inf)")
    epochs: int = flag(5, "PPO epochs per batch", range="[1, inf)")
    minibatch_size: int = flag(600, "PPO minibatch size", range="[1, inf)")
    entropy_coeff: float = flag(1e-3, "PPO entropy bonus (the MaxEnt policy's entropy)", range="[0, inf)")
    scale_rewards: bool = flag(True, "PPO (IRL's and the transfer's) on rewards / running std of their returns")
    hidden: int = flag(64, "width of the actor's and critic's two hidden layers", range="[1, inf)")
    transfer_batches: int = flag(100, "batches of a fresh PPO on the learned reward alone (0: skip)",
                                 range="[0, inf)")
    transfer_log_std: float = flag(-0.5, "initial log-std of that fresh PPO's actor (the IRL actor's: -0.5)",
                                   range="[-5, 1]")
    transfer_restarts: int = flag(6, "at most this many fresh PPO runs on the learned reward, stopping at the first "
                                  "that reaches --transfer-stop; the one of the highest learned return (mean of its "
                                  "last 5 batches) is kept and evaluated", range="[1, inf)")
    transfer_stop: float = flag(0.5, "a transfer run that closes this fraction of the way from its first batch's "
                                "learned return to the demonstrations' (same frozen reward) ends the restarts (inf: "
                                "run all)", range="(0, inf]")
    eval_episodes: int = flag(20, "deterministic evaluation episodes (each policy, expert)", range="[0, inf)",
                              shapes_run=False)
    backend: str = flag("direct", BACKEND_HELP, check=valid_backend, shapes_run=False)
    workers: int = flag(1, WORKERS_HELP + "; --episodes-per-batch a multiple of it", range="[1, inf)")
    seed: int = flag(0, "random seed", range="[0, inf)")
    out_dir: str = flag("outputs/maxent-irl-pointmaze", "CSV logs, summary, checkpoint, PNG, recorded demos")
    resume: bool = flag(False, "continue the run in --out-dir after its last finished phase (same settings)")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def maze_map(start: str, goal: str, maze: str = "umaze") -> list:
    """The map of ``maze`` (a key of ``MAZES``) with ``"r"`` (reset) and ``"g"`` (goal) in the given free cells."""
    base = MAZES[maze][1]
    m = [row[:] for row in base]
    for text, mark in ((start, "r"), (goal, "g")):
        try:
            i, j = (int(v) for v in text.split(","))
        except ValueError:
            raise SystemExit(f"cell {text!r}: write it as 'row,col'") from None
        if not (0 <= i < len(base) and 0 <= j < len(base[0])) or base[i][j] == 1:
            raise SystemExit(f"cell {text!r} is not a free cell of the {maze} map {base}")
        m[i][j] = mark
    return m


def cell_center(text: str, maze: str = "umaze") -> torch.Tensor:
    """The (x, y) centre of cell 'row,col' of ``maze``'s map (gymnasium-robotics' frame: cell size 1, the origin at
    the map's centre, rows downwards)."""
    rows, cols = len(MAZES[maze][1]), len(MAZES[maze][1][0])
    i, j = (int(v) for v in text.split(","))
    return torch.tensor([j - (cols - 1) / 2, (rows - 1) / 2 - i])


def free_half_width(maze: str) -> float:
    """Half the side of the maze's free area (inside the outer wall): 1.5 for the 5x5 U-maze, 3 for Medium."""
    return (len(MAZES[maze][1][0]) - 2) / 2


def make_env(cfg: Config, seed: int, reward=None):
    """The goal env (flat 6-dim observation, ``("next", "success")``), with the learned reward when given."""
    from rlblocks.collectors.learned_reward import LearnedReward
    from rlblocks.envs.goal_env import make_goal_env

    env = make_goal_env(MAZES[cfg.maze][0], seed=seed, maze_map=maze_map(cfg.start, cfg.goal, cfg.maze),
                        continuing_task=True,
                        reset_target=False, max_episode_steps=cfg.max_steps)
    if reward is not None:
        env.append_transform(LearnedReward(reward, original_key="true_reward"))
        env.train()  # append_transform leaves the transforms in eval mode
    return env


def flat_pointmaze(maze_id: str = ENV_ID, **kwargs):
    """``gymnasium.make(maze_id, **kwargs)`` observing ``concat(observation, desired_goal)`` (float32, 6 dims): the
    layout of :func:`make_env` (``make_goal_env``'s) and of the demonstrations, as a Box env for VectorGymEnv."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)

    class FlatGoal(gym.ObservationWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (6,), np.float32)

        def observation(self, obs):
            return np.concatenate([obs["observation"], obs["desired_goal"]]).astype(np.float32)

    return FlatGoal(gym.make(maze_id, **kwargs))


def make_train_env(cfg: Config, seed: int, copies: int, reward=None):
    """``copies`` episodes side by side in one ``VectorGymEnv`` (the env of :func:`make_env` without its success
    flag: in this continuing task the env's reward, kept as ``true_reward``, is 1 exactly where it succeeds)."""
    import gymnasium as gym
    from torchrl.envs import TransformedEnv

    from rlblocks.collectors import VectorGymEnv
    from rlblocks.collectors.learned_reward import LearnedReward

    if FLAT_ENV_ID not in gym.registry:
        gym.register(FLAT_ENV_ID, entry_point=f"{__name__}:flat_pointmaze")
    env = VectorGymEnv(FLAT_ENV_ID, copies, maze_id=MAZES[cfg.maze][0],
                       maze_map=maze_map(cfg.start, cfg.goal, cfg.maze), continuing_task=True, reset_target=False,
                       max_episode_steps=cfg.max_steps)
    env.set_seed(seed)
    if reward is not None:
        env = TransformedEnv(env, LearnedReward(reward, original_key="true_reward"))
        env.train()
    return env


def make_actor_critic(obs_dim: int, act_dim: int, hidden: int, log_std: float = -0.5):
    """A Gaussian actor (state-independent log-std, starting at ``log_std``) and a state-value critic, both two tanh
    layers."""
    from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
    from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator

    body = MLP(in_features=obs_dim, out_features=act_dim, num_cells=[hidden, hidden], activation_class=torch.nn.Tanh)
    net = torch.nn.Sequential(body, AddStateIndependentNormalScale(act_dim, init_value=log_std))
    actor = ProbabilisticActor(TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
                               in_keys=["loc", "scale"], distribution_class=IndependentNormal, return_log_prob=True)
    critic = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[hidden, hidden],
                               activation_class=torch.nn.Tanh), in_keys=["observation"])
    return actor, critic


class ReturnScaledUpdate:
    """``inner(batch)`` on the batch with its rewards divided by the running std of their discounted sums (the
    reward scaling of SB3's ``VecNormalize``): a positive scale leaves the policy's optimum unchanged, and the critic's
    targets stay O(1) however large the learned reward grows (unscaled, at |theta| ~ 100, its explained variance
    stayed ~0 and the fresh PPO did not learn to stop at the goal). Adds ``reward_scale`` to the metrics."""

    def __init__(self, inner, gamma: float, eps: float = 1e-8):
        self.inner, self.gamma, self.eps = inner, float(gamma), float(eps)
        self.count, self.mean, self.m2 = 0, 0.0, 0.0  # of every running discounted sum seen (Chan et al.'s merge)

    def __call__(self, batch):
        r = batch.get(("next", "reward"))
        done = batch.get(("next", "done")).reshape(-1, batch.shape[-1]).float()
        flat = r.reshape(-1, batch.shape[-1]).float()
        ret, acc = torch.zeros_like(flat), torch.zeros_like(flat[:, 0])
        for t in range(flat.shape[1]):
            acc = self.gamma * acc + flat[:, t]
            ret[:, t] = acc
            acc = acc * (1 - done[:, t])
        n, mean, var = ret.numel(), float(ret.mean()), float(ret.var(unbiased=False))
        delta, total = mean - self.mean, self.count + n
        self.m2 += var * n + delta**2 * self.count * n / total
        self.mean += delta * n / total
        self.count = total
        scale = (self.m2 / self.count) ** 0.5 + self.eps
        scaled = batch.clone(recurse=False)
        scaled.set("next", batch.get("next").clone(recurse=False).set("reward", r / scale))
        return {**self.inner(scaled), "reward_scale": scale}


def best_restart(runs: list) -> int:
    """The index of the run of the highest ``learned_return`` (the first of equals): the transfer's model selection,
    on the learned objective alone."""
    if not runs:
        raise ValueError("best_restart: no runs to choose from")
    return max(range(len(runs)), key=lambda i: (runs[i]["learned_return"], -i))


def transfer_progress(learned_return: float, first_return: float, demo_return: float) -> float:
    """How far a transfer run got from its first batch's learned return towards the demonstrations',
    ``(R - R_first) / (R_demo - R_first)``: 0 where it started, 1 at the demonstrations'. A constant added to the
    reward (the normalised RBFs sum to 1 everywhere, so MaxEnt IRL leaves it free) moves all three returns alike
    (same horizon) and leaves this unchanged. ``-inf`` when the demonstrations score no better than the run's first
    batch: then the learned reward ranks them wrongly and no run counts as having learned it."""
    span = demo_return - first_return
    return (learned_return - first_return) / span if span > 0 else -float("inf")


def reaches(progress: float, fraction: float) -> bool:
    """The restarts' stopping rule on :func:`transfer_progress`. On the 10-seed U-maze run the runs that learned the
    task closed 1.01-1.21 of the way and the ones parked on a plateau 0.09-0.18, hence the default 0.5."""
    return progress >= fraction


def make_ppo(cfg: Config, actor, critic):
    """``update(batch)``: GAE, then ``--epochs`` of ``--minibatch-size`` PPO steps (advantages normalised), on
    rewards scaled by :class:`ReturnScaledUpdate` with ``--scale-rewards``."""
    from torchrl.objectives import ValueEstimators

    from rlblocks.losses import OnPolicyUpdate, PPOLoss

    loss = PPOLoss(actor, critic, entropy_coeff=cfg.entropy_coeff, normalize_advantage=True, functional=False)
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=0.95)
    update = OnPolicyUpdate(loss, torch.optim.Adam(loss.parameters(), lr=cfg.lr), epochs=cfg.epochs,
                            minibatch_size=cfg.minibatch_size, max_grad_norm=0.5)
    return ReturnScaledUpdate(update, cfg.gamma) if cfg.scale_rewards else update


def rbf_features(cfg: Config):
    """Normalised RBFs on an ``--rbf-grid`` square grid over the free area's (x, y), width one spacing; with
    ``--rbf-frame goal`` they read ``(x, y) - desired_goal + c`` instead (``c`` the goal cell's centre: the same map,
    moved with the env's goal jitter, so that its peak follows the goal the observation shows); with
    ``--goal-rbf`` one more (plain) RBF of the ball's offset from the goal (observation entries 4, 5)."""
    from rlblocks.imitation.maxent_irl_features import ConcatFeatures, RBFFeatures, StateActionFeatures

    h = free_half_width(cfg.maze)
    if cfg.rbf_frame == "goal":
        c = cell_center(cfg.goal, cfg.maze).tolist()
        maze = RBFFeatures.grid([-h - c[0], -h - c[1]], [h - c[0], h - c[1]], [cfg.rbf_grid] * 2,
                                sigma=2 * h / max(cfg.rbf_grid - 1, 1), dims=[0, 1], normalize=True, relative_to=[4, 5])
    else:
        maze = RBFFeatures.grid([-h, -h], [h, h], [cfg.rbf_grid] * 2, dims=[0, 1], normalize=True)
    goal = [RBFFeatures(torch.zeros(1, 2), width, dims=[0, 1], relative_to=[4, 5])
            for width in (cfg.goal_rbf, cfg.goal_rbf_wide) if width]
    return StateActionFeatures(ConcatFeatures(maze, *goal) if goal else maze)


def find_demos(cfg: Config, out: Path, recorded: dict | None = None, replacing: bool = False) -> tuple[Path, bool]:
    """Where the demonstrations are and whether they are there already; reads only (see
    ``common.find_dataset``: the same checks, with the recording's maze, horizon, noise and seed)."""
    return find_dataset(cfg.dataset, out, episodes=cfg.record_episodes, settings=_recording(cfg), robot_type="point",
                        recorded=recorded, replacing=replacing)


def _recording(cfg: Config) -> dict:
    maze = {} if cfg.maze == "umaze" else {"maze": cfg.maze}  # the U-maze's recordings predate the flag
    return {**maze, "start": cfg.start, "goal": cfg.goal, "max_steps": cfg.max_steps, "noise": cfg.noise,
            "seed": cfg.seed}


def record_expert(cfg: Config, root: Path) -> Path:
    """Record ``--record-episodes`` noisy expert episodes into ``root`` (a missing or empty folder)."""
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import AdditiveGaussianModule

    from rlblocks.imitation import pointmaze_expert, record

    print(f"no LeRobot dataset at {root}: recording {cfg.record_episodes} expert episodes there")
    env = make_env(cfg, cfg.seed + 10_000)
    policy = pointmaze_expert(env)
    if cfg.noise > 0:
        policy = TensorDictSequential(policy, AdditiveGaussianModule(env.action_spec, sigma_init=cfg.noise,
                                                                     sigma_end=cfg.noise))
    record(env, policy, root, cfg.record_episodes, task="reach the goal", frames_per_batch=cfg.max_steps,
           robot_type="point")
    env.close()
    return root


def reward_map(reward, cfg: Config, n: int = 101):
    """The learned reward on an ``n x n`` grid over the maze's (x, y) plane (at rest, the goal at its cell's centre),
    NaN in walls: ``(xx, yy, r)``."""
    m = maze_map(cfg.start, cfg.goal, cfg.maze)
    half = len(m) / 2  # the map's half side (square maps), walls included
    xs = torch.linspace(-half, half, n)
    xx, yy = torch.meshgrid(xs, xs, indexing="xy")
    obs = torch.zeros(*xx.shape, 6)
    obs[..., 0], obs[..., 1] = xx, yy
    obs[..., 4:6] = cell_center(cfg.goal, cfg.maze)
    with torch.no_grad():
        r = reward(obs, torch.zeros(*xx.shape, 2))
    wall = torch.tensor([[c == 1 for c in row] for row in m])
    i = ((half - yy) // 1).long().clamp(0, len(m) - 1)
    j = ((xx + half) // 1).long().clamp(0, len(m) - 1)
    return xx, yy, torch.where(wall[i, j], torch.nan, r)


def reward_peak(reward, cfg: Config) -> torch.Tensor:
    """The (x, y) where the learned reward is highest over the maze's free area."""
    xx, yy, r = reward_map(reward, cfg)
    k = int(torch.nan_to_num(r, nan=-float("inf")).argmax())
    return torch.stack([xx.reshape(-1)[k], yy.reshape(-1)[k]])


def plot(reward, cfg: Config, metrics, summary: dict, path: Path, title: str) -> Path:
    """The learned reward over the maze (goal, start and argmax marked), the feature gap against its noise floor,
    and the success rates."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, _, r = reward_map(reward, cfg)
    fig, (ax, bx, cx) = plt.subplots(1, 3, figsize=(15, 4.6), gridspec_kw={"width_ratios": [1.1, 1.2, 0.8]})
    half = len(MAZES[cfg.maze][1]) / 2
    im = ax.imshow(r.numpy(), origin="lower", extent=(-half, half, -half, half), cmap="viridis")
    fig.colorbar(im, ax=ax, fraction=0.04)
    goal, start = cell_center(cfg.goal, cfg.maze), cell_center(cfg.start, cfg.maze)
    ax.add_patch(matplotlib.patches.Circle(goal.tolist(), 1.0, fill=False, ls="--", color="red", lw=1))
    ax.plot(*goal.tolist(), "*", color="red", markersize=16, markeredgecolor="black", label="true goal (1 cell: --)")
    ax.plot(*start.tolist(), "o", color="white", markersize=11, markeredgecolor="black", label="start")
    peak = summary["reward_peak_xy"]
    ax.plot(*peak, "X", color="orange", markersize=12, markeredgecolor="black",
            label=f"reward argmax ({summary['reward_peak_to_goal']:.2f} from goal)")
    ax.set_title("learned reward r(x, y) (walls blank)")
    ax.legend(loc="lower left", fontsize=7)
    it = np.arange(1, metrics.shape[0] + 1)
    gap = metrics["feature_gap"].numpy()
    bx.plot(it, gap, color="tab:blue", alpha=0.35, label="feature gap ||mu_E - mu_pi||")
    k = min(5, len(gap))
    bx.plot(it[k - 1:], np.convolve(gap, np.ones(k) / k, mode="valid"), color="tab:blue", label=f"mean of {k}")
    bx.axhline(float(metrics["feature_gap_noise"][0]), color="black", ls="--",
               label="noise floor (an expert-equal policy)")
    bx.set_yscale("log")
    bx.set_xlabel("IRL iteration")
    bx.set_title("feature-expectation gap")
    bx.grid(alpha=0.3)
    bx.legend(fontsize=8)
    names = [n for n in ("expert", "bc", "irl", "transfer") if f"{n}_success_rate" in summary]
    labels = {"expert": "expert", "bc": "BC warm start", "irl": "IRL policy",
              "transfer": "fresh PPO on\nlearned reward"}
    vals = [summary[f"{n}_success_rate"] for n in names]
    colors = {"expert": "grey", "bc": "tab:purple", "irl": "tab:blue", "transfer": "tab:green"}
    bars = cx.bar([labels[n] for n in names], vals, color=[colors[n] for n in names])
    for b, v in zip(bars, vals, strict=True):
        cx.text(b.get_x() + b.get_width() / 2, v + 0.02, f"{v:.0%}", ha="center")
    if "expert_success_rate" in summary:
        cx.axhline(0.9 * summary["expert_success_rate"], color="black", ls="--", lw=1, label="90% of expert")
        cx.legend(fontsize=8, loc="lower right")
    cx.set_ylim(0, 1.12)
    cx.set_title(f"success ({cfg.eval_episodes} deterministic episodes)")
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def evaluate(cfg: Config, policy, seed: int) -> dict:
    """Deterministic success rate and true return over ``--eval-episodes`` episodes of :func:`make_env`."""
    from rlblocks.imitation import evaluate_policy

    env = make_env(cfg, seed)
    ev = evaluate_policy(env, policy, episodes=cfg.eval_episodes, max_steps=cfg.max_steps)
    env.close()
    return {"success_rate": ev["success"].float().mean().item(), "return": ev["return"].float().mean().item()}


def main(argv=None, prog: str = "maxent-irl-pointmaze", defaults: dict | None = None) -> dict:
    preset = {**PRESETS.get(recipe_name(prog), {}), **(defaults or {})}
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0],
                       defaults=default_out_dir(prog, preset))
    maze_map(cfg.start, cfg.goal, cfg.maze)  # a bad cell stops here, before anything is written
    check_workers(cfg.backend, cfg.workers)
    if cfg.episodes_per_batch % cfg.workers:
        raise SystemExit(f"--episodes-per-batch {cfg.episodes_per_batch} must be a multiple of --workers "
                         f"{cfg.workers}: each worker collects whole episodes")
    if cfg.average_last and cfg.keep_best:
        raise SystemExit("--average-last and --keep-best true each choose the returned reward: pass one of them")
    out = Path(cfg.out_dir)
    logs = ["maxent-irl-pointmaze", "transfer"]
    run = RunDir(out, recipe=recipe_name(prog), cfg=cfg,
                 outputs=[*logs, "maxent_irl_pointmaze.png", "summary.json", "summary.json.tmp",
                          *([] if cfg.dataset else ["demos"])])
    root, present = find_demos(cfg, out, run.recorded(), replacing=run.overwrite)
    run.open()
    if not present:
        record_expert(cfg, root)
        run.note_recording(root, _recording(cfg))
    seed_everything(cfg.seed)

    from tensordict import TensorDict
    from torchrl.record.loggers import CSVLogger

    from rlblocks.imitation import GOAL_ENV_KEY_MAP, load_lerobot, pointmaze_expert
    from rlblocks.imitation.maxent_irl_continuous import discounted_returns, maxent_irl_continuous
    from rlblocks.imitation.maxent_irl_features import LinearReward

    demos = load_lerobot(root, key_map=GOAL_ENV_KEY_MAP)
    n_demos = len(demos.meta.episodes)
    reward = LinearReward(rbf_features(cfg))
    obs_dim, act_dim = 6, 2
    actor, critic = make_actor_critic(obs_dim, act_dim, cfg.hidden)
    fresh_actor, fresh_critic = make_actor_critic(obs_dim, act_dim, cfg.hidden, cfg.transfer_log_std)  # transfer
    # Checkpoints after the BC warm start, the IRL loop and the transfer (one library call each): --resume skips
    # what finished and redoes a phase that was cut from its start.
    modules = {"actor": actor, "critic": critic, "reward": reward, "fresh_actor": fresh_actor,
               "fresh_critic": fresh_critic}
    state = {"phase": None}
    if cfg.resume:
        state = load_checkpoint(run.checkpoint, modules=modules, optimizers={})["extra"]
        run.truncate_csv(logs, state["csv_rows"])
    bc_success = state.get("bc_success")

    def checkpoint(phase: str, **extra) -> None:
        keep = {k: state[k] for k in ("metrics", "transfer") if k in state}
        state.update(phase=phase, **extra)
        save_checkpoint(run.checkpoint, modules=modules, optimizers={}, frames=0,
                        extra={**keep, **extra, "phase": phase, "bc_success": bc_success,
                               "csv_rows": run.csv_rows(logs)})

    if cfg.bc_steps and state["phase"] is None:
        from rlblocks.imitation import train_bc

        train_bc(actor, demos, steps=cfg.bc_steps, batch_size=256, lr=cfg.bc_lr, progress=False)
        if cfg.eval_episodes:
            bc_success = evaluate(cfg, actor, cfg.seed + 1)["success_rate"]
            print(f"{prog}: BC warm start ({cfg.bc_steps} steps): success {bc_success:.0%}")
    if state["phase"] is None:
        checkpoint("bc")

    def collector_for(policy, reward_model, seed):
        """Whole episodes from a reset (see maxent_irl_continuous), ``--episodes-per-batch`` side by side."""
        copies = cfg.episodes_per_batch // cfg.workers
        if cfg.backend == "direct":  # the learned reward in the env, read at every step
            env = make_train_env(cfg, seed, copies, reward_model)
            make, relabel = (lambda: env), None
        else:  # the workers' envs hold no copy of the reward being learned: it labels each batch here
            from rlblocks.collectors.learned_reward import LearnedReward

            make = lambda: make_train_env(cfg, seed, copies)  # noqa: E731
            relabel = LearnedReward(reward_model, original_key="true_reward")
        return make_collector(make, policy, frames_per_batch=cfg.episodes_per_batch * cfg.max_steps,
                              total_frames=-1, backend=cfg.backend, workers=cfg.workers, seed=seed,
                              postproc=relabel, reset_at_each_iter=True)

    table = MetricsCSV(out / logs[0] / "metrics.csv", step="iteration")  # a row per IRL iteration
    print(f"{prog}: {n_demos} demonstrations ({len(demos)} frames) from {root}")
    start = time.perf_counter()
    if state["phase"] in ("irl", "transfer"):
        metrics = TensorDict(state["metrics"], batch_size=[cfg.iterations])
    else:
        logger = CSVLogger(exp_name=logs[0], log_dir=str(out))
        bar = tqdm(total=cfg.iterations, desc=prog, unit="it")

        def log(i, m):
            for key, value in m.items():
                logger.log_scalar(key.replace("/", "_"), value, step=i + 1)
            table.log(i + 1, m)
            bar.set_postfix(gap=f"{m['feature_gap']:.2f}", success=f"{m.get('success_rate', float('nan')):.2f}")
            bar.update(1)

        collector = collector_for(actor, reward, cfg.seed)
        # In this continuing task the env's reward (kept as true_reward) is 1 exactly where the env's success test
        # holds, so its value at an episode's last step is that episode's success.
        metrics = maxent_irl_continuous(collector, reward, demos, make_ppo(cfg, actor, critic), gamma=cfg.irl_gamma,
                                        iterations=cfg.iterations, policy_steps=cfg.policy_steps, lr=cfg.reward_lr,
                                        reward_rule=cfg.reward_rule, weight_decay=cfg.reward_l2,
                                        max_norm=cfg.reward_max_norm or None, replay=cfg.replay,
                                        importance_weights=cfg.importance_weights, average_last=cfg.average_last,
                                        keep_best=actor if cfg.keep_best else None,
                                        true_reward_key=("next", "true_reward"),
                                        success_key=("next", "true_reward"), callback=log)
        bar.close()
        collector.shutdown()
        checkpoint("irl", metrics=metrics.to_dict())
    irl_seconds = time.perf_counter() - start
    # The transfer check: a fresh PPO agent on the learned reward alone (frozen), the env's reward never read.
    transfer = state.get("transfer")
    if cfg.transfer_batches and state["phase"] != "transfer":
        reward.requires_grad_(False)

        def train_transfer(agent, value, seed: int, path: Path) -> tuple[float, float]:
            """A fresh PPO on the frozen learned reward; its learned return (mean of the last 5 batches) and that of
            its first batch."""
            collector = collector_for(agent, reward, seed)
            update, rows, returns = make_ppo(cfg, agent, value), MetricsCSV(path, step="batch"), []
            for b, batch in enumerate(tqdm(collector, total=cfg.transfer_batches, desc=f"{prog} transfer")):
                returns.append(batch["next", "reward"].sum(-2).mean().item())
                success = (batch["next", "true_reward"][..., -1, 0] > 0).float().mean().item()
                rows.log(b + 1, {"learned_return": returns[-1], "train_success_rate": success, **update(batch)})
                collector.update_policy_weights_()
                if b + 1 == cfg.transfer_batches:
                    break
            collector.shutdown()
            return float(np.mean(returns[-5:])), returns[0]

        # the restarts' stopping rule reads the learned reward alone: the demonstrations' undiscounted learned
        # return, on the same frozen reward and horizon as a transfer run's
        with torch.no_grad():
            demo_return = float(discounted_returns(demos, reward, gamma=1.0).mean())
        runs, kept = [], None
        for k in range(cfg.transfer_restarts):
            if k:  # another fresh agent and env seed (run 0 is the single run of --transfer-restarts 1)
                torch.manual_seed(cfg.seed + 1000 * k)
                agent, value = make_actor_critic(obs_dim, act_dim, cfg.hidden, cfg.transfer_log_std)
            else:
                agent, value = fresh_actor, fresh_critic
            name = "metrics.csv" if k == 0 else f"metrics_restart{k}.csv"
            learned, first = train_transfer(agent, value, cfg.seed + 2 + 1000 * k, out / logs[1] / name)
            entry = {"restart": k, "learned_return": learned, "first_learned_return": first,
                     "progress": transfer_progress(learned, first, demo_return)}
            if cfg.transfer_restarts > 1 and cfg.eval_episodes:  # reported only: the choice reads the learned return
                entry["success_rate"] = evaluate(cfg, agent, cfg.seed + 1)["success_rate"]
            runs.append(entry)
            if best_restart(runs) == k and k:
                kept = {"actor": {n: t.clone() for n, t in agent.state_dict().items()},
                        "critic": {n: t.clone() for n, t in value.state_dict().items()}}
            elif best_restart(runs) == 0:
                kept = None
            if reaches(entry["progress"], cfg.transfer_stop):
                break
        if kept is not None:  # a later restart won: it becomes the transfer agent (checkpointed, evaluated)
            fresh_actor.load_state_dict(kept["actor"])
            fresh_critic.load_state_dict(kept["critic"])
        transfer = {"batches": cfg.transfer_batches, "restarts": runs, "kept": best_restart(runs),
                    "demo_learned_return": demo_return}
        checkpoint("transfer", transfer=transfer)
    seconds = time.perf_counter() - start
    gap = metrics["feature_gap"]
    goal_xy, start_xy = cell_center(cfg.goal, cfg.maze), cell_center(cfg.start, cfg.maze)
    with torch.no_grad():  # the learned reward at the centres of the goal and start cells (at rest)
        at = torch.cat([torch.stack([goal_xy, start_xy]), torch.zeros(2, 2), goal_xy.expand(2, 2)], -1)
        r_goal, r_start = reward(at).tolist()
    peak = reward_peak(reward, cfg)
    k = min(5, cfg.iterations)
    frames_irl = cfg.iterations * cfg.policy_steps * cfg.episodes_per_batch * cfg.max_steps
    runs_done = len(transfer["restarts"]) if transfer and "restarts" in transfer else int(cfg.transfer_batches > 0)
    frames_transfer = runs_done * cfg.transfer_batches * cfg.episodes_per_batch * cfg.max_steps  # all runs
    summary = {"seed": cfg.seed, "demos": n_demos, "demo_frames": len(demos), "seconds": seconds,
               "irl_seconds": irl_seconds, "iterations": cfg.iterations, "frames": frames_irl,
               "transfer_frames": frames_transfer, "total_frames": frames_irl + frames_transfer,
               "feature_gap_first": float(gap[0]), "feature_gap_last": float(gap[-k:].mean()),
               "feature_gap_noise": float(metrics["feature_gap_noise"][0]),
               "train_success_last": float(metrics["success_rate"][-k:].mean()), "reward_goal": r_goal,
               "reward_start": r_start, "reward_peak_xy": peak.tolist(),
               "reward_peak_to_goal": float((peak - goal_xy).norm()),
               "expert_learned_return": float(metrics["expert_learned_return"][-1]),
               "policy_learned_return": float(metrics["policy_learned_return"][-1])}
    if bc_success is not None:
        summary["bc_success_rate"] = bc_success
    if cfg.keep_best:
        summary["best_iteration"] = int(metrics["is_best"].argmax()) + 1
        summary["feature_gap_best"] = float(gap[metrics["is_best"].bool()].squeeze())
    if transfer and "restarts" in transfer:
        summary["transfer_restarts"], summary["transfer_kept"] = transfer["restarts"], transfer["kept"]
        if "demo_learned_return" in transfer:
            summary["transfer_demo_learned_return"] = transfer["demo_learned_return"]
    if cfg.eval_episodes:
        eval_env = make_env(cfg, cfg.seed + 1)
        runs = [("irl", actor), ("expert", pointmaze_expert(eval_env))]
        eval_env.close()
        if cfg.transfer_batches:
            runs.insert(1, ("transfer", fresh_actor))
        for name, policy in runs:
            ev = evaluate(cfg, policy, cfg.seed + 1)
            summary[f"{name}_success_rate"], summary[f"{name}_return"] = ev["success_rate"], ev["return"]
        if "transfer_success_rate" in summary:
            summary["transfer_vs_expert"] = summary["transfer_success_rate"] / max(summary["expert_success_rate"],
                                                                                   1e-9)
    title = (f"MaxEnt IRL from scratch on {MAZES[cfg.maze][0]} ({n_demos} LeRobot demos, seed {cfg.seed})\nreward peak "
             f"{summary['reward_peak_to_goal']:.2f} from goal; gap {summary['feature_gap_first']:.1f} -> "
             f"{summary['feature_gap_last']:.1f} (noise {summary['feature_gap_noise']:.1f})"
             + (f"; success fresh PPO on learned reward {summary['transfer_success_rate']:.0%} vs expert "
                f"{summary['expert_success_rate']:.0%}" if "transfer_success_rate" in summary else ""))
    summary["png"] = str(plot(reward, cfg, metrics, summary, out / "maxent_irl_pointmaze.png", title))
    write_json(out / "summary.json", summary)
    print(f"{prog}: {frames_irl} IRL frames ({cfg.iterations} iterations, {irl_seconds:.1f} s) + {frames_transfer} "
          f"transfer frames = {frames_irl + frames_transfer} env frames; "
          + title.replace("\n", ": "))
    print(f"{prog}: metrics {table.path}, plot {summary['png']}, summary {out / 'summary.json'}")
    return summary


if __name__ == "__main__":
    main()
