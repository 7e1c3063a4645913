"""Expert demonstrations on goal envs: a scripted expert rolled out and written as a LeRobot v3.0 dataset.

The expert is :func:`rlblocks.imitation.fetch_reach_expert` (FetchReach) or :func:`rlblocks.imitation.pointmaze_expert`
(PointMaze), optionally with Gaussian action noise (TorchRL's ``AdditiveGaussianModule``; the stored action is the
executed one, as in a teleoperated recording). Observations are ``concat(observation, desired_goal)`` at
``observation.state``, the layout of the LeRobot ``reach`` dataset; :data:`GOAL_ENV_KEY_MAP` reads them back.
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import AdditiveGaussianModule

from .experts import fetch_reach_expert, pointmaze_expert
from .lerobot import record
from .lerobot.write import is_lerobot_dataset, written_episodes

__all__ = ["GOAL_ENV_KEY_MAP", "check_record_flags", "goal_env_expert", "record_demos", "robot_type_of"]

GOAL_ENV_KEY_MAP = {"observation.state": "observation"}  # LeRobot name -> TorchRL key, for load_lerobot


def goal_env_expert(env, env_id: str) -> TensorDictModule:
    """The scripted expert for ``env_id`` (a TensorDictModule on the flat goal-env observation)."""
    if "Fetch" in env_id:
        return fetch_reach_expert()
    if "Maze" in env_id:
        return pointmaze_expert(env)
    raise SystemExit(f"--env must be a FetchReach or PointMaze id (a scripted expert exists for those); got {env_id!r}")


def robot_type_of(env_id: str) -> str:
    """The ``robot_type`` :func:`record_demos` stores for ``env_id``."""
    return "fetch" if "Fetch" in env_id else "point"


def check_record_flags(episodes: int, noise: float, frames_per_batch: int) -> None:
    """Refuse bad numeric recording flags with a one-line message (SystemExit)."""
    for flag, ok, value, want in (("--episodes", episodes > 0, episodes, "> 0"), ("--noise", noise >= 0, noise, ">= 0"),
                                  ("--frames-per-batch", frames_per_batch > 0, frames_per_batch, "> 0")):
        if not ok:
            raise SystemExit(f"{flag} must be {want}; got {value}")


def record_demos(root, *, env_id: str = "FetchReach-v4", episodes: int = 20, noise: float = 0.1,
                 task: str = "reach the goal", seed: int = 0, frames_per_batch: int = 50,
                 overwrite: bool = False, resume: bool = False) -> Path:
    """Write ``episodes`` expert episodes on ``env_id`` (action noise ``noise``) as a LeRobot dataset at ``root``.

    ``resume`` continues an interrupted recording (or appends to a finished one) until ``root`` holds ``episodes``;
    the env and the noise are then seeded with ``seed`` plus the episodes already there, so no episode repeats.
    Bad arguments raise SystemExit with a one-line message naming the flag to fix.
    """
    from rlblocks.envs.goal_env import make_goal_env

    check_record_flags(episodes, noise, frames_per_batch)
    root = Path(root)
    if overwrite and resume:
        raise SystemExit("--overwrite true and --resume true exclude each other: replace the dataset or continue it")
    if root.exists() and any(root.iterdir()):
        if not (overwrite or resume):
            raise SystemExit(f"{root} exists and is not empty; pass --resume true to continue it (up to --episodes in "
                             "all), --overwrite true to replace it, or another --dataset")
        if not is_lerobot_dataset(root):
            raise SystemExit(f"{root} is not a LeRobot dataset nor an unfinished recording; --overwrite and --resume "
                             "take only those: pass another --dataset")
    done = written_episodes(root) if resume else 0
    torch.manual_seed(seed + done)
    env = make_goal_env(env_id, seed=seed + done)
    policy = goal_env_expert(env, env_id)
    if noise > 0:
        policy = TensorDictSequential(
            policy, AdditiveGaussianModule(env.action_spec, sigma_init=float(noise), sigma_end=float(noise))
        )
    try:
        out = record(env, policy, root, episodes, task=task, frames_per_batch=frames_per_batch,
                     robot_type=robot_type_of(env_id), overwrite=overwrite, resume=resume)
    except (FileExistsError, ValueError) as err:  # e.g. a dataset of another fps or features: say why, no traceback
        raise SystemExit(f"{root}: {err}") from err
    finally:
        env.close()
    return out
