"""Visit counts that stay shared across processes: the table behind the count bonuses of :mod:`.bonuses`.

Counts live in an int64 buffer. ``share_memory()`` moves them to a file-backed shared mapping (``/dev/shm``) whose
*path* is what gets pickled, so the counts stay shared even through ``cloudpickle`` (which TorchRL's
``MultiSyncCollector`` uses to ship env factories to its workers, and which copies ``share_memory_()`` tensors
by value); increments then take an ``flock`` so that concurrent workers never lose a visit.
"""

from __future__ import annotations

import os
import tempfile
import weakref

import torch
from torch import Tensor, nn

__all__ = ["CountTable"]


class CountTable(nn.Module):
    """An int64 ``counts`` buffer that :meth:`share_memory` maps onto a shared file (see the module doc)."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        super().__init__()
        self.register_buffer("counts", torch.zeros(shape, dtype=torch.long))
        self._shared_path: str | None = None
        self._lock_fd: tuple[int, int] | None = None  # (pid, fd), opened lazily in each process

    def share_memory(self) -> CountTable:
        """Put the counts in shared memory that survives any pickling (CPU only); returns ``self``."""
        if self._shared_path is not None:
            return self
        if self.counts.device.type != "cpu":
            raise RuntimeError("shared counts live in CPU memory; call share_memory() before moving to a GPU")
        folder = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()
        fd, path = tempfile.mkstemp(prefix="rlblocks-counts-", suffix=".bin", dir=folder)
        with os.fdopen(fd, "wb") as f:
            f.write(self.counts.contiguous().numpy().tobytes())
        self._map(path)
        weakref.finalize(self, _unlink, path)  # only the creating process removes the file
        return self

    def _map(self, path: str) -> None:
        shape = self.counts.shape
        mapped = torch.from_file(path, shared=True, size=max(self.counts.numel(), 1), dtype=torch.long)
        self.counts = mapped[: self.counts.numel()].view(shape)
        self._shared_path = path

    @property
    def is_shared_counts(self) -> bool:
        return self._shared_path is not None

    def _increment(self, flat: Tensor) -> None:
        flat = flat.to(self.counts.device)
        ones = torch.ones_like(flat)
        if self._shared_path is None:
            self.counts.view(-1).index_add_(0, flat, ones)
            return
        import fcntl

        if self._lock_fd is None or self._lock_fd[0] != os.getpid():
            self._lock_fd = (os.getpid(), os.open(self._shared_path, os.O_RDONLY))
        fcntl.flock(self._lock_fd[1], fcntl.LOCK_EX)
        try:
            self.counts.view(-1).index_add_(0, flat, ones)
        finally:
            fcntl.flock(self._lock_fd[1], fcntl.LOCK_UN)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_lock_fd"] = None
        if self._shared_path is not None:  # pickle the path, not the data: the copy maps the same memory
            state["_buffers"] = {**state["_buffers"], "counts": torch.empty(self.counts.shape, dtype=torch.long)}
        return state

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        if self._shared_path is not None:
            self._map(self._shared_path)

    def reset_counts(self) -> None:
        self.counts.zero_()


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
