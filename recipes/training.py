"""The training loop the on-policy recipes share (``ppo``, ``trpo``, ``reinforce``): collect, update, log,
checkpoint, evaluate, plot.

Each recipe file holds only what is its own (its ``Config`` fields, its loss, its presets) and calls, top to bottom:
:func:`parse_on_policy` (the flags over its preset), :func:`build_actor_critic` (seeded env and networks), its loss and
:class:`~rlblocks.losses.OnPolicyUpdate`, then :func:`train_on_policy`. What is TorchRL's is used as it ships:
``torchrl.collectors.Collector`` / ``MultiSyncCollector`` / ``RayCollector`` (through
:func:`rlblocks.collectors.make_collector`), its GAE (the loss's value estimator), its loggers (``--logger``:
``get_logger``'s csv, tensorboard, wandb, mlflow), its ``Evaluator`` (:func:`evaluate`) and its ``timeit`` (each
batch's seconds of collection, update and weight sync, logged as ``time/collect``, ``time/update``, ``time/sync``).

Checkpoints stay :func:`rlblocks.recipes.checkpoint.save_checkpoint`'s: one file replaced atomically, with the global
RNG states and the CSV row counts, which is what exact ``--resume`` needs (the kill-and-resume test checks it).
``torchrl.checkpoint.RunCheckpointer`` writes a rotated folder per save; adopting it would change every run folder's
layout for no gain in safety (both rename into place), so it is not used.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torchrl import timeit
from tqdm import tqdm

from rlblocks.collectors.build import make_collector, reseed_collector
from rlblocks.collectors.vector_gym_env import VectorGymEnv
from rlblocks.modules.actor_critic import POLICIES, mlp_actor_critic, orthogonal_init_
from rlblocks.modules.gaussian_sampler import collection_policy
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
from rlblocks.recipes.checkpoint import load_checkpoint, save_checkpoint, seed_everything
from rlblocks.recipes.metrics import LOGGERS, RunLog, plot_learning_curve
from rlblocks.recipes.run_dir import RunDir, default_out_dir, recipe_name

__all__ = ["OnPolicyConfig", "build_actor_critic", "check_on_policy", "evaluate", "make_env", "parse_on_policy",
           "train_on_policy", "make_adam"]

@dataclass
class OnPolicyConfig:
    """The flags every on-policy recipe has; a recipe's ``Config`` subclasses it and adds its own."""

    env: str = flag("Pendulum-v1", "Gymnasium id", check=registered_env)
    total_frames: int = flag(100_000, "environment steps in all", range="[1, inf)", shapes_run=False)
    frames_per_batch: int = flag(1024, "steps per collected batch (all workers)", range="[1, inf)")
    lr: float = flag(1e-3, "Adam learning rate (actor and critic)", range="(0, inf)")
    gamma: float = flag(0.9, "discount", range="(0, 1]")
    max_grad_norm: float = flag(0.5, "gradient clipping of Adam steps (<= 0: off)", range="(-inf, inf)")
    adam_eps: float = flag(1e-5, "Adam epsilon (stable-baselines3's 1e-5)", range="(0, inf)")
    critic_coeff: float = flag(0.5, "weight of the critic loss", range="[0, inf)")
    critic_loss: str = flag("l2", "critic loss: l2, smooth_l1 or l1", choices=("l2", "smooth_l1", "l1"))
    normalize_advantage: bool = flag(True, "standardise advantages per minibatch")
    hidden: int = flag(64, "width of the two hidden layers (actor and critic)", range="[1, inf)")
    ortho_init: bool = flag(True, "orthogonal init, gain sqrt(2); heads 0.01 / 1 (SB3)")
    policy: str = flag("normal", f"continuous-action policy, one of {POLICIES}", choices=POLICIES)
    num_envs: int = flag(8, "env copies stepped together per collector process", range="[1, inf)")
    backend: str = flag("direct", BACKEND_HELP, check=valid_backend, shapes_run=False)
    workers: int = flag(1, WORKERS_HELP, range="[1, inf)")
    threads: int = flag(1, "torch intra-op threads (0: torch's default); a 64-wide MLP on CPU runs fastest on one, "
                        "several threads thrash on a loaded box", range="[0, inf)", shapes_run=False)
    seed: int = flag(0, "random seed", range="[0, inf)")
    device: str = flag("cpu", "torch device", check=valid_device, shapes_run=False)
    eval_episodes: int = flag(5, "deterministic episodes at the end (TorchRL's Evaluator)", range="[0, inf)",
                              shapes_run=False)
    logger: str = flag("csv", f"TorchRL logger, one of {LOGGERS} (a metrics.csv is written in any case)",
                       choices=LOGGERS, shapes_run=False)
    out_dir: str = flag("outputs/RECIPE-NAME", "CSV log, checkpoint, PNG (default outputs/RECIPE-NAME)")
    checkpoint_every: int = flag(20, "batches between checkpoints (the envs are re-seeded and reset there)",
                                 range="[1, inf)")
    resume: bool = flag(False, "continue the run in --out-dir from its checkpoint (same settings)")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def parse_on_policy(config: type, presets: dict, argv, *, prog: str, defaults: dict | None, description: str):
    """Parse ``argv`` into ``config`` over the recipe's preset for ``prog`` (``presets[name]``), then ``defaults``,
    with ``--out-dir`` defaulting to ``outputs/<recipe name>``, and :func:`check_on_policy` it."""
    preset = {**presets.get(recipe_name(prog), {}), **(defaults or {})}
    cfg = parse_config(config, argv, prog=prog, description=description, defaults=default_out_dir(prog, preset))
    check_on_policy(cfg)
    return cfg


def check_on_policy(cfg: OnPolicyConfig) -> None:
    """Stop with the fix when the flags do not fit together (batch over envs and workers, minibatch over batch)."""
    check_workers(cfg.backend, cfg.workers)
    if cfg.frames_per_batch % (cfg.num_envs * cfg.workers):
        raise SystemExit(f"--frames-per-batch ({cfg.frames_per_batch}) must be a multiple of --num-envs x --workers"
                         f" ({cfg.num_envs} x {cfg.workers})")
    if cfg.total_frames < cfg.frames_per_batch:
        raise SystemExit(f"--total-frames {cfg.total_frames} is less than one batch (--frames-per-batch "
                         f"{cfg.frames_per_batch}): pass --total-frames >= {cfg.frames_per_batch}")
    minibatch = getattr(cfg, "minibatch_size", None)
    if minibatch is not None and minibatch > cfg.frames_per_batch:
        raise SystemExit(f"--minibatch-size {minibatch} is larger than a batch (--frames-per-batch "
                         f"{cfg.frames_per_batch}): pass --minibatch-size <= {cfg.frames_per_batch}")


def make_adam(params, *, lr: float, eps: float = 1e-8) -> torch.optim.Optimizer:
    """Adam with the fused kernel (one call for all parameters; the per-parameter loop is a third of a small
    network's update on CPU), falling back to the multi-tensor one where fused is unavailable."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr, eps=eps, foreach=True)


def make_env(name: str, device: str = "cpu", num_envs: int = 1) -> VectorGymEnv:
    """``num_envs`` copies of a Gymnasium env stepped together (:class:`~rlblocks.collectors.VectorGymEnv`): float32
    observations, the running ``episode_reward``, and continuous actions clipped to the bounds on their way in (the
    stored action is the policy's own sample, as stable-baselines3 does)."""
    return VectorGymEnv(name, num_envs, device=device)


def build_actor_critic(cfg: OnPolicyConfig):
    """Seed everything, then ``(env, actor, critic)``: one env copy (shapes and the final evaluation) and the
    networks of :func:`rlblocks.modules.mlp_actor_critic`, SB3-initialised with ``--ortho-init``, on the device, their
    lazy shapes set."""
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    env = make_env(cfg.env, cfg.device)
    env.set_seed(cfg.seed)
    actor, critic = mlp_actor_critic(env, cfg.hidden, cfg.policy)
    if cfg.ortho_init:
        orthogonal_init_(actor, 0.01), orthogonal_init_(critic, 1.0)
    actor, critic = actor.to(cfg.device), critic.to(cfg.device)
    with torch.no_grad():  # initialise lazy shapes before the loss wraps the modules
        actor(env.reset()), critic(env.reset())
    return env, actor, critic


def evaluate(env, policy, episodes: int, max_steps: int = 1000) -> float:
    """Mean return of ``episodes`` deterministic episodes of ``policy`` in ``env`` (TorchRL's ``Evaluator``; an env
    without ``RewardSum`` has its rewards summed per trajectory)."""
    from torchrl.collectors import Evaluator

    # TorchRL 0.16's trajectory layout, and no InitTracker appended to the caller's env (0.15 warns of both otherwise)
    evaluator = Evaluator(env, policy, num_trajectories=episodes, max_steps=max_steps,
                          collector_kwargs={"traj_format": "cat", "auto_register_policy_transforms": False})
    try:
        return float(evaluator.evaluate()["eval/reward"])
    finally:
        evaluator.shutdown()


def train_on_policy(cfg: OnPolicyConfig, *, prog: str, name: str, env, actor, loss, optimizer, update) -> dict:
    """Collect ``cfg.total_frames`` frames in batches, ``update(batch)`` after each, and write the run folder.

    ``name`` is the run's log folder in ``--out-dir`` (TorchRL's per-scalar files and ``metrics.csv``, a row per
    batch); the checkpoint (``loss`` and ``optimizer`` states, RNG states, the learning curve) is written every
    ``--checkpoint-every`` batches and at the end, and ``--resume`` continues from it exactly (the envs are
    re-seeded from ``(seed, frames)`` at every checkpoint, in the uninterrupted run as in a resumed one). Returns
    the summary: frames, seconds, frames/s, the last training return and the evaluation return."""
    out = Path(cfg.out_dir)
    logs = [name]
    run = RunDir(out, recipe=recipe_name(prog), cfg=cfg, outputs=[*logs, "learning_curve.png"])
    modules, optims = {"loss": loss}, {"optim": optimizer}
    frames, curve = 0, ([], [])
    run.open()
    if cfg.resume:
        meta = load_checkpoint(run.checkpoint, modules=modules, optimizers=optims)
        frames, curve = meta["frames"], tuple(meta["extra"].get("curve", ([], [])))
        run.truncate_csv(logs, meta["extra"].get("csv_rows", {}))  # rows logged after the checkpoint go
    remaining = max(cfg.total_frames - frames, 0)
    remaining -= remaining % cfg.frames_per_batch
    log = RunLog(out, name, kind=cfg.logger)

    def checkpoint() -> None:
        save_checkpoint(run.checkpoint, modules=modules, optimizers=optims, frames=frames,
                        extra={"curve": curve, "csv_rows": run.csv_rows(logs)})

    start, start_cpu, first_frame = time.perf_counter(), time.process_time(), frames
    summary = {"frames": frames, "train_return": float("nan"), "collector_seconds": 0.0}
    if remaining > 0:
        collector = make_collector(
            lambda: make_env(cfg.env, cfg.device, cfg.num_envs), collection_policy(actor),
            frames_per_batch=cfg.frames_per_batch, total_frames=remaining, backend=cfg.backend, workers=cfg.workers,
            device=cfg.device, seed=cfg.seed + frames,
        )
        summary["collector_seconds"] = time.perf_counter() - start  # building it (a Ray start: several seconds)
        bar = tqdm(total=frames + remaining, initial=frames, desc=f"{prog} [{name}]", unit="frames")
        batches = iter(collector)
        while True:
            timeit.reset()  # per batch: where its time went, as time/collect, time/update, time/sync in metrics.csv
            with timeit("collect"):
                batch = next(batches, None)
            if batch is None:
                break
            with timeit("update"):
                metrics = update(batch)
            frames += batch.numel()
            done = batch["next", "done"].squeeze(-1)
            if done.any():
                ret = batch["next", "episode_reward"][done].mean().item()
                curve[0].append(frames)
                curve[1].append(ret)
                metrics["train_return"] = ret
                bar.set_postfix(ret=f"{ret:.1f}")
            with timeit("sync"):
                collector.update_policy_weights_()
            log.log(frames, {**metrics, **timeit.todict(percall=False, prefix="time")})
            bar.update(batch.numel())
            if (frames // cfg.frames_per_batch) % cfg.checkpoint_every == 0 and frames < cfg.total_frames:
                checkpoint()
                # The checkpoint holds weights, optimizer and RNG states, not the envs' (a gym env's state does not
                # serialise in general): so the envs restart here from (seed, frames) in every run, resumed or not.
                # GAE bootstraps a batch's last step from its next value, so the cut does not bias the targets.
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
        log.logger.log_scalar("eval_return", summary["eval_return"], step=frames)  # metrics.csv: a row per batch
    png = out / "learning_curve.png"
    if curve[0]:
        plot_learning_curve({name: curve}, png, title=f"{cfg.env}: {name}")
    train = f"final train return {summary['train_return']:.1f}" if curve[1] else "no episode ended in training"
    print(f"{prog}: {frames} frames in {seconds:.1f} s ({summary['frames_per_second']:.0f} frames/s), {train}"
          + (f", eval return {summary['eval_return']:.1f}" if "eval_return" in summary else ""))
    print(f"{prog}: metrics {log.path}, learning curve {png if png.is_file() else '(none: no episode ended)'},"
          f" checkpoint {run.checkpoint}")
    return summary
