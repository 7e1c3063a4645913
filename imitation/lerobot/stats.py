"""LeRobot dataset statistics: per-episode and pixel statistics, their aggregation, reading them from a dataset
(``meta/stats.json``, v2.1's ``meta/episodes_stats.jsonl``), and :func:`stats_transform`, which normalises by them."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torchrl.envs import Compose, ObservationNorm

from .format import V30, LeRobotFormatError, feature_to_key, read_json, read_jsonl, read_parquet, require_fields

if TYPE_CHECKING:
    from .read import LeRobotMeta

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def read_stats(root: Path, version: str) -> dict[str, dict[str, np.ndarray]]:
    """Dataset statistics: ``meta/stats.json``, else (v2.1) the aggregate of ``meta/episodes_stats.jsonl``, else {}."""
    path = stats_path(root, version)
    if path is None:
        return {}
    if path.suffix == ".json":
        raw = read_json(path, "the dataset statistics")
        if not isinstance(raw, dict) or not all(isinstance(d, dict) for d in raw.values()):
            raise LeRobotFormatError(f"{path} is not an object of feature -> {{stat: values}}; re-download it, or "
                                     "recompute it (see rlblocks.imitation.lerobot.stats_transform).")
        return {k: {s: np.asarray(v) for s, v in d.items()} for k, d in raw.items()}
    rows = list(read_jsonl(path))
    require_fields(path, rows, ("stats",))
    stats = [{k: {s: np.asarray(v) for s, v in d.items()} for k, d in row["stats"].items()} for row in rows]
    return aggregate_stats(stats)


def stats_path(root: Path, version: str) -> Path | None:
    """The file the dataset statistics come from (``meta/stats.json``, or v2.1's ``meta/episodes_stats.jsonl``)."""
    path = root / "meta" / "stats.json"
    if path.is_file():
        return path
    per_episode = root / "meta" / "episodes_stats.jsonl"
    return per_episode if version != V30 and per_episode.is_file() else None


def episode_stats(array: np.ndarray, *, image: bool = False) -> dict[str, np.ndarray]:
    """Per-episode statistics of one feature, over frames (``array`` is ``[T, *shape]``).

    Images (``[T, C, H, W]`` in [0, 1]) reduce over frames and pixels to shape ``(C, 1, 1)``, as lerobot stores them.
    Quantiles are exact (``np.quantile``, inverted CDF) where lerobot 0.4 estimates them from histograms.
    """
    axes = (0, 2, 3) if image else 0
    values = array.astype(np.float64)
    keep = (lambda x: x.reshape(-1, 1, 1)) if image else (lambda x: x)
    out = {
        "min": keep(array.min(axis=axes)),
        "max": keep(array.max(axis=axes)),
        "mean": keep(values.mean(axis=axes)),
        "std": keep(values.std(axis=axes)),
        "count": np.array([len(array)]),
    }
    flat = values.transpose(0, 2, 3, 1).reshape(-1, values.shape[1]) if image else values
    for name, q in QUANTILES.items():
        out[name] = keep(np.quantile(flat, q, axis=0, method="inverted_cdf"))
    return out


def pixel_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """:func:`episode_stats` of ``uint8 [T, C, H, W]`` frames scaled to [0, 1] (``image=True``), from per-channel
    histograms of the 256 levels: the same values (quantiles exact, inverted CDF), without sorting the pixels."""
    if frames.dtype != np.uint8 or frames.ndim != 4:
        raise ValueError(f"pixel_stats takes uint8 [T, C, H, W] frames, got {frames.dtype} {list(frames.shape)}")
    c = frames.shape[1]
    per_channel = frames.transpose(1, 0, 2, 3).reshape(c, -1)
    hist = np.stack([np.bincount(channel, minlength=256) for channel in per_channel]).astype(np.float64)
    n = per_channel.shape[1]
    levels = np.arange(256, dtype=np.float64) / 255.0
    mean = hist @ levels / n
    var = hist @ (levels ** 2) / n - mean ** 2
    cdf = np.cumsum(hist, axis=1)
    present = hist > 0
    out = {"min": levels[np.argmax(present, axis=1)], "max": levels[255 - np.argmax(present[:, ::-1], axis=1)],
           "mean": mean, "std": np.sqrt(np.maximum(var, 0.0)), "count": np.array([len(frames)])}
    for name, q in QUANTILES.items():
        rank = np.ceil(np.float64(n) * q)  # numpy's inverted_cdf: the first value whose CDF reaches n * q
        out[name] = levels[np.argmax(cdf >= max(rank, 1), axis=1)]
    return {k: v if k == "count" else v.reshape(-1, 1, 1) for k, v in out.items()}


#: How per-episode quantiles become dataset quantiles. ``"weighted_mean"``: the count-weighted mean of the episodes'
#: quantiles (every lerobot release through 0.6.1; what ``LeRobotWriter`` writes). ``"envelope"``: the smallest
#: episode value for q <= 50, the largest for q > 50 (lerobot's main branch after 0.6.1: bounds, not estimates).
QUANTILE_AGGREGATIONS = ("weighted_mean", "envelope")


def aggregate_stats(stats: list[dict[str, dict[str, np.ndarray]]], *,
                    quantiles: str = "weighted_mean") -> dict[str, dict[str, np.ndarray]]:
    """Dataset statistics from per-episode ones: min of mins, max of maxes, count-weighted mean, pooled variance.

    Quantiles (``q01`` ... ``q99``) follow ``quantiles``, one of :data:`QUANTILE_AGGREGATIONS`.
    """
    if quantiles not in QUANTILE_AGGREGATIONS:
        raise ValueError(f"quantiles must be one of {QUANTILE_AGGREGATIONS}, got {quantiles!r}")
    out = {}
    for key in dict.fromkeys(k for s in stats for k in s):
        parts = [s[key] for s in stats if key in s]
        counts = np.stack([p["count"] for p in parts]).astype(np.float64)
        total = counts.sum()
        means = np.stack([np.asarray(p["mean"], np.float64) for p in parts])
        w = counts.reshape(-1, *([1] * (means.ndim - 1)))
        mean = (means * w).sum(0) / total
        var = ((np.stack([np.asarray(p["std"], np.float64) for p in parts]) ** 2 + (means - mean) ** 2) * w).sum(0)
        agg = {
            "min": np.min(np.stack([p["min"] for p in parts]), axis=0),
            "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
            "mean": mean,
            "std": np.sqrt(var / total),
            "count": np.array([int(total)]),
        }
        for q in _quantile_keys(parts[0]):
            if all(q in p for p in parts):
                values = np.stack([np.asarray(p[q], np.float64) for p in parts])
                if quantiles == "weighted_mean":
                    agg[q] = (values * w).sum(0) / total
                else:
                    agg[q] = values.min(0) if int(q[1:]) <= 50 else values.max(0)
        out[key] = agg
    return out


def _quantile_keys(stats: dict) -> list[str]:
    """The quantile entries of one feature's statistics (``q01``, ``q50``, ...), as lerobot names them."""
    return [k for k in stats if k.startswith("q") and k[1:].isdigit()]


def read_episode_stats(root: Path, version: str) -> list[dict[str, dict[str, np.ndarray]]]:
    """Per-episode statistics, by episode: v3.0's ``stats/<feature>/<stat>`` columns of meta/episodes, v2.1's
    ``meta/episodes_stats.jsonl``; [] where the dataset keeps none (v2.0)."""
    if version == V30:
        rows = []
        for path in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
            names = [n for n in read_parquet(path, schema_only=True).names if n.startswith("stats/")]
            table = read_parquet(path, columns=["episode_index", *names])
            for row in table.to_pylist():
                stats: dict[str, dict[str, np.ndarray]] = {}
                for name in names:
                    feature, stat = name[len("stats/"):].rsplit("/", 1)
                    if row[name] is not None:
                        stats.setdefault(feature, {})[stat] = np.asarray(row[name])
                rows.append((row["episode_index"], stats))
        return [s for _, s in sorted(rows, key=lambda r: r[0])]
    path = root / "meta" / "episodes_stats.jsonl"
    if not path.is_file():
        return []
    rows = list(read_jsonl(path))
    require_fields(path, rows, ("episode_index", "stats"))
    return [{k: {s: np.asarray(v) for s, v in d.items()} for k, d in row["stats"].items()}
            for row in sorted(rows, key=lambda r: r["episode_index"])]


def stats_quantile_aggregation(root: Path, version: str, *, rtol: float = 1e-6) -> str:
    """Which aggregation produced ``meta/stats.json``'s quantiles, found by recomputing both from the episodes' stats.

    Returns ``"weighted_mean"`` or ``"envelope"`` (see :data:`QUANTILE_AGGREGATIONS`), ``"either"`` when both give
    the same values (one episode), ``"other"`` when neither does (e.g. quantiles computed over all frames, or an
    edited file), ``"unknown"`` when there are no per-episode statistics to compare with, and ``"none"`` when the
    dataset has no stats.json or it holds no quantiles.
    """
    path = root / "meta" / "stats.json"
    if not path.is_file():
        return "none"
    stored = read_stats(root, version)
    if not any(_quantile_keys(d) for d in stored.values()):
        return "none"
    episodes = read_episode_stats(root, version)
    if not episodes:
        return "unknown"
    matches = []
    for how in QUANTILE_AGGREGATIONS:
        again, compared, equal = aggregate_stats(episodes, quantiles=how), 0, True
        for feature, d in stored.items():
            for q in _quantile_keys(d):
                if q in again.get(feature, {}):
                    compared += 1
                    want = np.asarray(d[q], np.float64)
                    got = again[feature][q]
                    equal &= want.shape == got.shape and bool(np.allclose(want, got, rtol=rtol, atol=1e-12))
        if compared and equal:
            matches.append(how)
    return "either" if len(matches) == 2 else matches[0] if matches else "other"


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
    from .read import LeRobotMeta  # imported here: read.py imports this module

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
