"""A memory-mapped cache of a dataset's frames: a TorchRL ``LazyMemmapStorage`` dump, built once, reused until the
files it was built from change.

A cache entry is a folder holding what ``LazyMemmapStorage.dumps`` writes (``storage_metadata.json`` and a
tensordict memmap: ``meta.json`` and one raw ``.memmap`` file per tensor) plus :data:`MANIFEST` (what it was built
from). It is written under a temporary name and renamed into place, so a reader sees a complete entry or none, and a
killed build leaves only a ``*.tmp-*`` folder. It is rebuilt when the fingerprint of its inputs (every input file's
path, size and mtime, and the load options) differs from the manifest's.

Rows are written with ``os.pwrite`` rather than through the mapping, so building keeps the written pages in the page
cache and out of the builder's resident memory; sampling maps only the pages it reads.

Byte strings of varying length by row (the PNG files of image features) go to ``blobs/<i>.bin`` back to back, with
each row's ``start`` and ``length`` (and any other per-row integers given with them) in a tensordict memmap under
``blobs/index``; :class:`ByteColumn` reads them. Everything in an entry pickles as file names
(``MemoryMappedTensor`` does; :class:`ByteColumn` too), so worker processes map the same pages instead of copying.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage

#: The manifest file of a cache entry; bump :data:`CACHE_LAYOUT` when what a cache stores changes.
MANIFEST = "rlblocks-cache.json"
CACHE_LAYOUT = 1
#: The folder of an entry holding its byte columns (see :class:`ByteColumn`).
BLOBS = "blobs"


def default_cache_dir() -> Path:
    """``$RLBLOCKS_CACHE`` if set, else ``$XDG_CACHE_HOME/rlblocks`` (``~/.cache/rlblocks``)."""
    if os.environ.get("RLBLOCKS_CACHE"):
        return Path(os.environ["RLBLOCKS_CACHE"]).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME", "~/.cache")).expanduser() / "rlblocks"


def file_states(root: Path, paths: Iterable[Path]) -> list[list]:
    """``[relative path, size, mtime_ns]`` of each file, sorted: what a cache built from them depends on.

    A missing file gets ``None`` for both (so a cache is never taken for it; the build then names what is missing).
    """
    out = []
    for path in sorted(set(paths)):
        try:
            st = path.stat()
            out.append([path.relative_to(root).as_posix(), st.st_size, st.st_mtime_ns])
        except FileNotFoundError:
            out.append([path.relative_to(root).as_posix(), None, None])
    return out


def fingerprint(**parts) -> str:
    """A sha256 of the JSON of ``parts`` (sorted keys)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def entry_dir(cache_dir: Path, root: Path, options: dict) -> Path:
    """Where the cache of ``root`` loaded with ``options`` lives: ``<cache_dir>/<root name>-<hash>/<options hash>``."""
    where = hashlib.sha256(str(root.resolve()).encode()).hexdigest()[:12]
    return Path(cache_dir) / f"{root.resolve().name}-{where}" / fingerprint(layout=CACHE_LAYOUT, **options)[:16]


def read_manifest(entry: Path) -> dict | None:
    """The manifest of a complete cache entry, or None (absent, unreadable, or not one)."""
    try:
        manifest = json.loads((entry / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return manifest if isinstance(manifest, dict) and manifest.get("layout") == CACHE_LAYOUT else None


class MappedStorage(LazyMemmapStorage):
    """A ``LazyMemmapStorage`` of a cache entry whose reads index plain tensors over copy-on-write maps of its files.

    Indexing a TensorDict of ``MemoryMappedTensor`` s costs ~25 us a leaf in Python (``storage[i]`` of a 20-leaf frame:
    ~0.5 ms); plain ``torch.Tensor`` s over the same files index in ~4 us a leaf. Samples hold the same values (plain
    tensors, as an in-memory storage gives them), and the files are mapped privately: an in-place edit of a sample
    (``rb[i]`` is a view) stays in this process and never reaches the cache on disk. The maps are made in each process
    when the entry is opened (:func:`open_storage`; so a buffer keeps reading the files it opened after a rebuild
    replaced them) and, in a process that unpickled the storage, on its first read; they are never pickled: the storage
    still pickles as the entry's file names.
    """

    def map_private(self) -> TensorDictBase:
        """The copy-on-write views of the stored frames (made now if absent, or if the storage was replaced)."""
        plain = self.__dict__.get("_plain")
        if plain is None or plain[0] is not self._storage:
            # no device, as an in-memory storage's frames have none: samples then equal the in-memory buffer's to the
            # TensorDict's device too, and setting a transform's non-tensor output (the task strings) skips the
            # per-element move to "cpu" (0.3 ms a 32-frame slice, the memmap path's only extra cost over memory's)
            plain = (self._storage, self._storage.apply(private_map).clear_device_())
            self.__dict__["_plain"] = plain
        return plain[1]

    def get(self, index):
        if not self.initialized or len(self) != self.max_size:
            return super().get(index)
        return self.map_private()[index]

    def __getstate__(self):
        state = super().__getstate__()
        state.pop("_plain", None)
        return state


def private_map(tensor: torch.Tensor) -> torch.Tensor:
    """A plain tensor over a copy-on-write map of a ``MemoryMappedTensor``'s file (writes stay in this process).

    A tensor that is not the whole of its file (or has no file, or no bytes) is returned as a plain view of itself.
    """
    filename = getattr(tensor, "filename", None)
    nbytes = tensor.numel() * tensor.element_size()
    if filename is None or not nbytes or not tensor.is_contiguous() or os.path.getsize(filename) != nbytes:
        return tensor.as_subclass(torch.Tensor)
    raw = torch.from_numpy(np.memmap(filename, np.uint8, mode="c", shape=(nbytes,)))
    return raw.view(tensor.dtype).reshape(tensor.shape)


def open_storage(entry: Path) -> tuple[MappedStorage, TensorDictBase]:
    """The cached frames as a :class:`MappedStorage` (nothing copied: it maps the entry's files) and as a TensorDict."""
    n = json.loads((entry / "storage_metadata.json").read_text())["len"]
    storage = MappedStorage(n, scratch_dir=entry, existsok=True, auto_cleanup=False)
    storage.loads(entry)
    storage.map_private()
    return storage, TensorDict.load_memmap(entry)


class ByteColumn:
    """Byte strings by row from a cache entry, memory-mapped: ``column[row] -> bytes``.

    ``index`` holds each row's ``start`` and ``length`` in the file (and any other per-row integers stored with them)
    as ``MemoryMappedTensor``s. Pickles as the file's path and those tensors' file names; the file is mapped on the
    first read in each process.
    """

    def __init__(self, path: Path, index: TensorDictBase):
        self.path, self.index = Path(path), index
        self._data: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, row: int) -> bytes:
        if self._data is None:
            size = self.path.stat().st_size
            self._data = np.memmap(self.path, np.uint8, mode="r") if size else np.zeros(0, np.uint8)
        start = int(self.index["start"][row])
        return self._data[start:start + int(self.index["length"][row])].tobytes()

    def __getstate__(self) -> dict:
        return {"path": self.path, "index": self.index}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"], state["index"])


def open_blobs(entry: Path) -> dict[str, ByteColumn]:
    """The byte columns of a cache entry by name (none: an empty dict)."""
    names = (read_manifest(entry) or {}).get("blobs", [])
    if not names:
        return {}
    index = TensorDict.load_memmap(entry / BLOBS / "index")
    return {name: ByteColumn(entry / BLOBS / f"{i}.bin", index.get(str(i))) for i, name in enumerate(names)}


def build(entry: Path, n: int, chunks: Iterable[tuple], manifest: dict,
          on_built: Callable[[TensorDictBase], dict] | None = None) -> None:
    """Write ``n`` rows from ``chunks`` (rows covering 0..n-1 once) as a cache at ``entry``.

    Each chunk is ``(rows, frames)`` or ``(rows, frames, blobs)``: ``blobs`` maps a name to ``{"bytes": a pyarrow
    binary array, **per-row int64 arrays}`` aligned with ``rows`` (every chunk the same names), stored as
    :class:`ByteColumn` s (:func:`open_blobs`). The entry is built under ``<entry>.tmp-<id>`` and renamed into place; a
    stale entry at ``entry`` is replaced (moved aside, then removed). On any error the temporary folder is removed and
    nothing at ``entry`` changes. ``on_built(frames)`` may add fields to the manifest from the finished frames.
    """
    entry.parent.mkdir(parents=True, exist_ok=True)
    tmp = entry.with_name(f"{entry.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        frames, written, names, blob_state = None, 0, [], {}
        for rows, chunk, *more in chunks:
            blobs = more[0] if more else {}
            if frames is None:
                frames = chunk[:1].expand(n).memmap_like(prefix=tmp)
                names = list(blobs)
            if sorted(blobs) != sorted(names):
                raise TypeError(f"chunk byte columns {sorted(blobs)} differ from the first chunk's {sorted(names)}.")
            _write_rows(frames, rows, chunk)
            if names:
                _write_blobs(tmp / BLOBS, n, rows, [blobs[name] for name in names], blob_state)
            written += len(chunk)
        if frames is None or written != n:
            raise RuntimeError(f"building {entry}: the chunks held {written} rows, not {n}.")
        (tmp / "storage_metadata.json").write_text(json.dumps({"metadata": {}, "is_pytree": False, "len": n}))
        extra = on_built(frames) if on_built is not None else {}
        (tmp / MANIFEST).write_text(json.dumps({**manifest, **extra, "blobs": names, "layout": CACHE_LAYOUT},
                                               indent=1))
        del frames, blob_state
        _swap_in(tmp, entry)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _write_blobs(folder: Path, n: int, rows, blobs: list[dict], state: dict) -> None:
    """Append each blob's bytes to ``<folder>/<i>.bin`` and write the rows' start, length and integers to the index."""
    parts = {}
    for i, blob in enumerate(blobs):
        data = blob["bytes"]
        data = data.combine_chunks() if isinstance(data, pa.ChunkedArray) else data
        if not (pa.types.is_binary(data.type) or pa.types.is_large_binary(data.type)) or data.null_count:
            raise TypeError(f"byte column {i} is {data.type} with {data.null_count} nulls, not binary without nulls.")
        wide = np.int64 if pa.types.is_large_binary(data.type) else np.int32
        offsets = np.frombuffer(data.buffers()[1], wide)[data.offset:data.offset + len(data) + 1].astype(np.int64)
        path = folder / f"{i}.bin"
        at = state.get(i, 0)
        if len(data) and offsets[-1] > offsets[0]:
            folder.mkdir(exist_ok=True)
            with open(path, "ab") as fh:
                fh.write(memoryview(data.buffers()[2])[offsets[0]:offsets[-1]])
        elif not path.exists():
            folder.mkdir(exist_ok=True)
            path.touch()
        state[i] = at + int(offsets[-1] - offsets[0]) if len(data) else at
        parts[str(i)] = {"start": torch.from_numpy(at + offsets[:-1] - offsets[0]),
                         "length": torch.from_numpy(np.diff(offsets)),
                         **{k: torch.from_numpy(np.array(v, dtype=np.int64)) for k, v in blob.items() if k != "bytes"}}
    part = TensorDict(parts, batch_size=[len(rows) if not isinstance(rows, slice) else rows.stop - rows.start])
    if "index" not in state:
        state["index"] = part[:1].expand(n).memmap_like(prefix=folder / "index")
    _write_rows(state["index"], rows, part)


def _write_rows(frames: TensorDictBase, rows, chunk: TensorDictBase) -> None:
    """``frames[rows] = chunk`` with ``os.pwrite`` into each leaf's file (contiguous runs of rows at once)."""
    if isinstance(rows, slice):
        runs = [(rows.start, 0, rows.stop - rows.start)]
    else:
        rows = torch.as_tensor(rows, dtype=torch.int64)
        breaks = torch.nonzero(rows[1:] != rows[:-1] + 1).squeeze(-1) + 1
        bounds = [0, *breaks.tolist(), len(rows)]
        runs = [(int(rows[a]), a, b - a) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    for key, target in frames.items(include_nested=True, leaves_only=True):
        values = chunk.get(key).contiguous()
        if values.dtype != target.dtype or values.shape[1:] != target.shape[1:]:
            raise TypeError(f"chunk entry {key!r} is {values.dtype}{list(values.shape[1:])}, the cache holds "
                            f"{target.dtype}{list(target.shape[1:])}: every chunk must share the first one's layout.")
        raw = values.view(torch.uint8).reshape(len(values), -1).numpy() if values.numel() else None
        width = target[0].numel() * target.element_size()
        fd = os.open(target.filename, os.O_WRONLY)
        try:
            for dest, src, count in runs:
                if raw is not None:
                    os.pwrite(fd, raw[src:src + count], dest * width)  # a C-contiguous view: no copy
        finally:
            os.close(fd)


def _swap_in(tmp: Path, entry: Path) -> None:
    """Rename the finished ``tmp`` to ``entry``; a stale ``entry`` is moved aside and removed; a concurrent builder's
    equal entry wins (ours is removed)."""
    try:
        os.rename(tmp, entry)
        return
    except OSError:
        if not entry.exists():
            raise
    stale = entry.with_name(f"{entry.name}.stale-{uuid.uuid4().hex[:8]}")
    os.rename(entry, stale)
    try:
        os.rename(tmp, entry)
    except OSError:
        if not entry.exists():
            os.rename(stale, entry)
            raise
        shutil.rmtree(tmp, ignore_errors=True)
    shutil.rmtree(stale, ignore_errors=True)
