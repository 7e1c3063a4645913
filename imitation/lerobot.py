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

Image features (lerobot's ``dtype: "image"``: PNG files inside the parquet) read as video features do, decoded on
sampling to ``float32 [C, H, W]`` in [0, 1]; ``LeRobotWriter(root, fps=..., features={"observation.image":
{"dtype": "image"}})`` writes them so (default: h264 video).

The pieces live in ``lerobot_format`` (format facts, metadata, statistics), ``lerobot_read``, ``lerobot_memmap``
(the memory-mapped cache), ``lerobot_windows`` (delta_timestamps), ``lerobot_write``, ``lerobot_record`` and
``lerobot_video`` (PyAV decoding and encoding).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torchrl.envs import Compose, ObservationNorm

from .lerobot_format import (
    QUANTILE_AGGREGATIONS,
    LeRobotFormatError,
    aggregate_stats,
    episode_stats,
    feature_to_key,
    read_episode_stats,
    stats_path,
    stats_quantile_aggregation,
)
from .lerobot_read import LeRobotImages, LeRobotMeta, LeRobotReplayBuffer, load_lerobot, resolve_root
from .lerobot_record import record, split_episodes, write_lerobot
from .lerobot_video import LeRobotFrames, decode_frames
from .lerobot_windows import LeRobotWindows, delta_indices
from .lerobot_write import LeRobotWriter, default_key_map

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


def stats_transform(
    stats: LeRobotMeta | dict,
    features: Sequence[str] | None = None,
    *,
    mode: str = "mean_std",
    key_map: dict | None = None,
    eps: float = 1e-8,
    device: torch.device | str | None = None,
) -> Compose:
    """A TorchRL transform normalising features by dataset statistics (``meta/stats.json``).

    ``mode="mean_std"`` maps ``x -> (x - mean) / std``, ``mode="min_max"`` maps ``[min, max] -> [-1, 1]``; a
    dimension whose spread is below ``eps`` is only shifted (scale 1). Each feature is normalised at its
    TorchRL key (observations also at ``("next", key)``) by one :class:`~torchrl.envs.ObservationNorm`, so the
    result goes on a replay buffer (``rb.append_transform``) or, for observations, on an env
    (``TransformedEnv(env, transform)``; use a separate instance for each).

    A dataset without statistics, or a feature they lack, is an error (never a transform that normalises nothing).

    Args:
        stats: a :class:`LeRobotMeta` (its stats and key map), or a dict ``{feature: {"mean": ..., ...}}``.
        features: LeRobot feature names; default every ``observation*`` feature of the dataset (of the dict).
        mode: ``"mean_std"`` or ``"min_max"``.
        key_map: LeRobot name -> TorchRL key (default the meta's, else the reader's rule).
        eps: smallest spread treated as non-constant.
        device: where loc and scale live (that of the data they normalise).
    """
    if mode not in ("mean_std", "min_max"):
        raise ValueError(f"mode must be 'mean_std' or 'min_max', got {mode!r}")
    source, observed = "the stats dict", lambda f: f == "observation" or f.startswith("observation.")
    if isinstance(stats, LeRobotMeta):
        meta, key_map = stats, stats.key_map if key_map is None else key_map
        source = str(stats_path(meta.root, meta.version) or meta.root / "meta" / "stats.json")
        if not meta.stats:
            raise LeRobotFormatError(
                f"{source} not found: the dataset has no statistics to normalise by. Compute them over the frames "
                "(rlblocks.imitation.lerobot.episode_stats per episode, aggregate_stats over episodes) and pass the "
                "dict as stats_transform(stats={feature: {'mean': ..., 'std': ...}}), or rewrite the dataset with "
                "LeRobotWriter, which writes meta/stats.json."
            )
        if features is None:
            features = [f for f in meta.features if observed(f)]
        stats = meta.stats
    if features is None:
        features = [f for f in stats if observed(f)]
    if not features:
        raise ValueError(f"no observation feature in {source}; pass the features to normalise, features=[...].")
    norms = []
    for name in features:
        if name not in stats:
            raise KeyError(f"{source} has no statistics for {name!r} (it has {sorted(stats)}); pass features=[...] "
                           "from those, or recompute the statistics with episode_stats / aggregate_stats.")
        needed = ("mean", "std") if mode == "mean_std" else ("min", "max")
        absent = [k for k in needed if k not in stats[name]]
        if absent:
            raise KeyError(f"{source}: the statistics of {name!r} lack {absent} (mode={mode!r}); recompute them with "
                           "episode_stats / aggregate_stats, or pick the other mode.")
        s = {k: torch.as_tensor(np.asarray(v, dtype=np.float64), dtype=torch.float32, device=device)
             for k, v in stats[name].items()}
        if mode == "mean_std":
            loc, scale = s["mean"], s["std"]
        else:
            loc, scale = (s["max"] + s["min"]) / 2, (s["max"] - s["min"]) / 2
        scale = torch.where(scale > eps, scale, torch.ones_like(scale))
        key = feature_to_key(name, key_map)
        key = key if isinstance(key, tuple) else (key,)
        observed = name == "observation" or name.startswith("observation.")
        in_keys = [key, ("next", *key)] if observed else [key]
        norms.append(ObservationNorm(loc=loc, scale=scale, in_keys=in_keys, standard_normal=True))
    return Compose(*norms)
