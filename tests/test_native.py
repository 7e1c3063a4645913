"""rlblocks._native: without a compiler or ninja the kernels' build says what is missing and what to use instead."""

import pytest

from rlblocks import _native


def test_build_without_a_toolchain_names_the_fix(monkeypatch):
    monkeypatch.setattr(_native, "native_available", lambda: False)
    with pytest.raises(RuntimeError, match=r"ninja.*pip install ninja.*build it with fused=False"):
        _native.build("rlblocks_test_missing", "int f() { return 1; }", ["f"], ["-O1"],
                      what="a bandit agent with fused=True", fallback="build it with fused=False otherwise")


def test_the_extension_name_follows_source_and_flags():
    # torch caches builds by name: a new source or new flags must get a new name, the same ones the same name
    names = [_native._extension_name("rlblocks_test_key", source, flags, [])
             for source, flags in [("a", ["-O1"]), ("a", ["-O2"]), ("b", ["-O1"]), ("a", ["-O1"])]]
    assert len(set(names[:3])) == 3 and names[0] == names[3]


def test_read_source_writes_in_each_local_header_once(tmp_path):
    # the kernels' text is self-contained (its hash covers the header); a second include of the same header adds
    # nothing, as its include guard would; <system> headers are left to the compiler
    cpp = tmp_path / "k.cpp"
    cpp.write_text('#include "splitmix64.h"\n#include <vector>\n#include "splitmix64.h"\nint f() { return 1; }\n')
    text = _native.read_source(cpp)
    header = (_native.HEADERS / "splitmix64.h").read_text()
    assert text == header + "\n#include <vector>\n\nint f() { return 1; }\n"
    assert text.count("static inline uint64_t mix64") == 1


def test_read_source_names_a_missing_header(tmp_path):
    cpp = tmp_path / "k.cpp"
    cpp.write_text('#include "nowhere.h"\n')
    with pytest.raises(FileNotFoundError, match=r"k\.cpp includes 'nowhere\.h', which is not in .*package data"):
        _native.read_source(cpp)


def test_every_kernel_source_is_shipped_as_package_data():
    # each LazyExtension reads a file beside its module: it must exist and match pyproject's package-data patterns
    import fnmatch
    import tomllib
    from pathlib import Path

    import rlblocks.envs.bandits.fused  # noqa: F401  (their kernels register in _native.EXTENSIONS)
    import rlblocks.modules.bandits.fused  # noqa: F401

    # the repository's pyproject (the tests live beside it; the installed package has none); the sources are looked
    # up beside the imported modules, so a non-editable install that did not ship them fails here
    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    data = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["package-data"]["*"]
    sources = [ext.source for ext in _native.EXTENSIONS]
    assert {s.name for s in sources} == {"pulls.cpp", "counts.cpp", "thompson.cpp"}
    for source in sources:
        assert source.is_file(), source
        assert any(fnmatch.fnmatch(source.name, pattern) for pattern in data), (source.name, data)
        assert _native.read_source(source)  # its headers resolve
    assert any(fnmatch.fnmatch("splitmix64.h", pattern) for pattern in data)
