"""Rewrite one benchmark's generated block of bench/RESULTS.md, leaving the rest of the file alone."""

from __future__ import annotations

import os


def write_block(path: str, *, begin: str, end: str, heading: str, command: str, report: str) -> None:
    """Replace the text between ``begin`` and ``end`` in ``path`` with ``command`` and ``report``; without the
    markers, put the block under ``heading`` (or append a new ``heading`` section). Notes around it are kept."""
    text = open(path).read() if os.path.exists(path) else "# Benchmark results\n"
    block = f"{begin}\nCommand: `{command.strip()}`\n\n{report}\n{end}"
    if begin in text and end in text:
        text = text[: text.index(begin)] + block + text[text.index(end) + len(end):]
    elif heading in text:
        at = text.index(heading) + len(heading)
        text = text[:at] + "\n\n" + block + text[at:]
    else:
        text = text.rstrip("\n") + f"\n\n{heading}\n\n{block}\n"
    with open(path, "w") as f:
        f.write(text)
