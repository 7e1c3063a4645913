"""On-policy policy optimization (REINFORCE, PPO, TRPO, NPG) on a Gymnasium task, from TorchRL parts and ours.

One top-to-bottom loop behind the recipes ``reinforce-cartpole``, ``ppo-pendulum``, ``trpo-pendulum``,
``npg-pendulum``, ``ppo-hopper`` and ``trpo-hopper`` (they differ only in defaults). ``--loss torchrl-ppo``
runs TorchRL's ``ClipPPOLoss`` in the identical loop. Collects with ``rlblocks.collectors.make_collector``
(``--backend direct``: one ``Collector`` here; ``process`` / ``ray``: ``--workers N`` processes or Ray actors) over
``--num-envs`` copies of the env stepped together in each worker, computes GAE once per batch with TorchRL's
estimator, shuffles minibatches with one gather per epoch, logs to CSV (TorchRL's per-scalar files and one
``metrics.csv``, a row per batch), checkpoints (``--resume``), and plots the learning curve. The continuous-action
policy is by default stable-baselines3's: a Gaussian with a state-independent log-std whose samples the env clips
to the action bounds (``--policy tanh-normal`` for TorchRL's TanhNormal instead); the collector samples it through
``rlblocks.modules.GaussianSampler`` (the actor's parameters, without the distribution object per step). The
defaults are stable-baselines3's (orthogonal init, Adam eps 1e-5, standardised advantages, 0.5 x MSE critic).

    rlblocks run ppo-pendulum --total-frames 100000 --seed 0
    rlblocks run ppo-pendulum --backend ray --workers 2 --num-envs 4
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from rlblocks.collectors.build import make_collector, reseed_collector
from rlblocks.collectors.fast_rollout import VectorGymEnv, epoch_minibatches, loss_data_keys
from rlblocks.recipes._config import (
    BACKEND_HELP,
    WORKERS_HELP,
    check_workers,
    flag,
    parse_config,
    registered_env,
    valid_backend,
    valid_device,
)
from rlblocks.recipes.common import (
    MetricsCSV,
    RunDir,
    default_out_dir,
    load_checkpoint,
    make_adam,
    orthogonal_init_,
    plot_learning_curve,
    recipe_name,
    save_checkpoint,
    seed_everything,
)

LOSSES = ("reinforce", "ppo", "torchrl-ppo", "trpo", "npg")
POLICIES = ("normal", "tanh-normal")


@dataclass
class Config:
    env: str = flag("Pendulum-v1", "Gymnasium id", check=registered_env)
    loss: str = flag("ppo", f"one of {LOSSES}")
    total_frames: int = flag(100_000, "environment steps in all", range="[1, inf)", shapes_run=False)
    frames_per_batch: int = flag(1024, "steps per collected batch (all workers)", range="[1, inf)")
    epochs: int = flag(10, "passes over each batch (PPO; critic for TRPO/NPG)", range="[1, inf)")
    minibatch_size: int = flag(64, "samples per gradient step", range="[1, inf)")
    lr: float = flag(1e-3, "Adam learning rate (actor and critic)", range="(0, inf)")
    gamma: float = flag(0.9, "discount", range="(0, 1]")
    gae_lambda: float = flag(0.95, "GAE lambda", range="[0, 1]")
    clip_epsilon: float = flag(0.2, "PPO clip range", range="(0, inf)")
    entropy_coeff: float = flag(0.0, "PPO entropy bonus", range="[0, inf)")
    delta: float = flag(0.01, "TRPO KL radius / NPG step size", range="(0, inf)")
    max_grad_norm: float = flag(0.5, "gradient clipping of Adam steps (<= 0: off)", range="(-inf, inf)")
    adam_eps: float = flag(1e-5, "Adam epsilon (stable-baselines3's 1e-5)", range="(0, inf)")
    critic_coeff: float = flag(0.5, "weight of the critic loss", range="[0, inf)")
    critic_loss: str = flag("l2", "critic loss: l2, smooth_l1 or l1", choices=("l2", "smooth_l1", "l1"))
    normalize_advantage: bool = flag(True, "standardise advantages per minibatch")
    cg_iters: int = flag(10, "conjugate-gradient iterations (TRPO/NPG)", range="[1, inf)")
    damped_step_size: bool = flag(False,
        "TRPO: size the step with s^T (F + damping I) s, as sb3-contrib and Schulman's code do")
    kl_direction: str = flag("old_new",
        "TRPO: the trust region's KL, old_new = KL(pi_old || pi) (the paper's) or new_old (sb3-contrib's)",
        choices=("old_new", "new_old"))
    kl_action_reduction: str = flag("sum",
        "TRPO: the KL over action dims, sum (the joint policy's, the paper's) or mean (sb3-contrib's)",
        choices=("sum", "mean"))
    hidden: int = flag(64, "width of the two hidden layers (actor and critic)", range="[1, inf)")
    ortho_init: bool = flag(True, "orthogonal init, gain sqrt(2); heads 0.01 / 1 (SB3)")
    policy: str = flag("normal", f"continuous-action policy, one of {POLICIES}")
    num_envs: int = flag(8, "env copies stepped together per collector process", range="[1, inf)")
    compile: bool = flag(False, "torch.compile the minibatch loss (pays on long runs)", shapes_run=False)
    backend: str = flag("direct", BACKEND_HELP, check=valid_backend, shapes_run=False)
    workers: int = flag(1, WORKERS_HELP, range="[1, inf)")
    threads: int = flag(1, "torch intra-op threads (0: torch's default); a 64-wide MLP on CPU runs fastest on one, "
                        "several threads thrash on a loaded box", range="[0, inf)", shapes_run=False)
    seed: int = flag(0, "random seed", range="[0, inf)")
    device: str = flag("cpu", "torch device", check=valid_device, shapes_run=False)
    eval_episodes: int = flag(5, "deterministic episodes at the end", range="[0, inf)", shapes_run=False)
    out_dir: str = flag("outputs/policy-gradient", "CSV log, checkpoint, PNG (default outputs/RECIPE-NAME)")
    checkpoint_every: int = flag(20, "batches between checkpoints (the envs are re-seeded and reset there)",
                                 range="[1, inf)")
    resume: bool = flag(False, "continue the run in --out-dir from its checkpoint (same settings)")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def make_env(name: str, device: str = "cpu", num_envs: int = 1):
    """``num_envs`` copies of a Gymnasium env stepped together (``collectors.fast_rollout.VectorGymEnv``): float32
    observations, the running ``episode_reward``, and continuous actions clipped to the bounds on their way in (the
    stored action is the policy's own sample, as stable-baselines3 does)."""
    return VectorGymEnv(name, num_envs, device=device)


def make_actor_critic(env, hidden: int, policy: str = "normal"):
    from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule
    from torchrl.data import Categorical as CategoricalSpec
    from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator

    obs_dim = env.observation_spec["observation"].shape[-1]
    spec = env.action_spec_unbatched
    discrete = isinstance(spec, CategoricalSpec)
    act_dim = spec.n if discrete else spec.shape[-1]
    out = act_dim if discrete or policy == "normal" else 2 * act_dim
    body = MLP(in_features=obs_dim, out_features=out, num_cells=[hidden, hidden], activation_class=torch.nn.Tanh)
    if discrete:
        module = TensorDictModule(body, in_keys=["observation"], out_keys=["logits"])
        actor = ProbabilisticActor(
            module, in_keys=["logits"], spec=spec, distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
        )
    else:
        if policy == "normal":  # N(mu(s), diag(exp(log_std))), log_std a free parameter initialised at 0
            net, dist = torch.nn.Sequential(body, AddStateIndependentNormalScale(act_dim)), IndependentNormal
            dist_kwargs = {"validate_args": False}
        else:
            net, dist = torch.nn.Sequential(body, NormalParamExtractor()), TanhNormal
            dist_kwargs = {"low": spec.space.low, "high": spec.space.high}
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
        actor = ProbabilisticActor(
            module, in_keys=["loc", "scale"], spec=spec, distribution_class=dist, distribution_kwargs=dist_kwargs,
            return_log_prob=True,
        )
    critic = ValueOperator(
        MLP(in_features=obs_dim, out_features=1, num_cells=[hidden, hidden], activation_class=torch.nn.Tanh),
        in_keys=["observation"],
    )
    return actor, critic


def collection_policy(actor):
    """The collector's policy: the lean :class:`~rlblocks.modules.GaussianSampler` over the actor's own parameters
    for the diagonal Gaussian (same samples' law, half the per-step cost), else the actor itself."""
    from rlblocks.modules import GaussianSampler

    try:
        return GaussianSampler(actor)
    except TypeError:
        return actor


def make_loss(cfg: Config, actor, critic):
    """The loss, on the modules' own parameters (``functional=False``: the collector's policy is the actor)."""
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    from rlblocks.losses import NPGLoss, PPOLoss, ReinforceLoss, TRPOLoss

    common = dict(critic_coeff=cfg.critic_coeff, loss_critic_type=cfg.critic_loss,
                  normalize_advantage=cfg.normalize_advantage, functional=False)
    if cfg.loss == "reinforce":
        return ReinforceLoss(actor, critic, gamma=cfg.gamma, **common)
    if cfg.loss == "ppo":
        loss = PPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coeff, **common)
    elif cfg.loss == "torchrl-ppo":
        loss = ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coeff, **common)
    elif cfg.loss == "trpo":
        loss = TRPOLoss(actor, critic, delta=cfg.delta, cg_iters=cfg.cg_iters, damped_step_size=cfg.damped_step_size,
                        kl_direction=cfg.kl_direction, kl_action_reduction=cfg.kl_action_reduction, **common)
    elif cfg.loss == "npg":
        loss = NPGLoss(actor, critic, step_size=cfg.delta, cg_iters=cfg.cg_iters, **common)
    else:
        raise SystemExit(f"--loss must be one of {LOSSES}; got {cfg.loss!r}")
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.gae_lambda)
    return loss


def evaluate(env, actor, episodes: int, max_steps: int = 1000) -> float:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    returns = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(max_steps, actor)
            returns.append(rollout["next", "reward"].sum().item())
    return sum(returns) / max(len(returns), 1)


def main(argv=None, prog: str = "policy-gradient", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0],
                       defaults=default_out_dir(prog, defaults))
    if cfg.loss not in LOSSES:
        raise SystemExit(f"--loss must be one of {LOSSES}; got {cfg.loss!r}")
    if cfg.policy not in POLICIES:
        raise SystemExit(f"--policy must be one of {POLICIES}; got {cfg.policy!r}")
    check_workers(cfg.backend, cfg.workers)
    if cfg.frames_per_batch % (cfg.num_envs * cfg.workers):
        raise SystemExit(f"--frames-per-batch ({cfg.frames_per_batch}) must be a multiple of --num-envs x --workers"
                         f" ({cfg.num_envs} x {cfg.workers})")
    if cfg.total_frames < cfg.frames_per_batch:
        raise SystemExit(f"--total-frames {cfg.total_frames} is less than one batch (--frames-per-batch "
                         f"{cfg.frames_per_batch}): pass --total-frames >= {cfg.frames_per_batch}")
    if cfg.minibatch_size > cfg.frames_per_batch and cfg.loss != "reinforce":
        raise SystemExit(f"--minibatch-size {cfg.minibatch_size} is larger than a batch (--frames-per-batch "
                         f"{cfg.frames_per_batch}): pass --minibatch-size <= {cfg.frames_per_batch}")
    out = Path(cfg.out_dir)
    logs = [cfg.loss]  # the CSV logger's folder
    run = RunDir(out, recipe=recipe_name(prog), cfg=cfg, outputs=[*logs, "learning_curve.png"])
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    env = make_env(cfg.env, cfg.device)  # one copy: shapes and the final evaluation
    env.set_seed(cfg.seed)
    actor, critic = make_actor_critic(env, cfg.hidden, cfg.policy)
    if cfg.ortho_init:
        orthogonal_init_(actor, 0.01), orthogonal_init_(critic, 1.0)
    actor, critic = actor.to(cfg.device), critic.to(cfg.device)
    with torch.no_grad():  # initialise lazy shapes before the loss wraps the modules
        actor(env.reset()), critic(env.reset())
    loss = make_loss(cfg, actor, critic)
    natural = cfg.loss in ("trpo", "npg")
    optim = make_adam(critic.parameters() if natural else loss.parameters(), lr=cfg.lr, eps=cfg.adam_eps)
    minibatch_loss = loss.critic_loss if natural else loss
    if cfg.compile:  # forward and backward of the minibatch loss as generated kernels (a one-off compile first)
        minibatch_loss = torch.compile(minibatch_loss)
    modules, optims = {"loss": loss}, {"optim": optim}
    frames, curve = 0, ([], [])
    run.open()
    if cfg.resume:
        meta = load_checkpoint(run.checkpoint, modules=modules, optimizers=optims)
        frames, curve = meta["frames"], tuple(meta["extra"].get("curve", ([], [])))
        run.truncate_csv(logs, meta["extra"].get("csv_rows", {}))  # rows logged after the checkpoint go
    remaining = max(cfg.total_frames - frames, 0)
    remaining -= remaining % cfg.frames_per_batch
    from torchrl.record.loggers import CSVLogger

    logger = CSVLogger(exp_name=cfg.loss, log_dir=str(out))
    table = MetricsCSV(out / cfg.loss / "metrics.csv")  # one row per batch, beside TorchRL's per-scalar files

    def checkpoint() -> None:
        save_checkpoint(run.checkpoint, modules=modules, optimizers=optims, frames=frames,
                        extra={"curve": curve, "csv_rows": run.csv_rows(logs)})

    start, start_cpu, first_frame = time.perf_counter(), time.process_time(), frames
    summary = {"frames": frames, "train_return": float("nan"), "collector_seconds": 0.0}
    if remaining > 0:
        collector = make_collector(
            lambda: make_env(cfg.env, cfg.device, cfg.num_envs), collection_policy(actor),
            frames_per_batch=cfg.frames_per_batch,
            total_frames=remaining, backend=cfg.backend, workers=cfg.workers, device=cfg.device,
            seed=cfg.seed + frames,
        )
        summary["collector_seconds"] = time.perf_counter() - start  # building it (a Ray start: several seconds)
        bar = tqdm(total=frames + remaining, initial=frames, desc=f"{prog} [{cfg.loss}]", unit="frames")
        for batch in collector:
            metrics = update(cfg, loss, optim, batch, natural, minibatch_loss)
            frames += batch.numel()
            done = batch["next", "done"].squeeze(-1)
            if done.any():
                ret = batch["next", "episode_reward"][done].mean().item()
                curve[0].append(frames)
                curve[1].append(ret)
                metrics["train_return"] = ret
                bar.set_postfix(ret=f"{ret:.1f}")
            for key, value in metrics.items():
                logger.log_scalar(key, value, step=frames)
            table.log(frames, metrics)
            bar.update(batch.numel())
            collector.update_policy_weights_()
            if (frames // cfg.frames_per_batch) % cfg.checkpoint_every == 0 and frames < cfg.total_frames:
                checkpoint()
                # Exact --resume: the checkpoint holds the weights, optimizer and global RNG states, not the envs'
                # (a gym env's internal state does not serialise in general). So at every checkpoint the envs are
                # re-seeded from (seed, frames) and reset, in the uninterrupted run as in a resumed one (which
                # builds its collector with that seed): both continue from the same state. GAE bootstraps a
                # batch's last step from its next value, so cutting episodes there does not bias the targets;
                # with the default 20 batches between checkpoints the cut is rare against the episode lengths.
                reseed_collector(collector, cfg.seed + frames)
        bar.close()
        collector.shutdown()
        checkpoint()
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - start_cpu
    summary.update(frames=frames, seconds=seconds, cpu_seconds=cpu_seconds,
                   frames_per_second=(frames - first_frame) / max(seconds, 1e-9),
                   train_return=curve[1][-1] if curve[1] else float("nan"))
    if cfg.eval_episodes:
        summary["eval_return"] = evaluate(env, actor, cfg.eval_episodes)
        logger.log_scalar("eval_return", summary["eval_return"], step=frames)
    if curve[0]:
        plot_learning_curve({cfg.loss: curve}, out / "learning_curve.png", title=f"{cfg.env}: {cfg.loss}")
    train = f"final train return {summary['train_return']:.1f}" if curve[1] else "no episode ended in training"
    print(f"{prog}: {frames} frames in {seconds:.1f} s ({summary['frames_per_second']:.0f} frames/s), {train}"
          + (f", eval return {summary['eval_return']:.1f}" if "eval_return" in summary else ""))
    png = out / "learning_curve.png"
    print(f"{prog}: metrics {table.path}, learning curve {png if png.is_file() else '(none: no episode ended)'},"
          f" checkpoint {run.checkpoint}")
    return summary


def update(cfg: Config, loss, optim, batch, natural: bool, minibatch_loss=None) -> dict:
    """One batch of learning: GAE once, then shuffled minibatch epochs (and one trust-region actor step).

    ``minibatch_loss`` (default: ``loss``, or ``loss.critic_loss`` for TRPO/NPG) is called on every minibatch."""
    params = optim.param_groups[0]["params"]

    def descend(total: torch.Tensor) -> None:
        optim.zero_grad(set_to_none=True)
        total.backward()
        if cfg.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm, foreach=True)
        optim.step()

    if cfg.loss == "reinforce":  # whole time-ordered batch: the reward-to-go runs along time
        out = loss(batch)
        descend(sum(v for k, v in out.items() if k.startswith("loss_")))
        return {k: float(v.detach()) for k, v in out.items() if v.numel() == 1}
    with torch.no_grad():
        loss.value_estimator(batch)
    flat = batch.reshape(-1).select(*loss_data_keys(loss), strict=False)  # only what the loss reads
    metrics = {}
    if natural:  # one trust-region actor step, then the critic alone (no actor pass per minibatch)
        info = loss.step(flat)
        metrics.update(kl=float(info["kl"]), accepted=float(info["accepted"]), surrogate=float(info["surrogate"]))
    forward = minibatch_loss if minibatch_loss is not None else (loss.critic_loss if natural else loss)
    loss_keys = None
    for minibatch in epoch_minibatches(flat, cfg.minibatch_size, epochs=cfg.epochs):
        out = forward(minibatch)
        loss_keys = loss_keys or [k for k in out.keys() if k.startswith("loss_")]
        descend(sum(out.get(k) for k in loss_keys))
    for k, v in out.items():
        if v.numel() == 1 and math.isfinite(float(v.detach())):
            metrics[k] = float(v.detach())
    return metrics


if __name__ == "__main__":
    main()
