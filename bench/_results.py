"""What the benchmarks share: rewriting one benchmark's generated block of bench/RESULTS.md (leaving the rest of the
file alone), the ``--device`` flag, and running one measurement in a fresh one-thread child process."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import torch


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
    tmp = f"{path}.tmp"  # renamed into place: an interrupted write leaves the old file whole
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def parse_device(ap: argparse.ArgumentParser, name: str) -> torch.device:
    """``--device`` as a torch.device; exits with an error that names the fix for an unknown name, or for CUDA on a
    machine without a CUDA device."""
    try:
        device = torch.device(name)
    except RuntimeError:
        ap.error(f"--device {name!r} is not a torch device; use cpu or cuda (cuda:0, ...)")
    if device.type not in ("cpu", "cuda"):
        ap.error(f"--device {name!r}: this benchmark runs on cpu or cuda only")
    if device.type == "cuda" and not torch.cuda.is_available():
        ap.error(f"--device {name}: no CUDA device here (torch.cuda.is_available() is False); run with --device cpu")
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        ap.error(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) here; pick a smaller index")
    return device


def child_result(result: dict) -> None:
    """In the child: hand ``result`` (JSON values) back to :func:`run_child`."""
    print("RESULT " + json.dumps(result), flush=True)


def run_child(script: str, spec: dict) -> dict:
    """Run ``script --child SPEC_JSON`` in a fresh Python (one BLAS / OpenMP thread, no progress bars) and return
    what it passed to :func:`child_result`; raises RuntimeError with the child's stderr tail when it fails."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TQDM_DISABLE="1")
    proc = subprocess.run([sys.executable, script, "--child", json.dumps(spec)], capture_output=True, text=True,
                          env=env)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        raise RuntimeError(f"run {spec} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def seeds_of(text: str, flag: str = "--seeds") -> list[int]:
    """``"0-9"`` or ``"0,3,5"`` -> the seeds; exits naming ``flag`` and the form it takes on anything else."""
    out = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            out += list(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        out = []
    if not out or min(out) < 0:
        raise SystemExit(f"{flag} takes seeds like 0-9 or 0,3,5; got {text!r}")
    return out
