"""LeRobotWriter's crash safety: overwrite keeps the old dataset until the new one is finished, every finished
episode is durable (resume continues a killed write to the dataset an uninterrupted write gives), appends check
fps and features, and bad episodes are refused before anything is written."""

import hashlib
import json
import multiprocessing
import os
import signal

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from tensordict import TensorDict

from rlblocks.imitation.lerobot import LeRobotWriter, load_lerobot
from rlblocks.imitation.lerobot.format import UNFINISHED_MARKER, UnfinishedWriteError
from rlblocks.imitation.lerobot.write import STAGING, written_episodes


def episode(T, *, seed, pixels=False):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(T + 1, 3, generator=g)
    td = TensorDict({"observation": obs[:-1], "action": torch.rand(T, 2, generator=g) * 2 - 1,
                     "next": {"observation": obs[1:], "reward": -torch.rand(T, 1, generator=g),
                              "terminated": torch.zeros(T, 1, dtype=torch.bool),
                              "done": torch.zeros(T, 1, dtype=torch.bool)}}, batch_size=[T])
    td["next", "done"][-1] = True
    if pixels:  # smooth images (h264 keeps them close), one brightness per frame
        ramp = torch.linspace(0, 1, 32).reshape(1, 1, 32, 1)
        td["pixels"] = ((ramp * 200 + torch.rand(T, 1, 1, 3, generator=g) * 50).expand(T, 32, 32, 3)).to(torch.uint8)
    return td


def tree_hash(root) -> dict:
    """Relative path -> sha256 of every file under root (and the folders, as None)."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        out[rel] = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
    return out


def write(root, episodes, **kwargs):
    with LeRobotWriter(root, fps=10, **kwargs) as writer:
        for i, ep in enumerate(episodes):
            writer.add_episode(ep, task=f"task {i % 2}")
    return root


def frames(root):
    return load_lerobot(root)[:]


def same_dataset(a, b, *, video=False):
    """Frames equal via load_lerobot; video frames equal via the decoder; and the same meta/ rows."""
    ta, tb = frames(a), frames(b)
    image = [("observation", "image"), ("next", "observation", "image"), "task"]
    assert (ta.exclude(*image) == tb.exclude(*image)).all()
    assert ta["task"].tolist() == tb["task"].tolist()
    if video:
        torch.testing.assert_close(ta["observation", "image"], tb["observation", "image"], atol=0, rtol=0)
    ia, ib = (json.loads((r / "meta" / "info.json").read_text()) for r in (a, b))
    assert ia == ib
    ea, eb = (pq.read_table(r / "meta/episodes/chunk-000/file-000.parquet").to_pylist() for r in (a, b))
    assert ea == eb
    assert json.loads((a / "meta/stats.json").read_text()) == json.loads((b / "meta/stats.json").read_text())


def test_overwrite_that_fails_in_the_first_episode_keeps_the_old_dataset(tmp_path):
    old = write(tmp_path / "ds", [episode(5, seed=0), episode(6, seed=1)])
    before = tree_hash(old)
    bad = episode(4, seed=2)
    bad["observation"][1, 0] = float("nan")
    with pytest.raises(ValueError, match="allow_nonfinite=True"):
        with LeRobotWriter(old, fps=10, overwrite=True) as writer:
            writer.add_episode(bad)  # the first episode fails
    assert tree_hash(old) == before
    with pytest.raises(ValueError, match="allow_nonfinite=True"):
        with LeRobotWriter(old, fps=10, overwrite=True) as writer:
            writer.add_episode(episode(4, seed=3))  # the first succeeds, then the loop fails
            writer.add_episode(bad)
    assert tree_hash(old) == before
    with pytest.raises(RuntimeError, match="killed"):  # an exception in the first episode itself
        with LeRobotWriter(old, fps=10, overwrite=True) as writer:
            raise RuntimeError("killed")
    assert tree_hash(old) == before
    # a finished overwrite replaces it, and leaves nothing beside it
    new = write(old, [episode(7, seed=4)], overwrite=True)
    assert frames(new)["episode"].unique().tolist() == [0] and len(frames(new)) == 7
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_interrupted_overwrite_resumes_and_then_swaps_in(tmp_path):
    old = write(tmp_path / "ds", [episode(5, seed=0)])
    before = tree_hash(old)
    writer = LeRobotWriter(old, fps=10, overwrite=True)
    writer.add_episode(episode(4, seed=1))  # then "killed": the writer is dropped without finalize
    del writer
    assert tree_hash(old) == before
    resumed = LeRobotWriter(old, fps=10, resume=True)  # continues the overwrite, not the old dataset
    assert resumed.episodes and len(resumed.episodes) == 1
    resumed.add_episode(episode(6, seed=2))
    resumed.finalize()
    assert frames(old)["episode"].tolist() == [0] * 4 + [1] * 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_overwrite_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    before = tree_hash(mine)
    with pytest.raises(FileExistsError, match="not a LeRobot dataset"):
        LeRobotWriter(mine, fps=10, overwrite=True)
    with pytest.raises(FileExistsError, match="resume=True has nothing to continue"):
        LeRobotWriter(mine, fps=10, resume=True)
    with pytest.raises(FileExistsError, match="resume=True.*overwrite=True"):
        LeRobotWriter(mine, fps=10)
    with pytest.raises(ValueError, match="exclude each other"):
        LeRobotWriter(tmp_path / "new", fps=10, overwrite=True, resume=True)
    assert tree_hash(mine) == before and not (tmp_path / "new").exists()


def _child(root, n, side, pixels):
    writer = LeRobotWriter(root, fps=10)
    for i in range(n):
        writer.add_episode(episode(5 + i, seed=i, pixels=pixels), task=f"task {i % 2}")
        with open(side, "a") as fh:
            fh.write(f"{i}\n")
    os.kill(os.getpid(), signal.SIGKILL)  # no finalize, no __exit__: as a kill -9 right after the k-th episode


# Python >= 3.12 warns that fork() in a process with threads may deadlock; the child only writes files
@pytest.mark.filterwarnings("ignore:.*fork.*:DeprecationWarning")
@pytest.mark.parametrize("pixels", [False, True])
def test_resume_after_sigkill_equals_an_uninterrupted_write(tmp_path, pixels):
    if pixels:
        pytest.importorskip("av")
    eps = [episode(5 + i, seed=i, pixels=pixels) for i in range(5)]
    ref = write(tmp_path / "ref", eps)
    root, side = tmp_path / "ds", tmp_path / "side.txt"
    proc = multiprocessing.get_context("fork").Process(target=_child, args=(root, 3, side, pixels))
    proc.start()
    proc.join(60)
    assert proc.exitcode == -signal.SIGKILL and side.read_text().split() == ["0", "1", "2"]
    assert (root / UNFINISHED_MARKER).is_file() and not (root / "meta").exists()
    assert written_episodes(root) == 3
    with pytest.raises(UnfinishedWriteError, match=r"resume it with LeRobotWriter\(.*fps=10, resume=True\)"):
        load_lerobot(root)  # the reader names the interrupted write and the exact call that resumes it
    writer = LeRobotWriter(root, fps=10, resume=True)
    assert [r["length"] for r in writer.episodes] == [5, 6, 7]  # exactly the first k episodes
    with writer:
        for i in (3, 4):
            writer.add_episode(eps[i], task=f"task {i % 2}")
    assert not (root / UNFINISHED_MARKER).exists() and not (root / STAGING).exists()
    same_dataset(root, ref, video=pixels)
    if pixels:  # one mp4 for the five episodes (the layout of an uninterrupted write)
        assert [p.name for p in (root / "videos").rglob("*.mp4")] == ["file-000.mp4"]


def test_resume_drops_what_the_journal_does_not_commit(tmp_path):
    eps = [episode(5 + i, seed=i) for i in range(3)]
    ref = write(tmp_path / "ref", eps)
    root = tmp_path / "ds"
    writer = LeRobotWriter(root, fps=10)
    writer.add_episode(eps[0], task="task 0")
    writer.add_episode(eps[1], task="task 1")
    del writer
    marker = root / UNFINISHED_MARKER
    text = marker.read_text()
    # a crash inside the second commit: a torn last line, and a staged file with no line
    marker.write_text(text[: text.rindex("\n", 0, len(text) - 1) + 1] + '{"episode": {"episode_ind')
    (root / STAGING / ".episode-000009.rlblocks-tmp-abcd.mp4").write_bytes(b"half")
    staged = root / STAGING / "data.arrows"
    size = staged.stat().st_size
    writer = LeRobotWriter(root, fps=10, resume=True)
    assert len(writer.episodes) == 1
    assert not list((root / STAGING).rglob("*.rlblocks-tmp-*"))
    assert 0 < staged.stat().st_size < size  # the uncommitted episode's frames are cut off
    writer.add_episode(eps[1], task="task 1")
    writer.add_episode(eps[2], task="task 0")
    writer.finalize()
    same_dataset(root, ref)


def test_append_to_a_finished_dataset_and_checks(tmp_path):
    eps = [episode(5 + i, seed=i) for i in range(4)]
    ref = write(tmp_path / "ref", eps)
    root = write(tmp_path / "ds", eps[:2])
    assert written_episodes(root) == 2
    before = tree_hash(root)
    with pytest.raises(ValueError, match="pass fps=10"):
        LeRobotWriter(root, fps=20, resume=True)
    writer = LeRobotWriter(root, fps=10, resume=True)
    wrong = eps[2].clone()
    wrong["action"] = wrong["action"][:, :1]
    with pytest.raises(ValueError, match=r"'action' is float32 \[1\] but the dataset stores float32 \[2\]"):
        writer.add_episode(wrong)
    assert tree_hash(root) == before  # nothing written
    assert writer.finalize() == root and tree_hash(root) == before  # nothing added, nothing changed
    with LeRobotWriter(root, fps=10, resume=True) as writer:
        writer.add_episode(eps[2], task="task 0")
        writer.add_episode(eps[3], task="task 1")
    same_dataset(root, ref)


def test_later_episode_must_match_the_first(tmp_path):
    root = tmp_path / "ds"
    writer = LeRobotWriter(root, fps=10)
    writer.add_episode(episode(5, seed=0))
    before = tree_hash(root)
    cases = {
        "shape": (lambda td: td.set("observation", td["observation"][:, :2]), r"'observation.state' is float32 \[2\]"),
        "dtype": (lambda td: td.set("action", td["action"].double()), r"'action' is float64 \[2\]"),
        "keys": (lambda td: td.set(("next", "success"), torch.ones(5, 1, dtype=torch.bool)), "has the keys"),
        "missing": (lambda td: td.exclude("action"), "has the keys"),
    }
    for name, (edit, match) in cases.items():
        td = episode(5, seed=1)
        td = edit(td) if name == "missing" else (edit(td), td)[1]
        with pytest.raises(ValueError, match=match):
            writer.add_episode(td)
        assert tree_hash(root) == before, name
    writer.add_episode(episode(6, seed=2))
    writer.finalize()
    assert frames(root)["episode"].tolist() == [0] * 5 + [1] * 6


def test_nonfinite_refused_unless_allowed(tmp_path):
    bad = episode(5, seed=0)
    bad["next", "reward"][3] = float("inf")
    root = tmp_path / "ds"
    writer = LeRobotWriter(root, fps=10)
    with pytest.raises(ValueError, match=r"inf in 'next.reward' at frame 3 of episode 0.*allow_nonfinite=True"):
        writer.add_episode(bad)
    assert not root.exists()
    writer = LeRobotWriter(root, fps=10, allow_nonfinite=True)
    writer.add_episode(bad)
    writer.finalize()
    reward = pq.read_table(root / "data/chunk-000/file-000.parquet")["next.reward"].to_numpy()
    assert np.isinf(reward[3]) and np.isfinite(np.delete(reward, 3)).all()


def test_add_episode_after_finalize_raises(tmp_path):
    root = write(tmp_path / "ds", [episode(5, seed=0)])
    before = tree_hash(root)
    writer = LeRobotWriter(root / ".." / "ds2", fps=10)
    writer.add_episode(episode(5, seed=0))
    writer.finalize()
    with pytest.raises(RuntimeError, match=r"resume=True"):
        writer.add_episode(episode(5, seed=1))
    assert frames(tmp_path / "ds2")["episode"].unique().tolist() == [0]
    assert tree_hash(root) == before


def test_exception_in_the_with_block_finalizes_the_finished_episodes(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(KeyboardInterrupt):
        with LeRobotWriter(root, fps=10) as writer:
            writer.add_episode(episode(5, seed=0))
            writer.add_episode(episode(6, seed=1))
            raise KeyboardInterrupt
    assert not (root / UNFINISHED_MARKER).exists()
    assert frames(root)["episode"].tolist() == [0] * 5 + [1] * 6


def test_record_recipe_resumes_an_interrupted_recording(tmp_path, monkeypatch):
    pytest.importorskip("gymnasium_robotics")
    from rlblocks.recipes import record

    root, args = tmp_path / "reach", ["--noise", "0.1", "--out-dir", str(tmp_path)]
    add = LeRobotWriter.add_episode

    def killed_after_two(self, episode, task=None):
        if len(self.episodes) == 2:
            raise KeyboardInterrupt  # as a kill -9 here: with __exit__ a no-op below, nothing runs after it
        return add(self, episode, task)

    monkeypatch.setattr(LeRobotWriter, "add_episode", killed_after_two)
    monkeypatch.setattr(LeRobotWriter, "__exit__", lambda self, *exc: None)
    with pytest.raises(KeyboardInterrupt):
        record.main(["--episodes", "4", "--dataset", str(root), *args])
    monkeypatch.undo()
    assert (root / UNFINISHED_MARKER).is_file() and written_episodes(root) == 2
    before = tree_hash(root)
    with pytest.raises(SystemExit, match="--resume true.*--overwrite true"):
        record.main(["--episodes", "3", "--dataset", str(root), *args])
    assert tree_hash(root) == before
    summary = record.main(["--episodes", "3", "--resume", "true", "--dataset", str(root), *args])
    assert summary["episodes"] == 3 and not (root / UNFINISHED_MARKER).exists()
    td = load_lerobot(root)[:]
    assert td["episode"].unique().tolist() == [0, 1, 2] and len(td) == 150
    ref = tmp_path / "ref"  # the two episodes written before the kill are those of an uninterrupted recording
    record.main(["--episodes", "2", "--dataset", str(ref), *args])
    assert (load_lerobot(ref)[:].exclude("task") == td[:100].exclude("task")).all()
    assert not torch.equal(td["action"][:50], td["action"][100:])  # the resumed episode is a new one
    summary = record.main(["--episodes", "3", "--resume", "true", "--dataset", str(root), *args])
    assert summary["episodes"] == 3  # already complete: nothing recorded


@pytest.mark.parametrize(("flag", "value", "message"), [("--episodes", "0", "--episodes must be > 0; got 0"),
                                                         ("--noise", "-0.5", "--noise must be >= 0; got -0.5"),
                                                         ("--frames-per-batch", "0", "--frames-per-batch must be > 0")])
def test_record_recipe_checks_its_numeric_flags(tmp_path, flag, value, message):
    from rlblocks.recipes import record

    with pytest.raises(SystemExit, match=message):
        record.main([flag, value, "--dataset", str(tmp_path / "d"), "--out-dir", str(tmp_path)])
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("name", ["reach", "pusht_video"])
def test_append_to_a_dataset_lerobot_wrote(copy_of, name):
    if name == "pusht_video":
        pytest.importorskip("av")
    root = copy_of(name)
    old = load_lerobot(root)[:]
    fps = load_lerobot(root).meta.fps
    first = old[old["episode"] == 0]
    with LeRobotWriter(root, fps=fps, resume=True) as writer:
        writer.add_episode(first)  # its own "task" strings
    new = load_lerobot(root)[:]
    n, T = len(old), len(first)
    image = [("observation", "image"), ("next", "observation", "image")]
    assert new["episode"].unique().tolist() == list(range(int(old["episode"].max()) + 2)) and len(new) == n + T
    assert (new[:n].exclude("task") == old.exclude("task")).all()  # the old frames, video ones included, unchanged
    again = new[n:].exclude("task", "episode", "dataset_index", *image)
    assert (again == first.exclude("task", "episode", "dataset_index", *image)).all()
    assert new["task"].tolist() == old["task"].tolist() + first["task"].tolist()
    if name == "pusht_video":  # re-encoded at crf 30: close, frame by frame
        assert (new["observation", "image"][n:] - first["observation", "image"]).abs().mean() < 0.02


def test_file_rollover_survives_a_crash(tmp_path):
    """Small files (several data and video files): a write killed after 3 episodes and resumed (the sizes come from
    the journal) equals an uninterrupted one, and its video frames equal those of a one-file write."""
    pytest.importorskip("av")
    eps = [episode(6 + i, seed=i, pixels=True) for i in range(5)]
    sizes = {"data_files_size_in_mb": 0.0006, "video_files_size_in_mb": 0.0005, "chunks_size": 2}
    ref = write(tmp_path / "ref", eps, **sizes)
    files = [p.relative_to(ref).as_posix() for p in sorted(ref.rglob("file-*.*")) if "meta" not in p.parts]
    assert sum("videos" in f for f in files) >= 3 and sum(f.startswith("data") for f in files) >= 3
    assert any("chunk-001" in f for f in files)
    root = tmp_path / "ds"
    writer = LeRobotWriter(root, fps=10, **sizes)
    for i in range(3):
        writer.add_episode(eps[i], task=f"task {i % 2}")
    del writer  # killed
    with LeRobotWriter(root, fps=10, resume=True) as writer:
        for i in (3, 4):
            writer.add_episode(eps[i], task=f"task {i % 2}")
    same_dataset(root, ref, video=True)
    one = write(tmp_path / "one", eps)
    torch.testing.assert_close(frames(root)["observation", "image"], frames(one)["observation", "image"], atol=0,
                               rtol=0)
    with pytest.raises(ValueError, match="leave it out"):
        LeRobotWriter(root, fps=10, resume=True, chunks_size=1000)


def test_a_write_killed_before_its_marker_leaves_nothing_that_blocks(tmp_path):
    """Killed while writing the first journal: only the marker's temporary file is there (in root, or in the
    overwrite's sibling); a new write treats root as empty and removes it, an overwrite removes the sibling."""
    root = tmp_path / "ds"
    root.mkdir()
    (root / "..rlblocks-unfinished.rlblocks-tmp-0123abcd.json").write_text('{"jour')
    write(root, [episode(5, seed=0)])
    assert sorted(p.name for p in root.iterdir()) == ["data", "meta"]
    sibling = tmp_path / ".ds.rlblocks-tmp-89abcdef"
    sibling.mkdir()
    (sibling / "..rlblocks-unfinished.rlblocks-tmp-0123abcd.json").write_text('{"jour')
    mine = tmp_path / ".ds.rlblocks-tmp-notes"  # the same pattern, but a folder with other files: not touched
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    write(root, [episode(6, seed=1)], overwrite=True)
    assert not sibling.exists() and (mine / "notes.txt").read_text() == "keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ds.rlblocks-tmp-notes", "ds"]
    assert len(frames(root)) == 6
