"""ppo-bonus: PPO with and without a count-based exploration bonus on a long chain with a distractor.

The chain (``rlblocks.envs.chain``): ``--chain`` states, start at the left end; going left at the left end pays
0.01, going right at the right end pays 1, episodes of ``--horizon`` steps. Plain PPO finds the 0.01 and stays there;
with ``IntrinsicBonus(CountBonus(S))`` in the env (reward ``r + beta / sqrt(N(s'))``, counts of the states reached)
the same PPO walks to the far end. One-hot observations, ``rlblocks.collectors.make_collector`` (``--backend process
--workers N``: the counts are shared across the processes), GAE, our ``PPOLoss`` and ``OnPolicyUpdate``. Logs CSV
per variant (TorchRL's per-scalar files and a ``metrics.csv``), prints the frame at which the far reward was first
reached and the greedy policy's return, and saves a PNG of both curves.

    rlblocks run ppo-bonus --chain 20 --total-frames 20000 --seed 0
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch

from rlblocks.collectors.build import make_collector
from rlblocks.recipes._config import BACKEND_HELP, WORKERS_HELP, check_workers, flag, parse_config, valid_backend
from rlblocks.recipes.checkpoint import load_checkpoint, save_checkpoint, seed_everything
from rlblocks.recipes.figures import save_figure
from rlblocks.recipes.metrics import RunLog
from rlblocks.recipes.run_dir import RunDir, recipe_name

VARIANTS = ("plain", "count")


@dataclass
class Config:
    variants: str = flag("plain,count", f"comma-separated subset of {VARIANTS}")
    chain: int = flag(20, "number of states of the chain", range="[2, inf)")
    horizon: int = flag(0, "steps per episode (0: 1.5 x chain)", range="[0, inf)")
    small_reward: float = flag(0.01, "reward of going left at the left end", range="(-inf, inf)")
    beta: float = flag(0.1, "count bonus scale: beta / sqrt(N(s'))", range="[0, inf)")
    total_frames: int = flag(20_000, "environment steps per variant", range="[1, inf)")
    frames_per_batch: int = flag(1_000, "steps per batch (all envs and workers)", range="[1, inf)")
    num_envs: int = flag(10, "chain copies stepped together per collector process", range="[1, inf)")
    backend: str = flag("direct", BACKEND_HELP, check=valid_backend, shapes_run=False)
    workers: int = flag(1, WORKERS_HELP, range="[1, inf)")
    epochs: int = flag(4, "PPO passes over each batch", range="[1, inf)")
    minibatch_size: int = flag(250, "samples per gradient step", range="[1, inf)")
    lr: float = flag(3e-3, "Adam learning rate", range="(0, inf)")
    gamma: float = flag(0.99, "discount", range="(0, 1]")
    gae_lambda: float = flag(0.95, "GAE lambda", range="[0, 1]")
    entropy_coeff: float = flag(0.01, "PPO entropy bonus", range="[0, inf)")
    hidden: int = flag(32, "hidden width of actor and critic", range="[1, inf)")
    seed: int = flag(0, "random seed", range="[0, inf)")
    out_dir: str = flag("outputs/ppo-bonus", "CSV logs, checkpoint and the PNG")
    resume: bool = flag(False, "continue the run in --out-dir: finished variants are kept (same settings)")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def make_env(cfg: Config, bonus=None, seed: int | None = None):
    """The chain as a batched ``TabularMDPEnv`` (one-hot), episode return of the *extrinsic* reward (``RewardSum``
    before the bonus), a ``StepCounter`` horizon and, with ``bonus``, ``IntrinsicBonus(bonus, reward_coeff=1)``."""
    from torchrl.envs import RewardSum, StepCounter, TransformedEnv

    from rlblocks.collectors.bonus_transforms import IntrinsicBonus
    from rlblocks.envs import TabularMDPEnv, chain

    mdp = chain(cfg.chain, small_reward=cfg.small_reward, gamma=cfg.gamma)
    env = TransformedEnv(TabularMDPEnv(mdp, num_envs=cfg.num_envs, observation="onehot", seed=seed),
                         StepCounter(cfg.horizon or (3 * cfg.chain) // 2))
    env.append_transform(RewardSum(in_keys=["reward"], out_keys=["episode_reward"]))
    if bonus is not None:
        env.append_transform(IntrinsicBonus(bonus, reward_coeff=1.0))
    env.train()  # append_transform leaves transforms in eval mode (IntrinsicBonus counts either way)
    return env


def make_agent(cfg: Config):
    from tensordict.nn import TensorDictModule
    from torchrl.data import Categorical
    from torchrl.modules import MLP, ProbabilisticActor, ValueOperator

    S, mlp = cfg.chain, dict(num_cells=[cfg.hidden], activation_class=torch.nn.Tanh)
    logits = TensorDictModule(MLP(in_features=S, out_features=2, **mlp), in_keys=["observation"], out_keys=["logits"])
    actor = ProbabilisticActor(logits, in_keys=["logits"], spec=Categorical(2), return_log_prob=True,
                               distribution_class=torch.distributions.Categorical)
    critic = ValueOperator(MLP(in_features=S, out_features=1, **mlp), in_keys=["observation"])
    return actor, critic


def greedy_return(cfg: Config, actor) -> float:
    """Extrinsic return of the deterministic (argmax) policy over one horizon from the start."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env = make_env(cfg, seed=cfg.seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(cfg.horizon or (3 * cfg.chain) // 2, actor)
    return float(rollout["next", "reward"].sum(-2).mean())


def train(cfg: Config, variant: str) -> dict:
    from torchrl.objectives import ValueEstimators

    from rlblocks.losses import OnPolicyUpdate, PPOLoss
    from rlblocks.modules.bonuses import CountBonus

    seed_everything(cfg.seed)
    bonus = CountBonus(cfg.chain, beta=cfg.beta) if variant == "count" else None
    if bonus is not None and cfg.workers > 1:
        bonus.share_memory()  # the workers' env copies count into the same table
    actor, critic = make_agent(cfg)
    loss = PPOLoss(actor, critic, entropy_coeff=cfg.entropy_coeff, loss_critic_type="l2", functional=False)
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.gae_lambda)
    update = OnPolicyUpdate(loss, torch.optim.Adam(loss.parameters(), lr=cfg.lr), epochs=cfg.epochs,
                            minibatch_size=cfg.minibatch_size, max_grad_norm=0.5)
    collector = make_collector(lambda: make_env(cfg, bonus), actor, frames_per_batch=cfg.frames_per_batch,
                               total_frames=cfg.total_frames, backend=cfg.backend, workers=cfg.workers, seed=cfg.seed)
    log = RunLog(cfg.out_dir, variant)
    frames, first_far, curve = 0, None, ([], [], [])
    for batch in collector:
        frames += batch.numel()
        done = batch["next", "done"].squeeze(-1)
        returns = batch["next", "episode_reward"][done]
        far = float((returns >= 1.0).float().mean()) if returns.numel() else 0.0
        if far > 0 and first_far is None:
            first_far = frames
        curve[0].append(frames)
        curve[1].append(far)
        curve[2].append(float(returns.mean()) if returns.numel() else 0.0)
        log.log(frames, {"far_reward_fraction": far, "episode_return": curve[2][-1]})
        update(batch)
        collector.update_policy_weights_()
    collector.shutdown()
    result = {"first_far_frame": first_far, "final_far_fraction": curve[1][-1], "curve": curve, "frames": frames,
              "greedy_return": greedy_return(cfg, actor)}
    if bonus is not None:
        result["visits"] = int(bonus.counts.sum())
        result["states_visited"] = int((bonus.counts > 0).sum())
    return result


def plot(results: dict, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for variant, res in results.items():
        x, far, ret = res["curve"]
        axes[0].plot(x, far, label=variant)
        axes[1].plot(x, ret, label=variant)
    axes[0].set_ylabel("episodes reaching the far reward")
    axes[1].set_ylabel("extrinsic episode return")
    for ax in axes:
        ax.set_xlabel("frames")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


def main(argv=None, prog: str = "ppo-bonus", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    variants = [v.strip() for v in cfg.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise SystemExit(f"--variants takes a comma-separated subset of {VARIANTS}; got {cfg.variants!r}")
    check_workers(cfg.backend, cfg.workers)
    if cfg.backend == "ray" and "count" in variants:
        raise SystemExit("--backend ray with the count variant: its visit counts are shared through this machine's "
                         "/dev/shm, which Ray workers on other nodes do not see: pass --backend process, or "
                         "--variants plain")
    if cfg.frames_per_batch % (cfg.num_envs * cfg.workers):
        raise SystemExit(f"--frames-per-batch ({cfg.frames_per_batch}) must be a multiple of --num-envs x --workers "
                         f"({cfg.num_envs} x {cfg.workers})")
    run = RunDir(cfg.out_dir, recipe=recipe_name(prog), cfg=cfg, outputs=[*variants, "ppo_bonus.png"])
    run.open()
    results = {}
    if cfg.resume:  # a checkpoint after each finished variant: those are kept, an unfinished one runs again
        meta = load_checkpoint(run.checkpoint, modules={}, optimizers={})
        results = meta["extra"]["results"]
        run.truncate_csv(variants, meta["extra"]["csv_rows"])
    for variant in variants:
        if variant in results:
            continue
        start = time.perf_counter()
        results[variant] = train(cfg, variant)
        save_checkpoint(run.checkpoint, modules={}, optimizers={}, frames=len(results),
                        extra={"results": results, "csv_rows": run.csv_rows(variants)})
        res = results[variant]
        first = res["first_far_frame"] if res["first_far_frame"] is not None else "never"
        print(f"{prog} [{variant}]: {res['frames']} frames in {time.perf_counter() - start:.1f} s; far reward first "
              f"reached at frame {first}; share of the last batch's episodes reaching it "
              f"{res['final_far_fraction']:.2f}; greedy return {res['greedy_return']:.2f}")
    png = plot(results, Path(cfg.out_dir) / "ppo_bonus.png", title=f"chain of {cfg.chain} states, seed {cfg.seed}")
    tables = ", ".join(str(Path(cfg.out_dir) / v / "metrics.csv") for v in variants)
    print(f"{prog}: metrics {tables}, plot {png}, checkpoint {run.checkpoint}")
    return results


if __name__ == "__main__":
    main()
