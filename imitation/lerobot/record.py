"""Write whole buffers, or rollouts of a policy through a TorchRL Collector, as LeRobot v3.0 datasets."""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase

from .format import DEFAULT_COLUMNS, feature_to_key
from .read import LeRobotReplayBuffer
from .write import LeRobotWriter


def write_lerobot(root, data: TensorDictBase | ReplayBuffer, *, fps: int | None = None, task: str | None = None,
                  key_map: dict | None = None, **writer_kwargs) -> Path:
    """Write a TensorDict ``[N]`` of frames, or a replay buffer, as a LeRobot v3.0 dataset at ``root``.

    Episodes are the runs of equal ``"episode"`` (else ``("collector", "traj_ids")``) values. A buffer from
    :func:`load_lerobot` is written with its own fps, robot type, feature names, key map and task strings, so
    reading a dataset and writing it back reproduces its frames and metadata. Returns ``root``.
    """
    meta = data.meta if isinstance(data, LeRobotReplayBuffer) else None
    if isinstance(data, ReplayBuffer):
        data = data[:]
    if meta is not None:
        fps = meta.fps if fps is None else fps
        writer_kwargs.setdefault("robot_type", meta.info.get("robot_type"))
        present = set(data.keys(include_nested=True, leaves_only=True))
        if key_map is None:
            key_map = {n: feature_to_key(n, meta.key_map) for n in meta.features if n not in DEFAULT_COLUMNS}
            if "next.done" in key_map and "next.done" not in meta.key_map:
                key_map["next.done"] = ("next", "terminated" if meta.next_done_is == "terminated" else "done")
            key_map = {n: k for n, k in key_map.items() if k in present}
        names = {n: {"names": meta.features[n]["names"]} for n in key_map if n in meta.features}
        writer_kwargs["features"] = {**names, **writer_kwargs.get("features", {})}
    if fps is None:
        raise ValueError("fps is required to write a TensorDict or a plain replay buffer; pass fps=...")
    if data.ndim != 1:
        raise ValueError(f"write_lerobot takes frames of shape [N]; got {tuple(data.shape)} (reshape(-1) first).")
    writer = LeRobotWriter(root, fps=fps, key_map=key_map, **writer_kwargs)
    for episode in split_episodes(data):
        writer.add_episode(episode, task)
    return writer.finalize()


def split_episodes(data: TensorDictBase) -> list[TensorDictBase]:
    """The contiguous runs of one episode id (``"episode"``, else ``("collector", "traj_ids")``) in ``data [N]``."""
    key = "episode" if "episode" in data.keys() else ("collector", "traj_ids")
    if key not in data.keys(include_nested=True):
        return [data]
    ids = data.get(key).reshape(-1)
    _, counts = torch.unique_consecutive(ids, return_counts=True)
    return list(data.split(counts.tolist()))


def record(env: EnvBase, policy, root, episodes: int, *, task: str = "", fps: int | None = None,
           frames_per_batch: int = 256, key_map: dict | None = None, **writer_kwargs) -> Path:
    """Roll ``policy`` out in ``env`` through a TorchRL :class:`~torchrl.collectors.Collector` and write the
    first ``episodes`` complete episodes as a LeRobot v3.0 dataset at ``root``.

    Each episode is durable once written; an exception or Ctrl-C finalizes the finished ones (see
    :class:`LeRobotWriter`). With ``resume=True`` (in ``writer_kwargs``) the episodes already at ``root`` count:
    it records until ``root`` holds ``episodes`` in all.

    Args:
        env: a TorchRL env (batched envs are split per sub-env); its episodes must end (``("next", "done")``).
        policy: a TensorDictModule or callable on TensorDicts; ``None`` samples random actions.
        episodes: how many complete episodes to write (in all, with ``resume=True``).
        task: the task string stored with every frame.
        fps: frame rate; default the gym env's ``metadata["render_fps"]``.
        frames_per_batch: the collector's batch size.
        key_map, writer_kwargs: passed to :class:`LeRobotWriter` (``overwrite``, ``resume``, ``robot_type``...).
    """
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    from torchrl.collectors import Collector  # imported here: importing collectors is slow and warns

    fps = fps if fps is not None else _env_fps(env)
    writer = LeRobotWriter(root, fps=fps, key_map=key_map, **writer_kwargs)
    written = len(writer.episodes)
    if written >= episodes:
        return writer.finalize()
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=-1)
    partial: dict[int, list[TensorDictBase]] = {}
    with writer:
        try:
            for batch in collector:
                rows = batch.reshape(-1, batch.shape[-1]) if batch.ndim > 1 else batch.unsqueeze(0)
                for row in rows:
                    for piece in split_episodes(row):
                        traj = int(piece.get(("collector", "traj_ids"))[0])
                        partial.setdefault(traj, []).append(piece)
                        if not bool(piece.get(("next", "done"))[-1].any()):
                            continue
                        episode = torch.cat(partial.pop(traj)).exclude("collector")
                        writer.add_episode(episode, task)
                        written += 1
                        if written == episodes:
                            return writer.finalize()
        finally:
            collector.shutdown()
    raise RuntimeError("the collector stopped before enough episodes ended")  # pragma: no cover


def _env_fps(env: EnvBase) -> int:
    base = getattr(env, "base_env", env)
    gym_env = getattr(base, "_env", None)
    fps = getattr(gym_env, "metadata", {}).get("render_fps") if gym_env is not None else None
    if not fps:
        raise ValueError("the env does not declare its frame rate (metadata['render_fps']); pass fps=...")
    return int(fps)
