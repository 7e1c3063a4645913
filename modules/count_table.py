"""Visit counts that stay shared across processes: the table behind the count bonuses of :mod:`.bonuses`.

Counts live in an int64 buffer. ``share_memory()`` moves them to a file-backed shared mapping (``/dev/shm``) whose
*path* is what gets pickled, so the counts stay shared through plain pickle, ``cloudpickle`` (which TorchRL's
``MultiSyncCollector`` uses to ship env factories to its workers, and which copies ``share_memory_()`` tensors by
value) and the arguments of ``spawn``/``forkserver`` processes; increments take an ``flock`` so that concurrent
workers never lose a visit.

Lifetime of the file: the process that called ``share_memory()`` owns it. It is removed when that table and all its
copies in the owner's process are garbage collected, at the owner's normal exit, and, when the owner is killed
(SIGTERM, SIGKILL), by a multiprocessing resource tracker once the owner and the processes forked from it are gone.
Copies in other processes never remove it. A copy already attached keeps counting after the name is removed (it
holds the memory open); making a new copy then raises :class:`FileNotFoundError` rather than starting from zero.
"""

from __future__ import annotations

import copy
import os
import tempfile
import threading
import weakref
from multiprocessing import resource_tracker

import torch
from torch import Tensor, nn

try:
    import fcntl
except ImportError:  # not POSIX: tables work, sharing them does not
    fcntl = None

__all__ = ["CountTable"]

_SHM_DIR = "/dev/shm"
_TRACKER_TYPE = "shared_memory"  # the resource tracker cleans this type with shm_unlink(name), i.e. /dev/shm/<name>
_open_files: weakref.WeakValueDictionary[str, _SharedFile] = weakref.WeakValueDictionary()  # this process's holds
_trackers: dict[int, resource_tracker.ResourceTracker] = {}  # one tracker process per owning process (by pid)
_trackers_lock = threading.Lock()


class CountTable(nn.Module):
    """An int64 ``counts`` buffer that :meth:`share_memory` maps onto a shared file (see the module doc)."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        super().__init__()
        self.register_buffer("counts", torch.zeros(shape, dtype=torch.long))
        self._shared: _SharedFile | None = None

    def share_memory(self) -> CountTable:
        """Put the counts in shared memory that survives any pickling (CPU only); returns ``self``."""
        if self._shared is not None:
            return self
        if self.counts.device.type != "cpu":
            raise RuntimeError("shared counts live in CPU memory; call share_memory() before moving to a GPU")
        if fcntl is None:
            raise RuntimeError("sharing counts needs POSIX file locks (fcntl); keep the table unshared here")
        self._use(_SharedFile.create(self.counts))
        return self

    def _use(self, shared: _SharedFile) -> None:
        self._shared = shared
        self.counts = shared.flat.view(shared.shape)

    @property
    def is_shared_counts(self) -> bool:
        return self._shared is not None

    @property
    def shared_file(self) -> str | None:
        """The path of the shared counts file (None before :meth:`share_memory`)."""
        return None if self._shared is None else self._shared.path

    def increment(self, flat: Tensor) -> None:
        """Add one visit at each index of ``flat`` of ``counts.view(-1)`` (repeats add up; locked when shared)."""
        flat = flat.to(self.counts.device)
        ones = torch.ones_like(flat)
        shared = self._shared
        if shared is None:
            self.counts.view(-1).index_add_(0, flat, ones)
            return
        if shared.pid != os.getpid():  # inherited through fork: lock with a descriptor of this process's own
            shared = self._shared = shared.for_this_process()
        with shared.lock:
            fcntl.flock(shared.fd, fcntl.LOCK_EX)
            try:
                self.counts.view(-1).index_add_(0, flat, ones)
            finally:
                fcntl.flock(shared.fd, fcntl.LOCK_UN)

    def reset_counts(self) -> None:
        shared = self._shared
        if shared is None:
            self.counts.zero_()
            return
        if shared.pid != os.getpid():
            shared = self._shared = shared.for_this_process()
        with shared.lock:
            fcntl.flock(shared.fd, fcntl.LOCK_EX)
            try:
                self.counts.zero_()
            finally:
                fcntl.flock(shared.fd, fcntl.LOCK_UN)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        shared = state["_shared"]
        state["_shared"] = None
        if shared is not None:  # pickle the path, not the data (and no tensor: see _SharedFile): copies map it
            if not os.path.exists(shared.path):
                raise FileNotFoundError(_missing_message(shared.path))
            state["_buffers"] = {**state["_buffers"], "counts": None}  # keeps the buffer's place in state_dict
            state["_shared_file"] = (shared.path, tuple(self.counts.shape))
        return state

    def __setstate__(self, state: dict) -> None:
        state = dict(state)
        shared_file = state.pop("_shared_file", None)
        super().__setstate__(state)
        if shared_file is not None:
            path, shape = shared_file
            self._use(_SharedFile.attach(path, shape))

    def __deepcopy__(self, memo: dict) -> CountTable:
        # Decision: a deep copy is an independent table with the same counts (shared again, in a new file that this
        # process owns, if the original is shared). deepcopy promises independence, and nn.Module users rely on it
        # for snapshots and frozen evaluation copies: a "copy" that kept counting into the original would be wrong
        # silently. Sharing goes through pickling; TorchRL's own Transform.clone() is shallow (it keeps this module).
        new = type(self).__new__(type(self))
        memo[id(self)] = new
        for key, value in self.__dict__.items():
            new.__dict__[key] = None if key == "_shared" else copy.deepcopy(value, memo)
        if self._shared is not None:
            new.share_memory()
        return new

    def _apply(self, fn, recurse: bool = True):
        if self._shared is not None:  # .to(device) would silently leave the shared memory
            moved = fn(self.counts)
            if moved.device != self.counts.device or moved.data_ptr() != self.counts.data_ptr():
                raise RuntimeError(f"these counts are shared through {self._shared.path} and stay in CPU memory; "
                                   "keep this table on the CPU (inputs on any device are moved to it), or move an "
                                   "unshared copy: build a new table and load_state_dict(table.state_dict())")
        return super()._apply(fn, recurse)


class _SharedFile:
    """This process's hold on one shared counts file: an open descriptor (for ``flock``; it also keeps the memory
    once the name is gone), a thread lock (``flock`` does not exclude threads that share a descriptor) and the
    mapping. Copies in one process share one hold, so the owner's file stays while any of them lives.

    Pickled tables carry no tensor for the counts: a ``spawn`` pickler would share a temporary tensor by file
    descriptor, and that descriptor is closed before the child receives it ("unable to resize file").
    """

    def __init__(self, path: str, fd: int, flat: Tensor, shape: tuple[int, ...], *, owner: bool,
                 tracked: bool = False) -> None:
        self.path, self.fd, self.flat, self.shape, self.pid = path, fd, flat, shape, os.getpid()
        self.lock = threading.Lock()
        weakref.finalize(self, _release, path, fd, self.pid, owner and tracked, owner)

    @classmethod
    def create(cls, counts: Tensor) -> _SharedFile:
        """A new file holding ``counts``, owned by this process (removed by a tracker if the process is killed)."""
        folder = _SHM_DIR if os.path.isdir(_SHM_DIR) else tempfile.gettempdir()
        fd, path = tempfile.mkstemp(prefix="rlblocks-counts-", suffix=".bin", dir=folder)
        tracked = False
        try:
            if folder == _SHM_DIR:  # registered before anything else can fail or be killed
                _tracker().register(_tracker_name(path), _TRACKER_TYPE)
                tracked = True
            os.ftruncate(fd, 8 * max(counts.numel(), 1))
            flat = _map(fd, path, counts.numel())
            flat.copy_(counts.reshape(-1))
            shared = cls(path, fd, flat, tuple(counts.shape), owner=True, tracked=tracked)
        except BaseException:
            _release(path, fd, os.getpid(), tracked, True)
            raise
        _open_files[path] = shared
        return shared

    @classmethod
    def attach(cls, path: str, shape: tuple[int, ...]) -> _SharedFile:
        """This process's hold on the existing file ``path``; never creates it."""
        shared = _open_files.get(path)
        if shared is not None and shared.pid == os.getpid():
            return shared
        try:
            fd = os.open(path, os.O_RDWR)
        except FileNotFoundError:
            raise FileNotFoundError(_missing_message(path)) from None
        try:
            numel = 1
            for n in shape:
                numel *= n
            size, expected = os.fstat(fd).st_size, 8 * max(numel, 1)
            if size != expected:
                raise ValueError(f"the shared counts file {path} holds {size} bytes but a table of shape "
                                 f"{tuple(shape)} needs {expected}: it is not this table's file; share the table "
                                 "again (share_memory() on a fresh table) and pickle that")
            shared = cls(path, fd, _map(fd, path, numel), tuple(shape), owner=False)
        except BaseException:
            os.close(fd)
            raise
        _open_files[path] = shared
        return shared

    def for_this_process(self) -> _SharedFile:
        """The hold of a process forked from the one that made ``self`` (its own descriptor, the same memory)."""
        shared = _open_files.get(self.path)
        if shared is not None and shared.pid == os.getpid():
            return shared
        proc = f"/proc/self/fd/{self.fd}"  # the inherited descriptor's file, even if its name was removed
        fd = os.open(proc if os.path.exists(proc) else self.path, os.O_RDWR)
        shared = type(self)(self.path, fd, self.flat, self.shape, owner=False)
        _open_files[self.path] = shared
        return shared


def _map(fd: int, path: str, numel: int) -> Tensor:
    proc = f"/proc/self/fd/{fd}"  # maps exactly the file opened (no race with a removal of the name)
    source = proc if os.path.exists(proc) else path
    return torch.from_file(source, shared=True, size=max(numel, 1), dtype=torch.long)[:numel]


def _tracker() -> resource_tracker.ResourceTracker:
    """This process's own resource tracker. Not the global one: that is shared with every ``spawn`` child and the
    parent, so a killed owner's file would wait for the whole process tree to end."""
    with _trackers_lock:
        pid = os.getpid()
        if pid not in _trackers:
            _trackers[pid] = resource_tracker.ResourceTracker()
        return _trackers[pid]


def _tracker_name(path: str) -> str:
    return "/" + os.path.basename(path)


def _missing_message(path: str) -> str:
    return (f"the shared counts file {path} is missing: the process that called share_memory() on this table has "
            f"exited or dropped the table, or {os.path.dirname(path)} was cleaned. Keep the owning table alive while "
            "copies are made, or save its state_dict() and load it into a new table")


def _release(path: str, fd: int, pid: int, tracked: bool, owner: bool) -> None:
    if os.getpid() != pid:  # a forked copy of another process's hold: not this process's to release
        return
    os.close(fd)
    if not owner:
        return
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    if tracked:
        try:
            _tracker().unregister(_tracker_name(path), _TRACKER_TYPE)
        except Exception:  # a garbage collection inside a tracker call (gh-109629): the tracker finds the name gone
            pass
