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

import pyarrow as pa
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
        rows = list(read_jsonl(path))
        require_fields(path, rows, ("task_index", "task"))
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
        rows = list(read_jsonl(path))
        require_fields(path, rows, required)
        where = [path] * len(rows)
    order = sorted(range(len(rows)), key=lambda i: int(rows[i]["episode_index"]))
    index = [int(rows[i]["episode_index"]) for i in order]
    repeated = sorted({a for a, b in zip(index, index[1:], strict=False) if a == b})
    if repeated:
        files = sorted({str(where[i]) for i in order if int(rows[i]["episode_index"]) in set(repeated)})
        raise LeRobotFormatError(f"{files}: episodes {repeated[:10]} are listed more than once; the episode index is "
                                 "corrupt: re-download the dataset, or rewrite it with LeRobotWriter.")
    return [rows[i] for i in order]


def _require(path: Path, what: str) -> None:
    if not path.is_file():
        raise LeRobotFormatError(
            f"{path} not found ({what}); the dataset is incomplete: re-download it or rewrite it with LeRobotWriter."
        )


def require_fields(path: Path, rows: list, fields: tuple[str, ...]) -> None:
    """Raise LeRobotFormatError naming the file and entry when a row of ``rows`` lacks one of ``fields``."""
    for i, row in enumerate(rows):
        absent = [f for f in fields if not isinstance(row, dict) or row.get(f) is None]
        if absent:
            raise LeRobotFormatError(f"{path}: entry {i} has no {absent}; the file is truncated or corrupt: "
                                     "re-download the dataset, or re-record it.")


def read_jsonl(path: Path):
    """The JSON objects of a ``.jsonl`` file, one a line (blank lines skipped); a bad line is a LeRobotFormatError."""
    with path.open("rb") as fh:
        for number, line in enumerate(fh, 1):
            if line.strip():
                try:
                    yield json.loads(line)
                except (ValueError, UnicodeDecodeError) as err:
                    raise LeRobotFormatError(f"{path}, line {number}: not valid JSON ({err}); the file is truncated "
                                             "or corrupt: re-download the dataset, or re-record it.") from err
