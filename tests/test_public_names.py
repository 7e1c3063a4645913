"""The public surface is what the README promises: every name a subpackage exports is named in the README's
component tables, and no object is exported under two names (no aliases)."""

import importlib
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
PACKAGES = ["envs", "planning", "modules", "losses", "collectors", "imitation"]


def table_code() -> str:
    """The code spans (between backticks) of the README's table rows."""
    rows = [line for line in README.read_text().splitlines() if line.startswith("| ")]
    return "\n".join(span for row in rows for span in re.findall(r"`([^`]+)`", row))


@pytest.mark.parametrize("package", PACKAGES)
def test_every_export_is_named_in_the_readme_tables(package):
    module = importlib.import_module(f"rlblocks.{package}")
    code = table_code()
    missing = [n for n in module.__all__ if not re.search(r"\b" + re.escape(n) + r"\b", code)]
    assert not missing, f"rlblocks.{package} exports names the README does not list: {missing}"


def test_no_object_is_exported_under_two_names():
    names: dict[int, set[str]] = {}
    for package in PACKAGES:
        module = importlib.import_module(f"rlblocks.{package}")
        for n in module.__all__:
            obj = getattr(module, n)
            if isinstance(obj, (str, int, float, tuple)):  # constants may share a value
                continue
            names.setdefault(id(obj), set()).add(n)
    aliases = [sorted(v) for v in names.values() if len(v) > 1]
    assert not aliases, f"exported under several names: {aliases}"
