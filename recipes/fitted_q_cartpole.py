"""Fitted Q-learning (target network, replay, epsilon-greedy) on CartPole-v1; --loss torchrl-dqn runs DQNLoss instead.

The loop of Mnih et al. (2015) from TorchRL parts and ours: ``rlblocks.collectors.make_collector`` (``--backend
direct | process | ray``, ``--workers N``) drives a ``QValueActor`` followed by ``EGreedyModule`` (epsilon annealed
linearly from ``--eps-start`` to ``--eps-end`` over ``--eps-frames``), transitions go to a ``ReplayBuffer`` over a
``LazyTensorStorage``, and after ``--learning-starts`` frames every collected batch is followed by
``--updates-per-batch`` Adam steps on :class:`rlblocks.losses.FittedQLoss` (or TorchRL's ``DQNLoss``, same settings:
``loss_function``, a target network, no double Q), each followed by a target update (``HardUpdate`` every
``--target-update`` steps, or ``SoftUpdate`` with ``--tau`` > 0). CSV logs (and a ``metrics.csv``, a row per batch),
checkpoints (``--resume``, the replay buffer included), a learning-curve PNG.

    rlblocks run fitted-q-cartpole --total-frames 100000 --seed 0
"""

from __future__ import annotations

import secrets
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from rlblocks.collectors.build import make_collector, reseed_collector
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
from rlblocks.recipes.metrics import MetricsCSV, plot_learning_curve
from rlblocks.recipes.run_dir import RunDir, recipe_name
from rlblocks.recipes.training import evaluate

LOSSES = ("fitted-q", "torchrl-dqn")


@dataclass
class Config:
    env: str = flag("CartPole-v1", "Gymnasium id (discrete actions)", check=registered_env)
    loss: str = flag("fitted-q", f"one of {LOSSES}")
    total_frames: int = flag(100_000, "environment steps in all", range="[1, inf)", shapes_run=False)
    frames_per_batch: int = flag(10, "steps per collected batch (all workers)", range="[1, inf)")
    learning_starts: int = flag(5_000, "frames collected before the first update", range="[0, inf)")
    buffer_size: int = flag(50_000, "replay buffer capacity (transitions)", range="[1, inf)")
    batch_size: int = flag(128, "transitions per gradient step", range="[1, inf)")
    updates_per_batch: int = flag(2, "gradient steps per collected batch", range="[1, inf)")
    lr: float = flag(5e-4, "Adam learning rate", range="(0, inf)")
    gamma: float = flag(0.99, "discount", range="(0, 1]")
    loss_function: str = flag("l2", "l2, l1 or smooth_l1 (Huber)", choices=("l2", "l1", "smooth_l1"))
    target_update: int = flag(250, "gradient steps between hard target updates", range="[1, inf)")
    tau: float = flag(0.0, "> 0: soft target updates with this rate instead", range="[0, 1]")
    eps_start: float = flag(1.0, "initial exploration rate", range="[0, 1]")
    eps_end: float = flag(0.05, "final exploration rate", range="[0, 1]")
    eps_frames: int = flag(25_000, "frames over which epsilon anneals linearly", range="[0, inf)")
    hidden: int = flag(128, "width of the two hidden layers", range="[1, inf)")
    max_grad_norm: float = flag(10.0, "gradient clipping of Adam steps", range="(0, inf)")
    backend: str = flag("direct", BACKEND_HELP, check=valid_backend, shapes_run=False)
    workers: int = flag(1, WORKERS_HELP, range="[1, inf)")
    seed: int = flag(0, "random seed", range="[0, inf)")
    device: str = flag("cpu", "torch device", check=valid_device, shapes_run=False)
    eval_episodes: int = flag(5, "greedy episodes at the end", range="[0, inf)", shapes_run=False)
    log_every: int = flag(100, "batches between loss log lines", range="[1, inf)")
    out_dir: str = flag("outputs/fitted-q-cartpole", "CSV log, checkpoint, PNG")
    checkpoint_every: int = flag(1000, "batches between checkpoints", range="[1, inf)")
    resume: bool = flag(False, "continue the run in --out-dir from its checkpoint (same settings)")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def make_env(name: str, device: str = "cpu"):
    from torchrl.envs import Compose, DoubleToFloat, GymEnv, RewardSum, StepCounter, TransformedEnv

    env = TransformedEnv(GymEnv(name, device=device), Compose(DoubleToFloat(), StepCounter(), RewardSum()))
    env.train()
    return env


def make_agent(cfg: Config, env):
    """The greedy ``QValueActor`` and the exploration policy ``actor -> EGreedyModule``."""
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import MLP, EGreedyModule, QValueActor

    spec = env.action_spec
    net = MLP(in_features=env.observation_spec["observation"].shape[-1], out_features=spec.shape[-1],
              num_cells=[cfg.hidden, cfg.hidden], activation_class=torch.nn.ReLU)
    actor = QValueActor(net, in_keys=["observation"], spec=spec).to(cfg.device)
    greedy = EGreedyModule(spec, eps_init=float(cfg.eps_start), eps_end=float(cfg.eps_end),
                           annealing_num_steps=max(cfg.eps_frames, 1), device=cfg.device)
    return actor, TensorDictSequential(actor, greedy), greedy


def make_loss(cfg: Config, actor):
    from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate

    from rlblocks.losses.fitted_q import FittedQLoss

    if cfg.loss == "fitted-q":
        loss = FittedQLoss(actor, gamma=cfg.gamma, loss_function=cfg.loss_function, delay_value=True)
    else:
        loss = DQNLoss(actor, loss_function=cfg.loss_function, delay_value=True, double_dqn=False)
        loss.make_value_estimator(gamma=cfg.gamma)
    updater = SoftUpdate(loss, tau=cfg.tau) if cfg.tau > 0 else HardUpdate(
        loss, value_network_update_interval=cfg.target_update)
    return loss, updater


def update(cfg: Config, loss, updater, optim, rb) -> dict:
    """``updates_per_batch`` gradient steps on replayed transitions, each followed by a target update."""
    for _ in range(cfg.updates_per_batch):
        out = loss(rb.sample().to(cfg.device))
        total = sum(v for k, v in out.items() if k.startswith("loss"))
        optim.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(optim.param_groups[0]["params"], cfg.max_grad_norm)
        optim.step()
        updater.step()
    return {k: float(v.detach()) for k, v in out.items() if v.numel() == 1}


def main(argv=None, prog: str = "fitted-q-cartpole", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    if cfg.loss not in LOSSES:
        raise SystemExit(f"--loss must be one of {LOSSES}; got {cfg.loss!r}")
    if cfg.updates_per_batch < 1 or cfg.target_update < 1:
        raise SystemExit("--updates-per-batch and --target-update must be >= 1")
    check_workers(cfg.backend, cfg.workers)
    if cfg.frames_per_batch % cfg.workers:
        raise SystemExit(f"--frames-per-batch ({cfg.frames_per_batch}) must be a multiple of --workers ({cfg.workers})")
    seed_everything(cfg.seed)
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.record.loggers import CSVLogger

    out = Path(cfg.out_dir)
    logs = [cfg.loss]
    run = RunDir(out, recipe=recipe_name(prog), cfg=cfg, outputs=[*logs, "learning_curve.png", "replay_buffer"])
    env = make_env(cfg.env, cfg.device)
    env.set_seed(cfg.seed)
    actor, policy, greedy = make_agent(cfg, env)
    loss, updater = make_loss(cfg, actor)
    optim = torch.optim.Adam(loss.parameters(), lr=cfg.lr)
    rb = ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size)
    modules, optims = {"loss": loss, "exploration": greedy}, {"optim": optim}
    frames, curve = 0, ([], [])
    run.open()
    buffers = out / "replay_buffer"  # one dump per checkpoint, named by its frame count
    if cfg.resume:
        meta = load_checkpoint(run.checkpoint, modules=modules, optimizers=optims)
        frames, curve = meta["frames"], tuple(meta["extra"].get("curve", ([], [])))
        updater.load_state_dict(meta["extra"].get("updater", {}))
        if meta["extra"].get("replay_buffer"):
            rb.loads(buffers / meta["extra"]["replay_buffer"])
        run.truncate_csv(logs, meta["extra"].get("csv_rows", {}))

    def checkpoint() -> None:
        # the buffer goes to a new folder first and the checkpoint names it: a kill at any point leaves a
        # checkpoint and the buffer it names; older dumps are removed once the checkpoint is in place
        name = f"frames-{frames}-{secrets.token_hex(4)}"  # a fresh folder: never the one a checkpoint names
        (buffers / name).mkdir(parents=True)
        rb.dumps(buffers / name)
        save_checkpoint(run.checkpoint, modules=modules, optimizers=optims, frames=frames,
                        extra={"curve": curve, "updater": updater.state_dict(), "replay_buffer": name,
                               "csv_rows": run.csv_rows(logs)})
        for old in buffers.iterdir():
            if old.name != name:
                shutil.rmtree(old)

    remaining = max(cfg.total_frames - frames, 0)
    remaining -= remaining % cfg.frames_per_batch
    logger = CSVLogger(exp_name=cfg.loss, log_dir=str(out))
    table = MetricsCSV(out / cfg.loss / "metrics.csv")  # one row per logged batch
    start = time.perf_counter()
    if remaining > 0:
        collector = make_collector(
            lambda: make_env(cfg.env, cfg.device), policy, frames_per_batch=cfg.frames_per_batch,
            total_frames=remaining, backend=cfg.backend, workers=cfg.workers, device=cfg.device,
            seed=cfg.seed + frames,
        )
        bar = tqdm(total=cfg.total_frames, initial=frames, desc=f"{prog} [{cfg.loss}]", unit="frames")
        for batch in collector:
            batch = batch.reshape(-1)
            rb.extend(batch.cpu())
            frames += batch.numel()
            greedy.step(batch.numel())
            metrics = update(cfg, loss, updater, optim, rb) if frames >= cfg.learning_starts else {}
            done = batch["next", "done"].squeeze(-1)
            row = {"epsilon": float(greedy.eps), **metrics}
            if done.any():
                ret = batch["next", "episode_reward"][done].mean().item()
                curve[0].append(frames)
                curve[1].append(ret)
                row["train_return"] = ret
                logger.log_scalar("train_return", ret, step=frames)
                bar.set_postfix(ret=f"{ret:.1f}", eps=f"{float(greedy.eps):.2f}")
            table.log(frames, row)
            if metrics and (frames // cfg.frames_per_batch - 1) % cfg.log_every == 0:
                for key, value in {**metrics, "epsilon": float(greedy.eps)}.items():
                    logger.log_scalar(key, value, step=frames)
            bar.update(batch.numel())
            collector.update_policy_weights_()
            if (frames // cfg.frames_per_batch) % cfg.checkpoint_every == 0 and frames < cfg.total_frames:
                checkpoint()
                reseed_collector(collector, cfg.seed + frames)  # as a resumed run starts (see recipes/training.py)
        bar.close()
        collector.shutdown()
        checkpoint()
    seconds = time.perf_counter() - start
    summary = {"frames": frames, "seconds": seconds, "train_return": curve[1][-1] if curve[1] else float("nan")}
    if cfg.eval_episodes:
        summary["eval_return"] = evaluate(env, actor, cfg.eval_episodes)
        logger.log_scalar("eval_return", summary["eval_return"], step=frames)
    if curve[0]:
        plot_learning_curve({cfg.loss: curve}, out / "learning_curve.png", title=f"{cfg.env}: {cfg.loss}")
    print(f"{prog}: {frames} frames in {seconds:.1f} s, last train return {summary['train_return']:.1f}"
          + (f", eval return {summary['eval_return']:.1f}" if "eval_return" in summary else ""))
    png = out / "learning_curve.png"
    print(f"{prog}: metrics {table.path}, learning curve {png if png.is_file() else '(none: no episode ended)'},"
          f" checkpoint {run.checkpoint}")
    return summary


if __name__ == "__main__":
    main()
