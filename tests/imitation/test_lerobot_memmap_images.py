"""Image features (PNG files inside the parquet) on the memory-mapped path: equal to the in-memory path frame for
frame, their bytes memory-mapped in the cache (not held by the buffer), the reader's checks and messages kept."""

import hashlib
import io
import pickle
import re

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image
from tensordict import TensorDict

from rlblocks.imitation.lerobot import LeRobotFormatError, LeRobotWriter, load_lerobot
from rlblocks.imitation.lerobot import read as lerobot_read
from rlblocks.imitation.lerobot.memmap import BLOBS, ByteColumn

DATA_FILE = "data/chunk-000/file-000.parquet"


def _snapshot(root) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _assert_same_frames(a, b):
    keys = set(a.keys(include_nested=True, leaves_only=True))
    assert keys == set(b.keys(include_nested=True, leaves_only=True))
    for key in keys:
        va, vb = a.get(key), b.get(key)
        if isinstance(va, torch.Tensor):
            assert va.dtype == vb.dtype and torch.equal(va, vb), key
        else:
            assert list(va) == list(vb), key


def _pillow(root) -> torch.Tensor:
    """float32 [N, C, H, W] of every frame of every data file, decoded with Pillow (not through rlblocks)."""
    frames = []
    for path in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        for cell in pq.read_table(path)["observation.image"].to_pylist():
            frames.append(np.asarray(Image.open(io.BytesIO(cell["bytes"]))))
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255.0


def _png_bytes(root, rows=None) -> int:
    table = pq.read_table(root / DATA_FILE)
    cells = table["observation.image"].to_pylist()
    return sum(len(cells[r]["bytes"]) for r in (range(len(cells)) if rows is None else rows))


@pytest.mark.parametrize("kwargs", [{}, {"episodes": [0, 2]}, {"key_map": {"observation.image": "pixels"}},
                                    {"exclude": ["observation.state"], "next_done_is": "truncated"}])
def test_memmap_images_equal_memory(tmp_path, lr, kwargs):
    root = lr.data / "image_small"  # written by lerobot 0.4.4's own LeRobotDataset
    before = _snapshot(root)
    mem = load_lerobot(root, progress=False, **kwargs)
    mm = load_lerobot(root, storage="memmap", cache_dir=tmp_path, progress=False, **kwargs)
    assert mm.meta.cache_built
    a, b = mem[:], mm[:]
    _assert_same_frames(a, b)
    key = kwargs.get("key_map", {}).get("observation.image", ("observation", "image"))
    want = _pillow(root)[a["dataset_index"]]  # Pillow's pixels of the selected rows
    assert torch.equal(b[key], want)
    assert torch.equal(b[("next", *((key,) if isinstance(key, str) else key))], want[_successor(a["episode"])])
    # the PNG files are in the cache, byte for byte, not in the buffer
    assert (mm.meta.cache / BLOBS / "0.bin").stat().st_size == _png_bytes(root, a["dataset_index"].tolist())
    assert _snapshot(root) == before  # nothing written into the dataset folder
    for i in (0, len(mm) - 1, 7):
        _assert_same_frames(mem[i], mm[i])


def _successor(episode: torch.Tensor) -> torch.Tensor:
    n = len(episode)
    last = torch.ones(n, dtype=torch.bool)
    last[:-1] = episode[1:] != episode[:-1]
    return torch.where(last, torch.arange(n), torch.arange(n) + 1)


def _random_episode(T: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": {"image": torch.randint(0, 256, (T, 12, 20, 3), dtype=torch.uint8, generator=g),
                                       "state": torch.randn(T, 3, generator=g)},
                       "action": torch.randn(T, 2, generator=g)}, batch_size=[T])


@pytest.fixture
def written(tmp_path):
    """Seven image episodes written by LeRobotWriter over several data files (a 0.004 MB file size)."""
    eps = [_random_episode(T, seed) for seed, T in enumerate((6, 9, 4, 11, 5, 8, 7))]
    root = tmp_path / "ds"
    with LeRobotWriter(root, fps=10, features={"observation.image": {"dtype": "image"}},
                       data_files_size_in_mb=0.004) as writer:
        for ep in eps:
            writer.add_episode(ep, task="t")
    assert len(list((root / "data").glob("chunk-*/file-*.parquet"))) >= 3
    return root, eps


@pytest.mark.parametrize("piece_rows", [1 << 10, 4])  # 4: pieces cut inside episodes
def test_written_dataset_round_trips_through_the_cache(tmp_path, written, monkeypatch, piece_rows):
    monkeypatch.setattr(lerobot_read, "IMAGE_PIECE_ROWS", piece_rows)
    root, eps = written
    frames = torch.cat([ep["observation", "image"] for ep in eps]).permute(0, 3, 1, 2).float() / 255.0
    mem = load_lerobot(root, batch_size=16, progress=False)
    mm = load_lerobot(root, batch_size=16, storage="memmap", cache_dir=tmp_path / "cache", progress=False)
    b = mm[:]
    assert torch.equal(b["observation", "image"], frames)  # what was written, exactly (lossless PNG)
    assert torch.equal(b["next", "observation", "image"], frames[_successor(b["episode"])])
    _assert_same_frames(mem[:], b)
    for seed in range(3):  # sampled batches too
        torch.manual_seed(seed)
        x = mem.sample()
        torch.manual_seed(seed)
        y = mm.sample()
        _assert_same_frames(x, y)
        assert torch.equal(y["observation", "image"], frames[y["dataset_index"]])
    again = load_lerobot(root, storage="memmap", cache_dir=tmp_path / "cache", progress=False)
    assert not again.meta.cache_built and again.meta.cache == mm.meta.cache
    _assert_same_frames(again[:], b)


def test_the_buffer_pickles_as_file_names(tmp_path, written):
    """As DataLoader and collector workers receive it: the PNG bytes stay in the cache, the copy reads the same."""
    root, _ = written
    mem = load_lerobot(root, progress=False)
    mm = load_lerobot(root, storage="memmap", cache_dir=tmp_path, progress=False)
    data = sum(p.stat().st_size for p in (mm.meta.cache / BLOBS).glob("*.bin"))
    assert data > 50 * 12 * 20 * 3  # random pixels do not compress: the PNG files hold more than the raw frames
    assert len(pickle.dumps(mm)) < len(pickle.dumps(mem)) - data * 0.9
    column = mm._transform[-1].images["observation.image"]["data"]
    assert isinstance(column, ByteColumn) and len(pickle.dumps(column)) < 2_000
    copy = pickle.loads(pickle.dumps(column))  # the column alone (a whole buffer's copy: test_lerobot_workers.py)
    assert [copy[i] for i in range(len(column))] == [column[i] for i in range(len(column))]
    table = pa.concat_tables(pq.read_table(p) for p in sorted((root / "data").glob("chunk-*/file-*.parquet")))
    assert [copy[i] for i in range(len(column))] == [c["bytes"] for c in table["observation.image"].to_pylist()]


def _corrupt(root, row: int, edit) -> None:
    path = root / DATA_FILE
    table = pq.read_table(path)
    cells = table["observation.image"].to_pylist()
    cells[row] = {**cells[row], "bytes": edit(cells[row]["bytes"])}
    column = pa.array(cells, table.schema.field("observation.image").type)
    pq.write_table(table.set_column(table.schema.get_field_index("observation.image"), "observation.image", column),
                   path)


def test_a_corrupt_png_is_named_when_decoded(tmp_path, copy_of):
    root = copy_of("image_small")
    _corrupt(root, 12, lambda data: data[:40] + bytes(len(data) - 40))  # header intact, pixel data zeroed
    mm = load_lerobot(root, storage="memmap", cache_dir=tmp_path / "cache", progress=False)
    mm[10]
    message = None
    for rb in (load_lerobot(root, progress=False), mm):  # the same message on both paths
        pattern = r"file-000\.parquet: image 'observation\.image' at episode 1, frame 3: Pillow cannot decode it .*" \
                  r"re-download .*exclude="
        with pytest.raises(LeRobotFormatError, match=pattern) as err:
            rb[11:13]
        text = re.sub(r" at 0x[0-9a-f]+", "", str(err.value))  # Pillow's text names an object's address
        assert message is None or text == message
        message = text
    assert message.startswith(str(root / DATA_FILE))


def test_a_broken_png_header_fails_the_build(tmp_path, copy_of):
    root = copy_of("image_small")
    _corrupt(root, 20, lambda data: b"GIF89a" + data[6:])
    for storage in ("memory", "memmap"):
        with pytest.raises(LeRobotFormatError, match=r"file-000\.parquet: image 'observation\.image' at episode 1, "
                                                     r"frame 11 is not a PNG file \(no PNG signature\)"):
            load_lerobot(root, storage=storage, cache_dir=tmp_path / "cache", progress=False)
    assert not any(p for d in (tmp_path / "cache").iterdir() for p in d.iterdir())  # no entry, no temporary left


def test_a_changed_image_rebuilds_the_cache(tmp_path, copy_of):
    root = copy_of("image_small")
    first = load_lerobot(root, storage="memmap", cache_dir=tmp_path, progress=False)
    black = io.BytesIO()
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(black, format="PNG")
    _corrupt(root, 5, lambda data: black.getvalue())
    again = load_lerobot(root, storage="memmap", cache_dir=tmp_path, progress=False)
    assert again.meta.cache_built and again.meta.cache == first.meta.cache
    assert torch.equal(again[5]["observation", "image"], torch.zeros(3, 32, 32))
    _assert_same_frames(load_lerobot(root, progress=False)[:], again[:])
