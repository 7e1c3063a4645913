"""Facts of the LeRobot dataset format (v3.0 and v2.1) and the metadata readers shared by reader and writer.

A LeRobot dataset is a folder::

    meta/info.json                         codebase_version, fps, features (dtype, shape, names), path templates
    meta/tasks.parquet                     v3.0: column task_index, the task string as the pandas index
    meta/episodes/chunk-XXX/file-XXX.parquet   v3.0: one row per episode (length, data/video file, offsets, stats)
    meta/stats.json                        dataset statistics per feature (min, max, mean, std, count, quantiles)
    data/chunk-XXX/file-XXX.parquet        v3.0: many episodes per file, one row per frame
    videos/<key>/chunk-XXX/file-XXX.mp4    v3.0: many episodes per file, located by from/to timestamps

Format v2.1 (and v2.0) keeps one file per episode instead: ``data/chunk-{episode_chunk:03d}/
episode_{episode_index:06d}.parquet`` and ``videos/chunk-{episode_chunk:03d}/{video_key}/episode_{...}.mp4``
(``episode_chunk = episode_index // chunks_size``), with ``meta/episodes.jsonl`` (episode_index, tasks, length),
``meta/tasks.jsonl`` (task_index, task) and ``meta/episodes_stats.jsonl`` (episode_index, stats); v2.0 has
``meta/stats.json`` in place of the per-episode stats.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

V30 = "v3.0"
V2X = ("v2.0", "v2.1")
SUPPORTED_VERSIONS = (V30, *V2X)
#: Columns every LeRobot frame carries besides the user features, and where they land in the TensorDict.
DEFAULT_COLUMNS = {
    "timestamp": "timestamp",
    "frame_index": "frame",
    "episode_index": "episode",
    "index": "dataset_index",
    "task_index": "task_index",
}
DATA_PATH_V30 = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH_V30 = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH_V30 = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_REPO_ID = re.compile(r"[\w.-]+/[\w.-]+")
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


#: Present at a dataset's root while a ``LeRobotWriter`` writes it, removed by ``finalize()``: a folder holding it is an
#: unfinished write (the writer crashed or was killed), continued with ``LeRobotWriter(root, fps=..., resume=True)``.
UNFINISHED_MARKER = ".rlblocks-unfinished.json"


class LeRobotFormatError(ValueError):
    """A LeRobot folder that does not hold what its metadata promises; the message names the file and the fix."""


class UnfinishedWriteError(LeRobotFormatError):
    """The folder is a write in progress or an interrupted one (it holds :data:`UNFINISHED_MARKER`)."""


def resolve_root(source: str | os.PathLike, revision: str | None = None) -> Path:
    """A local dataset folder: ``source`` itself, lerobot's cache (``$HF_LEROBOT_HOME/<repo id>``), or a hub snapshot.

    Hub downloads go through ``huggingface_hub.snapshot_download`` (its cache, ``HF_HOME`` and ``HF_HUB_OFFLINE``).
    """
    path = Path(source).expanduser()
    if path.exists() or not _REPO_ID.fullmatch(str(source)):
        if not path.is_dir():
            raise FileNotFoundError(f"{path}: no such folder, and not a hub repo id of the form 'owner/name'.")
        return path
    home = Path(os.environ.get("HF_LEROBOT_HOME", Path(os.environ.get("HF_HOME", "~/.cache/huggingface")) / "lerobot"))
    cached = home.expanduser() / str(source)
    if (cached / "meta" / "info.json").is_file():
        return cached
    try:
        from huggingface_hub import snapshot_download
    except ImportError as err:
        raise ImportError(
            f"{source!r} is not a local folder; downloading it from the hub needs `pip install huggingface_hub`. "
            "Or pass the path of a local LeRobot folder."
        ) from err
    return Path(snapshot_download(repo_id=str(source), repo_type="dataset", revision=revision))


def read_info(root: Path) -> dict:
    """Read ``meta/info.json`` and check the codebase version."""
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise LeRobotFormatError(
            f"{path} not found: {root} is not a LeRobot dataset folder. Point `source` at the dataset root "
            "(the folder holding meta/ and data/), or pass a hub repo id such as 'lerobot/pusht'."
        )
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise LeRobotFormatError(f"{path} is not valid JSON ({err}); restore it from the original dataset.") from err
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise LeRobotFormatError(
            f"{path}: codebase_version {version!r} is not supported (supported: {', '.join(SUPPORTED_VERSIONS)}). "
            "Convert the dataset with the lerobot package (lerobot.datasets.v30.convert_dataset_v21_to_v30) "
            "or download a supported revision."
        )
    for field in ("fps", "features"):
        if field not in info:
            raise LeRobotFormatError(f"{path} has no {field!r} field; it is truncated or not a LeRobot info.json.")
    return info


def feature_to_key(name: str, key_map: dict | None = None):
    """TorchRL key of a LeRobot feature: ``observation.state -> ("observation", "state")``, ``action -> "action"``.

    ``next.X`` columns go under ``"next"``. ``key_map`` (LeRobot name -> TorchRL key) overrides the rule.
    """
    if key_map and name in key_map:
        return key_map[name]
    if name in DEFAULT_COLUMNS:
        return DEFAULT_COLUMNS[name]
    parts = tuple(name.split("."))
    return parts if len(parts) > 1 else name


def read_tasks(root: Path, version: str) -> list[str]:
    """Task strings indexed by task_index."""
    if version == V30:
        path = root / "meta" / "tasks.parquet"
        _require(path, "the task list")
        table = pq.read_table(path)
        names = table.column_names
        text_col = "task" if "task" in names else next((n for n in names if n != "task_index"), None)
        if "task_index" not in names or text_col is None:
            raise LeRobotFormatError(f"{path} needs a task_index column and the task strings; found {names}.")
        pairs = zip(table.column("task_index").to_pylist(), table.column(text_col).to_pylist(), strict=True)
    else:
        path = root / "meta" / "tasks.jsonl"
        _require(path, "the task list")
        pairs = ((row["task_index"], row["task"]) for row in _jsonl(path))
    tasks = dict(pairs)
    if sorted(tasks) != list(range(len(tasks))):
        raise LeRobotFormatError(f"{path}: task_index values {sorted(tasks)} are not 0..{len(tasks) - 1}.")
    return [tasks[i] for i in range(len(tasks))]


def read_episodes(root: Path, version: str) -> list[dict]:
    """One dict per episode, sorted by episode_index (v3.0: the non-stats columns of meta/episodes)."""
    if version == V30:
        files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise LeRobotFormatError(
                f"no {root / 'meta' / 'episodes'}/chunk-*/file-*.parquet: the episode index is missing; "
                "re-download the dataset or rewrite it with LeRobotWriter."
            )
        rows = []
        for path in files:
            schema = pq.read_schema(path)
            keep = [n for n in schema.names if not n.startswith("stats/")]
            rows.extend(pq.read_table(path, columns=keep).to_pylist())
    else:
        path = root / "meta" / "episodes.jsonl"
        _require(path, "the episode index")
        rows = list(_jsonl(path))
    return sorted(rows, key=lambda r: int(r["episode_index"]))


def read_stats(root: Path, version: str) -> dict[str, dict[str, np.ndarray]]:
    """Dataset statistics: ``meta/stats.json``, else (v2.1) the aggregate of ``meta/episodes_stats.jsonl``."""
    path = root / "meta" / "stats.json"
    if path.is_file():
        raw = json.loads(path.read_text())
        return {k: {s: np.asarray(v) for s, v in d.items()} for k, d in raw.items()}
    per_episode = root / "meta" / "episodes_stats.jsonl"
    if version != V30 and per_episode.is_file():
        stats = [{k: {s: np.asarray(v) for s, v in d.items()} for k, d in row["stats"].items()}
                 for row in _jsonl(per_episode)]
        return aggregate_stats(stats)
    return {}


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


def aggregate_stats(stats: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Dataset statistics from per-episode ones: min of mins, max of maxes, count-weighted mean, pooled variance.

    Quantiles are the count-weighted mean of the episodes' quantiles (what lerobot 0.4 stores in stats.json).
    """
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
        for q in QUANTILES:
            if all(q in p for p in parts):
                agg[q] = (np.stack([np.asarray(p[q], np.float64) for p in parts]) * w).sum(0) / total
        out[key] = agg
    return out


def _require(path: Path, what: str) -> None:
    if not path.is_file():
        raise LeRobotFormatError(
            f"{path} not found ({what}); the dataset is incomplete: re-download it or rewrite it with LeRobotWriter."
        )


def _jsonl(path: Path):
    with path.open() as fh:
        for line in fh:
            if line.strip():
                yield json.loads(line)
