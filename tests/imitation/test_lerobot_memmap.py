"""load_lerobot(storage="memmap"): equal to the in-memory storage frame for frame, a cache rebuilt exactly when its
input files change, the reader's strict checks on this path too, and bounded resident memory at 10^6 x 50 floats."""

import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from torchrl.data import LazyMemmapStorage

from rlblocks.imitation.lerobot import LeRobotFormatError, load_lerobot
from rlblocks.imitation.lerobot import read as lerobot_read
from rlblocks.imitation.lerobot.memmap import MANIFEST

DATA_FILE = "data/chunk-000/file-000.parquet"
VIDEO_FILE = "videos/observation.image/chunk-000/file-000.mp4"


def _snapshot(root) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _assert_same_frames(a, b):
    ta, tb = a[:], b[:]
    keys = set(ta.keys(include_nested=True, leaves_only=True))
    assert keys == set(tb.keys(include_nested=True, leaves_only=True))
    for key in keys:
        va, vb = ta.get(key), tb.get(key)
        if isinstance(va, torch.Tensor):
            assert va.dtype == vb.dtype and torch.equal(va, vb), key
        else:
            assert list(va) == list(vb), key


def _entries(cache) -> list[Path]:
    """Every folder two levels under the cache root (the entries, and any temporary or stale folder)."""
    return sorted(p for d in Path(cache).iterdir() for p in d.iterdir())


@pytest.mark.parametrize(("name", "kwargs"), [
    ("reach", {}),
    ("reach", {"episodes": [2, 5, 17], "key_map": {"observation.state": "observation"}}),
    ("reach", {"next_done_is": "truncated", "exclude": ["next.success"]}),
    ("pusht_video", {}),  # video references included
    ("pusht_video", {"video": False}),
])
def test_memmap_equals_memory(tmp_path, lr, name, kwargs):
    root = lr.data / name
    before = _snapshot(root)
    mem = load_lerobot(root, progress=False, **kwargs)
    mm = load_lerobot(root, storage="memmap", cache_dir=tmp_path, progress=False, **kwargs)
    assert isinstance(mm.storage, LazyMemmapStorage) and mm.meta.cache_built
    assert mm.meta.cache.parent.parent == tmp_path and (mm.meta.cache / MANIFEST).is_file()
    _assert_same_frames(mem, mm)
    assert mm.meta.video_files == mem.meta.video_files and mm.meta.episodes == mem.meta.episodes
    assert _snapshot(root) == before  # nothing written into the dataset folder


@pytest.mark.parametrize("name", ["reach", "pusht_video"])
def test_pieces_cut_inside_episodes(tmp_path, lr, monkeypatch, name):
    monkeypatch.setattr(lerobot_read, "PIECE_ROWS", 64)  # episodes of 50 (reach) or 40 (pusht) frames span batches
    mem = load_lerobot(lr.data / name, progress=False)
    _assert_same_frames(mem, load_lerobot(lr.data / name, storage="memmap", cache_dir=tmp_path, progress=False))


def test_unordered_file_read_whole(tmp_path, copy_of, lr):
    root = copy_of("reach")
    table = pq.read_table(root / DATA_FILE)
    pq.write_table(table.take(np.random.default_rng(0).permutation(len(table))), root / DATA_FILE)
    mm = load_lerobot(root, storage="memmap", cache_dir=tmp_path / "cache", progress=False)
    _assert_same_frames(load_lerobot(lr.data / "reach", progress=False), mm)


def test_v21_layout_on_the_memmap_path(tmp_path, reach, lr):
    """A v2.1 copy (one parquet per episode, jsonl metadata): memmap equals memory, windows included."""
    root = tmp_path / "reach_v21"
    (root / "meta").mkdir(parents=True)
    info = json.loads((reach / "meta" / "info.json").read_text())
    info.update(codebase_version="v2.1", data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")
    (root / "meta" / "info.json").write_text(json.dumps(info))
    table = lr.frames_table(reach)
    with open(root / "meta" / "episodes.jsonl", "w") as eps:
        for row in lr.episode_rows(reach):
            path = root / "data" / "chunk-000" / f"episode_{row['episode_index']:06d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table.slice(row["dataset_from_index"], row["length"]), path)
            eps.write(json.dumps({"episode_index": row["episode_index"], "length": row["length"]}) + "\n")
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "reach the red target"}) + "\n")
    windows = {"action": [-0.04, 0.0, 0.04]}
    mm = load_lerobot(root, storage="memmap", cache_dir=tmp_path / "cache", delta_timestamps=windows, progress=False)
    assert mm.meta.version == "v2.1" and mm.meta.cache_built
    _assert_same_frames(load_lerobot(reach, delta_timestamps=windows, progress=False), mm)


def test_memmap_samples_equal_memory(tmp_path, reach):
    windows = {"observation.state": [-0.08, -0.04, 0.0], "action": [0.0, 0.04, 0.08]}
    mem = load_lerobot(reach, batch_size=32, slice_len=8, delta_timestamps=windows, progress=False)
    mm = load_lerobot(reach, batch_size=32, slice_len=8, delta_timestamps=windows, storage="memmap",
                      cache_dir=tmp_path, progress=False)
    for seed in range(3):
        torch.manual_seed(seed)
        a = mem.sample()
        torch.manual_seed(seed)
        b = mm.sample()
        for key in a.keys(include_nested=True, leaves_only=True):
            if isinstance(a.get(key), torch.Tensor):
                assert torch.equal(a.get(key), b.get(key)), key
    assert b["observation", "state"].shape == (32, 3, 13) and b["action_is_pad"].shape == (32, 3)


def test_single_frames_equal_memory_and_never_write_the_cache(tmp_path, reach):
    """rb[i] from the memmap path (plain copy-on-write views) equals the in-memory rb[i]; an in-place edit of a sample
    stays in this process: the cache files on disk, and a buffer that maps them afresh, keep the stored values."""
    mem = load_lerobot(reach, progress=False)
    mm = load_lerobot(reach, storage="memmap", cache_dir=tmp_path, progress=False)
    for i in (0, 49, 50, 517, len(mem) - 1):
        a, b = mem[i], mm[i]
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in a.keys(include_nested=True, leaves_only=True):
            if isinstance(a.get(key), torch.Tensor):
                assert a.get(key).dtype == b.get(key).dtype and torch.equal(a.get(key), b.get(key)), (i, key)
        assert type(b["action"]) is torch.Tensor  # a plain tensor, as the in-memory storage gives
        assert b.device == a.device and mm[i:i + 2].device == mem[i:i + 2].device  # no device, as in memory
    files = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in mm.meta.cache.rglob("*.memmap")}
    want = mem[3]["action"].clone()
    mm[3]["action"].add_(100.0)  # rb[i] is a view of the storage
    mm[3:5]["observation", "state"].mul_(0.0)
    assert {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in mm.meta.cache.rglob("*.memmap")} == files
    fresh = load_lerobot(reach, storage="memmap", cache_dir=tmp_path, progress=False)
    assert not fresh.meta.cache_built
    assert torch.equal(fresh[3]["action"], want)
    assert torch.equal(fresh[3:5]["observation", "state"], mem[3:5]["observation", "state"])


def test_cache_reused_until_a_file_changes(tmp_path, copy_of, lr):
    root, cache = copy_of("reach"), tmp_path / "cache"
    first = load_lerobot(root, storage="memmap", cache_dir=cache, progress=False)
    entry = first.meta.cache
    stamp = {p: p.stat().st_mtime_ns for p in entry.rglob("*.memmap")}
    again = load_lerobot(root, storage="memmap", cache_dir=cache, progress=False)
    assert first.meta.cache_built and not again.meta.cache_built and again.meta.cache == entry
    assert {p: p.stat().st_mtime_ns for p in entry.rglob("*.memmap")} == stamp  # not rewritten
    # a changed data file (new values, same size) rebuilds the cache, which then holds the new values
    table = pq.read_table(root / DATA_FILE)
    reward = pa.array(np.asarray(table["next.reward"].to_pylist(), np.float32) + 1.0)
    pq.write_table(table.set_column(table.schema.get_field_index("next.reward"), "next.reward", reward),
                   root / DATA_FILE)
    changed = load_lerobot(root, storage="memmap", cache_dir=cache, progress=False)
    assert changed.meta.cache_built and changed.meta.cache == entry
    np.testing.assert_array_equal(changed[:]["next", "reward"].numpy()[:, 0], reward.to_numpy())
    _assert_same_frames(load_lerobot(root, progress=False), changed)
    # only the new mtime of an unchanged file also rebuilds; other options get an entry of their own
    os.utime(root / "meta" / "info.json")
    assert load_lerobot(root, storage="memmap", cache_dir=cache, progress=False).meta.cache_built
    other = load_lerobot(root, storage="memmap", cache_dir=cache, episodes=[0, 1], progress=False)
    assert other.meta.cache_built and other.meta.cache != entry and len(other) == 100
    assert not load_lerobot(root, storage="memmap", cache_dir=cache, progress=False).meta.cache_built
    assert [p.name for p in _entries(cache)] == sorted([entry.name, other.meta.cache.name])  # no tmp/stale left
    # the frames of a buffer loaded before a rebuild stay readable (the old files are unlinked, not overwritten)
    assert torch.equal(first[:]["next", "reward"][:, 0] + 1.0, changed[:]["next", "reward"][:, 0])


def test_progress_bars(tmp_path, reach, monkeypatch):
    bars = []

    def fake_tqdm(items, **kwargs):
        bars.append(kwargs)
        return items

    monkeypatch.setattr(lerobot_read, "tqdm", fake_tqdm)
    load_lerobot(reach, storage="memmap", cache_dir=tmp_path)
    load_lerobot(reach, storage="memmap", cache_dir=tmp_path)  # reused: nothing to read, no bar
    load_lerobot(reach, progress=False)
    assert [(b["desc"], b["disable"]) for b in bars] == [("building memmap cache of reach", False),
                                                         ("reading reach", True)]
    assert bars[0]["unit"] == "file" and bars[0]["delay"] == 1.0  # shown once a load takes over a second


def test_default_cache_dir_from_env(tmp_path, reach, monkeypatch):
    monkeypatch.setenv("RLBLOCKS_CACHE", str(tmp_path / "c"))
    rb = load_lerobot(reach, storage="memmap", progress=False)
    assert rb.meta.cache.is_relative_to(tmp_path / "c")


def _damage_nan(root):
    table = pq.read_table(root / DATA_FILE)
    values = np.asarray(table["action"].to_pylist(), np.float32)
    values[999, 3] = np.nan
    column = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float32()), 4)
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action", column), root / DATA_FILE)


def _damage_frame_index(root):
    table = pq.read_table(root / DATA_FILE)
    frame = np.asarray(table["frame_index"].to_pylist())
    frame[105] = 4
    pq.write_table(table.set_column(table.schema.get_field_index("frame_index"), "frame_index", pa.array(frame)),
                   root / DATA_FILE)


def _damage_dtype(root):
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["action"]["dtype"] = "float64"
    (root / "meta" / "info.json").write_text(json.dumps(info))


def _damage_missing_file(root):
    (root / DATA_FILE).unlink()


@pytest.mark.parametrize(("damage", "pattern"), [
    (_damage_nan, r"file-000\.parquet: NaN in 'action' at episode 19, frame 49; drop that episode"),
    (_damage_frame_index, r"file-000\.parquet: frame_index 4 appears twice in episode 2"),
    (_damage_dtype, r"column 'action' is stored as float32 but meta/info\.json declares dtype 'float64'"),
    (_damage_missing_file, r"file-000\.parquet not found \(frames of episodes \[0, 1, "),
])
@pytest.mark.parametrize("piece_rows", [1 << 16, 64])
def test_strict_checks_on_the_memmap_path(tmp_path, copy_of, monkeypatch, damage, pattern, piece_rows):
    monkeypatch.setattr(lerobot_read, "PIECE_ROWS", piece_rows)
    root = copy_of("reach")
    cache = tmp_path / "cache"
    built = load_lerobot(root, storage="memmap", cache_dir=cache, progress=False).meta.cache
    damage(root)
    before = _snapshot(root)
    for storage in ("memory", "memmap", "memmap"):  # the stale cache is never served instead of the error
        with pytest.raises(LeRobotFormatError, match=pattern):
            load_lerobot(root, storage=storage, cache_dir=cache, progress=False)
    assert _snapshot(root) == before
    assert _entries(cache) == [built]  # the failed builds left no temporary folder and kept the old entry


def test_failed_first_build_leaves_no_entry(tmp_path, copy_of):
    root = copy_of("reach")
    _damage_nan(root)
    with pytest.raises(LeRobotFormatError, match="NaN in 'action'"):
        load_lerobot(root, storage="memmap", cache_dir=tmp_path / "cache", progress=False)
    assert _entries(tmp_path / "cache") == []


def test_truncated_video_named_on_cache_reuse(tmp_path, copy_of):
    root = copy_of("pusht_video")
    load_lerobot(root, storage="memmap", cache_dir=tmp_path / "cache", progress=False)
    data = (root / VIDEO_FILE).read_bytes()
    (root / VIDEO_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(LeRobotFormatError, match=r"file-000\.mp4: its 'mdat' box ends at byte|file-000\.mp4: no"):
        load_lerobot(root, storage="memmap", cache_dir=tmp_path / "cache", progress=False)


@pytest.mark.parametrize(("kwargs", "pattern"), [
    ({"capacity": 5000}, r"capacity with storage='memmap' would add frames to the shared cache"),
    ({"device": "cuda"}, r"storage='memmap' keeps the frames on disk \(cpu\), not on cuda"),
    ({"storage": "disk"}, r"storage must be 'memory' or 'memmap', got 'disk'"),
])
def test_memmap_options_refused(tmp_path, reach, kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        load_lerobot(reach, cache_dir=tmp_path, **{"storage": "memmap", **kwargs})
    assert not any(tmp_path.iterdir())


# --- resident memory at scale ---------------------------------------------------------------------------------------

def write_synthetic(root: Path, frames: int, *, dim: int = 50, episode_len: int = 1000, per_file: int = 100_000,
                    fps: int = 30) -> None:
    """A LeRobot v3.0 dataset of ``frames`` x ``dim`` float32 states, written with pyarrow one file at a time."""
    assert frames % episode_len == 0 and per_file % episode_len == 0
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    feature = {"dtype": "float32", "names": None}
    info = {"codebase_version": "v3.0", "fps": fps, "total_episodes": frames // episode_len, "total_frames": frames,
            "total_tasks": 1, "chunks_size": 1000, "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}"
            ".parquet", "video_path": None, "features": {
                "observation.state": {**feature, "shape": [dim]}, "timestamp": {**feature, "shape": [1]},
                **{k: {"dtype": "int64", "shape": [1], "names": None}
                   for k in ("frame_index", "episode_index", "index", "task_index")}}}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pq.write_table(pa.table({"task_index": [0], "task": ["synthetic"]}), root / "meta" / "tasks.parquet")
    rows = []
    for f, start in enumerate(range(0, frames, per_file)):
        count = min(per_file, frames - start)
        index = np.arange(start, start + count)
        state = np.random.default_rng(f).standard_normal((count, dim), dtype=np.float32)
        chunk, file = divmod(f, 1000)
        path = root / info["data_path"].format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), dim),
            "timestamp": pa.array(((index % episode_len) / fps).astype(np.float32)),
            "frame_index": index % episode_len, "episode_index": index // episode_len, "index": index,
            "task_index": np.zeros(count, np.int64)}), path)
        for ep in range(start // episode_len, (start + count) // episode_len):
            rows.append({"episode_index": ep, "tasks": ["synthetic"], "length": episode_len, "data/chunk_index": chunk,
                         "data/file_index": file, "dataset_from_index": ep * episode_len,
                         "dataset_to_index": (ep + 1) * episode_len})
    pq.write_table(pa.Table.from_pylist(rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")


_MEASURE = textwrap.dedent("""
    import json, sys, time
    import torch
    from rlblocks.imitation.lerobot import load_lerobot

    def status():
        fields = dict(line.split(":", 1) for line in open("/proc/self/status"))
        return {k: int(fields[k].split()[0]) // 1024 for k in ("VmHWM", "VmRSS", "RssAnon", "RssFile")}

    root, cache, storage, batches = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    torch.set_num_threads(1)
    base = status()
    t0 = time.perf_counter()
    rb = load_lerobot(root, storage=storage, cache_dir=cache, batch_size=256, progress=False)
    t1 = time.perf_counter()
    loaded = status()
    total = 0.0
    for _ in range(batches):
        total += float(rb.sample()["observation", "state"].sum())
    t2 = time.perf_counter()
    print(json.dumps({"base": base, "loaded": loaded, "end": status(), "load_s": t1 - t0,
                      "frames_per_s": batches * 256 / (t2 - t1), "built": rb.meta.cache_built, "n": len(rb)}))
""")


def measure(root: Path, cache: Path, storage: str = "memmap", batches: int = 200) -> dict:
    """Load and sample in a fresh interpreter; its memory figures (MiB, from /proc/self/status) and timings."""
    out = subprocess.run([sys.executable, "-c", _MEASURE, str(root), str(cache), storage, str(batches)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads VmHWM from /proc")
def test_peak_memory_of_a_million_frames(tmp_path):
    root = tmp_path / "synthetic"
    write_synthetic(root, 1_000_000)  # 10 files of 10^5 frames x 50 float32
    built = measure(root, tmp_path / "cache")
    reused = measure(root, tmp_path / "cache")
    memory = measure(root, tmp_path / "cache", storage="memory", batches=20)
    assert built["built"] and not reused["built"] and built["n"] == reused["n"] == memory["n"] == 1_000_000

    def peak(run):  # MiB above the interpreter's own peak after the imports (torch alone maps ~500 MiB)
        return run["loaded"]["VmHWM"] - run["base"]["VmHWM"]

    # building reads one data file at a time and writes with pwrite: its peak is a fraction of reading into memory
    assert peak(built) < peak(memory) / 2, (built, memory)
    assert peak(reused) < 100, reused  # opening an existing cache maps files, reads nothing
    # sampling adds mapped file pages (page cache the kernel can reclaim), not heap
    assert reused["end"]["RssAnon"] - reused["base"]["RssAnon"] < 100, reused
    assert reused["load_s"] < built["load_s"]
