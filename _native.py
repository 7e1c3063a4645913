"""Building rlblocks' small C++ CPU kernels on first use (``torch.utils.cpp_extension.load_inline``).

The kernels are real ``.cpp`` files shipped beside the Python that calls them (``envs/bandits/pulls.cpp``,
``modules/bandits/counts.cpp``, ``modules/bandits/thompson.cpp``); each caller holds a ``LazyExtension`` that reads
its file (with the ``#include "..."`` headers of this folder, e.g. ``splitmix64.h``, written in) and hands the text
and flags to ``build``. The extension's name is a hash of that text, the flags, torch's version and the CPU's flags,
so torch's extension cache (``TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``) builds anew when any of
them changes (``-march=native``) and otherwise loads the build of an earlier process in about a second.

A kernel that needs nothing of torch's C++ API (it reads and writes raw arrays) is a plain shared library instead
(``planning/lqr_doubling.cpp``): :class:`SharedLibrary` compiles it with the system's C++ compiler, without torch's
headers (~4 s of CPU instead of ~35 s for a torch extension), into ``RLBLOCKS_NATIVE_DIR`` (default
``~/.cache/rlblocks/native``) under a name hashed the same way, and loads it with ``ctypes``.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

__all__ = ["EXTENSIONS", "HEADERS", "LazyExtension", "SharedLibrary", "arm_index_error", "build", "compiler",
           "native_available", "random_keys", "read_source"]

HEADERS = Path(__file__).parent  # where the kernels' shared headers (``splitmix64.h``) live
_LOCAL_INCLUDE = re.compile(r'^#include "([^"]+)"[ \t]*$', re.MULTILINE)

_built: dict[str, object] = {}
EXTENSIONS: list[LazyExtension] = []  # every LazyExtension made (one per kernel file), in the order of their imports


def random_keys(n: int, generator: torch.Generator | None = None, device=None) -> list[int]:
    """``n`` uniform 64-bit keys (as signed ints, for the kernels' ``int64_t`` arguments) from ``generator``."""
    return torch.randint(-(2**63), 2**63 - 1, (n,), dtype=torch.int64, generator=generator, device=device).tolist()


def native_available() -> bool:
    """Whether the kernels can be built here: Linux with a C++ compiler and ninja on the PATH."""
    return platform.system() == "Linux" and shutil.which("ninja") is not None and \
        (shutil.which("c++") is not None or shutil.which("g++") is not None)


def compiler() -> str | None:
    """The C++ compiler a :class:`SharedLibrary` uses (``$CXX``, else ``c++`` or ``g++`` on the PATH), or None."""
    for name in (os.environ.get("CXX"), "c++", "g++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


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


def read_source(path: str | Path) -> str:
    """The C++ source at ``path`` with each ``#include "name"`` line replaced by the file ``name`` of ``HEADERS``
    (once each, as ``#pragma once`` would): one self-contained text for ``build``, so its hash covers the headers."""
    seen: set[str] = set()

    def expand(match: re.Match) -> str:
        name = match.group(1)
        if name in seen:
            return ""
        seen.add(name)
        header = HEADERS / name
        if not header.is_file():
            raise FileNotFoundError(f"{path} includes {name!r}, which is not in {HEADERS}: ship it as package data")
        return _LOCAL_INCLUDE.sub(expand, header.read_text())

    return _LOCAL_INCLUDE.sub(expand, Path(path).read_text())


class LazyExtension:
    """A kernel's extension, built from its ``.cpp`` file by :func:`build` at the first call and then held:
    ``ext()`` is the compiled module (the hot paths call it every step, so it must not reread or rehash the source
    each time). ``functions`` are the C++ functions bound to Python."""

    def __init__(self, name: str, source: str | Path, functions: list[str], flags: list[str],
                 ldflags: list[str] = (), *, what: str, fallback: str) -> None:
        self.name, self.source, self.functions = name, Path(source), list(functions)
        self.flags, self.ldflags = list(flags), list(ldflags)
        self.what, self.fallback = what, fallback
        self.module = None
        EXTENSIONS.append(self)

    def __call__(self):
        if self.module is None:
            self.module = build(self.name, read_source(self.source), self.functions, self.flags, self.ldflags,
                                what=self.what, fallback=self.fallback)
        return self.module


def arm_index_error(action, row: int, num_arms: int, batch_shape) -> ValueError:
    """The kernels' error for an arm index outside ``[0, K)`` at flat instance ``row`` of ``action``."""
    return ValueError(f"action {int(action.reshape(-1)[row])} at instance {row} (flat index into batch_size "
                      f"{tuple(batch_shape)}) is not an arm index in [0, {num_arms})")


class SharedLibrary:
    """A plain C++ kernel (``extern "C"`` functions over raw arrays, no torch headers), compiled at the first call
    and then held: ``lib()`` is the ``ctypes.CDLL``. The build goes to a temporary name in the cache folder and is
    renamed into place, so concurrent processes and an interrupted build never leave a half-written library; a later
    process loads the cached one. ``signatures`` declare the C functions' ctypes argument and return types, once.
    ``what`` and ``fallback`` name the feature and its alternative in the error raised when no compiler is found or
    the build fails."""

    def __init__(self, name: str, source: str | Path, flags: list[str], *, what: str, fallback: str,
                 signatures: dict[str, tuple[list, object]] | None = None) -> None:
        self.name, self.source, self.flags = name, Path(source), list(flags)
        self.what, self.fallback = what, fallback
        self.signatures = dict(signatures or {})  # function name -> (ctypes argtypes, restype), set once at load
        self.lib = None

    @staticmethod
    def cache_dir() -> Path:
        if os.environ.get("RLBLOCKS_NATIVE_DIR"):
            return Path(os.environ["RLBLOCKS_NATIVE_DIR"])
        return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rlblocks" / "native"

    def __call__(self) -> ctypes.CDLL:
        if self.lib is None:
            lib = ctypes.CDLL(str(self.build()))
            for fname, (argtypes, restype) in self.signatures.items():
                fn = getattr(lib, fname)
                fn.argtypes, fn.restype = argtypes, restype
            self.lib = lib
        return self.lib

    def build(self) -> Path:
        """The library's path, compiled now unless the cache holds it."""
        cxx = compiler()
        if cxx is None or platform.system() != "Linux":
            raise RuntimeError(f"{self.what} compiles a C++ kernel on first use and needs Linux and a C++ compiler "
                               f"(c++ or g++ on the PATH, or $CXX); {self.fallback}")
        source = read_source(self.source)
        key = hashlib.sha1("\0".join([source, *self.flags, cxx, _cpu_signature()]).encode()).hexdigest()[:12]
        folder = self.cache_dir()
        path = folder / f"{self.name}_{key}.so"
        if path.is_file():
            return path
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder, prefix=f".{self.name}-") as tmp:
            src, out = Path(tmp) / f"{self.name}.cpp", Path(tmp) / f"{self.name}.so"
            src.write_text(source)
            proc = subprocess.run([cxx, *self.flags, "-shared", "-fPIC", "-o", str(out), str(src)],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"{self.what}: compiling {self.source.name} failed ({cxx}, exit "
                                   f"{proc.returncode}):\n{proc.stderr[-2000:]}\n{self.fallback}")
            os.replace(out, path)
        return path
