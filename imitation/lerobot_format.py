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
import math
import os
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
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
    A missing ``owner/name`` path fails naming both tries: the local folder and the hub (and why the hub failed).
    """
    path = Path(source).expanduser()
    if path.exists() or not _REPO_ID.fullmatch(str(source)):
        if not path.is_dir():
            what = "is a file, not a folder" if path.exists() else "no such folder"
            raise FileNotFoundError(f"{path}: {what}, and not a hub repo id of the form 'owner/name'.")
        return path
    home = Path(os.environ.get("HF_LEROBOT_HOME", Path(os.environ.get("HF_HOME", "~/.cache/huggingface")) / "lerobot"))
    cached = home.expanduser() / str(source)
    if (cached / "meta" / "info.json").is_file():
        return cached
    tried = (f"{source!r} was tried as a local folder ({path.absolute()}: does not exist; lerobot's cache {cached}: "
             "no meta/info.json) and as a hub dataset repo id")
    try:
        from huggingface_hub import snapshot_download
    except ImportError as err:
        raise ImportError(
            f"{tried}: huggingface_hub is not installed. To download it, `pip install huggingface_hub` "
            "(or rlblocks[hub]); or pass the path of a local LeRobot folder."
        ) from err
    try:
        return Path(snapshot_download(repo_id=str(source), repo_type="dataset", revision=revision))
    except Exception as err:  # the hub's own error types are not importable without huggingface_hub
        raise FileNotFoundError(f"{tried}: {_hub_failure(err, revision)}") from err


def _hub_failure(err: Exception, revision: str | None) -> str:
    """Why a hub download failed, and what to do, from the class names of huggingface_hub's (or the network's) error."""
    names = {c.__name__ for c in type(err).__mro__}
    if "OfflineModeIsEnabled" in names or "LocalEntryNotFoundError" in names or os.environ.get("HF_HUB_OFFLINE"):
        return (f"offline (HF_HUB_OFFLINE or no network) and not in the hub cache ({err}). Download it once online, "
                "or pass the path of a local LeRobot folder.")
    if "RevisionNotFoundError" in names:
        return f"the hub repo has no revision {revision!r} ({err}); pass an existing revision (branch, tag or commit)."
    if "GatedRepoError" in names:
        return f"the hub repo is gated ({err}); accept its terms on the hub and log in (`hf auth login`)."
    if "RepositoryNotFoundError" in names:
        return (f"the hub has no such dataset repo, or it is private ({err}); check the spelling, log in for a "
                "private repo (`hf auth login`), or pass the path of a local LeRobot folder.")
    if names & {"ConnectionError", "ConnectError", "Timeout", "TimeoutError", "ReadTimeout", "ConnectTimeout"}:
        return f"the hub could not be reached ({type(err).__name__}: {err}); check the network or use a local folder."
    return f"the hub download failed ({type(err).__name__}: {err}); fix that, or pass a local LeRobot folder."


def check_finished(root: Path) -> None:
    """Raise :class:`UnfinishedWriteError` when ``root`` holds :data:`UNFINISHED_MARKER` (an interrupted write)."""
    marker = root / UNFINISHED_MARKER
    if not marker.exists():
        return
    fps = "<fps>"
    try:  # the writer's journal: its first line holds the settings (fps among them); only a hint for the message
        recorded = json.loads(marker.read_text().split("\n", 1)[0])
        if isinstance(recorded, dict) and _positive_number(recorded.get("fps")):
            fps = recorded["fps"]
    except (OSError, ValueError):
        pass
    raise UnfinishedWriteError(
        f"unfinished write at {root} (a LeRobotWriter was interrupted; {marker.name} is still there); resume it with "
        f"LeRobotWriter({str(root)!r}, fps={fps}, resume=True) and call finalize(), or `rlblocks run record --resume "
        "true`; or delete the folder."
    )


def read_json(path: Path, what: str):
    """Parse a JSON file, naming the path and the fix when it is truncated or corrupt."""
    try:
        return json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError) as err:  # JSONDecodeError is a ValueError
        raise LeRobotFormatError(f"{path} is not valid JSON ({err}), so {what} cannot be read: the file is truncated "
                                 "or corrupt; re-download the dataset (or restore the file), or re-record it.") from err


def read_parquet(path: Path, columns: list[str] | None = None, *, schema_only: bool = False):
    """``pq.read_table`` (or ``pq.read_schema``) naming the path and the fix when the file is truncated or corrupt."""
    try:
        return pq.read_schema(path) if schema_only else pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as err:
        raise parquet_error(path, err) from err


def parquet_error(path: Path, err: Exception) -> LeRobotFormatError:
    """The error for a parquet file that pyarrow cannot read: the path, arrow's reason, and the fix."""
    detail = " ".join(str(err).split())  # arrow's messages span lines
    return LeRobotFormatError(f"{path}: not a readable parquet file ({type(err).__name__}: {detail}); it is "
                              "truncated or corrupt: re-download the dataset, or re-record it.")


def read_info(root: Path) -> dict:
    """Read ``meta/info.json``: codebase version, a positive fps, the path template, totals and feature entries."""
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise LeRobotFormatError(
            f"{path} not found: {root} is not a LeRobot dataset folder. Point `source` at the dataset root "
            "(the folder holding meta/ and data/), or pass a hub repo id such as 'lerobot/pusht'."
        )
    info = read_json(path, "the dataset's features")
    if not isinstance(info, dict):
        raise LeRobotFormatError(f"{path} holds a {type(info).__name__}, not an object; restore it from the dataset.")
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise LeRobotFormatError(
            f"{path}: codebase_version {version!r} is not supported (supported: {', '.join(SUPPORTED_VERSIONS)}). "
            "Convert the dataset with the lerobot package (lerobot.datasets.v30.convert_dataset_v21_to_v30) "
            "or download a supported revision."
        )
    for name in ("fps", "features", "data_path", "total_episodes", "total_frames"):
        if name not in info:
            raise LeRobotFormatError(f"{path} has no {name!r} field; it is truncated or not a LeRobot info.json: "
                                     "restore it from the original dataset.")
    if not _positive_number(info["fps"]):
        raise LeRobotFormatError(f"{path}: fps is {info['fps']!r}, not a positive number; set it to the frame rate "
                                 "the data was recorded at.")
    if not isinstance(info["data_path"], str):
        raise LeRobotFormatError(f"{path}: data_path is {info['data_path']!r}, not a path template such as "
                                 f"{DATA_PATH_V30!r}; restore it from the original dataset.")
    for name in ("total_episodes", "total_frames"):
        if isinstance(info[name], bool) or not isinstance(info[name], int) or info[name] < 0:
            raise LeRobotFormatError(f"{path}: {name} is {info[name]!r}, not a count; restore it from the dataset.")
    if not isinstance(info["features"], dict):
        raise LeRobotFormatError(f"{path}: features is not an object of name -> {{dtype, shape}}; restore it.")
    for name, feature in info["features"].items():
        if not isinstance(feature, dict) or "dtype" not in feature or not isinstance(feature.get("shape"), list):
            raise LeRobotFormatError(f"{path}: feature {name!r} needs a 'dtype' and a 'shape' list, got {feature!r}; "
                                     "fix that entry of features or restore info.json from the dataset.")
    return info


def _positive_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) and x > 0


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
        table = read_parquet(path)
        names = table.column_names
        text_col = "task" if "task" in names else next((n for n in names if n != "task_index"), None)
        if "task_index" not in names or text_col is None:
            raise LeRobotFormatError(f"{path} needs a task_index column and the task strings; found {names}.")
        pairs = zip(table.column("task_index").to_pylist(), table.column(text_col).to_pylist(), strict=True)
    else:
        path = root / "meta" / "tasks.jsonl"
        _require(path, "the task list")
        rows = list(_jsonl(path))
        _require_fields(path, rows, ("task_index", "task"))
        pairs = ((row["task_index"], row["task"]) for row in rows)
    tasks = dict(pairs)
    if sorted(tasks) != list(range(len(tasks))):
        raise LeRobotFormatError(f"{path}: task_index values {sorted(tasks)} are not 0..{len(tasks) - 1}.")
    return [tasks[i] for i in range(len(tasks))]


def read_episodes(root: Path, version: str, columns: tuple[str, ...] = ()) -> list[dict]:
    """One dict per episode, sorted by episode_index (v3.0: the non-stats columns of meta/episodes).

    Checks that every row has ``episode_index``, ``length`` (v3.0: ``data/chunk_index``, ``data/file_index``) and the
    extra ``columns``, without nulls, and that no episode_index repeats.
    """
    required = ("episode_index", "length", *(("data/chunk_index", "data/file_index") if version == V30 else ()))
    required = tuple(dict.fromkeys((*required, *columns)))
    if version == V30:
        files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise LeRobotFormatError(
                f"no {root / 'meta' / 'episodes'}/chunk-*/file-*.parquet: the episode index is missing; "
                "re-download the dataset or rewrite it with LeRobotWriter."
            )
        rows, where = [], []
        for path in files:
            schema = read_parquet(path, schema_only=True)
            absent = [c for c in required if c not in schema.names]
            if absent:
                raise LeRobotFormatError(f"{path} lacks the episode columns {absent}; it is truncated or not written "
                                         "by lerobot: re-download the dataset, or rewrite it with LeRobotWriter.")
            table = read_parquet(path, columns=[n for n in schema.names if not n.startswith("stats/")])
            nulls = [c for c in required if table.column(c).null_count]
            if nulls:
                raise LeRobotFormatError(f"{path}: the episode columns {nulls} have null entries; re-download the "
                                         "dataset, or rewrite it with LeRobotWriter.")
            rows.extend(table.to_pylist())
            where.extend([path] * table.num_rows)
    else:
        path = root / "meta" / "episodes.jsonl"
        _require(path, "the episode index")
        rows = list(_jsonl(path))
        _require_fields(path, rows, required)
        where = [path] * len(rows)
    order = sorted(range(len(rows)), key=lambda i: int(rows[i]["episode_index"]))
    index = [int(rows[i]["episode_index"]) for i in order]
    repeated = sorted({a for a, b in zip(index, index[1:], strict=False) if a == b})
    if repeated:
        files = sorted({str(where[i]) for i in order if int(rows[i]["episode_index"]) in set(repeated)})
        raise LeRobotFormatError(f"{files}: episodes {repeated[:10]} are listed more than once; the episode index is "
                                 "corrupt: re-download the dataset, or rewrite it with LeRobotWriter.")
    return [rows[i] for i in order]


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
    rows = list(_jsonl(path))
    _require_fields(path, rows, ("stats",))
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
    rows = list(_jsonl(path))
    _require_fields(path, rows, ("episode_index", "stats"))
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


def _require(path: Path, what: str) -> None:
    if not path.is_file():
        raise LeRobotFormatError(
            f"{path} not found ({what}); the dataset is incomplete: re-download it or rewrite it with LeRobotWriter."
        )


def _require_fields(path: Path, rows: list, fields: tuple[str, ...]) -> None:
    for i, row in enumerate(rows):
        absent = [f for f in fields if not isinstance(row, dict) or row.get(f) is None]
        if absent:
            raise LeRobotFormatError(f"{path}: entry {i} has no {absent}; the file is truncated or corrupt: "
                                     "re-download the dataset, or re-record it.")


def _jsonl(path: Path):
    with path.open("rb") as fh:
        for number, line in enumerate(fh, 1):
            if line.strip():
                try:
                    yield json.loads(line)
                except (ValueError, UnicodeDecodeError) as err:
                    raise LeRobotFormatError(f"{path}, line {number}: not valid JSON ({err}); the file is truncated "
                                             "or corrupt: re-download the dataset, or re-record it.") from err


# ------------------------------------------------------------------------------------------------ image features
#: The ``datasets`` library's Image feature, as lerobot writes ``dtype: "image"`` columns: a struct of the encoded
#: file's bytes (PNG) and a file name, with ``{"_type": "Image"}`` in the parquet's ``huggingface`` schema metadata.
IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
IMAGE_HF_FEATURE = {"_type": "Image"}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def image_hwc(shape: list) -> tuple[int, int, int]:
    """``(H, W, C)`` of an image feature's info.json shape (lerobot writes ``[H, W, C]``; ``[C, H, W]`` is accepted)."""
    if len(shape) != 3:
        raise ValueError(f"an image feature has a 3-D shape, got {shape}")
    h, w, c = shape
    return (h, w, c) if c in (1, 3, 4) or shape[0] not in (1, 3, 4) else (w, c, h)


def require_pillow():
    """Import Pillow or fail with the install line."""
    try:
        from PIL import Image
    except ImportError as err:
        raise ImportError("reading or writing LeRobot image features needs Pillow: `pip install pillow`; or leave "
                          "them out (load_lerobot(..., exclude=[...]))") from err
    return Image


def encode_png(frames: np.ndarray, compress_level: int = 6) -> list[bytes]:
    """PNG files of ``uint8 [T, H, W, C]`` frames (C = 1, 3 or 4), with Pillow at lerobot's level for images (6)."""
    import io

    Image = require_pillow()
    out = []
    for frame in frames:
        buffer = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(frame[..., 0] if frame.shape[-1] == 1 else frame)).save(
            buffer, format="PNG", compress_level=compress_level)
        out.append(buffer.getvalue())
    return out


def decode_png(data: bytes, hwc: tuple[int, int, int]) -> np.ndarray:
    """One encoded image as ``uint8 [H, W, C]``; ValueError (the reason) when it is corrupt or not of shape ``hwc``."""
    import io

    Image = require_pillow()
    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()
            array = np.asarray(image)
    except (OSError, SyntaxError, ValueError) as err:  # Pillow's errors for truncated and corrupt files
        raise ValueError(f"Pillow cannot decode it ({type(err).__name__}: {err})") from err
    if array.ndim == 2:
        array = array[..., None]
    if array.dtype != np.uint8 or array.shape != hwc:
        raise ValueError(f"it decodes to {array.dtype} {list(array.shape)} (mode {image.mode}), not uint8 {list(hwc)} "
                         "as meta/info.json declares")
    return array


def check_image_column(column: pa.ChunkedArray | pa.Array, hwc: tuple[int, int, int]) -> tuple[pa.Array, int | None,
                                                                                                str | None]:
    """The bytes of an image column, and the first row that is not a PNG of size ``hwc`` (None) with the reason.

    Vectorised: reads the PNG signature and the IHDR width and height, not the pixels (decoding checks those).
    """
    if not pa.types.is_struct(column.type) or column.type.get_field_index("bytes") < 0:
        return None, 0, f"is stored as {column.type}, not as images (struct<bytes: binary, path: string>)"
    if isinstance(column, pa.ChunkedArray):
        if column.nbytes >= 1 << 31:  # one array of 32-bit offsets holds < 2 GiB: 64-bit ones then
            column = column.cast(pa.struct([("bytes", pa.large_binary()), ("path", pa.large_string())]))
        column = column.combine_chunks()
    data = column.field("bytes")
    if column.null_count or data.null_count:
        row = int(np.argmax(np.asarray(column.is_null()) | np.asarray(data.is_null())))
        path = column.field("path")[row].as_py() if column.type.get_field_index("path") >= 0 else None
        what = f"holds the file name {path!r} instead of the image bytes" if path else "has no image"
        return data, row, f"{what} (rlblocks reads images embedded in the parquet files, as lerobot writes them)"
    short = pc.binary_length(data).to_numpy(zero_copy_only=False) < 24
    if short.any():
        return data, int(np.argmax(short)), "is not a PNG file (shorter than a PNG header)"
    head = pc.binary_slice(data, 0, 24)
    wide = np.int64 if pa.types.is_large_binary(head.type) else np.int32
    offsets = np.frombuffer(head.buffers()[1], wide)[head.offset:head.offset + len(head) + 1] if len(head) else [0]
    raw = np.frombuffer(head.buffers()[2], np.uint8)[offsets[0]:offsets[-1]] if len(head) else np.zeros(0, np.uint8)
    raw = raw.reshape(-1, 24)
    signed = (raw[:, :8] == np.frombuffer(PNG_SIGNATURE, np.uint8)).all(1)
    if not signed.all():
        return data, int(np.argmin(signed)), "is not a PNG file (no PNG signature)"
    width = raw[:, 16:20].copy().view(">u4")[:, 0]
    height = raw[:, 20:24].copy().view(">u4")[:, 0]
    wrong = (height != hwc[0]) | (width != hwc[1])
    if wrong.any():
        row = int(np.argmax(wrong))
        return data, row, f"is a {height[row]}x{width[row]} PNG, not {hwc[0]}x{hwc[1]} as meta/info.json declares"
    return data, None, None
