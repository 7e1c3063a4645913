"""Kept-open video decoders: the cache never serves a frame from the wrong file or time (checked against a full
sequential decode of each file), notices files changed on disk, stays per process (DataLoader workers, a spawned
child), and windows (delta_timestamps) on video features decode the right frames with their pad masks."""

import concurrent.futures
import multiprocessing
import operator
import os
import shutil

import numpy as np
import pytest
import torch

from rlblocks.imitation.lerobot import load_lerobot
from rlblocks.imitation.lerobot.format import LeRobotFormatError
from rlblocks.imitation.lerobot.video import DecoderCache, VideoEncoder, decode_frames

av = pytest.importorskip("av")

FPS = 10
PUSHT_MP4 = ("videos", "observation.image", "chunk-000", "file-000.mp4")


def _torchcodec_works() -> bool:
    try:
        from torchcodec.decoders import VideoDecoder  # noqa: F401
    except (ImportError, RuntimeError, OSError):
        return False
    return True


BACKENDS = ["pyav", pytest.param("torchcodec", marks=pytest.mark.skipif(
    not _torchcodec_works(), reason="torchcodec (with the system FFmpeg libraries) is not installed"))]


def _full_decode(path, backend="pyav") -> np.ndarray:
    """Every frame of ``path`` in order, decoded sequentially without seeking (the reference)."""
    if backend == "torchcodec":
        from torchcodec.decoders import VideoDecoder
        return VideoDecoder(str(path), dimension_order="NHWC")[:].numpy()
    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def _write_video(path, n, size, gop, seed):
    frames = np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    enc = VideoEncoder(path, FPS, size, size, gop=gop)
    enc.write(frames)
    enc.close()
    return path


@pytest.fixture
def videos(tmp_path, pusht):
    """Three files: lerobot's pusht mp4 (keyframe every 2) and two of ours (keyframe every 2 and every 12)."""
    return [pusht.joinpath(*PUSHT_MP4), _write_video(tmp_path / "a.mp4", 30, 32, 2, 0),
            _write_video(tmp_path / "b.mp4", 45, 48, 12, 1)]


@pytest.mark.parametrize("backend", BACKENDS)
def test_cache_serves_the_right_file_and_time(videos, backend):
    refs = [_full_decode(p, backend) for p in videos]
    cache = DecoderCache(size=2, backend=backend)  # three files through two slots: decoders are dropped and reopened
    rng = np.random.default_rng(0)
    for step in range(40):
        f = int(rng.integers(len(videos)))
        n = len(refs[f])
        if step % 4 == 0:  # a forward run, as sequential reading asks
            start = int(rng.integers(n - 8))
            index = np.arange(start, start + 8)
        else:  # random access, duplicates and backward jumps included
            index = rng.integers(n, size=int(rng.integers(1, 9)))
        got = decode_frames(videos[f], index / FPS, FPS, cache)
        np.testing.assert_array_equal(got, refs[f][index], err_msg=f"file {f}, frames {index.tolist()}")
        assert len(cache) <= 2
    assert len(cache) == 2


def test_changed_file_gets_a_fresh_decoder(videos, tmp_path):
    path = tmp_path / "moving.mp4"
    shutil.copyfile(videos[1], path)
    cache = DecoderCache(size=4)
    index = np.array([3, 0, 7])
    np.testing.assert_array_equal(decode_frames(path, index / FPS, FPS, cache), _full_decode(videos[1])[index])
    before = os.stat(path).st_mtime_ns
    shutil.copyfile(videos[2], tmp_path / "new.mp4")
    os.replace(tmp_path / "new.mp4", path)  # another file at the same path
    os.utime(path, ns=(before + 10**9, before + 10**9))
    np.testing.assert_array_equal(decode_frames(path, index / FPS, FPS, cache), _full_decode(videos[2])[index])
    assert len(cache) == 1  # the stale decoder was replaced, not kept beside the new one


def test_truncated_after_loading_names_the_file(copy_of):
    root = copy_of("pusht_video")
    rb = load_lerobot(root, progress=False)
    rb[5]  # the decoder is open now
    mp4 = root.joinpath(*PUSHT_MP4)
    data = mp4.read_bytes()
    mp4.write_bytes(data[: len(data) // 3])
    with pytest.raises(LeRobotFormatError, match=r"episodes \[3\]: .*file-000\.mp4.*truncated or corrupt.*Re-download"):
        rb[150]


def test_bad_cache_settings():
    with pytest.raises(ValueError, match="decoder cache size must be a positive int"):
        DecoderCache(size=0)
    with pytest.raises(ValueError, match=r"video backend must be one of \('pyav', 'torchcodec'\)"):
        DecoderCache(backend="opencv")


def _expected(pusht_frames, rb, rows, offsets=(0,)):
    """Frames (float [C, H, W]) of the stored rows at frame offsets, clamped to their episodes, and pad masks."""
    episodes = rb.meta.episodes
    start = {int(e["episode_index"]): round(float(e["videos/observation.image/from_timestamp"]) * FPS)
             for e in episodes}
    length = {int(e["episode_index"]): int(e["length"]) for e in episodes}
    td = rb.storage[:]
    frames, pads = [], []
    for r in rows:
        e, f = int(td["episode"][r]), int(td["frame"][r])
        window, pad = [], []
        for d in offsets:
            pad.append(not 0 <= f + d < length[e])
            window.append(pusht_frames[start[e] + min(max(f + d, 0), length[e] - 1)])
        frames.append(np.stack(window))
        pads.append(pad)
    pixels = torch.from_numpy(np.stack(frames)).permute(0, 1, 4, 2, 3).float() / 255.0
    return pixels, torch.tensor(pads)


@pytest.mark.parametrize("storage", ["memory", "memmap"])
def test_video_windows(pusht, tmp_path, storage):
    offsets = [-0.3, -0.1, 0.0, 0.2]
    rb = load_lerobot(pusht, storage=storage, cache_dir=tmp_path, progress=False,
                      delta_timestamps={"observation.image": offsets, "action": [0.0, 0.1]})
    ref = _full_decode(pusht.joinpath(*PUSHT_MP4))
    rows = [0, 1, 2, 20, 37, 38, 39, 40, 41, 79, 80, 120, 157, 159]
    got = rb[torch.tensor(rows)]
    frames, pads = _expected(ref, rb, rows, [round(d * FPS) for d in offsets])
    assert got["observation", "image"].shape == (len(rows), 4, 3, 96, 96)
    torch.testing.assert_close(got["observation", "image"], frames, rtol=0, atol=0)
    assert torch.equal(got["observation", "image_is_pad"], pads)
    assert pads[:, 0].any() and pads[:, -1].any()  # both episode edges are covered
    nxt, _ = _expected(ref, rb, rows, [1])
    torch.testing.assert_close(got["next", "observation", "image"], nxt[:, 0], rtol=0, atol=0)
    assert got["action"].shape == (len(rows), 2, 2) and "video_ref" not in got.keys()
    # one frame (rb[i]) and the whole buffer (rb[:]) take the same path; the storage gains no window keys
    single = rb[38]
    torch.testing.assert_close(single["observation", "image"], frames[5], rtol=0, atol=0)
    whole = rb[:]
    assert whole["observation", "image"].shape == (160, 4, 3, 96, 96)
    assert ("observation", "image_is_pad") not in rb.storage[:].keys(include_nested=True)


def test_video_window_needs_the_video(pusht):
    with pytest.raises(KeyError, match=r"'observation\.image', which is not a loaded feature"):
        load_lerobot(pusht, video=False, delta_timestamps={"observation.image": [0.0]})


def test_prefetch_threads_share_the_cache(pusht):
    rb = load_lerobot(pusht, batch_size=16, prefetch=3, progress=False)
    ref = _full_decode(pusht.joinpath(*PUSHT_MP4))
    start = {int(e["episode_index"]): round(float(e["videos/observation.image/from_timestamp"]) * FPS)
             for e in rb.meta.episodes}
    torch.manual_seed(0)
    for _ in range(6):
        batch = rb.sample()
        pos = [start[int(e)] + int(f) for e, f in zip(batch["episode"], batch["frame"], strict=True)]
        want = torch.from_numpy(ref[pos]).permute(0, 3, 1, 2).float() / 255.0
        torch.testing.assert_close(batch["observation", "image"], want, rtol=0, atol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_backends_agree_with_their_full_decode(pusht, backend):
    rb = load_lerobot(pusht, video_backend=backend, progress=False)
    ref = _full_decode(pusht.joinpath(*PUSHT_MP4), backend)
    rows = torch.tensor([159, 3, 80, 81, 0, 42])
    want = torch.from_numpy(ref[rows.numpy()]).permute(0, 3, 1, 2).float() / 255.0
    torch.testing.assert_close(rb[rows]["observation", "image"], want, rtol=0, atol=0)


_FORKED_LOADER = """
import os, sys, torch
from rlblocks.imitation.lerobot import load_lerobot

class Frames(torch.utils.data.Dataset):
    def __init__(self, rb):
        self.rb = rb
    def __len__(self):
        return len(self.rb)
    def __getitem__(self, i):
        return self.rb[i]["observation", "image"], os.getpid()

rb = load_lerobot(sys.argv[1], progress=False)
order = torch.randperm(len(rb), generator=torch.Generator().manual_seed(0))
want = rb[order]["observation", "image"]  # decoders are open in the parent now
assert len(rb.transform[0].cache) == 1
loader = torch.utils.data.DataLoader(Frames(rb), batch_size=20, sampler=order.tolist(), num_workers=2,
                                     multiprocessing_context="fork", timeout=120)
got, pids = zip(*loader, strict=True)
torch.testing.assert_close(torch.cat(got), want, rtol=0, atol=0)
assert len(set(torch.cat(pids).tolist()) - {os.getpid()}) == 2  # decoded in the two workers
print("ok")
"""


def test_dataloader_workers_reopen_their_decoders(pusht):
    """Forked DataLoader workers reopen the decoders the parent had open and decode the same frames. Run in a fresh
    interpreter: forking the test process, where earlier tests started pyarrow's and collectors' threads, can
    deadlock the children (a fork-safety limit of those libraries, not of the decoder cache)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _FORKED_LOADER, str(pusht)], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-2000:]


@pytest.mark.slow
def test_spawned_child_decodes_the_same_frames(pusht):
    rb = load_lerobot(pusht, batch_size=8, progress=False)
    rows = torch.tensor([7, 100, 3, 159])
    want = rb[rows]
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        got = pool.submit(operator.getitem, rb, rows).result(timeout=120)
    torch.testing.assert_close(got["observation", "image"], want["observation", "image"], rtol=0, atol=0)
    torch.testing.assert_close(got["next", "observation", "image"], want["next", "observation", "image"], rtol=0,
                               atol=0)


def test_frames_and_successors_share_no_memory(pusht):
    rb = load_lerobot(pusht, progress=False)
    batch, fresh = rb[0:10], rb[0:10]
    batch["observation", "image"].add_(1.0)  # an in-place edit, as a normalising transform might make
    torch.testing.assert_close(batch["next", "observation", "image"], fresh["next", "observation", "image"], rtol=0,
                               atol=0)
    torch.testing.assert_close(rb[0:10]["observation", "image"], fresh["observation", "image"], rtol=0, atol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_video_windows_equal_lerobot(pusht, backend):
    """lerobot 0.4.4's own LeRobotDataset windows (tests/data/lerobot_windows/make_video_reference.py dumped them)."""
    ref = np.load(pusht.parents[1] / "lerobot_windows" / "pusht_video_image.npz")
    assert str(ref["lerobot"]) == "0.4.4"
    rb = load_lerobot(pusht, video_backend=backend, progress=False,
                      delta_timestamps={"observation.image": ref["offsets"].tolist()})
    got = rb[torch.as_tensor(ref["rows"])]
    np.testing.assert_array_equal(got["episode"].numpy(), ref["episode_index"])
    np.testing.assert_array_equal(got["frame"].numpy(), ref["frame_index"])
    torch.testing.assert_close(got["observation", "image"], torch.from_numpy(ref["image"]).float() / 255, rtol=0,
                               atol=0)
    np.testing.assert_array_equal(got["observation", "image_is_pad"].numpy(), ref["image_is_pad"])
    assert ref["image_is_pad"][:, 0].any() and ref["image_is_pad"][:, -1].any()


def test_grouping_paths_decode_the_same_frames(tmp_path):
    """LeRobotFrames.decode groups a few references in Python and many with numpy: both give, for references across
    files with duplicates and in any order, each file's frames from a full decode (as float32 [C, H, W] in [0, 1])."""
    from tensordict import TensorDict

    from rlblocks.imitation.lerobot import video as lerobot_video

    videos = [_write_video(tmp_path / "a.mp4", 30, 32, 2, 0), _write_video(tmp_path / "b.mp4", 30, 32, 5, 1)]
    full = [torch.from_numpy(_full_decode(p)).permute(0, 3, 1, 2).float() / 255 for p in videos]
    frames = lerobot_video.LeRobotFrames([], [], videos, FPS)
    rng = np.random.default_rng(3)
    for n in (1, 7, lerobot_video.SMALL_BATCH // 2, 3 * lerobot_video.SMALL_BATCH):
        shape = (n,) if n > 1 else ()
        file = torch.from_numpy(rng.integers(0, 2, n))
        index = torch.from_numpy(rng.integers(0, 30, n))
        succ = torch.minimum(index + 1, torch.tensor(29))
        refs = [TensorDict({"file": file.reshape(shape), "time": (index / FPS).double().reshape(shape)}, shape),
                TensorDict({"file": file.reshape(shape), "time": (succ / FPS).double().reshape(shape)}, shape)]
        got = frames.decode(refs)
        for out, rows in zip(got, (index, succ), strict=True):
            want = torch.stack([full[f][r] for f, r in zip(file.tolist(), rows.tolist(), strict=True)])
            assert out.shape == (*shape, 3, 32, 32) and out.dtype == torch.float32
            torch.testing.assert_close(out.reshape(n, 3, 32, 32), want, rtol=0, atol=0)
        assert got[0].untyped_storage().data_ptr() != got[1].untyped_storage().data_ptr()


def test_seek_lands_on_the_keyframe_before(tmp_path, monkeypatch):
    """A frame behind the decoder is reached by one seek to the keyframe at or before it and decoding forward from
    there: no frame before that keyframe is decoded (a seek to a float time rounded down landed one keyframe early)."""
    from rlblocks.imitation.lerobot.video import PyAVDecoder

    gop, n = 4, 40
    path = _write_video(tmp_path / "g.mp4", n, 32, gop, 0)
    full = _full_decode(path)
    decoded = []
    real = PyAVDecoder._seek

    def counting(self, t):
        real(self, t)
        frames = self._frames

        def counted():
            for frame in frames:
                decoded.append(round(float(frame.pts * self.stream.time_base) * FPS))
                yield frame

        self._frames = counted()

    monkeypatch.setattr(PyAVDecoder, "_seek", counting)
    decoder = PyAVDecoder(path, FPS)
    keys = sorted(round(k * FPS) for k in decoder.keyframes)  # x264 adds some past every gop-th (scene cuts)
    assert 1 < len(keys) < n // 2
    steps = 0
    for frame in (37, 8, 21, 12, 3, 36, 4, 39, 1):  # each behind the last: a seek every time
        decoded.clear()
        np.testing.assert_array_equal(decoder.frames(np.array([frame / FPS])), full[[frame]])
        key = max(k for k in keys if k <= frame)
        assert decoded == list(range(key, frame + 1)), frame
        steps += frame - key
    assert steps > 0  # some frames are not keyframes: decoding from the right keyframe matters
    decoder.close()
