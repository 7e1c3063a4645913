"""bc-fetchreach: behavioural cloning from LeRobot demonstrations, then the success rate on FetchReach-v4.

Loads a LeRobot dataset (``observation.state`` = observation ++ desired_goal, 13 dims; ``action``, 4 dims) with
``load_lerobot`` as a TorchRL replay buffer, fits a deterministic MLP actor by regression on the expert actions
(``BCLoss`` through ``train_bc``), and rolls it out on FetchReach-v4 (``evaluate_policy``) to count the episodes
whose last step is within 5 cm of the goal. Without ``--dataset`` (or when the folder is missing) it first records
one with the scripted expert (``record_demos``, as the ``record`` recipe does) into the output folder. Logs the loss
to CSV, plots it.

    rlblocks run bc-fetchreach --dataset outputs/record/reach --demos 5 --eval-episodes 100
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from rlblocks.recipes._config import flag, parse_config, registered_env, valid_device
from rlblocks.recipes.checkpoint import load_checkpoint, save_checkpoint, seed_everything
from rlblocks.recipes.demo_folders import ensure_dataset
from rlblocks.recipes.metrics import RunLog, plot_learning_curve
from rlblocks.recipes.run_dir import RunDir, recipe_name


@dataclass
class Config:
    dataset: str = flag("", "LeRobot folder (default OUT_DIR/demos, recorded if missing)")
    demos: int = flag(0, "train on the first DEMOS episodes (0: all)", range="[0, inf)")
    record_episodes: int = flag(20, "episodes to record when the dataset is missing", range="[1, inf)")
    noise: float = flag(0.1, "expert action noise when recording", range="[0, inf)")
    env: str = flag("FetchReach-v4", "the env the policy is evaluated on", check=registered_env)
    steps: int = flag(2000, "gradient steps", range="[1, inf)", shapes_run=False)
    batch_size: int = flag(128, "frames per gradient step", range="[1, inf)")
    lr: float = flag(1e-3, "Adam learning rate", range="(0, inf)")
    hidden: int = flag(256, "width of the actor's two hidden layers", range="[1, inf)")
    eval_episodes: int = flag(100, "evaluation episodes (success rate)", range="[0, inf)", shapes_run=False)
    max_steps: int = flag(50, "steps per evaluation episode (FetchReach's limit)", range="[1, inf)", shapes_run=False)
    log_every: int = flag(50, "steps between logged (averaged) losses", range="[1, inf)")
    seed: int = flag(0, "random seed", range="[0, inf)")
    device: str = flag("cpu", "torch device (policy, data and env outputs)", check=valid_device, shapes_run=False)
    out_dir: str = flag("outputs/bc-fetchreach", "CSV log, checkpoint, PNG, recorded demos")
    checkpoint_every: int = flag(10, "logged chunks (of --log-every steps) between checkpoints", range="[1, inf)")
    resume: bool = flag(False, "continue the run in --out-dir from its checkpoint (same settings)")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def main(argv=None, prog: str = "bc-fetchreach", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    out = Path(cfg.out_dir)
    logs = ["bc-fetchreach"]
    run = RunDir(out, recipe=recipe_name(prog), cfg=cfg,
                 outputs=[*logs, "bc_loss.png", *([] if cfg.dataset else ["demos"])])
    if cfg.demos > cfg.record_episodes:  # a dataset in use holds exactly --record-episodes episodes
        raise SystemExit(f"--demos {cfg.demos}: the dataset holds only {cfg.record_episodes} episodes "
                         "(--record-episodes); pass --demos <= that")
    root = ensure_dataset(cfg.dataset, out, episodes=cfg.record_episodes, noise=cfg.noise, env_id=cfg.env,
                          seed=cfg.seed, run=run)
    seed_everything(cfg.seed)  # after a recording (which seeds on its own): the same run with or without one

    from rlblocks.envs.goal_env import make_goal_env
    from rlblocks.imitation import GOAL_ENV_KEY_MAP, bc_actor, load_lerobot, success_of, train_bc

    episodes = range(cfg.demos) if cfg.demos else None
    buffer = load_lerobot(root, key_map=GOAL_ENV_KEY_MAP, episodes=episodes, device=cfg.device)
    data = buffer[:]
    actor = bc_actor(data["observation"].shape[-1], data["action"].shape[-1], cfg.hidden, cfg.device)
    n_demos = len(buffer.meta.episodes)
    print(f"{prog}: {n_demos} demonstrations, {len(buffer)} expert labels from {root}")

    optim = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
    curve, done = ([], []), 0
    if cfg.resume:
        meta = load_checkpoint(run.checkpoint, modules={"actor": actor}, optimizers={"optim": optim})
        done, curve = meta["frames"], tuple(meta["extra"]["curve"])
        run.truncate_csv(logs, meta["extra"]["csv_rows"])
    log = RunLog(out, "bc-fetchreach", step="step")

    def checkpoint() -> None:  # "frames" counts gradient steps here
        save_checkpoint(run.checkpoint, modules={"actor": actor}, optimizers={"optim": optim}, frames=done,
                        extra={"curve": curve, "csv_rows": run.csv_rows(logs)})

    start = time.perf_counter()
    with tqdm(total=cfg.steps, initial=min(done, cfg.steps), desc=prog, unit="step") as bar:
        while done < cfg.steps:  # train_bc in chunks of log_every steps: one logged point per chunk
            chunk = min(cfg.log_every, cfg.steps - done)
            m = train_bc(actor, buffer, steps=chunk, optimizer=optim, batch_size=cfg.batch_size, progress=False)
            done += chunk
            loss = m["loss"].mean().item()
            curve[0].append(done)
            curve[1].append(loss)
            log.log(done, {"loss_bc": loss})
            bar.set_postfix(loss=f"{loss:.4f}")
            bar.update(chunk)
            if len(curve[0]) % cfg.checkpoint_every == 0 and done < cfg.steps:
                checkpoint()
    checkpoint()
    seconds = time.perf_counter() - start
    summary = {"demos": n_demos, "labels": len(buffer), "final_loss": curve[1][-1] if curve[1] else float("nan"),
               "train_seconds": seconds}
    if cfg.eval_episodes:
        env = make_goal_env(cfg.env, seed=cfg.seed + 1, device=cfg.device)
        summary.update(success_of(env, actor, cfg.eval_episodes, cfg.max_steps))
        env.close()
        log.log(done, {"success_rate": summary["success_rate"], "eval_return": summary["eval_return"]})
    png = plot_learning_curve({"BC": curve}, out / "bc_loss.png", xlabel="gradient step", ylabel="BC loss (MSE)",
                              title=f"BC on {n_demos} demos ({len(buffer)} labels)")
    summary["png"] = str(png)
    print(f"{prog}: loss {summary['final_loss']:.4f} after {done} steps ({seconds:.1f} s)"
          + (f"; success {summary['success_rate']:.0%} over {cfg.eval_episodes} episodes" if cfg.eval_episodes
             else "") + f"; metrics {log.path}, plot {png}, checkpoint {run.checkpoint}")
    return summary


if __name__ == "__main__":
    main()
