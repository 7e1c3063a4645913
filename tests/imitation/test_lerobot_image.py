"""LeRobot ``image`` features (PNG files inside the parquet, lerobot's ``dtype: "image"``), read and written.

``tests/data/lerobot/image_small`` was written by lerobot 0.4.4's own LeRobotDataset (see its README.md); the pixels
are checked against the PNG bytes decoded here independently with Pillow.
"""

import hashlib
import io
import json
import multiprocessing
import os
import pickle
import signal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image
from tensordict import TensorDict

from rlblocks.imitation.lerobot import LeRobotFormatError, LeRobotWriter, load_lerobot
from rlblocks.imitation.lerobot.format import UNFINISHED_MARKER
from rlblocks.imitation.lerobot.stats import episode_stats, pixel_stats
from rlblocks.imitation.lerobot.write import STAGING

DATA_FILE = "data/chunk-000/file-000.parquet"
KEY_MAP = {"observation.image": ("observation", "image"), "observation.state": ("observation", "state"),
           "action": "action"}
AS_IMAGE = {"observation.image": {"dtype": "image"}}


def pillow_frames(root) -> np.ndarray:
    """uint8 [N, H, W, C] of every frame, decoded from the parquet's PNG bytes with Pillow (not through rlblocks)."""
    table = pq.read_table(root / DATA_FILE)
    return np.stack([np.asarray(Image.open(io.BytesIO(cell["bytes"]))) for cell in table["observation.image"]
                     .to_pylist()])


def as_chw_float(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0


def tree_hash(root) -> dict:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def lerobot_episodes(root) -> list[TensorDict]:
    """The episodes of a dataset as TensorDicts of uint8 HWC frames, state and action (read with pyarrow + Pillow)."""
    table = pq.read_table(root / DATA_FILE)
    frames, episode = pillow_frames(root), table["episode_index"].to_numpy()
    state = np.asarray(table["observation.state"].to_pylist(), np.float32)
    action = np.asarray(table["action"].to_pylist(), np.float32)
    out = []
    for e in np.unique(episode):
        rows = episode == e
        out.append(TensorDict({"observation": {"image": torch.from_numpy(frames[rows]),
                                               "state": torch.from_numpy(state[rows])},
                               "action": torch.from_numpy(action[rows])}, batch_size=[int(rows.sum())]))
    return out


def random_episode(T: int, seed: int, *, chw: bool = False) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (T, 3, 24, 16) if chw else (T, 24, 16, 3), dtype=torch.uint8, generator=g)
    return TensorDict({"observation": {"image": image, "state": torch.randn(T, 2, generator=g)},
                       "action": torch.randn(T, 2, generator=g)}, batch_size=[T])


def test_reader_equals_the_pixels_lerobot_wrote(lr):
    root = lr.data / "image_small"
    rb = load_lerobot(root, batch_size=8)
    td = rb[:]
    want = as_chw_float(pillow_frames(root))
    assert td["observation", "image"].dtype == torch.float32 and td["observation", "image"].shape == (37, 3, 32, 32)
    assert torch.equal(td["observation", "image"], want)
    episode = td["episode"]
    last = torch.ones(37, dtype=torch.bool)
    last[:-1] = episode[1:] != episode[:-1]
    successor = torch.where(last, torch.arange(37), torch.arange(37) + 1)
    assert torch.equal(td["next", "observation", "image"], want[successor])
    state = torch.tensor(lr.column(lr.frames_table(root), "observation.state"), dtype=torch.float32)
    assert torch.equal(td["observation", "state"], state)
    assert "image_ref" not in td.keys() and ("next", "image_ref") not in td.keys(include_nested=True)
    batch = rb.sample()  # sampled frames are decoded too, from the row each one came from
    assert torch.equal(batch["observation", "image"], want[batch["dataset_index"]])
    assert torch.equal(rb[5]["observation", "image"], want[5])  # a single frame: [C, H, W]
    some = load_lerobot(root, episodes=[2])[:]  # rows of a selection point at that selection's frames
    assert torch.equal(some["observation", "image"], want[21:]) and torch.equal(some["episode"], torch.full((16,), 2))
    again = pickle.loads(pickle.dumps(rb))  # as DataLoader / collector workers get it
    assert torch.equal(again[3:9]["observation", "image"], want[3:9])


def test_image_features_look_like_video_features(lr, pusht):
    pytest.importorskip("av")
    image = load_lerobot(lr.data / "image_small")[:4]["observation", "image"]
    video = load_lerobot(pusht)[:4]["observation", "image"]
    layout = (torch.float32, 4, 3)  # float32 [N, C, H, W], RGB
    assert (image.dtype, image.ndim, image.shape[1]) == (video.dtype, video.ndim, video.shape[1]) == layout
    assert 0 <= image.min() and image.max() <= 1 and 0 <= video.min() and video.max() <= 1


@pytest.mark.parametrize("chw", [False, True])
def test_writer_round_trip_is_exact(tmp_path, chw):
    eps = [random_episode(T, seed=T, chw=chw) for T in (5, 9)]
    with LeRobotWriter(tmp_path / "ds", fps=10, features=AS_IMAGE) as writer:
        for ep in eps:
            writer.add_episode(ep, task="t")
    hwc = [ep["observation", "image"] if not chw else ep["observation", "image"].permute(0, 2, 3, 1) for ep in eps]
    frames = torch.cat(hwc).numpy()
    assert np.array_equal(pillow_frames(tmp_path / "ds"), frames)  # lossless PNG, as Pillow reads it back
    td = load_lerobot(tmp_path / "ds")[:]
    assert torch.equal(td["observation", "image"], as_chw_float(frames))
    assert torch.equal(td["observation", "state"], torch.cat([ep["observation", "state"] for ep in eps]))
    assert not list((tmp_path / "ds").rglob("*.mp4"))
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["features"]["observation.image"]["shape"] == [24, 16, 3] and info["video_path"] is None


def test_float_frames_in_unit_range_are_scaled(tmp_path):
    ep = random_episode(4, seed=0)
    ep["observation", "image"] = ep["observation", "image"].float() / 255.0
    with LeRobotWriter(tmp_path / "ds", fps=10, features=AS_IMAGE) as writer:
        writer.add_episode(ep)
    assert torch.equal(load_lerobot(tmp_path / "ds")[:]["observation", "image"],
                       ep["observation", "image"].permute(0, 3, 1, 2))


def test_written_dataset_has_the_schema_lerobot_writes(tmp_path, lr):
    ref = lr.data / "image_small"
    root = tmp_path / "ours"
    features = {**AS_IMAGE, "observation.state": {"names": ["x", "y"]}, "action": {"names": ["dx", "dy"]}}
    with LeRobotWriter(root, fps=10, features=features, robot_type="synthetic") as writer:
        for i, ep in enumerate(lerobot_episodes(ref)):
            writer.add_episode(ep, task=["reach", "push"][i % 2])
    theirs, ours = pq.read_schema(ref / DATA_FILE), pq.read_schema(root / DATA_FILE)
    assert [(f.name, f.type) for f in ours] == [(f.name, f.type) for f in theirs]
    assert ours.field("observation.image").type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])

    def hf(schema):
        return json.loads(schema.metadata[b"huggingface"])["info"]["features"]

    assert hf(ours) == hf(theirs) and hf(ours)["observation.image"] == {"_type": "Image"}
    info_theirs = json.loads((ref / "meta" / "info.json").read_text())
    info_ours = json.loads((root / "meta" / "info.json").read_text())
    assert info_ours == info_theirs  # the image entry {dtype: image, shape: [H, W, C], names} included
    table_theirs, table_ours = pq.read_table(ref / DATA_FILE), pq.read_table(root / DATA_FILE)
    paths = [t["observation.image"].combine_chunks().field("path").to_pylist() for t in (table_ours, table_theirs)]
    assert paths[0] == paths[1] and paths[0][:2] == ["frame-000000.png", "frame-000001.png"]
    assert np.array_equal(pillow_frames(root), pillow_frames(ref))
    stats_theirs = json.loads((ref / "meta" / "stats.json").read_text())["observation.image"]
    stats_ours = json.loads((root / "meta" / "stats.json").read_text())["observation.image"]
    for stat in ("min", "max", "mean", "count"):  # per channel, [C, 1, 1], over [0, 1] floats
        np.testing.assert_allclose(stats_ours[stat], stats_theirs[stat], rtol=1e-6, err_msg=stat)
    # lerobot 0.4.4 squares the uint8 pixels (RunningQuantileStats: batch**2 wraps around), so its per-episode std
    # of image and video features comes out 0; ours is the std of the [0, 1] pixels over the dataset
    assert all(np.all(np.asarray(r["stats/observation.image/std"]) == 0) for r in lr.episode_rows(ref))
    pixels = pillow_frames(ref) / 255.0
    np.testing.assert_allclose(np.asarray(stats_ours["std"]).ravel(), pixels.std(axis=(0, 1, 2)), rtol=1e-9)
    assert np.asarray(stats_ours["q50"]).shape == (3, 1, 1)  # lerobot estimates quantiles from histograms
    ep_theirs = pq.read_schema(ref / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    ep_ours = pq.read_schema(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    names = [n for n in ep_theirs.names if n.startswith("stats/observation.image/")]
    assert names and all(n in ep_ours.names for n in names)
    rows_theirs, rows_ours = lr.episode_rows(ref), lr.episode_rows(root)
    for a, b in zip(rows_ours, rows_theirs, strict=True):
        np.testing.assert_allclose(a["stats/observation.image/mean"], b["stats/observation.image/mean"], rtol=1e-6)


def _corrupt(root, row: int, edit) -> None:
    """Replace the PNG bytes of one row of the data file (rewritten, schema and metadata kept)."""
    path = root / DATA_FILE
    table = pq.read_table(path)
    cells = table["observation.image"].to_pylist()
    cells[row] = {**cells[row], "bytes": edit(cells[row]["bytes"])}
    column = pa.array(cells, table.schema.field("observation.image").type)
    table = table.set_column(table.schema.get_field_index("observation.image"), "observation.image", column)
    pq.write_table(table, path)


def test_a_corrupt_png_is_named_when_decoded(copy_of):
    root = copy_of("image_small")
    _corrupt(root, 12, lambda data: data[:40] + bytes(len(data) - 40))  # header intact, pixel data zeroed
    before = tree_hash(root)
    rb = load_lerobot(root)
    rb[10]  # other frames decode (frame 1 of episode 1, and its successor)
    with pytest.raises(LeRobotFormatError, match=r"file-000\.parquet: image 'observation\.image' at episode 1, "
                                                 r"frame 3: Pillow cannot decode it .*re-download .*exclude="):
        rb[12]
    with pytest.raises(LeRobotFormatError, match=r"at episode 1, frame 3"):
        rb[11:13]  # the successor of frame 2 is frame 3
    assert tree_hash(root) == before


@pytest.mark.parametrize(("edit", "message"), [
    (lambda data: b"GIF89a" + data[6:], "is not a PNG file \\(no PNG signature\\)"),
    (lambda data: data[:10], "is not a PNG file \\(shorter than a PNG header\\)"),
    (lambda data: None, "holds the file name 'frame-000011\\.png' instead of the image bytes \\(rlblocks reads images "
                        "embedded in the parquet files, as lerobot writes them\\)"),
])
def test_a_broken_png_header_is_named_at_load(copy_of, edit, message):
    root = copy_of("image_small")
    _corrupt(root, 20, edit)
    before = tree_hash(root)
    with pytest.raises(LeRobotFormatError, match=rf"file-000\.parquet: image 'observation\.image' at episode 1, "
                                                 rf"frame 11 {message}; the file is corrupt"):
        load_lerobot(root)
    assert tree_hash(root) == before


def test_a_png_of_another_size_is_named_at_load(copy_of, lr):
    root = copy_of("image_small")
    small = io.BytesIO()
    Image.fromarray(np.zeros((16, 32, 3), np.uint8)).save(small, format="PNG")
    _corrupt(root, 0, lambda data: small.getvalue())
    with pytest.raises(LeRobotFormatError, match=r"at episode 0, frame 0 is a 16x32 PNG, not 32x32 as meta/info\.json "
                                                 r"declares"):
        load_lerobot(root)
    td = load_lerobot(root, exclude=["observation.image"])[:]  # the way out the message names
    assert ("observation", "image") not in td.keys(include_nested=True) and len(td) == 37


def test_image_windows_refused(lr):
    root = lr.data / "image_small"  # image features in the memmap cache: tests/imitation/test_lerobot_memmap_images.py
    with pytest.raises(NotImplementedError, match=r"observation\.image'\]: windows of image features are not"):
        load_lerobot(root, delta_timestamps={"observation.image": [0.0]})


def test_bad_image_episodes_are_refused_before_writing(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(ValueError, match=r"features\['observation\.state'\] asks for dtype 'image', but .* has "
                                         r"shape \[4, 2\]"):
        LeRobotWriter(root, fps=10, features={"observation.state": {"dtype": "image"}}).add_episode(
            random_episode(4, 0))
    ep = random_episode(4, seed=0)
    ep["observation", "image"] = ep["observation", "image"].float()  # 0..255 floats, not [0, 1]
    with pytest.raises(ValueError, match=r"float images are in \[0, 1\]; scale them, or pass uint8"):
        LeRobotWriter(root, fps=10, features=AS_IMAGE).add_episode(ep)
    ep["observation", "image"] = ep["observation", "image"].to(torch.int16)
    with pytest.raises(TypeError, match=r"is int16 .*uint8 frames, or floats in \[0, 1\]"):
        LeRobotWriter(root, fps=10, features=AS_IMAGE).add_episode(ep)
    assert not root.exists() or not any(root.iterdir())


def _killed_child(root, n, side):
    writer = LeRobotWriter(root, fps=10, features=AS_IMAGE)
    for i in range(n):
        writer.add_episode(random_episode(5 + i, seed=i), task=f"task {i % 2}")
        with open(side, "a") as fh:
            fh.write(f"{i}\n")
    os.kill(os.getpid(), signal.SIGKILL)  # as a kill -9 right after the n-th episode


@pytest.mark.filterwarnings("ignore:.*fork.*:DeprecationWarning")
def test_resume_after_sigkill_equals_an_uninterrupted_write(tmp_path):
    eps = [random_episode(5 + i, seed=i) for i in range(4)]
    ref = tmp_path / "ref"
    with LeRobotWriter(ref, fps=10, features=AS_IMAGE) as writer:
        for i, ep in enumerate(eps):
            writer.add_episode(ep, task=f"task {i % 2}")
    root, side = tmp_path / "ds", tmp_path / "side.txt"
    proc = multiprocessing.get_context("fork").Process(target=_killed_child, args=(root, 2, side))
    proc.start()
    proc.join(60)
    assert proc.exitcode == -signal.SIGKILL and side.read_text().split() == ["0", "1"]
    assert (root / UNFINISHED_MARKER).is_file() and not (root / "meta").exists()
    with LeRobotWriter(root, fps=10, features=AS_IMAGE, resume=True) as writer:
        assert [r["length"] for r in writer.episodes] == [5, 6]
        for i in (2, 3):
            writer.add_episode(eps[i], task=f"task {i % 2}")
    assert not (root / UNFINISHED_MARKER).exists() and not (root / STAGING).exists()
    a, b = load_lerobot(root)[:], load_lerobot(ref)[:]
    assert (a.exclude("task") == b.exclude("task")).all() and a["task"].tolist() == b["task"].tolist()
    assert np.array_equal(pillow_frames(root), torch.cat([ep["observation", "image"] for ep in eps]).numpy())
    stats = [json.loads((r / "meta" / "stats.json").read_text()) for r in (root, ref)]
    assert stats[0] == stats[1] and "observation.image" in stats[0]


def test_append_to_the_image_dataset_lerobot_wrote(copy_of):
    root = copy_of("image_small")
    old = load_lerobot(root)[:]
    first = old[old["episode"] == 0]
    with LeRobotWriter(root, fps=10, key_map=KEY_MAP, resume=True) as writer:
        writer.add_episode(first)  # float [0, 1] CHW frames as the reader gives them: k / 255, stored exactly
    new = load_lerobot(root)[:]
    n, T = len(old), len(first)
    assert len(new) == n + T and (new[:n].exclude("task") == old.exclude("task")).all()
    assert torch.equal(new["observation", "image"][n:], first["observation", "image"])
    assert pq.read_schema(root / DATA_FILE).field("observation.image").type == \
        pa.struct([("bytes", pa.binary()), ("path", pa.string())])


@pytest.mark.parametrize("shape", [(1, 3, 1, 1), (7, 3, 5, 3), (40, 3, 9, 11), (3, 1, 4, 4)])
def test_pixel_stats_equal_episode_stats_of_the_scaled_frames(shape):
    rng = np.random.default_rng(sum(shape))
    for frames in (rng.integers(0, 256, shape, dtype=np.uint8), (rng.integers(0, 3, shape) * 100).astype(np.uint8)):
        fast, slow = pixel_stats(frames), episode_stats(frames / 255.0, image=True)
        assert sorted(fast) == sorted(slow)
        for stat in slow:
            assert fast[stat].shape == slow[stat].shape, stat
            if stat in ("mean", "std"):
                np.testing.assert_allclose(fast[stat], slow[stat], rtol=1e-10, atol=1e-12, err_msg=stat)
            else:  # min, max, count and the quantiles (inverted CDF) exactly
                assert np.array_equal(fast[stat], slow[stat]), stat
    with pytest.raises(ValueError, match=r"uint8 \[T, C, H, W\] frames, got float64"):
        pixel_stats(np.zeros((2, 3, 4, 4)))
