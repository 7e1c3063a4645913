"""Exact resume: ppo-pendulum killed (SIGKILL) right after a checkpoint and resumed with --resume true ends with the
same CSV logs and the same final checkpoint as an uninterrupted run with the same seed."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from rlblocks.recipes.ppo import main

FRAMES = 64 * 60
ARGS = ["--total-frames", str(FRAMES), "--frames-per-batch", "64", "--minibatch-size", "32", "--epochs", "1",
        "--hidden", "16", "--eval-episodes", "0", "--checkpoint-every", "10", "--seed", "3"]


def _csv(out: Path) -> dict:
    """Every CSV log of the run without the wall-clock timings (``time/*``: they differ between any two runs)."""
    import csv
    import io

    logs = {}
    for p in sorted(out.rglob("*.csv")):
        rel = p.relative_to(out)
        if "time" in rel.parts[:-1]:  # TorchRL's per-scalar files of time/collect, time/update, time/sync
            continue
        rows = list(csv.reader(io.StringIO(p.read_text())))
        if p.name == "metrics.csv":  # its time/* columns
            keep = [i for i, name in enumerate(rows[0]) if not name.startswith("time/")]
            rows = [[r[i] for i in keep] for r in rows]
        logs[str(rel)] = rows
    return logs


def _assert_same_state(a, b, path=""):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _assert_same_state(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_state(x, y, f"{path}[{i}]")
    elif hasattr(a, "shape") and hasattr(a, "dtype"):  # numpy RNG state
        assert (a == b).all(), path
    else:
        assert a == b, path


@pytest.mark.slow
def test_sigkill_then_resume_equals_an_uninterrupted_run(tmp_path):
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    main([*ARGS, "--out-dir", str(reference)], prog="ppo-pendulum")

    code = (f"from rlblocks.recipes.ppo import main; main({[*ARGS, '--out-dir', str(killed)]!r}, "
            f"prog='ppo-pendulum')")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            cwd=tmp_path)
    ckpt, log = killed / "checkpoint.pt", killed / "ppo" / "scalars" / "loss_objective.csv"

    def rows() -> int:
        return len(log.read_text().splitlines()) if log.exists() else 0

    try:  # kill it once the first checkpoint (batch 10) is written and a batch past it is logged
        deadline = time.monotonic() + 120
        while not (ckpt.exists() and rows() > 10) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.001)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL  # killed, not finished
    frames_at_kill = torch.load(ckpt, weights_only=False)["frames"]
    assert 0 < frames_at_kill < FRAMES and rows() > frames_at_kill // 64  # rows past the checkpoint to drop

    summary = main([*ARGS, "--out-dir", str(killed), "--resume", "true"], prog="ppo-pendulum")
    assert summary["frames"] == FRAMES
    assert _csv(killed) == _csv(reference) and len(_csv(reference)) >= 3
    rows = _csv(reference)["ppo/scalars/loss_objective.csv"]
    assert len(rows) == FRAMES // 64 and rows[-1][0] == str(FRAMES)  # one row per batch, no duplicate
    _assert_same_state(torch.load(ckpt, weights_only=False),
                       torch.load(reference / "checkpoint.pt", weights_only=False))
