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
