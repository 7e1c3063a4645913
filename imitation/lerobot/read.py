"""Read a LeRobot dataset (v3.0, v2.1, v2.0) into a TorchRL replay buffer, with pyarrow only.

Layout of the stored TensorDict (one row per frame, TorchRL's ``("next", key)`` time convention):

- each ``observation.X`` feature at ``("observation", "X")`` (``key_map`` renames), and its successor frame at
  ``("next", "observation", "X")``; at an episode's last frame the successor is the frame itself;
- ``action`` and any other feature at its dotted path (``next.success -> ("next", "success")``);
- ``("next", "reward")`` from ``next.reward`` (zeros without it); ``("next", "terminated")`` from ``next.done``
  (``next_done_is="terminated"``, the default) and ``("next", "truncated")`` at episode ends without it;
  ``("next", "done")`` is their union; root ``done``/``terminated``/``truncated`` are False as in collector data;
- ``episode``, ``frame``, ``timestamp``, ``dataset_index`` (LeRobot's ``index``: the buffer writes its own
  ``"index"`` on sampling) and ``task_index``; the sampling transform adds the ``task`` string;
- video features as frame references, decoded on sampling (see :mod:`rlblocks.imitation.lerobot.video`) to
  ``float32 [C, H, W]`` in [0, 1], or ``uint8`` as stored with ``video_dtype=torch.uint8``; ``next_video=False``
  leaves their successors (``("next", key)``) out;
- image features (PNG files inside the parquet, lerobot's ``dtype: "image"``) as row references, decoded on sampling
  by :class:`LeRobotImages` to what a video feature gives: ``float32 [C, H, W]`` in [0, 1].

``storage="memory"`` holds this TensorDict in RAM; ``storage="memmap"`` holds the same one in a memory-mapped cache
(:mod:`rlblocks.imitation.lerobot.memmap`) built by decoding the data files a piece of whole episodes at a time,
with the same checks. ``delta_timestamps`` adds temporal windows on sampling
(:mod:`rlblocks.imitation.lerobot.windows`).
"""

from __future__ import annotations

import os
import pickle
import re
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from multiprocessing import context as mp_context
from pathlib import Path

import cloudpickle
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers import SliceSampler
from torchrl.envs import Transform
from tqdm.auto import tqdm

from . import memmap
from .format import (
    DEFAULT_COLUMNS,
    V30,
    LeRobotFormatError,
    check_finished,
    feature_to_key,
    parquet_error,
    read_episodes,
    read_info,
    read_parquet,
    read_tasks,
    resolve_root,
)
from .images import check_image_column, decode_png, image_hwc
from .stats import read_stats, stats_quantile_aggregation
from .video import VIDEO_REF, LeRobotFrames, check_video_options
from .windows import LeRobotWindows, delta_indices

#: Rows decoded at a time when building a memory-mapped cache (pieces hold whole episodes, so they can be longer);
#: :data:`IMAGE_PIECE_ROWS` when the frames hold image features (their PNG files are read with the piece).
PIECE_ROWS = 1 << 16
IMAGE_PIECE_ROWS = 1 << 10
_TORCH_DTYPES = {"float32": torch.float32, "float64": torch.float64, "float16": torch.float16, "int64": torch.int64,
                 "int32": torch.int32, "int16": torch.int16, "int8": torch.int8, "uint8": torch.uint8,
                 "bool": torch.bool}


@dataclass
class LeRobotMeta:
    """What a LeRobot folder says about itself, next to the frames the buffer holds."""

    root: Path
    info: dict
    tasks: list[str]
    episodes: list[dict]
    stats: dict[str, dict[str, np.ndarray]]
    key_map: dict = field(default_factory=dict)
    video_files: list[Path] = field(default_factory=list)
    next_done_is: str = "terminated"
    #: the memory-mapped cache entry the frames live in (``storage="memmap"``), and whether this load built it
    cache: Path | None = None
    cache_built: bool = False

    @property
    def fps(self) -> float:
        return self.info["fps"]

    @property
    def features(self) -> dict:
        return self.info["features"]

    @property
    def version(self) -> str:
        return self.info["codebase_version"]

    def quantile_aggregation(self) -> str:
        """How ``meta/stats.json``'s quantiles were aggregated over episodes (see ``stats_quantile_aggregation``)."""
        return stats_quantile_aggregation(self.root, self.version)


class LeRobotReplayBuffer(TensorDictReplayBuffer):
    """A :class:`~torchrl.data.TensorDictReplayBuffer` holding a LeRobot dataset, with its metadata in ``.meta``.

    A memory-mapped one (``storage="memmap"``) pickles as its cache's file names, so DataLoader and collector
    workers map the same pages: also when a ``MultiSyncCollector`` env factory holds it (TorchRL cloudpickles the
    factory while spawning the worker, when its storage would otherwise pickle shared ``mp.Value`` counters that only
    ``ForkingPickler`` can send); the copy's counters are then its own (the cache is never written).
    """

    def __init__(self, *, meta: LeRobotMeta, **kwargs):
        super().__init__(**kwargs)
        self.meta = meta

    def __reduce_ex__(self, protocol):
        popen = mp_context.get_spawning_popen()
        if popen is None or self.meta.cache is None:
            return super().__reduce_ex__(protocol)
        mp_context.set_spawning_popen(None)  # this thread's only: pickle as outside a spawn
        try:
            data = cloudpickle.dumps(self, protocol)
        finally:
            mp_context.set_spawning_popen(popen)
        return pickle.loads, (data,)


#: Where the reader stores image features' row references (``(IMAGE_REF, *key)``), replaced by pixels on sampling.
IMAGE_REF = "image_ref"


class LeRobotImages(Transform):
    """Replay-buffer transform decoding the image features (PNG) of a sampled batch with Pillow.

    Each ``(IMAGE_REF, *key)`` row reference (and its ``("next", ...)`` one) becomes ``float32 [*batch, C, H, W]`` in
    [0, 1] at ``key``: the layout and range of a video feature, so a policy cannot tell the two apart. A corrupt
    image raises :class:`LeRobotFormatError` naming the data file, the feature, the episode and the frame.

    Args:
        images: LeRobot name -> ``{"key", "hwc", "data" (the PNG bytes by row: a pyarrow binary array, or a
            memory-mapped :class:`~rlblocks.imitation.lerobot.memmap.ByteColumn`), "files", "file", "episode",
            "frame"}`` (by row: the index of its data file into ``files``, its episode and frame), as the reader
            builds it.
    """

    def __init__(self, images: dict[str, dict]):
        super().__init__(in_keys=[], out_keys=[])
        self.images = images

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if IMAGE_REF not in tensordict.keys() and ("next", IMAGE_REF) not in tensordict.keys(include_nested=True):
            return tensordict
        tensordict = tensordict.copy()  # never write into a storage handed over as is (rb[:])
        for name, image in self.images.items():
            refs = [(*prefix, IMAGE_REF, *image["key"]) for prefix in ((), ("next",))]
            refs = [ref for ref in refs if ref in tensordict.keys(include_nested=True)]
            if not refs:
                continue
            rows = [tensordict.get(ref) for ref in refs]
            # each distinct row decoded once: a frame's successor is often sampled too (slices)
            unique, inverse = torch.unique(torch.cat([r.reshape(-1) for r in rows]), return_inverse=True)
            pixels, at = self.decode(name, unique)[inverse.to(unique.device)], 0
            for ref, r in zip(refs, rows, strict=True):
                tensordict.set(ref[:-len(image["key"]) - 1] + image["key"],
                               pixels[at:at + r.numel()].reshape(*r.shape, *pixels.shape[1:]))
                at += r.numel()
        return tensordict.exclude(IMAGE_REF, ("next", IMAGE_REF))

    _call = forward

    def decode(self, name: str, rows: torch.Tensor) -> torch.Tensor:
        """The frames of feature ``name`` at dataset rows ``rows`` (any shape) as ``float32 [*rows.shape, C, H, W]``."""
        image = self.images[name]
        flat = rows.reshape(-1).cpu().numpy()
        h, w, c = image["hwc"]
        out = np.empty((len(flat), h, w, c), np.uint8)
        for i, row in enumerate(flat):
            data = image["data"][int(row)]
            try:
                out[i] = decode_png(data.as_py() if isinstance(data, pa.Scalar) else data, image["hwc"])
            except ValueError as err:
                where = (image["files"][int(image["file"][row])], int(image["episode"][row]), int(image["frame"][row]))
                raise LeRobotFormatError(
                    f"{where[0]}: image {name!r} at episode {where[1]}, frame {where[2]}: {err}; the file is corrupt: "
                    "re-download the dataset or re-record that episode, or load without it (episodes=[...]) or without "
                    f"{name!r} (exclude=[{name!r}])."
                ) from err
        pixels = torch.from_numpy(out).permute(0, 3, 1, 2).float().div_(255.0)
        return pixels.reshape(*rows.shape, c, h, w).to(rows.device)


def load_lerobot(
    source: str | os.PathLike,
    *,
    episodes: Iterable[int] | None = None,
    key_map: dict | None = None,
    batch_size: int | None = None,
    sampler=None,
    slice_len: int | None = None,
    capacity: int | None = None,
    video: bool = True,
    exclude: Sequence[str] = (),
    next_done_is: str = "terminated",
    revision: str | None = None,
    device: torch.device | str | None = None,
    storage: str = "memory",
    cache_dir: str | os.PathLike | None = None,
    delta_timestamps: dict[str, Sequence[float]] | None = None,
    progress: bool = True,
    video_backend: str = "pyav",
    prefetch: int | None = None,
    video_dtype: torch.dtype = torch.float32,
    next_video: bool = True,
) -> LeRobotReplayBuffer:
    """Load a LeRobot dataset as a TorchRL replay buffer (layout in the module docstring).

    Args:
        source: a local LeRobot folder, or a hub repo id (``"lerobot/pusht"``).
        episodes: episode indices to load (default: all).
        key_map: LeRobot feature name -> TorchRL key, e.g. ``{"observation.state": "observation"}``.
        batch_size, sampler: passed to the buffer; ``slice_len`` builds a
            ``SliceSampler(slice_len=..., traj_key="episode")`` instead of a sampler.
        capacity: storage size, when more frames will be added later (DAgger); default: the dataset size.
        video: decode video features on sampling (needs PyAV); False drops them.
        exclude: feature names to leave out (e.g. ``string`` features, which are not supported).
        next_done_is: ``"terminated"`` (default) or ``"truncated"``: what LeRobot's ``next.done`` column means.
        revision: hub revision, for a repo id.
        device: where the stored tensors live (``storage="memory"`` only).
        storage: ``"memory"`` (the frames in RAM) or ``"memmap"``: the non-video frames in a memory-mapped TorchRL
            ``LazyMemmapStorage`` built once from the parquet files (a piece of one file in memory at a time) into a
            cache folder and reused until an input file changes (see :mod:`rlblocks.imitation.lerobot.memmap`);
            image features' PNG files are memory-mapped there too. The buffer then equals the in-memory one frame
            for frame, and pickles as file names (DataLoader and collector workers map the same pages).
        cache_dir: where memmap caches live (default ``$RLBLOCKS_CACHE`` or ``~/.cache/rlblocks``); never the
            dataset folder.
        delta_timestamps: temporal windows, ``{feature: offsets in seconds}`` as ``LeRobotDataset`` takes them:
            sampled frames hold ``[*batch, T, *shape]`` at the feature's key and ``<key>_is_pad`` masks (see
            :mod:`rlblocks.imitation.lerobot.windows`).
        progress: show a progress bar over the data files when reading takes more than a second.
        video_backend: ``"pyav"`` (default) or ``"torchcodec"`` (needs the system FFmpeg); decoders stay open per
            file and process (see :mod:`rlblocks.imitation.lerobot.video`).
        prefetch: batches sampled ahead in background threads (TorchRL's ``ReplayBuffer(prefetch=...)``).
        video_dtype: video frames as ``torch.float32`` in [0, 1] (default) or ``torch.uint8`` as decoded (0..255, a
            quarter of the bytes, no conversion: ``x.float() / 255`` gives the default's values); same ``[C, H, W]``
            layout. Image features stay ``float32``.
        next_video: False leaves video features' successor frames undecoded and out of sampled batches (no
            ``("next", key)`` entry for them); every other key is as with the default, True.

    Raises:
        UnfinishedWriteError: the folder is a LeRobotWriter's unfinished write (it holds ``UNFINISHED_MARKER``).
        LeRobotFormatError: the folder disagrees with its metadata (dtype, shape, NaN/inf, totals, frame numbering,
            task indices, truncated or corrupt files); the message names the file and the fix. The reader never
            writes to the folder, and its checks are vectorised over whole columns.
    """
    check_video_options(video_dtype, next_video)
    if next_done_is not in ("terminated", "truncated"):
        raise ValueError(f"next_done_is must be 'terminated' or 'truncated', got {next_done_is!r}")
    if storage not in ("memory", "memmap"):
        raise ValueError(f"storage must be 'memory' or 'memmap', got {storage!r}")
    if storage == "memmap" and capacity is not None:
        raise ValueError("capacity with storage='memmap' would add frames to the shared cache of the dataset; use "
                         "storage='memory' for a buffer that grows (DAgger), or leave capacity out.")
    if storage == "memmap" and device is not None and torch.device(device).type != "cpu":
        raise ValueError(f"storage='memmap' keeps the frames on disk (cpu), not on {device}; move sampled batches "
                         "with rb.append_transform(lambda td: td.to(device)), or use storage='memory'.")
    if delta_timestamps is not None and capacity is not None:
        raise ValueError("delta_timestamps with capacity: windows index the dataset's own frames and frames added "
                         "later have no episode layout; leave one of them out.")
    if set(exclude) & set(DEFAULT_COLUMNS):
        raise ValueError(f"exclude={list(exclude)}: the columns {list(DEFAULT_COLUMNS)} are always read.")
    root = resolve_root(source, revision)
    check_finished(root)
    info = read_info(root)
    info_path = root / "meta" / "info.json"
    version, key_map = info["codebase_version"], dict(key_map or {})
    absent = [c for c in DEFAULT_COLUMNS if c not in info["features"]]
    if absent:
        raise LeRobotFormatError(f"{info_path}: features lacks {absent}, which every LeRobot dataset has; restore "
                                 "info.json from the original dataset.")
    features = {k: v for k, v in info["features"].items() if k not in exclude and (video or v["dtype"] != "video")}
    for name, feat in features.items():
        if feat["dtype"] not in _TORCH_DTYPES and feat["dtype"] not in ("video", "image"):
            raise NotImplementedError(f"{info_path}: feature {name!r} has dtype {feat['dtype']!r},"
                                      f" which load_lerobot does not read; pass exclude=[{name!r}].")
    videos = [k for k, v in features.items() if v["dtype"] == "video"]
    if videos and not isinstance(info.get("video_path"), str):
        raise LeRobotFormatError(f"{info_path}: video features {videos} but video_path is {info.get('video_path')!r}; "
                                 "restore info.json from the original dataset, or load with video=False.")
    windows = _window_keys(delta_timestamps, features, info, key_map) if delta_timestamps is not None else {}
    needed = tuple(f"videos/{n}/{c}" for n in videos for c in ("chunk_index", "file_index", "from_timestamp"))
    all_episodes = read_episodes(root, version, needed if version == V30 else ())
    _check_totals(root, info, all_episodes)
    by_index = {int(e["episode_index"]): e for e in all_episodes}
    wanted = sorted(by_index) if episodes is None else sorted(set(map(int, episodes)))
    if not wanted:
        raise ValueError("episodes selects no episode; pass at least one index, or episodes=None for all.")
    missing = [e for e in wanted if e not in by_index]
    if missing:
        raise ValueError(f"episodes {missing} are not in {root}; it holds episodes 0..{len(by_index) - 1}.")
    eps = [by_index[e] for e in wanted]
    meta = LeRobotMeta(root, info, read_tasks(root, version), eps, read_stats(root, version), key_map,
                       next_done_is=next_done_is)
    columns = {k: v for k, v in features.items() if v["dtype"] != "video"}
    groups = _file_groups(root, info, eps)
    reading = dict(columns=columns, known=np.array(sorted(by_index)), n_tasks=len(meta.tasks), key_map=key_map,
                   next_done_is=next_done_is, videos=videos, progress=progress, images={})
    if storage == "memmap":
        store, td = _memmap_frames(meta, groups, cache_dir, reading)
    else:
        td = _memory_frames(meta, groups, reading)
        if device is not None:
            td = td.to(device)
        if capacity is not None and capacity > len(td):
            store = LazyTensorStorage(capacity, device=device if device is not None else "cpu")
        else:
            store = TensorStorage(td)
    if slice_len is not None:
        sampler = SliceSampler(slice_len=slice_len, traj_key="episode", strict_length=False)
    transform = LeRobotFrames(meta.tasks, [feature_to_key(n, key_map) for n in videos], meta.video_files, meta.fps,
                              backend=video_backend, dtype=video_dtype, next_video=next_video)
    rb = LeRobotReplayBuffer(meta=meta, storage=store, sampler=sampler, batch_size=batch_size, transform=transform,
                             prefetch=prefetch)
    if reading["images"]:
        rb.append_transform(LeRobotImages(reading["images"]))
    if isinstance(store, LazyTensorStorage) and not isinstance(store, LazyMemmapStorage):
        rb.extend(td)
    if windows:
        lengths = [int(e["length"]) for e in eps]
        starts = np.cumsum([0, *lengths[:-1]])
        first = td.get("frame")[torch.as_tensor(starts)].tolist()
        # before the decoding: a video window becomes references that LeRobotFrames decodes with the other frames
        rb.insert_transform(0, LeRobotWindows(td, windows, wanted, lengths, first,
                                              videos=[feature_to_key(n, key_map) for n in videos]))
    return rb


def _window_keys(delta_timestamps: dict, features: dict, info: dict, key_map: dict) -> dict:
    """TorchRL key -> frame offsets of each windowed feature; a feature that is not loaded, or an image, is refused."""
    offsets = delta_indices(delta_timestamps, info["fps"])
    out = {}
    for name, frames in offsets.items():
        if name not in features:
            raise KeyError(f"delta_timestamps names {name!r}, which is not a loaded feature (loaded: "
                           f"{sorted(features)}); fix the name, or remove it from exclude=[...].")
        if features[name]["dtype"] == "image":
            raise NotImplementedError(f"delta_timestamps[{name!r}]: windows of {features[name]['dtype']} features are "
                                      "not supported yet; window the other features, or sample slices (slice_len=...).")
        if name == "next.done" and name not in key_map:
            raise ValueError("delta_timestamps['next.done']: next.done is stored as ('next', 'terminated'/"
                             "'truncated'), not at a key of its own; window those with key_map={'next.done': ...}.")
        out[feature_to_key(name, key_map)] = frames
    return out


def _file_groups(root: Path, info: dict, eps: list[dict]) -> dict[Path, list[dict]]:
    """Data file -> the wanted episodes whose frames it holds (in episode order)."""
    groups: dict[Path, list[dict]] = {}
    for e, name in zip(eps, _data_files(info, eps), strict=True):
        groups.setdefault(root / name, []).append(e)
    return groups


def _bar(items, progress: bool, what: str):
    return tqdm(items, desc=what, unit="file", delay=1.0, disable=not progress)


def _memory_frames(meta: LeRobotMeta, groups: dict[Path, list[dict]], reading: dict) -> TensorDict:
    """The stored layout of every wanted frame, in memory."""
    tables, files = [], []
    for path, eps in _bar(groups.items(), reading["progress"], f"reading {meta.root.name}"):
        tables.append(_read_file(path, eps, reading["columns"], reading["known"], reading["n_tasks"]))
        files.append(np.full(len(tables[-1]), str(path), dtype=object))
    try:
        table = pa.concat_tables(tables)
    except pa.ArrowInvalid as err:
        raise LeRobotFormatError(f"{list(map(str, groups))}: the data files store different column types ({err}); "
                                 "rewrite the dataset so that they agree with meta/info.json.") from err
    row_files = np.concatenate(files)
    order = np.lexsort((table["frame_index"].to_numpy(), table["episode_index"].to_numpy()))
    if not np.array_equal(order, np.arange(len(order))):
        table, row_files = table.take(pa.array(order)), row_files[order]
    td, successor = _frames_to_tensordict(table, row_files, reading["columns"], reading["key_map"],
                                          reading["next_done_is"])
    timestamp = table["timestamp"].to_numpy()
    for name in reading["videos"]:
        _add_video_refs(td, meta, name, timestamp, successor, meta.episodes)
    for name, feature in reading["columns"].items():
        if feature["dtype"] == "image":
            files, file_id = np.unique(row_files.astype(str), return_inverse=True)
            data = _add_image_refs(td, table, row_files, name, feature, meta.key_map, torch.arange(len(table)),
                                   successor)
            reading["images"][name] = {"key": _key_tuple(name, meta.key_map), "hwc": image_hwc(feature["shape"]),
                                       "data": data, "files": files.tolist(), "file": file_id.astype(np.int32),
                                       "episode": table["episode_index"].to_numpy(),
                                       "frame": table["frame_index"].to_numpy()}
    return td


def _memmap_frames(meta: LeRobotMeta, groups: dict[Path, list[dict]], cache_dir, reading: dict):
    """The frames in a memory-mapped cache entry (built now when absent or stale): its storage and TensorDict."""
    root = meta.root
    inputs = [root / "meta" / "info.json", *groups]
    if meta.version == V30:
        inputs += [root / "meta" / "tasks.parquet", *(root / "meta" / "episodes").glob("chunk-*/file-*.parquet")]
    else:
        inputs += [root / "meta" / n for n in ("tasks.jsonl", "episodes.jsonl")]
    options = dict(episodes=[int(e["episode_index"]) for e in meta.episodes], columns=reading["columns"],
                   key_map=sorted((k, repr(v)) for k, v in meta.key_map.items()), videos=reading["videos"],
                   next_done_is=reading["next_done_is"], version=meta.version)
    entry = memmap.entry_dir(Path(cache_dir) if cache_dir is not None else memmap.default_cache_dir(),
                                     root, options)
    states = memmap.file_states(root, inputs)
    manifest = memmap.read_manifest(entry)
    if manifest is None or manifest.get("files") != states:
        n = sum(int(e["length"]) for e in meta.episodes)
        by_index = {int(e["episode_index"]): e for e in meta.episodes}
        starts = dict(zip((int(e["episode_index"]) for e in meta.episodes),
                          np.cumsum([0, *(int(e["length"]) for e in meta.episodes[:-1])]).tolist(), strict=True))

        images = [name for name, feature in reading["columns"].items() if feature["dtype"] == "image"]
        image_files: list[str] = []

        def chunks():
            for path, eps in _bar(groups.items(), reading["progress"], f"building memmap cache of {root.name}"):
                if images:
                    image_files.append(path.relative_to(root).as_posix())
                for table in _file_pieces(path, eps, reading["columns"], reading["known"], reading["n_tasks"],
                                          min(PIECE_ROWS, IMAGE_PIECE_ROWS) if images else PIECE_ROWS):
                    if not len(table):
                        continue
                    row_files = np.full(len(table), str(path), dtype=object)
                    td, successor = _frames_to_tensordict(table, row_files, reading["columns"], meta.key_map,
                                                          reading["next_done_is"])
                    episode = table["episode_index"].to_numpy()
                    first = np.r_[0, np.nonzero(np.diff(episode))[0] + 1]
                    held = [by_index[int(i)] for i in episode[first]]
                    timestamp = table["timestamp"].to_numpy()
                    for name in reading["videos"]:
                        _add_video_refs(td, meta, name, timestamp, successor, held)
                    rows = torch.from_numpy(np.concatenate([
                        np.arange(starts[int(e["episode_index"])], starts[int(e["episode_index"])] + int(e["length"]))
                        for e in held]))
                    blobs = {}
                    for name in images:
                        data = _add_image_refs(td, table, row_files, name, reading["columns"][name], meta.key_map,
                                               rows, successor)
                        blobs[name] = {"bytes": data, "file": np.full(len(table), len(image_files) - 1),
                                       "episode": episode, "frame": table["frame_index"].to_numpy()}
                    yield rows, td, blobs

        def video_list(_frames):
            return {"video_files": [p.relative_to(root).as_posix() for p in meta.video_files],
                    "image_files": image_files}

        memmap.build(entry, n, chunks(), {"source": str(root.resolve()), "options": options,
                                                  "files": states}, video_list)
        meta.cache_built = True
        pa.default_memory_pool().release_unused()  # the decoded pieces are gone: hand arrow's idle pages back
        manifest = memmap.read_manifest(entry)
    else:
        for rel in manifest["video_files"]:
            path = root / rel
            problem = "not found" if not path.is_file() else _mp4_problem(path)
            if problem:
                raise LeRobotFormatError(f"{path}: {problem}; the video is missing, truncated or corrupt: re-download "
                                         "the dataset or re-record it, or load without video (video=False).")
    meta.video_files[:] = [root / rel for rel in manifest["video_files"]]
    meta.cache = entry
    for name, column in memmap.open_blobs(entry).items():
        feature = reading["columns"][name]
        reading["images"][name] = {"key": _key_tuple(name, meta.key_map), "hwc": image_hwc(feature["shape"]),
                                   "data": column, "files": [str(root / rel) for rel in manifest["image_files"]],
                                   "file": column.index["file"], "episode": column.index["episode"],
                                   "frame": column.index["frame"]}
    return memmap.open_storage(entry)


def _data_files(info: dict, episodes: list[dict]) -> list[str]:
    """The data file of each episode, relative to the dataset root (formatted once per distinct file)."""
    template = info["data_path"]
    if info["codebase_version"] == V30:
        keys = [(e["data/chunk_index"], e["data/file_index"]) for e in episodes]
        names = {k: template.format(chunk_index=k[0], file_index=k[1]) for k in set(keys)}
        return [names[k] for k in keys]
    size = info.get("chunks_size", 1000)
    return [template.format(episode_chunk=ep // size, chunk_index=ep // size, episode_index=ep)
            for ep in (int(e["episode_index"]) for e in episodes)]


def _check_totals(root: Path, info: dict, episodes: list[dict]) -> None:
    """info.json's totals equal what the episode index lists, and every data file on disk is one it lists."""
    index = root / "meta" / ("episodes" if info["codebase_version"] == V30 else "episodes.jsonl")
    frames = sum(int(e["length"]) for e in episodes)
    if (info["total_episodes"], info["total_frames"]) != (len(episodes), frames):
        raise LeRobotFormatError(
            f"{root / 'meta' / 'info.json'} says total_episodes={info['total_episodes']}, total_frames="
            f"{info['total_frames']} but {index} lists {len(episodes)} episodes of {frames} frames in all: the "
            "episode index is incomplete or info.json is stale; re-download the dataset, or rewrite it."
        )
    on_disk = {p.relative_to(root).as_posix() for p in root.glob(re.sub(r"\{[^}]*\}", "*", info["data_path"]))}
    unlisted = sorted(on_disk - set(_data_files(info, episodes)))
    if unlisted:
        raise LeRobotFormatError(
            f"{[str(root / p) for p in unlisted[:5]]}: data files that {index} does not list (and info.json does not "
            "count); the episode index is incomplete: re-download the dataset, or rewrite it."
        )


def _read_file(path: Path, eps: list[dict], columns: dict, known: np.ndarray, n_tasks: int) -> pa.Table:
    """The frames of ``eps`` in one data file, sorted by (episode, frame), checked (see ``_check_frames``)."""
    _check_schema(path, eps, columns)
    table = read_parquet(path, columns=list(columns))
    return _check_frames(path, table, eps, known, n_tasks, sort=True)


def _file_pieces(path: Path, eps: list[dict], columns: dict, known: np.ndarray, n_tasks: int, piece_rows: int):
    """The frames of ``eps`` in one data file as checked tables of whole episodes, about ``piece_rows`` rows each.

    The file is decoded ``piece_rows`` rows at a time (so its decoded size never sits in memory at once) while it is
    stored in (episode, frame) order, as lerobot writes it; a file in another order is read whole and sorted.
    """
    _check_schema(path, eps, columns)
    try:
        batches = pq.ParquetFile(path).iter_batches(batch_size=piece_rows, columns=list(columns))
        pending, seen, last = None, set(), (-1, -1)
        for batch in batches:
            piece = pa.Table.from_batches([batch])
            episode, frame = piece["episode_index"].to_numpy(), piece["frame_index"].to_numpy()
            if piece["episode_index"].null_count or piece["frame_index"].null_count or len(episode) == 0:
                raise _Unordered
            key = np.stack([episode, frame], 1)
            if (tuple(key[0]) <= last) or (np.lexsort((frame, episode)) != np.arange(len(episode))).any():
                raise _Unordered
            last = tuple(key[-1])
            piece = piece if pending is None else pa.concat_tables([pending, piece])
            episode = piece["episode_index"].to_numpy()
            cut = int(np.searchsorted(episode, episode[-1]))  # the last episode may go on in the next batch
            pending = piece.slice(cut)
            if cut:
                yield _whole(path, piece.slice(0, cut), eps, known, n_tasks, seen)
        if pending is not None and len(pending):
            yield _whole(path, pending, eps, known, n_tasks, seen)
    except LeRobotFormatError:
        raise
    except _Unordered:
        yield _read_file(path, eps, columns, known, n_tasks)
        return
    except (pa.ArrowException, OSError) as err:
        raise parquet_error(path, err) from err
    unseen = [e for e in eps if int(e["episode_index"]) not in seen]
    if unseen:
        e = unseen[0]
        raise LeRobotFormatError(f"{[str(path)]}: episode {e['episode_index']} has 0 frames but the episode index "
                                 f"says {e['length']}; the data and meta/episodes disagree: re-download or rewrite.")


class _Unordered(Exception):
    """A data file not stored in (episode, frame) order: it is read whole instead of in pieces."""


def _whole(path: Path, piece: pa.Table, eps: list[dict], known: np.ndarray, n_tasks: int, seen: set) -> pa.Table:
    """``_check_frames`` on a piece of whole episodes, for the wanted episodes it holds."""
    present = set(pc.unique(piece["episode_index"]).to_pylist())
    mine = [e for e in eps if int(e["episode_index"]) in present]
    seen.update(int(e["episode_index"]) for e in mine)
    return _check_frames(path, piece, mine, known, n_tasks, sort=False)


def _check_schema(path: Path, eps: list[dict], columns: dict) -> None:
    """The data file exists and holds every declared column."""
    if not path.is_file():
        wanted = [int(e["episode_index"]) for e in eps]
        raise LeRobotFormatError(
            f"{path} not found (frames of episodes {wanted}): re-download the dataset, or load the "
            f"others with episodes=[...] leaving out {wanted}."
        )
    names = read_parquet(path, schema_only=True).names
    absent = [c for c in columns if c not in names]
    if absent:
        raise LeRobotFormatError(f"{path} lacks columns {absent} that meta/info.json declares; fix info.json's "
                                 "features or pass exclude=[...] for them.")


def _check_frames(path: Path, table: pa.Table, eps: list[dict], known: np.ndarray, n_tasks: int, *,
                  sort: bool) -> pa.Table:
    """The rows of ``eps`` in ``table`` (sorted by (episode, frame) when ``sort``), checked.

    Checks (vectorised over whole columns): no nulls in the default columns, no rows of episodes that the episode
    index does not list, frame_index steps by one within each episode, each episode's frame count, and task_index
    within the task list. An episode's frames lie in one data file (v3.0 and v2.x), so the checks are per file.
    """
    wanted = [int(e["episode_index"]) for e in eps]
    nulls = [c for c in DEFAULT_COLUMNS if table[c].null_count]
    if nulls:
        raise LeRobotFormatError(f"{path}: columns {nulls} have null entries; the file is corrupt: re-download "
                                 "the dataset, or re-record it.")
    present = pc.unique(table["episode_index"]).to_numpy()
    unknown = np.setdiff1d(present, known)
    if unknown.size:
        raise LeRobotFormatError(
            f"{path} holds frames of episodes {unknown[:10].tolist()} that the episode index (meta/episodes) does "
            "not list; the episode index is incomplete: re-download the dataset, or rewrite it."
        )
    if not np.isin(present, np.array(wanted, np.int64)).all():
        table = table.filter(pc.is_in(table["episode_index"], pa.array(wanted, pa.int64())))
    episode, frame = table["episode_index"].to_numpy(), table["frame_index"].to_numpy()
    if sort:
        order = np.lexsort((frame, episode))
        if not np.array_equal(order, np.arange(len(order))):
            table = table.take(pa.array(order))
            episode, frame = episode[order], frame[order]
    step = np.diff(frame)
    bad = np.nonzero((episode[1:] == episode[:-1]) & (step != 1))[0]
    if bad.size:
        i = int(bad[0]) + 1
        what = f"frame_index {frame[i]} appears twice" if step[i - 1] == 0 else \
            f"frame_index jumps from {frame[i - 1]} to {frame[i]}"
        raise LeRobotFormatError(f"{path}: {what} in episode {episode[i]}; an episode's frames are numbered "
                                 "0, 1, 2, ...: re-record that episode, or leave it out with episodes=[...].")
    counts = dict(zip(*np.unique(episode, return_counts=True), strict=True))
    for e in eps:
        got, want = int(counts.get(int(e["episode_index"]), 0)), int(e["length"])
        if got != want:
            raise LeRobotFormatError(f"{[str(path)]}: episode {e['episode_index']} has {got} frames but the episode "
                                     f"index says {want}; the data and meta/episodes disagree: re-download or rewrite.")
    task = table["task_index"].to_numpy()
    outside = (task < 0) | (task >= n_tasks)
    if outside.any():
        i = int(np.argmax(outside))
        raise LeRobotFormatError(
            f"{path}: task_index {task[i]} at episode {episode[i]}, frame {frame[i]} is not in the task list "
            f"(meta/tasks holds {n_tasks} tasks, 0..{n_tasks - 1}); add the task to meta/tasks or re-record."
        )
    return table


def _column(table: pa.Table, name: str, feature: dict, row_files: np.ndarray) -> np.ndarray:
    """One column as ``[n, *shape]``, its shape and stored dtype checked against info.json and its floats finite."""
    arr, shape = table[name].combine_chunks(), tuple(feature["shape"])
    n, width = len(arr), int(np.prod(shape))
    per_row, nulls = None, arr.null_count
    while not nulls and (isinstance(arr.type, pa.ExtensionType) or pa.types.is_list(arr.type)
                         or pa.types.is_large_list(arr.type) or pa.types.is_fixed_size_list(arr.type)):
        arr = arr.storage if isinstance(arr.type, pa.ExtensionType) else arr
        if per_row is None and not pa.types.is_fixed_size_list(arr.type):
            lengths = pc.list_value_length(arr).to_numpy()
            per_row = None if lengths.size == 0 or (lengths == lengths[0]).all() else lengths
        arr = arr.flatten()
        nulls = arr.null_count
    if nulls:
        raise LeRobotFormatError(f"{sorted(set(row_files))}: column {name!r} has {nulls} nulls; "
                                 "fill or drop those frames.")
    values = arr.to_numpy(zero_copy_only=False)
    if per_row is not None or values.size != n * width:
        got = "a varying number of" if per_row is not None else (values.size // n if n else 0)
        raise LeRobotFormatError(
            f"{sorted(set(row_files))}: column {name!r} holds {got} values per frame but meta/info.json declares "
            f"shape {list(shape)}; correct the feature's shape in meta/info.json or rewrite the data."
        )
    if values.dtype != np.dtype(feature["dtype"]):
        raise LeRobotFormatError(
            f"{sorted(set(row_files))}: column {name!r} is stored as {values.dtype} but meta/info.json declares dtype "
            f"{feature['dtype']!r}; correct the feature's dtype in meta/info.json to {str(values.dtype)!r}, or "
            "rewrite the data."
        )
    values = values.reshape(n, *shape)
    if values.dtype.kind == "f" and not np.isfinite(values).all():
        rows = values.reshape(n, -1)
        bad = int(np.argmin(np.isfinite(rows).all(axis=1)))
        what = "NaN" if np.isnan(rows[bad]).any() else "inf"
        raise LeRobotFormatError(
            f"{row_files[bad]}: {what} in {name!r} at episode {table['episode_index'][bad].as_py()}, frame "
            f"{table['frame_index'][bad].as_py()}; drop that episode (episodes=[...]) or clean the data."
        )
    return values


def _frames_to_tensordict(table, row_files, columns, key_map, next_done_is) -> tuple[TensorDict, torch.Tensor]:
    """The stored layout (module docstring), and the row of each frame's successor."""
    n = len(table)
    episode = table["episode_index"].to_numpy()
    last = np.ones(n, bool)
    last[:-1] = episode[1:] != episode[:-1]
    successor = torch.arange(n) + 1
    successor[torch.from_numpy(last)] = torch.nonzero(torch.from_numpy(last)).squeeze(-1)
    td = TensorDict({}, batch_size=[n])
    ended = torch.zeros(n, 1, dtype=torch.bool)
    for name, feature in columns.items():
        if feature["dtype"] == "image":  # row references, added by _add_image_refs
            continue
        values = torch.from_numpy(np.require(_column(table, name, feature, row_files), requirements=["C", "W"]))
        if name in DEFAULT_COLUMNS:
            td.set(feature_to_key(name, key_map), values.reshape(n))
            continue
        if name == "next.done" and name not in key_map:
            ended = values.reshape(n, 1).bool()
            continue
        key = feature_to_key(name, key_map)
        td.set(key, values)
        if name == "observation" or name.startswith("observation."):
            td.set(("next", *(key if isinstance(key, tuple) else (key,))), values[successor])
    last_t = torch.from_numpy(last).reshape(n, 1)
    terminated = ended if next_done_is == "terminated" else torch.zeros_like(ended)
    truncated = (last_t | ended) & ~terminated
    td.set(("next", "terminated"), terminated)
    td.set(("next", "truncated"), truncated)
    td.set(("next", "done"), terminated | truncated)
    if ("next", "reward") not in td.keys(include_nested=True):
        td.set(("next", "reward"), torch.zeros(n, 1))
    for flag in ("done", "terminated", "truncated"):
        td.set(flag, torch.zeros(n, 1, dtype=torch.bool))
    return td, successor


def _add_video_refs(td: TensorDict, meta: LeRobotMeta, name: str, timestamp: np.ndarray, successor: torch.Tensor,
                    episodes: list[dict]) -> None:
    """Store (file, time) references of a video feature for the frames of ``episodes`` (in order) and successors."""
    info, root = meta.info, meta.root
    size = info.get("chunks_size", 1000)
    file_ids, offsets = {str(p): i for i, p in enumerate(meta.video_files)}, []
    for e in episodes:
        ep = int(e["episode_index"])
        if meta.version == V30:
            path = root / info["video_path"].format(video_key=name, chunk_index=e[f"videos/{name}/chunk_index"],
                                                    file_index=e[f"videos/{name}/file_index"])
            start = float(e[f"videos/{name}/from_timestamp"])
        else:
            path = root / info["video_path"].format(video_key=name, episode_chunk=ep // size,
                                                    chunk_index=ep // size, episode_index=ep)
            start = 0.0
        if not path.is_file():
            raise LeRobotFormatError(f"{path} not found (video {name!r} of episode {ep}): re-download the dataset, "
                                     "or load without video (video=False) or without that episode.")
        if str(path) not in file_ids:
            problem = _mp4_problem(path)
            if problem:
                raise LeRobotFormatError(f"{path}: {problem} (video {name!r}, episode {ep}); the file is truncated or "
                                         "corrupt: re-download the dataset or re-record it, or load without video "
                                         "(video=False) or without that episode.")
            file_ids[str(path)] = len(meta.video_files)
            meta.video_files.append(path)
        offsets.append((file_ids[str(path)], start, int(e["length"])))
    file = torch.cat([torch.full((length,), f, dtype=torch.int64) for f, _, length in offsets])
    start = torch.cat([torch.full((length,), s, dtype=torch.float64) for _, s, length in offsets])
    time = start + torch.from_numpy(timestamp.astype(np.float64))
    key = feature_to_key(name, meta.key_map)
    key = key if isinstance(key, tuple) else (key,)
    ref = TensorDict({"file": file, "time": time}, batch_size=[len(file)])
    td.set((VIDEO_REF, *key), ref)
    td.set(("next", VIDEO_REF, *key), ref[successor])


def _key_tuple(name: str, key_map: dict) -> tuple:
    key = feature_to_key(name, key_map)
    return key if isinstance(key, tuple) else (key,)


def _add_image_refs(td: TensorDict, table: pa.Table, row_files: np.ndarray, name: str, feature: dict, key_map: dict,
                    rows: torch.Tensor, successor: torch.Tensor) -> pa.Array:
    """Store the dataset rows ``rows`` of ``table``'s frames as references of an image feature (and their successors,
    ``successor`` indexing ``table``); returns the PNG bytes of the column.

    The PNG headers are checked here (signature, width, height: vectorised); the pixels when a batch decodes them.
    """
    hwc = image_hwc(feature["shape"])
    data, row, why = check_image_column(table[name], hwc)
    episode, frame = table["episode_index"].to_numpy(), table["frame_index"].to_numpy()
    if row is not None:
        raise LeRobotFormatError(f"{row_files[row]}: image {name!r} at episode {episode[row]}, frame {frame[row]} "
                                 f"{why}; the file is corrupt or not written by lerobot: re-download the dataset or "
                                 f"re-record that episode, or load without it (episodes=[...]) or without {name!r} "
                                 f"(exclude=[{name!r}]).")
    key = _key_tuple(name, key_map)
    td.set((IMAGE_REF, *key), rows)
    td.set(("next", IMAGE_REF, *key), rows[successor])
    return data


def _mp4_problem(path: Path) -> str | None:
    """What is wrong with an mp4's top-level boxes (one running past the end, no ``moov``), or None; reads headers only.

    Files of other containers are not checked here (decoding names their problems).
    """
    if path.suffix.lower() != ".mp4":
        return None
    size, offset, kinds = path.stat().st_size, 0, set()
    with path.open("rb") as fh:
        while offset < size:
            fh.seek(offset)
            header = fh.read(16)
            if len(header) < 8:
                return f"{size - offset} stray bytes at offset {offset}"
            box, kind = struct.unpack(">I4s", header[:8])
            if box == 1 and len(header) == 16:
                box = struct.unpack(">Q", header[8:])[0]
            elif box == 0:
                box = size - offset
            if box < 8 or not kind.isalnum():
                return f"no valid mp4 box at offset {offset}"
            if offset + box > size:
                return f"its {kind.decode(errors='replace')!r} box ends at byte {offset + box}, past the end ({size})"
            kinds.add(kind)
            offset += box
    return None if b"moov" in kinds else "no 'moov' box (the index of the frames)"
