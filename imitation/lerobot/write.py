"""Write LeRobot v3.0 datasets with pyarrow (the layout and metadata lerobot 0.4.4 writes), crash-safe per episode.

What the writer produces, field for field as in the datasets lerobot 0.4.4 wrote: ``meta/info.json`` (same
fields and order, default features ``timestamp``/``frame_index``/``episode_index``/``index``/``task_index``),
``data/chunk-000/file-000.parquet`` (one row group per episode; shape-(1,) features as scalar columns, vectors as
``fixed_size_list``; the ``huggingface`` schema metadata that the ``datasets`` library reads),
``meta/episodes/chunk-000/file-000.parquet`` (episode rows with ``stats/<feature>/<stat>`` columns),
``meta/tasks.parquet`` (task strings as the pandas index) and ``meta/stats.json``. Video features (3-D
pixel tensors) go to h264 mp4 files through PyAV; with ``features={name: {"dtype": "image"}}`` they are stored
as lerobot stores ``image`` features instead: lossless PNG files (Pillow) in the parquet, a ``struct<bytes: binary,
path: string>`` column with ``{"_type": "Image"}`` in the ``huggingface`` metadata. Statistics are exact per episode
(see ``episode_stats``); those of video and image features per channel over the episode's frames (up to 100, evenly
spaced) in [0, 1].

Durability. While it writes, the dataset root holds :data:`UNFINISHED_MARKER`, a JSON-lines journal: a header line
(fps, features, key map, file sizes) and one line per finished episode (its meta/episodes row), appended and fsynced
before ``add_episode`` returns: that line is the commit point. Each episode's frames go to ``.rlblocks-staging/``
first (appended to one Arrow IPC file; an mp4 per video feature), fsynced before the line. ``finalize`` assembles
them into the data and video files of the layout above (remuxing the mp4 packets, no re-encoding), writes meta/
(each file tmp + ``os.replace``) and removes the marker last. Why stage, not rewrite the current data file per
episode as lerobot does: rewriting a parquet file of k row groups costs O(k); 200 episodes x 50 frames took 9 s
that way (0.4 s before this change), staged about 0.8 s. After a crash (``kill -9``, power loss),
``LeRobotWriter(root, fps=..., resume=True)`` trusts only the journal's complete lines, deletes what it staged that
no line commits, and continues.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import secrets
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tensordict import TensorDictBase

from .format import (
    DATA_PATH_V30,
    EPISODES_PATH_V30,
    UNFINISHED_MARKER,
    V30,
    VIDEO_PATH_V30,
    LeRobotFormatError,
    read_info,
    read_tasks,
)
from .images import IMAGE_HF_FEATURE, IMAGE_TYPE, encode_png
from .stats import aggregate_stats, episode_stats, pixel_stats

_MB = 1024 * 1024
_DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
_ARROW = {"float32": pa.float32(), "float64": pa.float64(), "float16": pa.float16(), "int64": pa.int64(),
          "int32": pa.int32(), "int16": pa.int16(), "int8": pa.int8(), "uint8": pa.uint8(), "bool": pa.bool_()}
STAGING = ".rlblocks-staging"
STAGED_DATA = "data.arrows"  # the staged frames of every episode, one Arrow IPC stream each
TMP_TAG = ".rlblocks-tmp-"
_JOURNAL = "rlblocks-lerobot-writer/1"
_SIZES = {"chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200}


def default_key_map(td: TensorDictBase, next_done_is: str = "terminated") -> dict:
    """LeRobot name -> TorchRL key for the usual TorchRL keys (observations, pixels, action, reward, done)."""
    keys = list(td.keys(include_nested=True, leaves_only=True))
    out = {}
    for key in keys:
        if key == "observation":
            out["observation.state"] = key
        elif isinstance(key, tuple) and key[0] == "observation":
            out[".".join(key)] = key
    if "pixels" in keys:
        out["observation.image"] = "pixels"
    if "action" in keys:
        out["action"] = "action"
    for name, key in (("next.reward", ("next", "reward")), ("next.success", ("next", "success"))):
        if key in keys:
            out[name] = key
    done = ("next", "terminated") if next_done_is == "terminated" else ("next", "done")
    if done in keys or ("next", "done") in keys:
        out["next.done"] = done if done in keys else ("next", "done")
    return out


def is_lerobot_dataset(root) -> bool:
    """Whether ``root`` holds a LeRobot dataset (``meta/info.json``) or an unfinished rlblocks write (the marker)."""
    root = Path(root)
    return (root / "meta" / "info.json").is_file() or (root / UNFINISHED_MARKER).is_file()


def written_episodes(root) -> int:
    """Episodes already committed at ``root``: a finished dataset's, or an unfinished write's (0 if none)."""
    root = Path(root)
    work = _resumable(root)
    if work is not None:
        lines, _ = _read_journal(work / UNFINISHED_MARKER)
        return sum("episode" in line for line in lines)
    if (root / "meta" / "info.json").is_file():
        return int(read_info(root)["total_episodes"])
    return 0


def _is_video(values: torch.Tensor) -> bool:
    return values.ndim == 4 and (values.shape[-1] == 3 or values.shape[1] == 3)


def _frame_stats(frames: np.ndarray) -> dict:
    """Per-channel statistics of ``uint8 [T, H, W, C]`` frames in [0, 1], over up to 100 evenly spaced frames."""
    pick = np.round(np.linspace(0, len(frames) - 1, min(len(frames), 100))).astype(int)
    return pixel_stats(frames[pick].transpose(0, 3, 1, 2))


def _to_hwc_uint8(values: torch.Tensor) -> np.ndarray:
    if values.shape[-1] != 3:
        values = values.permute(0, 2, 3, 1)
    if values.is_floating_point():
        values = (values.clamp(0, 1) * 255).round()
    return values.to(torch.uint8).contiguous().numpy()


class LeRobotWriter:
    """Write episodes (TensorDicts of shape ``[T]`` in TorchRL's layout) as a LeRobot v3.0 dataset.

    Every episode is durable once :meth:`add_episode` returns (see the module docstring); :meth:`finalize` turns the
    folder into the dataset. Used as a context manager it finalizes on exit, on an exception too (Ctrl-C included):
    the finished episodes become a valid dataset rather than a folder only ``resume=True`` can read; except in
    ``overwrite`` mode, where an exception keeps the old dataset and leaves the new one resumable.

    Args:
        root: the dataset folder to create.
        fps: frames per second of the recording (sets ``timestamp``).
        key_map: LeRobot name -> TorchRL key; default :func:`default_key_map` of the first episode.
        features: per-feature overrides of the inferred info.json entries (e.g. ``{"action": {"names": [...]}}``);
            ``{"observation.image": {"dtype": "image"}}`` stores those frames (``uint8``, or floats in [0, 1], as
            ``[T, H, W, 3]`` or ``[T, 3, H, W]``) as PNG images in the parquet files rather than as h264 video.
        robot_type: stored in info.json.
        overwrite: replace an existing dataset (or unfinished write) at ``root``; the new one is written beside it
            (``.<name>.rlblocks-tmp-<hex>``) and swapped in by ``finalize``, so until then the old one stays intact.
        resume: continue an unfinished write at ``root`` (an interrupted overwrite included), or append episodes
            to the finished dataset there; a missing or empty ``root`` starts a new one.
        allow_nonfinite: store NaN/inf in float features instead of refusing the episode.
        fsync: flush each episode to the disk before ``add_episode`` returns, so that it survives a power loss too
            (two fsyncs per episode); False keeps the guarantee for a killed or crashed process only.
        chunks_size, data_files_size_in_mb, video_files_size_in_mb: file layout (default 1000, 100, 200; on
            ``resume`` the stored values).
    """

    def __init__(self, root, *, fps: int, key_map: dict | None = None, features: dict | None = None,
                 robot_type: str | None = None, next_done_is: str = "terminated", chunks_size: int | None = None,
                 data_files_size_in_mb: float | None = None, video_files_size_in_mb: float | None = None,
                 overwrite: bool = False, resume: bool = False, allow_nonfinite: bool = False, fsync: bool = True):
        self.root = Path(root)
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        if overwrite and resume:
            raise ValueError("overwrite=True and resume=True exclude each other: replace the dataset or continue it.")
        if self.root.exists() and not self.root.is_dir():
            raise FileExistsError(f"{self.root} is a file, not a dataset folder; pick another root.")
        sizes = {"chunks_size": chunks_size, "data_files_size_in_mb": data_files_size_in_mb,
                 "video_files_size_in_mb": video_files_size_in_mb}
        self.fps, self.allow_nonfinite, self.fsync = fps, allow_nonfinite, fsync
        self.features: dict | None = None
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.stats: list[dict] = []
        self.frames = 0
        self._lines: list[dict] = []  # committed journal lines, header first
        self._journal_on_disk = False
        self._finalized = False
        self._inferred_key_map = key_map is None
        self._data = {"pos": [0, 0], "bytes": 0, "count": 0}
        self._videos: dict[str, dict] = {}
        self._cache: dict[int, pa.Table] = {}  # this session's staged tables of the current data file (<= its size)
        self._cache_pos: list[int] | None = None
        self.work = self.root  # the folder written: root, or a sibling that finalize swaps in (overwrite)
        nonempty = self.root.is_dir() and any(not _is_marker_tmp(p) for p in self.root.iterdir())
        if resume:
            work = _resumable(self.root)
            if work is not None and _read_journal(work / UNFINISHED_MARKER)[0][-1:] == [{"finalized": True}]:
                _finish(work, self.root)  # it crashed after meta/ was complete: finish it, then append to it
                work = None
            if work is not None:
                self.work = work
                self._load_journal(fps, key_map, features, robot_type, next_done_is, sizes)
                return
            if (self.root / "meta" / "info.json").is_file():
                self._load_dataset(fps, key_map, features, robot_type, next_done_is, sizes)
                return
            if nonempty:
                raise FileExistsError(f"{self.root} is not empty and holds neither a LeRobot dataset (meta/info.json) "
                                      "nor an unfinished write; resume=True has nothing to continue: pick another "
                                      "root.")
        elif nonempty:
            if not overwrite:
                raise FileExistsError(f"{self.root} exists and is not empty; pass resume=True to continue or append "
                                      "to it, overwrite=True to replace it, or pick a new folder.")
            if not is_lerobot_dataset(self.root):
                raise FileExistsError(f"{self.root} is not a LeRobot dataset (no meta/info.json) nor an unfinished "
                                      "write; overwrite=True replaces only those. Empty it yourself or pick another "
                                      "root.")
            for stale in _siblings(self.root, unstarted=True):  # interrupted overwrites: this one replaces them
                shutil.rmtree(stale)
            self.work = self.root.parent / f".{self.root.name}{TMP_TAG}{secrets.token_hex(4)}"
        elif overwrite:
            for stale in _siblings(self.root, unstarted=True):
                shutil.rmtree(stale)
        self.header = {"journal": _JOURNAL, "fps": fps, "robot_type": robot_type, "next_done_is": next_done_is,
                       **{k: v if v is not None else _SIZES[k] for k, v in sizes.items()},
                       "key_map": None if key_map is None else _encode_key_map(key_map), "features": None,
                       "overrides": dict(features or {}), "target": str(self.root), "base": False}

    # ----------------------------------------------------------------------------------------------------- public

    @property
    def key_map(self) -> dict | None:
        return None if self.header["key_map"] is None else _decode_key_map(self.header["key_map"])

    def add_episode(self, episode: TensorDictBase, task: str | None = None) -> int:
        """Append one episode; ``task`` defaults to the episode's own ``"task"`` strings (else ``""``).

        Everything is checked before anything is written: the keys, shapes and dtypes must match the first
        episode's, and float features must be finite (unless ``allow_nonfinite``). Returns the episode index.
        """
        if self._finalized:
            raise RuntimeError(f"{self.root} is finalized; to add episodes open it again with "
                               f"LeRobotWriter({str(self.root)!r}, fps={self.fps}, resume=True).")
        if episode.ndim != 1 or episode.shape[0] == 0:
            raise ValueError(f"an episode is a TensorDict of shape [T] with T > 0, got {tuple(episode.shape)}")
        episode = episode.cpu()
        index = len(self.episodes)
        key_map = self.key_map
        if key_map is None:
            key_map = default_key_map(episode, self.header["next_done_is"])
        elif self._inferred_key_map and self.features is not None:
            other = default_key_map(episode, self.header["next_done_is"])
            if other != key_map:
                raise ValueError(f"episode {index} has the keys {sorted(map(str, other.values()))} but the dataset "
                                 f"{sorted(map(str, key_map.values()))} (nothing written to {self.root}); pass the "
                                 "same keys, or a key_map to select the ones to store.")
        features = self.features or self._infer_features(episode, key_map)
        if self.features is not None:
            self._check_matches(episode, key_map, index)
        T = episode.shape[0]
        tasks = self._frame_tasks(episode, task, T)
        known = dict(self.tasks)
        task_index = np.array([known.setdefault(t, len(known)) for t in tasks], np.int64)
        new_tasks = list(known)[len(self.tasks):]
        columns, stats, videos = {}, {}, {}
        for name, feat in features.items():
            if name in _DEFAULT_FEATURES:
                continue
            values = episode.get(key_map[name])
            if feat["dtype"] == "video":
                if values.is_floating_point():
                    self._check_finite(name, values.reshape(T, -1).numpy(), index, always=True)
                frames = _to_hwc_uint8(values)
                videos[name] = frames
                stats[name] = _frame_stats(frames)
                continue
            if feat["dtype"] == "image":
                frames = self._image_frames(name, values, index)
                stats[name] = _frame_stats(frames)
                columns[name] = encode_png(frames)
                continue
            array = values.reshape(T, *feat["shape"]).numpy().astype(feat["dtype"])
            if np.issubdtype(array.dtype, np.floating):
                self._check_finite(name, array.reshape(T, -1), index)
            columns[name] = array
        frame = np.arange(T, dtype=np.int64)
        columns.update(timestamp=(frame / self.fps).astype(np.float32), frame_index=frame,
                       episode_index=np.full(T, index, np.int64), index=self.frames + frame, task_index=task_index)
        with np.errstate(invalid="ignore", over="ignore"):  # NaN/inf reach here only with allow_nonfinite
            for name in columns:
                if name not in stats:  # image features have theirs
                    stats[name] = episode_stats(columns[name].reshape(T, -1))
        if not self._journal_on_disk:  # the first write: the header (and a resumed dataset's episodes)
            self.header.update(features=features, key_map=_encode_key_map(key_map),
                               inferred_key_map=self._inferred_key_map)
            self._write_journal()
        table = self._table(columns, features)
        at = _append_staged(self.work / STAGING / STAGED_DATA, table, self.fsync)
        pos, nbytes = self._data_pos(table.nbytes), table.nbytes
        record = {"episode_index": index, "tasks": list(dict.fromkeys(tasks)), "length": T,
                  "data/chunk_index": pos[0], "data/file_index": pos[1], "dataset_from_index": self.frames,
                  "dataset_to_index": self.frames + T}
        video_lines = {}
        for name, frames in videos.items():
            path = self.work / STAGING / "videos" / name / f"episode-{index:06d}.mp4"
            _staged_write(path, lambda path, frames=frames: _encode(path, frames, self.fps), self.fsync)
            digest = _stream_digest(path)
            vpos, start = self._video_pos(name, digest)
            video_lines[name] = {"bytes": path.stat().st_size, "digest": digest}
            record.update({f"videos/{name}/chunk_index": vpos[0], f"videos/{name}/file_index": vpos[1],
                           f"videos/{name}/from_timestamp": start,
                           f"videos/{name}/to_timestamp": start + T / self.fps})
        for name in features:
            for stat, value in stats[name].items():
                record[f"stats/{name}/{stat}"] = value.tolist()
        record.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        line = {"episode": record, "new_tasks": new_tasks, "staged": True, "at": at, "nbytes": nbytes,
                "videos": video_lines}
        self._append_journal(line)  # the commit point
        self.features = features
        self._apply(line)
        if pos != self._cache_pos:
            self._cache, self._cache_pos = {}, pos
        self._cache[index] = table
        return index

    def finalize(self) -> Path:
        """Assemble the data and video files, write meta/ (info.json, episodes, tasks.parquet, stats.json), remove
        the marker (and, for ``overwrite``, swap the new dataset in). Returns ``root``."""
        if self._finalized:
            return self.root
        if not self.episodes:
            raise ValueError(f"no episode was added; nothing to write to {self.root}")
        if not self._journal_on_disk:  # a finished dataset reopened with resume=True, nothing added
            self._finalized = True
            return self.root
        if not self._lines[-1].get("finalized"):
            self._assemble()
            self._write_meta()
            self._append_journal({"finalized": True})
        _finish(self.work, self.root)
        self.work = self.root
        self._finalized = True
        return self.root

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if self._finalized or not self.episodes:
            return
        if exc_type is None or self.work == self.root:
            self.finalize()

    # ------------------------------------------------------------------------------------------------ journal

    def _write_journal(self) -> None:
        self.work.mkdir(parents=True, exist_ok=True)
        lines = [self.header, *self._lines[1:]] if self._lines else [self.header]
        text = "".join(json.dumps(line) + "\n" for line in lines)
        for leftover in filter(_is_marker_tmp, self.work.iterdir()):
            leftover.unlink()
        _atomic(self.work / UNFINISHED_MARKER, lambda tmp: Path(tmp).write_text(text))
        self._lines, self._journal_on_disk = lines, True

    def _append_journal(self, line: dict) -> None:
        with open(self.work / UNFINISHED_MARKER, "a") as fh:
            fh.write(json.dumps(line) + "\n")
            fh.flush()
            if self.fsync:
                os.fsync(fh.fileno())
        self._lines.append(line)

    def _apply(self, line: dict) -> None:
        """Fold one committed journal line into the in-memory state (live, and when replaying on resume)."""
        record = line["episode"]
        for t in line["new_tasks"]:
            self.tasks.setdefault(t, len(self.tasks))
        self.episodes.append(record)
        self.stats.append({name: {s: np.asarray(record[f"stats/{name}/{s}"]) for s in _stat_names(record, name)}
                           for name in self.features})
        self.frames = record["dataset_to_index"]
        pos = [record["data/chunk_index"], record["data/file_index"]]
        if pos != self._data["pos"]:
            self._data = {"pos": pos, "bytes": 0, "count": 0}
        self._data["bytes"] += line["nbytes"]
        self._data["count"] += 1
        for name, video in line["videos"].items():
            vpos = [record[f"videos/{name}/chunk_index"], record[f"videos/{name}/file_index"]]
            state = self._videos.get(name)
            if state is None or vpos != state["pos"]:
                state = self._videos[name] = {"pos": vpos, "bytes": 0}
            state["bytes"] += video["bytes"]
            state["digest"] = video["digest"]
            state["frames"] = round(record[f"videos/{name}/to_timestamp"] * self.fps)

    def _load_journal(self, fps, key_map, features, robot_type, next_done_is, sizes) -> None:
        """Continue an unfinished write: replay the committed lines, delete what they do not commit."""
        path = self.work / UNFINISHED_MARKER
        lines, torn = _read_journal(path)
        if not lines or lines[0].get("journal") != _JOURNAL:
            raise ValueError(f"{path} is not a journal this LeRobotWriter reads; move it away if the folder is "
                             "otherwise complete, or rewrite the dataset.")
        header = lines[0]
        self._check_same(header, fps, key_map, features, robot_type, next_done_is, sizes)
        self.header, self._lines, self._journal_on_disk = header, lines, True
        self._inferred_key_map = key_map is None and header.get("inferred_key_map", True)
        self.features = header["features"]
        for line in lines[1:]:
            if "episode" in line:
                self._apply(line)
        if torn:
            self._write_journal()
        committed = [line for line in lines[1:] if line.get("staged")]
        staged = {line["episode"]["episode_index"] for line in committed}
        for path in sorted((self.work / STAGING).rglob("episode-*")) if (self.work / STAGING).is_dir() else []:
            if int(path.name.split("-")[1].split(".")[0]) not in staged:
                path.unlink()
        data = self.work / STAGING / STAGED_DATA
        end = max((sum(line["at"]) for line in committed), default=0)
        if data.exists() and data.stat().st_size > end:  # frames appended by an episode that was never committed
            os.truncate(data, end)
        elif end and (not data.exists() or data.stat().st_size < end):
            raise LeRobotFormatError(f"{data} holds less than {self.work / UNFINISHED_MARKER} commits (a power loss "
                                     "with fsync=False?); the folder cannot be resumed: record it again.")
        for path in self.work.rglob(f"*{TMP_TAG}*"):
            if path.is_file():
                path.unlink()

    def _load_dataset(self, fps, key_map, features, robot_type, next_done_is, sizes) -> None:
        """Append to a finished dataset: its episodes become the journal's first lines (written at the first add)."""
        info = read_info(self.root)
        if info["codebase_version"] != V30:
            raise ValueError(f"{self.root} is a LeRobot {info['codebase_version']} dataset; the writer appends to "
                             "v3.0 only: convert it first (lerobot.datasets.v30.convert_dataset_v21_to_v30).")
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if len(files) != 1:
            raise NotImplementedError(f"{self.root / 'meta' / 'episodes'} holds {len(files)} files; the writer "
                                      "appends to datasets with one episodes file only.")
        rows = sorted(pq.read_table(files[0]).to_pylist(), key=lambda r: r["episode_index"])
        if [r["episode_index"] for r in rows] != list(range(len(rows))):
            raise ValueError(f"{files[0]}: episode indices are not 0..{len(rows) - 1}; rewrite the dataset first.")
        header = {"journal": _JOURNAL, "fps": info["fps"], "robot_type": info.get("robot_type"),
                  "next_done_is": next_done_is, "chunks_size": info.get("chunks_size", 1000),
                  "data_files_size_in_mb": info.get("data_files_size_in_mb", 100),
                  "video_files_size_in_mb": info.get("video_files_size_in_mb", 200),
                  "key_map": None if key_map is None else _encode_key_map(key_map), "features": info["features"],
                  "overrides": {}, "target": str(self.root), "base": True}
        self._check_same(header, fps, None, features, robot_type, next_done_is, sizes)
        names = [n for n in info["features"] if n not in _DEFAULT_FEATURES]
        if key_map is not None and sorted(key_map) != sorted(names):
            raise ValueError(f"key_map names {sorted(key_map)} but {self.root} stores {sorted(names)}; map exactly "
                             "the dataset's features.")
        self.header, self.features = header, info["features"]
        self._lines = [header]
        tasks = read_tasks(self.root, V30)
        final = rows[-1]
        data_path = self.root / DATA_PATH_V30.format(chunk_index=final["data/chunk_index"],
                                                     file_index=final["data/file_index"])
        for row in rows:
            e = row["episode_index"]
            nbytes, videos = 0, {}
            if e == final["episode_index"]:  # the open files' sizes go with the last episode
                nbytes = pq.read_table(data_path).nbytes
            for name, feat in self.features.items():
                if feat["dtype"] == "video":
                    vpath = self.root / VIDEO_PATH_V30.format(video_key=name,
                                                              chunk_index=row[f"videos/{name}/chunk_index"],
                                                              file_index=row[f"videos/{name}/file_index"])
                    videos[name] = {"bytes": vpath.stat().st_size if e == final["episode_index"] else 0,
                                    "digest": _stream_digest(vpath) if e == final["episode_index"] else ""}
            line = {"episode": row, "new_tasks": tasks if e == 0 else [], "staged": False, "nbytes": nbytes,
                    "videos": videos}
            self._lines.append(line)
            self._apply(line)

    def _check_same(self, header, fps, key_map, features, robot_type, next_done_is, sizes) -> None:
        where = f"{self.root} was written with"
        if fps != header["fps"]:
            raise ValueError(f"fps={fps} but {where} fps={header['fps']}; pass fps={header['fps']}.")
        if robot_type is not None and robot_type != header["robot_type"]:
            raise ValueError(f"robot_type={robot_type!r} but {where} {header['robot_type']!r}; leave it out.")
        if next_done_is != header["next_done_is"]:
            raise ValueError(f"next_done_is={next_done_is!r} but {where} {header['next_done_is']!r}.")
        for k, v in sizes.items():
            if v is not None and v != header[k]:
                raise ValueError(f"{k}={v} but {where} {k}={header[k]}; leave it out.")
        if key_map is not None and header["key_map"] is not None and _encode_key_map(key_map) != header["key_map"]:
            raise ValueError(f"key_map={key_map} but {where} {_decode_key_map(header['key_map'])}; leave it out.")
        if features and header["features"] is not None:
            for name, override in features.items():
                stored = header["features"].get(name, {})
                if any(stored.get(k) != v for k, v in override.items()):
                    raise ValueError(f"features[{name!r}]={override} differs from what {where}: {stored}; leave "
                                     "features out.")

    # ------------------------------------------------------------------------------------------ episode checks

    def _infer_features(self, episode: TensorDictBase, key_map: dict) -> dict:
        features = {}
        for name, key in key_map.items():
            if key not in episode.keys(include_nested=True):
                raise KeyError(f"key_map maps {name!r} to {key!r}, which the episode lacks; fix key_map.")
            values = episode.get(key)
            as_image = self.header["overrides"].get(name, {}).get("dtype") == "image"
            if as_image and not _is_video(values):
                raise ValueError(f"features[{name!r}] asks for dtype 'image', but {key!r} has shape "
                                 f"{list(values.shape)}, not frames [T, H, W, 3] or [T, 3, H, W] (RGB); pass the "
                                 "frames, or drop the 'image' override (nothing written).")
            if _is_video(values):
                h, w = (values.shape[1:3]) if values.shape[-1] == 3 else values.shape[2:4]
                feat = {"dtype": "video", "shape": [int(h), int(w), 3], "names": ["height", "width", "channel"]}
                if as_image:  # lerobot's entry for an image feature
                    feat = {"dtype": "image", "shape": [int(h), int(w), 3], "names": ["height", "width", "channels"]}
            else:
                if values.ndim > 2:
                    raise NotImplementedError(f"{name!r} has shape {list(values.shape[1:])}: the writer stores "
                                              "vectors and videos (3-D pixels) only; flatten it first.")
                dtype = str(values.dtype).removeprefix("torch.")
                if dtype not in _ARROW:
                    raise TypeError(f"{name!r} has dtype {dtype}, which LeRobot does not store; cast it to one of "
                                    f"{sorted(_ARROW)}.")
                feat = {"dtype": dtype, "shape": [int(values.shape[1]) if values.ndim == 2 else 1], "names": None}
            features[name] = {**feat, **self.header["overrides"].get(name, {})}
        for name in _DEFAULT_FEATURES:
            dtype = "float32" if name == "timestamp" else "int64"
            features[name] = {"dtype": dtype, "shape": [1], "names": None}
        return features

    def _check_matches(self, episode: TensorDictBase, key_map: dict, index: int) -> None:
        """A later episode must carry the first one's features: same keys, shapes and dtypes."""
        names = [n for n in self.features if n not in _DEFAULT_FEATURES]
        if sorted(key_map) != sorted(names):
            raise ValueError(f"episode {index} maps the features {sorted(key_map)} but the dataset has "
                             f"{sorted(names)} (nothing written to {self.root}); pass a key_map naming the dataset's.")
        for name in names:
            key, feat = key_map[name], self.features[name]
            if key not in episode.keys(include_nested=True):
                raise ValueError(f"episode {index} lacks {key!r} (feature {name!r}); nothing written to {self.root}. "
                                 "Every episode must carry the first one's keys.")
            values = episode.get(key)
            if feat["dtype"] in ("video", "image"):
                got = list(values.shape[1:]) if values.shape[-1] == 3 else [*values.shape[2:4], values.shape[1]]
                ok, want = _is_video(values) and got == feat["shape"], f"frames {feat['shape']} (H, W, C)"
            else:
                dtype = str(values.dtype).removeprefix("torch.")
                got = f"{dtype} {list(values.shape[1:]) or [1]}"
                ok = dtype == feat["dtype"] and (list(values.shape[1:]) or [1]) == feat["shape"]
                want = f"{feat['dtype']} {feat['shape']}"
            if not ok:
                raise ValueError(f"episode {index}: {name!r} is {got} but the dataset stores {want} (nothing written "
                                 f"to {self.root}); convert it, or write it to another dataset.")

    def _image_frames(self, name: str, values: torch.Tensor, index: int) -> np.ndarray:
        """The frames of an image feature as ``uint8 [T, H, W, 3]``: uint8 as is, floats in [0, 1] scaled by 255."""
        if values.is_floating_point():
            flat = values.reshape(values.shape[0], -1).numpy()
            self._check_finite(name, flat, index, always=True)
            outside = (flat < 0) | (flat > 1)
            if outside.any():
                frame = int(outside.any(-1).nonzero()[0][0])
                raise ValueError(f"{name!r} holds {flat[frame][outside[frame]][0]} at frame {frame} of episode {index} "
                                 f"(nothing written to {self.root}): float images are in [0, 1]; scale them, or pass "
                                 "uint8 frames.")
        elif values.dtype != torch.uint8:
            raise TypeError(f"{name!r} is {str(values.dtype).removeprefix('torch.')} (nothing written to {self.root}); "
                            "image features take uint8 frames, or floats in [0, 1]: cast them.")
        return _to_hwc_uint8(values)

    def _check_finite(self, name: str, array: np.ndarray, index: int, always: bool = False) -> None:
        if self.allow_nonfinite and not always:
            return
        bad = ~np.isfinite(array)
        if bad.any():
            frame = int(bad.any(-1).nonzero()[0][0])
            what = "NaN" if np.isnan(array[frame]).any() else "inf"
            fix = "fix the data or drop the episode" + ("" if always else ", or pass allow_nonfinite=True")
            raise ValueError(f"{what} in {name!r} at frame {frame} of episode {index} (nothing written to "
                             f"{self.root}); {fix}.")

    def _frame_tasks(self, episode: TensorDictBase, task, T: int) -> list[str]:
        if task is not None:
            return [str(task)] * T
        if "task" in episode.keys():
            strings = episode.get("task")
            strings = strings.tolist() if hasattr(strings, "tolist") else [strings] * T
            return [str(s) for s in strings]
        return [""] * T

    # -------------------------------------------------------------------------------------------------- files

    def _table(self, columns: dict, features: dict) -> pa.Table:
        arrays, fields, hf = [], [], {}
        for name, array in columns.items():
            feat = features[name]
            if feat["dtype"] == "image":  # the datasets library's Image feature: the PNG bytes and a file name
                paths = pa.array([f"frame-{t:06d}.png" for t in range(len(array))], pa.string())
                arrays.append(pa.StructArray.from_arrays([pa.array(array, pa.binary()), paths],
                                                         fields=list(IMAGE_TYPE)))
                hf[name] = dict(IMAGE_HF_FEATURE)
                fields.append(pa.field(name, IMAGE_TYPE))
                continue
            value = _ARROW[feat["dtype"]]
            if feat["shape"] == [1]:
                arrays.append(pa.array(array.reshape(-1), value))
                hf[name] = {"dtype": feat["dtype"], "_type": "Value"}
            else:
                n = feat["shape"][0]
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(array.reshape(-1), value), n))
                hf[name] = {"feature": {"dtype": feat["dtype"], "_type": "Value"}, "length": n, "_type": "List"}
            fields.append(pa.field(name, arrays[-1].type))
        meta = {"huggingface": json.dumps({"info": {"features": hf}, "fingerprint": secrets.token_hex(8)})}
        return pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata=meta))

    def _data_pos(self, nbytes: int) -> list[int]:
        state = self._data
        if state["count"] and state["bytes"] + nbytes > self.header["data_files_size_in_mb"] * _MB:
            return self._next(state["pos"])
        return list(state["pos"])

    def _video_pos(self, name: str, digest: str) -> tuple[list[int], float]:
        """File and start time of the next episode of ``name``: a new file once the current one is full, or when
        its h264 parameters differ from the new episode's (packets of two streams cannot share one file)."""
        state = self._videos.get(name)
        if state is None:
            return [0, 0], 0.0
        if state["bytes"] > self.header["video_files_size_in_mb"] * _MB or state["digest"] != digest:
            return self._next(state["pos"]), 0.0
        return list(state["pos"]), state["frames"] / self.fps

    def _next(self, pos: list[int]) -> list[int]:
        return [pos[0] + 1, 0] if pos[1] + 1 >= self.header["chunks_size"] else [pos[0], pos[1] + 1]

    def _assemble(self) -> None:
        """Write each data and video file that holds staged episodes (one pass; tmp name, then os.replace)."""
        lines = [line for line in self._lines[1:] if "episode" in line]
        groups: dict[tuple, list[dict]] = {}
        for line in lines:
            r = line["episode"]
            groups.setdefault((r["data/chunk_index"], r["data/file_index"]), []).append(line)
        for (chunk, file), members in groups.items():
            if not any(m["staged"] for m in members):
                continue
            path = self.work / DATA_PATH_V30.format(chunk_index=chunk, file_index=file)
            tables = []
            base = {m["episode"]["episode_index"] for m in members if not m["staged"]}
            if base:
                pf = pq.ParquetFile(path)
                for i in range(pf.num_row_groups):
                    group = pf.read_row_group(i)
                    keep = np.isin(group["episode_index"].to_numpy(), list(base))
                    tables.append(group.filter(pa.array(keep)) if not keep.all() else group)
                tables = [t for t in tables if len(t)]
            for m in members:
                e = m["episode"]["episode_index"]
                if m["staged"]:
                    tables.append(self._cache[e] if e in self._cache else
                                  _read_staged(self.work / STAGING / STAGED_DATA, m["at"]))

            def write(tmp, tables=tables):
                with pq.ParquetWriter(tmp, tables[0].schema) as writer:
                    for table in tables:
                        writer.write_table(table if table.schema.equals(tables[0].schema, check_metadata=False)
                                           else table.cast(tables[0].schema.remove_metadata()))

            _atomic(path, write)
        from .video import concat_videos

        # Video: each episode is encoded to its own staged mp4, and here the packets are remuxed into the file of the
        # usual layout (one mp4 per <= 200 MB, episodes located by timestamps), not re-encoded: the decoded frames are
        # those of the staged encodes (tests check it pixel for pixel, resumed or not), the layout of a finished
        # dataset stays what it was, and the cost is one pass over the packets (0.3-0.6 s at finalize for 200 episodes
        # x 50 frames of 32x32, next to 6-8 s of encoding). One mp4 per episode is valid v3.0 too, but a new layout.
        for name, feat in self.features.items():
            if feat["dtype"] != "video":
                continue
            vgroups: dict[tuple, list[dict]] = {}
            for line in lines:
                r = line["episode"]
                vgroups.setdefault((r[f"videos/{name}/chunk_index"], r[f"videos/{name}/file_index"]), []).append(line)
            for (chunk, file), members in vgroups.items():
                if not any(m["staged"] for m in members):
                    continue
                path = self.work / VIDEO_PATH_V30.format(video_key=name, chunk_index=chunk, file_index=file)
                parts = []
                base = [m for m in members if not m["staged"]]
                if base:
                    parts.append((path, round(base[-1]["episode"][f"videos/{name}/to_timestamp"] * self.fps)))
                for m in members:
                    if m["staged"]:
                        e = m["episode"]
                        parts.append((self.work / STAGING / "videos" / name / f"episode-{e['episode_index']:06d}.mp4",
                                      e["length"]))
                _atomic(path, lambda tmp, parts=parts: concat_videos(tmp, parts, self.fps))
            if "info" not in feat:
                from .video import probe_video_info

                feat["info"] = probe_video_info(self.work / VIDEO_PATH_V30.format(video_key=name, chunk_index=0,
                                                                                  file_index=0))

    def _write_meta(self) -> None:
        meta = self.work / "meta"
        episodes = pa.Table.from_pylist(self.episodes)
        _atomic(self.work / EPISODES_PATH_V30.format(chunk_index=0, file_index=0),
                lambda tmp: pq.write_table(episodes, tmp))
        _atomic(meta / "tasks.parquet", self._write_tasks)
        with np.errstate(invalid="ignore", over="ignore"):
            stats = {k: {s: v.tolist() for s, v in d.items()} for k, d in aggregate_stats(self.stats).items()}
        _atomic(meta / "stats.json", lambda tmp: Path(tmp).write_text(json.dumps(stats, indent=4)))
        n = len(self.episodes)
        h = self.header
        video = any(f["dtype"] == "video" for f in self.features.values())
        info = {"codebase_version": V30, "robot_type": h["robot_type"], "total_episodes": n,
                "total_frames": self.frames, "total_tasks": len(self.tasks), "chunks_size": h["chunks_size"],
                "data_files_size_in_mb": h["data_files_size_in_mb"],
                "video_files_size_in_mb": h["video_files_size_in_mb"], "fps": self.fps, "splits": {"train": f"0:{n}"},
                "data_path": DATA_PATH_V30, "video_path": VIDEO_PATH_V30 if video else None,
                "features": self.features}
        if h["base"]:  # appending: keep what else the dataset's info.json holds (lerobot writes a few more fields)
            info = {**read_info(self.work), **info}
        _atomic(meta / "info.json", lambda tmp: Path(tmp).write_text(json.dumps(info, indent=4)))

    def _write_tasks(self, path) -> None:
        names = list(self.tasks)
        pandas = {"index_columns": ["__index_level_0__"], "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "str",
             "metadata": {"encoding": "UTF-8"}}], "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "object", "numpy_type": "str",
             "metadata": None}], "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.3"}
        table = pa.table({"task_index": pa.array([self.tasks[t] for t in names], pa.int64()),
                          "__index_level_0__": pa.array(names, pa.large_string())})
        pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas)}), path)


def _finish(work: Path, root: Path) -> None:
    """After meta/ is complete: drop the staging files, swap the new dataset in (overwrite), remove the marker."""
    if (work / STAGING).exists():
        shutil.rmtree(work / STAGING)
    old = None
    if work != root:
        if root.exists():
            _exchange(work, root)
            old = root.parent / f".{root.name}.rlblocks-old-{secrets.token_hex(4)}"
            os.replace(work, old)
        else:  # a crash between the renames of the fallback swap left the new one only
            os.replace(work, root)
    (root / UNFINISHED_MARKER).unlink()
    _fsync_dir(root)
    if old is not None:
        shutil.rmtree(old)


def _stream_digest(path: Path) -> str:
    """The codec parameters (h264 SPS/PPS) of an mp4's video stream, as hex: equal digests concatenate."""
    from .video import require_av

    av = require_av()
    with av.open(str(path)) as container:
        ctx = container.streams.video[0].codec_context
        return f"{ctx.name}:{ctx.width}x{ctx.height}:{ctx.pix_fmt}:{(ctx.extradata or b'').hex()}"


def _encode(path, frames: np.ndarray, fps: int) -> None:
    from .video import VideoEncoder

    encoder = VideoEncoder(Path(path), fps, width=frames.shape[2], height=frames.shape[1])
    encoder.write(frames)
    encoder.close()


def _stat_names(record: dict, name: str) -> list[str]:
    prefix = f"stats/{name}/"
    return [k[len(prefix):] for k in record if k.startswith(prefix)]


def _encode_key_map(key_map: dict) -> dict:
    return {name: list(key) if isinstance(key, tuple) else key for name, key in key_map.items()}


def _decode_key_map(stored: dict) -> dict:
    return {name: tuple(key) if isinstance(key, list) else key for name, key in stored.items()}


def _read_journal(path: Path) -> tuple[list[dict], bool]:
    """The complete lines of a journal, and whether a torn (uncommitted) tail followed them."""
    lines, torn = [], False
    with open(path) as fh:
        for text in fh:
            if not text.endswith("\n"):
                torn = True
                break
            try:
                lines.append(json.loads(text))
            except json.JSONDecodeError:
                torn = True
                break
    return lines, torn


def _siblings(root: Path, unstarted: bool = False) -> list[Path]:
    """Interrupted overwrites of ``root``: sibling work folders holding the marker (``unstarted``: or killed before
    the marker was in place, holding nothing but its temporary file)."""
    if not root.parent.is_dir():
        return []
    found = []
    for path in sorted(root.parent.glob(f".{root.name}{TMP_TAG}*")):
        if (path / UNFINISHED_MARKER).is_file():
            found.append(path)
        elif unstarted and path.is_dir() and all(_is_marker_tmp(p) for p in path.iterdir()):
            found.append(path)
    return found


def _is_marker_tmp(path: Path) -> bool:
    """A temporary marker that a writer killed while writing its first journal left (its only file then)."""
    return path.name.startswith(f".{Path(UNFINISHED_MARKER).stem}{TMP_TAG}")


def _resumable(root: Path) -> Path | None:
    """The unfinished write of ``root``: an interrupted overwrite beside it (the later intent), else ``root``."""
    siblings = _siblings(root)
    if len(siblings) > 1:
        raise FileExistsError(f"several interrupted overwrites of {root}: {[str(p) for p in siblings]}; delete all "
                              "but the one to continue.")
    if siblings:
        return siblings[0]
    return root if (root / UNFINISHED_MARKER).is_file() else None


def _atomic(path: Path, write) -> None:
    """``write(tmp)`` to a temporary name beside ``path``, fsync it, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}{TMP_TAG}{secrets.token_hex(4)}{path.suffix}")
    try:
        write(str(tmp))
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _append_staged(path: Path, table: pa.Table, fsync: bool) -> list[int]:
    """Append ``table`` as an Arrow IPC stream to the staging file; returns its ``[offset, size]`` there.

    One file for all episodes (not one per episode): creating a file per episode cost 4 ms on a busy disk."""
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    data = sink.getvalue()
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "ab") as fh:
        offset = fh.tell()
        fh.write(data)
        fh.flush()
        if fsync:
            os.fsync(fh.fileno())
    return [offset, data.size]


def _read_staged(path: Path, at: list[int]) -> pa.Table:
    with open(path, "rb") as fh:
        fh.seek(at[0])
        return pa.ipc.open_stream(pa.py_buffer(fh.read(at[1]))).read_all()


def _staged_write(path: Path, write, fsync: bool) -> None:
    """``write(path)``, then fsync it. No tmp name and rename: only the journal line commits a staged file, and
    resume deletes one that no line names (e.g. one cut short by a crash)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write(str(path))
    if fsync:
        with open(path, "rb+") as fh:
            os.fsync(fh.fileno())


def _fsync_dir(path: Path) -> None:
    if os.name == "nt":  # Windows cannot open a folder to fsync it
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _exchange(a: Path, b: Path) -> None:
    """Swap two folders: atomically with Linux's renameat2(RENAME_EXCHANGE), else with two renames."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError, TypeError):  # not Linux (or an old glibc): two renames
        renameat2 = None
    if renameat2 is not None:
        at_fdcwd, rename_exchange = -100, 2
        if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
            return
        err = ctypes.get_errno()
        if err not in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
            raise OSError(err, f"renameat2 exchange of {a} and {b}: {os.strerror(err)}")
    aside = b.parent / f".{b.name}.rlblocks-old-{secrets.token_hex(4)}"
    os.replace(b, aside)
    os.replace(a, b)
    os.replace(aside, a)
