"""record: roll a scripted expert out on a goal env and write the episodes as a LeRobot v3.0 dataset.

The recording itself is :func:`rlblocks.imitation.demos.record_demos`; this recipe adds the flags and a report.

The expert is :func:`rlblocks.imitation.fetch_reach_expert` (FetchReach) or :func:`rlblocks.imitation.pointmaze_expert`
(PointMaze), optionally with Gaussian action noise (TorchRL's ``AdditiveGaussianModule``; the stored action is the
executed one, as in a teleoperated recording). Observations are ``concat(observation, desired_goal)`` at
``observation.state``, the layout of the LeRobot ``reach`` dataset. The dataset is read back with ``load_lerobot``
to report frames, episodes, returns and successes (CSV log and a per-episode PNG).

    rlblocks run record --env FetchReach-v4 --episodes 20 --noise 0.1 --dataset outputs/record/reach

Every finished episode is durable: after a crash, Ctrl-C or ``kill -9``, ``--resume true`` continues the recording
up to ``--episodes`` in all (it also appends to a finished dataset).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from rlblocks.recipes._config import parse_config
from rlblocks.recipes.checkpoint import seed_everything
from rlblocks.recipes.metrics import plot_learning_curve


@dataclass
class Config:
    env: str = field(default="FetchReach-v4", metadata={"help": "a FetchReach or PointMaze gymnasium-robotics id"})
    episodes: int = field(default=20, metadata={"help": "complete episodes to write"})
    noise: float = field(default=0.1, metadata={"help": "std of the Gaussian noise on the expert's actions"})
    task: str = field(default="reach the goal", metadata={"help": "task string stored with every frame"})
    dataset: str = field(default="", metadata={"help": "dataset folder (default OUT_DIR/dataset)"})
    overwrite: bool = field(default=False, metadata={"help": "replace an existing dataset (kept until the new one "
                                                              "is finished)"})
    resume: bool = field(default=False, metadata={"help": "continue an interrupted recording (or append to a "
                                                           "finished one) up to --episodes in all"})
    frames_per_batch: int = field(default=50, metadata={"help": "collector batch size (one FetchReach episode)"})
    seed: int = field(default=0, metadata={"help": "random seed (env and noise)"})
    out_dir: str = field(default="outputs/record", metadata={"help": "CSV log and PNG"})


def main(argv=None, prog: str = "record", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)

    from rlblocks.imitation.demos import GOAL_ENV_KEY_MAP, check_record_flags, record_demos

    check_record_flags(cfg.episodes, cfg.noise, cfg.frames_per_batch)
    seed_everything(cfg.seed)
    out = Path(cfg.out_dir)
    root = Path(cfg.dataset) if cfg.dataset else out / "dataset"
    start = time.perf_counter()
    record_demos(root, env_id=cfg.env, episodes=cfg.episodes, noise=cfg.noise, task=cfg.task, seed=cfg.seed,
                 frames_per_batch=cfg.frames_per_batch, overwrite=cfg.overwrite, resume=cfg.resume)
    seconds = time.perf_counter() - start

    from torchrl.record.loggers import CSVLogger

    from rlblocks.imitation import load_lerobot

    td = load_lerobot(root, key_map=GOAL_ENV_KEY_MAP)[:]  # read back what was written
    episode = td["episode"].reshape(-1)
    ids = episode.unique().tolist()
    logger = CSVLogger(exp_name="record", log_dir=str(out))
    returns, successes = [], []
    for i, e in enumerate(ids):
        ep = td[episode == e]
        returns.append(float(ep["next", "reward"].sum()))
        successes.append(float(ep["next", "success"][-1].any()) if ("next", "success") in ep.keys(True) else 0.0)
        logger.log_scalar("return", returns[-1], step=i)
        logger.log_scalar("success", successes[-1], step=i)
        logger.log_scalar("length", float(ep.shape[0]), step=i)
    summary = {"dataset": str(root), "episodes": len(ids), "frames": int(td.shape[0]),
               "success_rate": sum(successes) / len(ids), "mean_return": sum(returns) / len(ids),
               "seconds": seconds}
    png = plot_learning_curve({"return": (range(len(ids)), returns)}, out / "episode_returns.png", xlabel="episode",
                              title=f"{cfg.env}: expert (noise {cfg.noise}), success {summary['success_rate']:.0%}")
    print(f"{prog}: wrote {summary['episodes']} episodes, {summary['frames']} frames to {root} in {seconds:.1f} s; "
          f"expert success {summary['success_rate']:.0%}, mean return {summary['mean_return']:.2f}; saved {png}")
    return summary


if __name__ == "__main__":
    main()
