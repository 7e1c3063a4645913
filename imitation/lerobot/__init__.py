"""LeRobot datasets <-> TorchRL replay buffers: read v3.0/v2.1, write v3.0, record rollouts, normalise by stats.

Example::

    from rlblocks.imitation.lerobot import load_lerobot, stats_transform

    rb = load_lerobot("path/to/dataset", slice_len=16, batch_size=256)  # or a hub id like "lerobot/pusht"
    rb.append_transform(stats_transform(rb.meta))                      # (x - mean) / std on observations
    batch = rb.sample()                                                # ("observation", "state"), "action", ...

Datasets larger than memory, and temporal windows as ``LeRobotDataset(delta_timestamps=...)`` gives them::

    rb = load_lerobot("path/to/dataset", storage="memmap", batch_size=256,       # memory-mapped, cached once
                      delta_timestamps={"observation.state": [-0.1, 0.0], "action": [0.0, 0.1, 0.2]})
    batch = rb.sample()  # batch["action"]: [256, 3, A], batch["action_is_pad"]: [256, 3]

A memory-mapped buffer pickles as its cache's file names: DataLoader workers and the env factories of a
``MultiSyncCollector`` can hold it, and every process maps the same pages.

Image features (lerobot's ``dtype: "image"``: PNG files inside the parquet) read as video features do, decoded on
sampling to ``float32 [C, H, W]`` in [0, 1] (with ``storage="memmap"`` their PNG files are memory-mapped from the
cache too); ``LeRobotWriter(root, fps=..., features={"observation.image": {"dtype": "image"}})`` writes them so
(default: h264 video).

The pieces: ``format`` (format facts and metadata readers), ``stats`` (statistics and :func:`stats_transform`),
``images`` (PNG image features), ``read``, ``memmap`` (the memory-mapped cache), ``windows`` (delta_timestamps),
``video`` (PyAV decoding and encoding), ``write`` and ``record``.
"""

from __future__ import annotations

from .format import LeRobotFormatError, feature_to_key
from .read import LeRobotImages, LeRobotMeta, LeRobotReplayBuffer, load_lerobot, resolve_root
from .record import record, split_episodes, write_lerobot
from .stats import (
    QUANTILE_AGGREGATIONS,
    aggregate_stats,
    episode_stats,
    read_episode_stats,
    stats_quantile_aggregation,
    stats_transform,
)
from .video import LeRobotFrames, decode_frames
from .windows import LeRobotWindows, delta_indices
from .write import LeRobotWriter, default_key_map

__all__ = [
    "QUANTILE_AGGREGATIONS",
    "LeRobotFormatError",
    "LeRobotFrames",
    "LeRobotImages",
    "LeRobotMeta",
    "LeRobotReplayBuffer",
    "LeRobotWindows",
    "LeRobotWriter",
    "aggregate_stats",
    "decode_frames",
    "default_key_map",
    "delta_indices",
    "episode_stats",
    "feature_to_key",
    "load_lerobot",
    "read_episode_stats",
    "record",
    "resolve_root",
    "split_episodes",
    "stats_quantile_aggregation",
    "stats_transform",
    "write_lerobot",
]
