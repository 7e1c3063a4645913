"""Building rlblocks' small C++ CPU kernels on first use (``torch.utils.cpp_extension.load_inline``).

Each kernel module (``modules.thompson_kernel``, ``modules.count_kernels``, ``envs.bandit_kernels``) hands its
source and flags to ``build``. The extension's name is a hash of the source, the flags, torch's version and the
CPU's flags, so torch's extension cache (``TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``) builds
anew when any of them changes (``-march=native``) and otherwise loads the build of an earlier process in about a
second.
"""

from __future__ import annotations

import hashlib
import platform
import shutil

import torch

__all__ = ["SPLITMIX64", "LazyExtension", "arm_index_error", "build", "native_available", "random_keys"]

# The C++ head of the kernels that draw random numbers: the headers and SplitMix64's finaliser (Steele, Lea & Flood
# 2014, "Fast splittable pseudorandom number generators"); the j-th word of a stream is mix64(key + j * 0x9E37...).
SPLITMIX64 = r"""
#include <torch/extension.h>
#include <cmath>
#include <cstdint>
#include <vector>

static inline uint64_t mix64(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
  return z ^ (z >> 31);
}
"""

_built: dict[str, object] = {}


def random_keys(n: int, generator: torch.Generator | None = None, device=None) -> list[int]:
    """``n`` uniform 64-bit keys (as signed ints, for the kernels' ``int64_t`` arguments) from ``generator``."""
    return torch.randint(-(2**63), 2**63 - 1, (n,), dtype=torch.int64, generator=generator, device=device).tolist()


def native_available() -> bool:
    """Whether the kernels can be built here: Linux with a C++ compiler and ninja on the PATH."""
    return platform.system() == "Linux" and shutil.which("ninja") is not None and \
        (shutil.which("c++") is not None or shutil.which("g++") is not None)


def _cpu_signature() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu += next((ln for ln in f if ln.startswith("flags")), "")
    except OSError:
        pass
    return cpu


def _extension_name(name: str, source: str, flags, ldflags) -> str:
    key = hashlib.sha1("\0".join([source, *flags, *ldflags, torch.__version__, _cpu_signature()]).encode())
    return f"{name}_{key.hexdigest()[:12]}"


def build(name: str, source: str, functions: list[str], flags: list[str], ldflags: list[str] = (), *,
          what: str, fallback: str):
    """The compiled extension ``name`` (built or loaded once per process). ``what`` names the feature that needs
    it and ``fallback`` what to use instead, for the error raised when the kernels cannot be built here."""
    full = _extension_name(name, source, flags, ldflags)
    if full not in _built:
        if not native_available():
            raise RuntimeError(f"{what} builds a C++ kernel on first use and needs Linux, a C++ compiler and ninja "
                               f"(`pip install ninja`); {fallback}")
        from torch.utils.cpp_extension import load_inline

        _built[full] = load_inline(full, cpp_sources=source, functions=functions, extra_cflags=list(flags),
                                   extra_ldflags=list(ldflags), verbose=False)
    return _built[full]


class LazyExtension:
    """A kernel module's extension, built by :func:`build` at the first call and then held: ``ext()`` is the
    compiled module (the hot paths call it every step, so it must not rehash the source each time)."""

    def __init__(self, name: str, source: str, functions: list[str], flags: list[str], ldflags: list[str] = (), *,
                 what: str, fallback: str) -> None:
        self._args = (name, source, functions, flags, ldflags)
        self._what, self._fallback = what, fallback
        self._module = None

    def __call__(self):
        if self._module is None:
            self._module = build(*self._args, what=self._what, fallback=self._fallback)
        return self._module


def arm_index_error(action, row: int, num_arms: int, batch_shape) -> ValueError:
    """The kernels' error for an arm index outside ``[0, K)`` at flat instance ``row`` of ``action``."""
    return ValueError(f"action {int(action.reshape(-1)[row])} at instance {row} (flat index into batch_size "
                      f"{tuple(batch_shape)}) is not an arm index in [0, {num_arms})")
