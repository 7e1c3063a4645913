"""A LeRobotWriter process killed with SIGKILL at 20 random moments (fixed seed): afterwards the folder is either a
valid dataset of the completed episodes, or a marked unfinished write that ``resume=True`` + ``finalize()`` turns
into one; an interrupted overwrite leaves the old dataset byte-identical; video features included in half the runs."""

import hashlib
import multiprocessing
import os
import shutil
import signal
import time

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from rlblocks.imitation.lerobot import LeRobotWriter, load_lerobot
from rlblocks.imitation.lerobot.format import UNFINISHED_MARKER
from rlblocks.imitation.lerobot.write import TMP_TAG

N = 6  # episodes each child writes
BASE = 2  # episodes of the dataset an overwrite replaces or an append extends


def episode(i, pixels):
    T = 5 + i
    g = torch.Generator().manual_seed(i)
    obs = torch.randn(T + 1, 3, generator=g)
    td = TensorDict({"observation": obs[:-1], "action": torch.rand(T, 2, generator=g),
                     "next": {"observation": obs[1:], "reward": -torch.rand(T, 1, generator=g),
                              "terminated": torch.zeros(T, 1, dtype=torch.bool),
                              "done": torch.zeros(T, 1, dtype=torch.bool)}}, batch_size=[T])
    if pixels:
        ramp = torch.linspace(0, 1, 32).reshape(1, 1, 32, 1)
        td["pixels"] = ((ramp * 200 + torch.rand(T, 1, 1, 3, generator=g) * 50).expand(T, 32, 32, 3)).to(torch.uint8)
    return td


def write(root, indices, pixels, **kwargs):
    with LeRobotWriter(root, fps=10, **kwargs) as writer:
        for i in indices:
            writer.add_episode(episode(i, pixels), task=f"task {i % 3}")
    return root


def tree_hash(root, skip_tmp=False) -> dict:
    """Relative path -> sha256 of every file under root (folders: None); ``skip_tmp`` leaves out the writer's
    temporary files (a kill inside the first journal write leaves the marker's)."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
            for p in sorted(root.rglob("*")) if not (skip_tmp and TMP_TAG in p.name)}


def child(root, mode, pixels, side, fsync=True):
    torch.set_num_threads(1)
    ready(side).write_text("ready")  # imports done: the parent's clock for the kill starts here
    kwargs = {"overwrite": mode == "overwrite", "resume": mode == "append", "fsync": fsync}
    writer = LeRobotWriter(root, fps=10, **kwargs)
    for i in range(BASE, BASE + N):
        writer.add_episode(episode(i, pixels), task=f"task {i % 3}")
        with open(side, "a") as fh:
            fh.write(f"{i}\n")
    writer.finalize()
    with open(side, "a") as fh:
        fh.write("finalized\n")
    os._exit(0)


def ready(side):
    return side.with_name(side.name + ".ready")


def start_child(ctx, args):
    """Start ``child(*args)`` in a spawned process and return it once its imports are done (a spawned interpreter
    takes seconds to import torch; the kill moments are drawn over the writing, not the imports)."""
    proc = ctx.Process(target=child, args=args)
    proc.start()
    deadline = time.monotonic() + 120
    while not ready(args[3]).exists():
        assert proc.is_alive() and time.monotonic() < deadline, "the writer child did not start"
        time.sleep(0.01)
    return proc


def frames(root, episodes=None):
    td = load_lerobot(root, episodes=episodes)[:]
    return td.exclude("task", ("observation", "image"), ("next", "observation", "image")), td


def assert_holds(root, ref, count):
    """``root`` loads as the first ``count`` episodes of ``ref`` (frames, task strings, video frames)."""
    (got, full), (want, want_full) = frames(root), frames(ref, range(count))
    assert got.shape == want.shape and (got == want).all()
    assert full["task"].tolist() == want_full["task"].tolist()
    if ("observation", "image") in want_full.keys(True):
        torch.testing.assert_close(full["observation", "image"], want_full["observation", "image"], atol=0, rtol=0)


# spawn, not fork: forking this process after earlier tests started pyarrow's or collectors' threads could leave
# the child holding a lock no thread will release (the test hung in a full slow-suite run)
@pytest.mark.slow
def test_sigkill_at_random_moments(tmp_path):
    rng = np.random.default_rng(1234)
    ctx = multiprocessing.get_context("spawn")
    runs = [(mode, pixels) for pixels in (False, True) for mode in ("fresh", "overwrite", "append")]
    refs, bases, durations = {}, {}, {}
    for mode, pixels in runs:  # the references, and one child that is not killed (its duration sets the delays)
        key = (mode, pixels)
        first = [] if mode == "overwrite" else list(range(BASE)) if mode == "append" else []
        refs[key] = write(tmp_path / f"ref-{mode}-{pixels}", first + list(range(BASE, BASE + N)), pixels)
        bases[key] = write(tmp_path / f"base-{mode}-{pixels}", range(BASE), pixels)
        root, side = tmp_path / "timing" / f"{mode}-{pixels}", tmp_path / "timing" / f"{mode}-{pixels}.txt"
        root.parent.mkdir(exist_ok=True)
        if mode != "fresh":
            shutil.copytree(bases[key], root)
        proc = start_child(ctx, (root, mode, pixels, side))
        start = time.perf_counter()
        proc.join(120)
        durations[key] = time.perf_counter() - start
        assert proc.exitcode == 0 and side.read_text().split()[-1] == "finalized"
        assert_holds(root, refs[key], BASE * (mode == "append") + N)
    outcomes = []
    for run in range(20):
        mode, pixels = runs[run % len(runs)]
        key = (mode, pixels)
        root, side = tmp_path / f"run{run}" / "ds", tmp_path / f"run{run}" / "side.txt"
        root.parent.mkdir()
        if mode != "fresh":
            shutil.copytree(bases[key], root)
        before = tree_hash(root) if root.exists() else {}
        proc = start_child(ctx, (root, mode, pixels, side, run % 4 < 2))  # a kill needs no fsync
        time.sleep(rng.uniform(0, 1.2 * durations[key]))
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(60)
        lines = side.read_text().split() if side.exists() else []
        completed = len([x for x in lines if x != "finalized"])
        offset = BASE if mode == "append" else 0
        siblings = [p for p in root.parent.glob(".ds.rlblocks-tmp-*") if (p / UNFINISHED_MARKER).is_file()]
        if siblings:  # an interrupted overwrite, not swapped in yet: the old dataset is intact, byte for byte
            assert tree_hash(root) == before, run
        if siblings or (root / UNFINISHED_MARKER).is_file():
            writer = LeRobotWriter(root, fps=10, resume=True)
            committed = len(writer.episodes) - offset
            assert completed <= committed <= completed + 1, (run, completed, committed)  # +1: killed before the note
            if committed + offset:
                writer.finalize()
                assert not (root / UNFINISHED_MARKER).exists()
                assert_holds(root, refs[key], offset + committed)
            outcome = "resumed"
        elif not root.exists() or tree_hash(root, skip_tmp=True) == before:  # killed before the first commit
            assert completed == 0, run
            if mode == "overwrite":  # the old dataset, byte for byte (no temporary file in it either)
                assert tree_hash(root) == before, run
            if root.exists():  # a later write takes the folder as it was (the marker's tmp file is no obstacle)
                LeRobotWriter(root, fps=10, resume=True).add_episode(episode(0, pixels))
                assert not list(root.glob(f"*{TMP_TAG}*")), run
            outcome = "untouched"
        else:  # finalize ran to its end
            assert completed == N, run
            assert_holds(root, refs[key], offset + N)
            outcome = "finished"
        outcomes.append((mode, pixels, completed, outcome))
    kinds = {o[-1] for o in outcomes}
    assert "resumed" in kinds, outcomes  # the random moments reach mid-write states, not only the ends
