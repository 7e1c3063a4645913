"""maxent-irl-pointmaze: continuous MaxEnt IRL from LeRobot demonstrations on PointMaze (U-maze, fixed goal).

The scripted expert (``pointmaze_expert``: shortest-path waypoints + PD, Gaussian action noise) is recorded as a
LeRobot v3.0 dataset (or an existing one is given with ``--dataset``) and read back with ``load_lerobot``. The task
is ``PointMaze_UMaze-v3`` with the start and goal cells fixed (``--start`` / ``--goal``, row,col of the 5x5 map),
``continuing_task=True`` (the ball may stay at the goal; the env pays 1 per step within 0.45 of it) and
``--max-steps`` steps per episode. Continuous MaxEnt IRL (``maxent_irl_continuous``; Ziebart et al. 2008, Finn et
al. 2016) fits a linear reward on normalised RBF features of the ball's (x, y); the inner loop is PPO
(``rlblocks.losses.PPOLoss``) on the learned reward, which a ``LearnedReward`` transform writes into the collector's
env (the env's own reward kept as ``true_reward``, never trained on; with ``--backend process`` or ``ray`` it labels
each batch in this process instead, as the batch arrives: the same values up to float rounding). The actor is
warm-started by BC on the same demonstrations (``--bc-steps``, 0 to start from scratch), the reward takes plain
gradient steps ``theta += lr (mu_E - mu_pi)`` (``--reward-rule gradient``; optional L2 / norm ball) and the iterate
with the smallest feature gap is returned (``--keep-best``; a data-only criterion). Reports the feature-expectation
gap over iterations and the success rate (at the goal at the episode's end) and true return of the BC start, the IRL
policy and the expert; CSV log, a PNG of the learned reward over the maze next to the true goal, and the curves.

    rlblocks run maxent-irl-pointmaze --seed 1 --eval-episodes 20
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from rlblocks.collectors.build import make_collector
from rlblocks.recipes._config import BACKEND_HELP, WORKERS_HELP, check_workers, flag, parse_config, valid_backend
from rlblocks.recipes.common import (
    MetricsCSV,
    RunDir,
    find_dataset,
    load_checkpoint,
    recipe_name,
    save_checkpoint,
    seed_everything,
)

ENV_ID = "PointMaze_UMaze-v3"
UMAZE = [[1, 1, 1, 1, 1], [1, 0, 0, 0, 1], [1, 1, 1, 0, 1], [1, 0, 0, 0, 1], [1, 1, 1, 1, 1]]


@dataclass
class Config:
    dataset: str = flag("", "LeRobot folder (default OUT_DIR/demos, recorded if missing)")
    record_episodes: int = flag(20, "expert episodes to record when it is missing", range="[1, inf)")
    noise: float = flag(0.1, "std of the expert's action noise when recording", range="[0, inf)")
    start: str = flag("1,1", "start cell 'row,col' of the U-maze map")
    goal: str = flag("3,3", "goal cell 'row,col' of the U-maze map")
    max_steps: int = flag(150, "steps per episode", range="[1, inf)")
    iterations: int = flag(40, "reward updates (outer loop)", range="[1, inf)")
    policy_steps: int = flag(2, "PPO batches per reward update (inner loop)", range="[1, inf)")
    episodes_per_batch: int = flag(4, "whole episodes per collected batch", range="[1, inf)")
    reward_rule: str = flag("gradient", "reward step: 'adam' or 'gradient' (projected)", choices=("adam", "gradient"))
    reward_lr: float = flag(0.05, "step size of the reward weights", range="(0, inf)")
    reward_l2: float = flag(0.0, "L2 penalty on the reward weights (weight decay)", range="[0, inf)")
    reward_max_norm: float = flag(0.0, "radius of the reward-weight ball (0: none)", range="[0, inf)")
    keep_best: bool = flag(True, "return the iterate with the smallest feature gap")
    bc_steps: int = flag(2000, "BC warm start of the actor on the demos (0: none)", range="[0, inf)")
    bc_lr: float = flag(3e-3, "Adam learning rate of the BC warm start", range="(0, inf)")
    rbf_grid: int = flag(7, "RBF centres per axis over the maze's free area", range="[1, inf)")
    gamma: float = flag(0.99, "discount (feature expectations and PPO)", range="(0, 1]")
    lr: float = flag(3e-4, "PPO Adam learning rate", range="(0, inf)")
    epochs: int = flag(5, "PPO epochs per batch", range="[1, inf)")
    minibatch_size: int = flag(100, "PPO minibatch size", range="[1, inf)")
    entropy_coeff: float = flag(1e-3, "PPO entropy bonus (the MaxEnt policy's entropy)", range="[0, inf)")
    hidden: int = flag(64, "width of the actor's and critic's two hidden layers", range="[1, inf)")
    eval_episodes: int = flag(20, "deterministic evaluation episodes (IRL policy, expert)", range="[0, inf)",
        shapes_run=False)
    backend: str = flag("direct", BACKEND_HELP, check=valid_backend, shapes_run=False)
    workers: int = flag(1, WORKERS_HELP + "; --episodes-per-batch a multiple of it", range="[1, inf)")
    seed: int = flag(0, "random seed", range="[0, inf)")
    out_dir: str = flag("outputs/maxent-irl-pointmaze", "CSV log, checkpoint, PNG, recorded demos")
    resume: bool = flag(False, "continue the run in --out-dir after its BC warm start or its IRL loop (same settings)")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def maze_map(start: str, goal: str) -> list:
    """The U-maze map with ``"r"`` (reset) and ``"g"`` (goal) in the given free cells."""
    m = [row[:] for row in UMAZE]
    for text, mark in ((start, "r"), (goal, "g")):
        i, j = (int(v) for v in text.split(","))
        if not (0 <= i < 5 and 0 <= j < 5) or UMAZE[i][j] == 1:
            raise SystemExit(f"cell {text!r} is not a free cell of the U-maze {UMAZE}")
        m[i][j] = mark
    return m


def make_env(cfg: Config, seed: int, reward=None):
    """The goal env (flat 6-dim observation, ``("next", "success")``), with the learned reward when given."""
    from rlblocks.collectors.learned_reward import LearnedReward
    from rlblocks.envs.goal_env import make_goal_env

    env = make_goal_env(ENV_ID, seed=seed, maze_map=maze_map(cfg.start, cfg.goal), continuing_task=True,
                        reset_target=False, max_episode_steps=cfg.max_steps)
    if reward is not None:
        env.append_transform(LearnedReward(reward, original_key="true_reward"))
        env.train()  # append_transform leaves the transforms in eval mode
    return env


def make_actor_critic(obs_dim: int, act_dim: int, hidden: int):
    """A Gaussian actor (state-independent log-std) and a state-value critic, both two tanh layers."""
    from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
    from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator

    body = MLP(in_features=obs_dim, out_features=act_dim, num_cells=[hidden, hidden], activation_class=torch.nn.Tanh)
    net = torch.nn.Sequential(body, AddStateIndependentNormalScale(act_dim, init_value=-0.5))
    actor = ProbabilisticActor(TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
                               in_keys=["loc", "scale"], distribution_class=IndependentNormal, return_log_prob=True)
    critic = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[hidden, hidden],
                               activation_class=torch.nn.Tanh), in_keys=["observation"])
    return actor, critic


def find_demos(cfg: Config, out: Path, recorded: dict | None = None, replacing: bool = False) -> tuple[Path, bool]:
    """Where the demonstrations are and whether they are there already; reads only (see
    ``common.find_dataset``: the same checks, with the recording's maze, horizon, noise and seed)."""
    return find_dataset(cfg.dataset, out, episodes=cfg.record_episodes, settings=_recording(cfg), robot_type="point",
                        recorded=recorded, replacing=replacing)


def _recording(cfg: Config) -> dict:
    return {"start": cfg.start, "goal": cfg.goal, "max_steps": cfg.max_steps, "noise": cfg.noise, "seed": cfg.seed}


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
    """The learned reward on an ``n x n`` grid over the maze's (x, y) plane, NaN in walls: ``(xx, yy, r)``."""
    xs = torch.linspace(-2.5, 2.5, n)
    xx, yy = torch.meshgrid(xs, xs, indexing="xy")
    obs = torch.zeros(*xx.shape, 6)
    obs[..., 0], obs[..., 1] = xx, yy
    with torch.no_grad():
        r = reward(obs, torch.zeros(*xx.shape, 2))
    wall = torch.tensor([[c == 1 for c in row] for row in maze_map(cfg.start, cfg.goal)])
    i = ((2.5 - yy) // 1).long().clamp(0, 4)
    j = ((xx + 2.5) // 1).long().clamp(0, 4)
    return xx, yy, torch.where(wall[i, j], torch.nan, r)


def plot(reward, cfg: Config, metrics, path: Path, title: str) -> Path:
    """Left: the learned reward over the maze's (x, y) plane (walls grey, true goal starred); right: the curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, _, r = reward_map(reward, cfg)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.5))
    im = ax.imshow(r.numpy(), origin="lower", extent=(-2.5, 2.5, -2.5, 2.5), cmap="viridis")
    fig.colorbar(im, ax=ax, fraction=0.04)
    for text, mark, color in ((cfg.goal, "*", "red"), (cfg.start, "o", "white")):
        gi, gj = (int(v) for v in text.split(","))
        ax.plot(gj - 2.0, 2.0 - gi, mark, color=color, markersize=16, markeredgecolor="black",
                label="true goal" if mark == "*" else "start")
    ax.set_title("learned reward r(x, y) (walls blank)")
    ax.legend(loc="lower left", fontsize=8)
    it = torch.arange(1, metrics.shape[0] + 1)
    bx.plot(it, metrics["feature_gap"] / metrics["feature_gap"][0], label="feature gap / initial")
    if "success_rate" in metrics.keys():
        bx.plot(it, metrics["success_rate"], label="success rate (training batches)")
    bx.set_xlabel("IRL iteration")
    bx.grid(alpha=0.3)
    bx.legend()
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None, prog: str = "maxent-irl-pointmaze", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    maze_map(cfg.start, cfg.goal)  # a bad cell stops here, before anything is written
    check_workers(cfg.backend, cfg.workers)
    if cfg.episodes_per_batch % cfg.workers:
        raise SystemExit(f"--episodes-per-batch {cfg.episodes_per_batch} must be a multiple of --workers "
                         f"{cfg.workers}: each worker collects whole episodes")
    out = Path(cfg.out_dir)
    logs = ["maxent-irl-pointmaze"]
    run = RunDir(out, recipe=recipe_name(prog), cfg=cfg,
                 outputs=[*logs, "maxent_irl_pointmaze.png", *([] if cfg.dataset else ["demos"])])
    root, present = find_demos(cfg, out, run.recorded(), replacing=run.overwrite)
    run.open()
    if not present:
        record_expert(cfg, root)
        run.note_recording(root, _recording(cfg))
    seed_everything(cfg.seed)

    from tensordict import TensorDict
    from torchrl.objectives import ValueEstimators
    from torchrl.record.loggers import CSVLogger

    from rlblocks.imitation import GOAL_ENV_KEY_MAP, evaluate_policy, load_lerobot, pointmaze_expert
    from rlblocks.imitation.maxent_irl_continuous import maxent_irl_continuous, ppo_update
    from rlblocks.imitation.maxent_irl_features import LinearReward, RBFFeatures, StateActionFeatures
    from rlblocks.losses import PPOLoss

    demos = load_lerobot(root, key_map=GOAL_ENV_KEY_MAP)
    n_demos = len(demos.meta.episodes)
    rbf = RBFFeatures.grid([-1.5, -1.5], [1.5, 1.5], [cfg.rbf_grid] * 2, dims=[0, 1], normalize=True)
    reward = LinearReward(StateActionFeatures(rbf))
    env = make_env(cfg, cfg.seed, reward)
    actor, critic = make_actor_critic(env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1],
                                      cfg.hidden)
    with torch.no_grad():
        actor(env.reset()), critic(env.reset())
    # Checkpoints after the BC warm start and after the IRL loop (one library call): --resume skips what finished
    # and redoes the IRL loop from the warm start if it was cut.
    last_actor = copy.deepcopy(actor)
    modules = {"actor": actor, "critic": critic, "reward": reward, "last_actor": last_actor}
    state = {"phase": None}
    if cfg.resume:
        state = load_checkpoint(run.checkpoint, modules=modules, optimizers={})["extra"]
        run.truncate_csv(logs, state["csv_rows"])
    bc_success = state.get("bc_success")

    def checkpoint(phase: str, **extra) -> None:
        save_checkpoint(run.checkpoint, modules=modules, optimizers={}, frames=0,
                        extra={"phase": phase, "bc_success": bc_success, "csv_rows": run.csv_rows(logs), **extra})

    if cfg.bc_steps and state["phase"] is None:
        from rlblocks.imitation import train_bc

        train_bc(actor, demos, steps=cfg.bc_steps, batch_size=256, lr=cfg.bc_lr, progress=False)
        if cfg.eval_episodes:
            eval_env = make_env(cfg, cfg.seed + 1)
            ev = evaluate_policy(eval_env, actor, episodes=cfg.eval_episodes, max_steps=cfg.max_steps)
            bc_success = ev["success"].float().mean().item()
            eval_env.close()
            print(f"{prog}: BC warm start ({cfg.bc_steps} steps): success {bc_success:.0%}")
    if state["phase"] is None:
        checkpoint("bc")
    loss = PPOLoss(actor, critic, entropy_coeff=cfg.entropy_coeff, functional=False)
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=0.95)
    update = ppo_update(loss, torch.optim.Adam(loss.parameters(), lr=cfg.lr), epochs=cfg.epochs,
                        minibatch_size=cfg.minibatch_size)
    if cfg.backend == "direct":  # the learned reward in the env, read at every step
        make, relabel = (lambda: env), None
    else:  # the workers' envs hold no copy of the reward being learned: it labels each batch here, as it arrives
        from rlblocks.collectors.learned_reward import LearnedReward

        make, relabel = (lambda: make_env(cfg, cfg.seed)), LearnedReward(reward, original_key="true_reward")
    collector = make_collector(make, actor, frames_per_batch=cfg.episodes_per_batch * cfg.max_steps,
                               total_frames=-1, backend=cfg.backend, workers=cfg.workers, seed=cfg.seed,
                               postproc=relabel,
                               reset_at_each_iter=True)  # whole episodes from a reset (see maxent_irl_continuous)
    logger = CSVLogger(exp_name="maxent-irl-pointmaze", log_dir=str(out))
    table = MetricsCSV(out / logs[0] / "metrics.csv", step="iteration")  # a row per IRL iteration
    bar = tqdm(total=cfg.iterations, desc=prog, unit="it")

    def log(i, m):
        for key, value in m.items():
            logger.log_scalar(key.replace("/", "_"), value, step=i + 1)
        table.log(i + 1, m)
        bar.set_postfix(gap=f"{m['feature_gap']:.3f}", success=f"{m.get('success_rate', float('nan')):.2f}")
        bar.update(1)
        if i == cfg.iterations - 1:  # the last iterate, evaluated beside the selected one
            last_actor.load_state_dict(actor.state_dict())

    print(f"{prog}: {n_demos} demonstrations ({len(demos)} frames) from {root}")
    start = time.perf_counter()
    if state["phase"] == "irl":
        metrics = TensorDict(state["metrics"], batch_size=[cfg.iterations])
    else:
        metrics = maxent_irl_continuous(collector, reward, demos, update, gamma=cfg.gamma,
                                        iterations=cfg.iterations, policy_steps=cfg.policy_steps, lr=cfg.reward_lr,
                                        reward_rule=cfg.reward_rule, weight_decay=cfg.reward_l2,
                                        max_norm=cfg.reward_max_norm or None,
                                        keep_best=actor if cfg.keep_best else None,
                                        true_reward_key=("next", "true_reward"), callback=log)
        checkpoint("irl", metrics=metrics.to_dict())
    seconds = time.perf_counter() - start
    bar.close()
    collector.shutdown()
    gap = metrics["feature_gap"]
    with torch.no_grad():  # the learned reward at the centres of the goal and start cells
        cells = [[int(v) for v in c.split(",")] for c in (cfg.goal, cfg.start)]
        xy = torch.tensor([[j - 2.0, 2.0 - i] for i, j in cells])
        r_goal, r_start = reward(torch.cat([xy, torch.zeros(2, 4)], -1)).tolist()
    xx, yy, r = reward_map(reward, cfg)  # where the learned reward peaks, against the goal cell's centre
    k = int(torch.nan_to_num(r, nan=-float("inf")).argmax())
    peak = torch.stack([xx.reshape(-1)[k], yy.reshape(-1)[k]])
    summary = {"demos": n_demos, "seconds": seconds, "iterations": cfg.iterations,
               "frames": cfg.iterations * cfg.policy_steps * cfg.episodes_per_batch * cfg.max_steps,
               "feature_gap_first": float(gap[0]), "feature_gap_last": float(gap[-3:].mean()),
               "train_success_last": float(metrics["success_rate"][-3:].mean()), "reward_goal": r_goal,
               "reward_start": r_start, "reward_peak_xy": peak.tolist(),
               "reward_peak_to_goal": float((peak - xy[0]).norm()),
               "expert_learned_return": float(metrics["expert_learned_return"][-1]),
               "policy_learned_return": float(metrics["policy_learned_return"][-1])}
    if bc_success is not None:
        summary["bc_success_rate"] = bc_success
    if cfg.keep_best:
        summary["best_iteration"] = int(metrics["is_best"].argmax()) + 1
        summary["feature_gap_best"] = float(gap[metrics["is_best"].bool()].squeeze())
    if cfg.eval_episodes:
        eval_env = make_env(cfg, cfg.seed + 1)
        runs = (("irl", actor), ("irl_last", last_actor), ("expert", pointmaze_expert(eval_env)))
        for name, policy in runs[:1] + runs[1 + (not cfg.keep_best):]:
            ev = evaluate_policy(eval_env, policy, episodes=cfg.eval_episodes, max_steps=cfg.max_steps)
            summary[f"{name}_success_rate"] = ev["success"].float().mean().item()
            summary[f"{name}_return"] = ev["return"].float().mean().item()
            logger.log_scalar(f"eval_{name}_success_rate", summary[f"{name}_success_rate"], step=cfg.iterations)
            logger.log_scalar(f"eval_{name}_return", summary[f"{name}_return"], step=cfg.iterations)
        eval_env.close()
    title = (f"MaxEnt IRL on {ENV_ID} ({n_demos} demos): gap {summary['feature_gap_first']:.2f} -> "
             f"{summary['feature_gap_last']:.2f}"
             + (f"; success IRL {summary['irl_success_rate']:.0%} vs expert {summary['expert_success_rate']:.0%}"
                if cfg.eval_episodes else ""))
    summary["png"] = str(plot(reward, cfg, metrics, out / "maxent_irl_pointmaze.png", title))
    env.close()
    print(f"{prog}: {summary['frames']} frames, {cfg.iterations} iterations in {seconds:.1f} s; {title}")
    print(f"{prog}: metrics {table.path}, plot {summary['png']}, checkpoint {run.checkpoint}")
    return summary


if __name__ == "__main__":
    main()
