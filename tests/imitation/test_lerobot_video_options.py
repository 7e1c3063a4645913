"""load_lerobot's opt-in video outputs: ``video_dtype=torch.uint8`` (frames as stored) and ``next_video=False``."""

import json

import numpy as np
import pytest
import torch

from rlblocks.imitation.lerobot import load_lerobot

KEY = ("observation", "image")
NEXT = ("next", "observation", "image")


def full_decode(root) -> np.ndarray:
    """Every frame of the dataset's one mp4, decoded in order by PyAV: ``uint8 [n, H, W, 3]``."""
    av = pytest.importorskip("av")
    with av.open(str(root / "videos" / "observation.image" / "chunk-000" / "file-000.mp4")) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def positions(root, lr, batch) -> tuple[np.ndarray, np.ndarray]:
    """The mp4 frame index of each sampled frame and of its successor (itself at an episode's last frame)."""
    fps = json.loads((root / "meta" / "info.json").read_text())["fps"]
    rows = {r["episode_index"]: r for r in lr.episode_rows(root)}
    pos, nxt = [], []
    for e, f in zip(batch["episode"].reshape(-1).tolist(), batch["frame"].reshape(-1).tolist(), strict=True):
        p = round(rows[e]["videos/observation.image/from_timestamp"] * fps) + f
        pos.append(p)
        nxt.append(p if f == rows[e]["length"] - 1 else p + 1)
    return np.array(pos), np.array(nxt)


def chw(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(frames).permute(0, 3, 1, 2)


def test_uint8_frames_equal_a_full_decode(pusht, lr):
    frames = full_decode(pusht)
    rb = load_lerobot(pusht, video_dtype=torch.uint8, progress=False)
    batch = rb[:]
    assert batch[KEY].dtype == torch.uint8 and batch[NEXT].dtype == torch.uint8
    assert batch[KEY].shape == (len(rb), 3, 96, 96)
    pos, nxt = positions(pusht, lr, batch)
    assert len(set(pos.tolist())) == len(rb)  # every frame of the file, each once
    assert torch.equal(batch[KEY], chw(frames[pos]))
    assert torch.equal(batch[NEXT], chw(frames[nxt]))
    one = rb[37]
    assert one[KEY].dtype == torch.uint8 and torch.equal(one[KEY], batch[KEY][37])
    # without successors the references of a slice are distinct and in order: decoded without regrouping
    lean = load_lerobot(pusht, video_dtype=torch.uint8, next_video=False, progress=False)
    for part in (lean[:], lean[40:100]):
        assert torch.equal(part[KEY], chw(frames[positions(pusht, lr, part)[0]]))


@pytest.mark.parametrize("storage", ["memory", "memmap"])
def test_float_frames_are_uint8_over_255_in_the_same_layout(pusht, tmp_path, storage):
    kw = dict(progress=False, batch_size=16, storage=storage, cache_dir=tmp_path)
    default, raw = load_lerobot(pusht, **kw), load_lerobot(pusht, video_dtype=torch.uint8, **kw)
    pairs = [(default[10:42], raw[10:42]), (default[5], raw[5]), (default[[3, 3, 90, 4]], raw[[3, 3, 90, 4]])]
    torch.manual_seed(3)
    a = default.sample()
    torch.manual_seed(3)
    pairs.append((a, raw.sample()))
    for f, u in pairs:
        assert torch.equal(f["frame"], u["frame"]) and torch.equal(f["episode"], u["episode"])
        for key in (KEY, NEXT):
            assert f[key].dtype == torch.float32 and u[key].dtype == torch.uint8
            assert torch.equal(f[key], u[key].float() / 255.0)
            assert f[key].stride() == u[key].stride()  # same memory layout (HWC order for a sequential slice)
        assert (f.exclude(KEY, NEXT) == u.exclude(KEY, NEXT)).all()
    # the uint8 outputs never share memory: writing into one changes no other one, nor a later read
    s = raw[0:8]
    before = s[NEXT].clone()
    s[KEY].zero_()
    assert torch.equal(s[NEXT], before)  # frames 1..7 are in both outputs: not through the same memory
    assert raw[0:8][KEY].any()  # a later read decodes afresh


@pytest.mark.parametrize("storage", ["memory", "memmap"])
def test_next_video_false_drops_the_successor_frames_only(pusht, tmp_path, storage):
    kw = dict(progress=False, batch_size=16, storage=storage, cache_dir=tmp_path)
    default, lean = load_lerobot(pusht, **kw), load_lerobot(pusht, next_video=False, **kw)
    torch.manual_seed(5)
    a = default.sample()
    torch.manual_seed(5)
    outs = [(default[20:52], lean[20:52]), (default[7], lean[7]), (a, lean.sample()), (default[:], lean[:])]
    for d, n in outs:
        assert NEXT not in n.keys(include_nested=True)
        assert not any("video_ref" in (k if isinstance(k, tuple) else (k,)) for k in n.keys(True, True))
        assert set(d.keys(True, True)) - set(n.keys(True, True)) == {NEXT}
        assert set(n.keys(True, True)) <= set(d.keys(True, True))
        rest = d.exclude(NEXT)
        for key in n.keys(True, True):
            if key == "task":
                assert n[key] == rest[key]
            else:
                assert torch.equal(n[key], rest[key]), key
    both = load_lerobot(pusht, next_video=False, video_dtype=torch.uint8, **kw)[20:52]
    assert NEXT not in both.keys(include_nested=True)
    assert torch.equal(both[KEY].float() / 255.0, outs[0][1][KEY])


def test_windows_take_the_dtype(pusht):
    kw = dict(progress=False, delta_timestamps={"observation.image": [-0.1, 0.0]})
    f, u = load_lerobot(pusht, **kw)[30:40], load_lerobot(pusht, video_dtype=torch.uint8, next_video=False, **kw)[30:40]
    assert u[KEY].dtype == torch.uint8 and u[KEY].shape == (10, 2, 3, 96, 96)
    assert torch.equal(f[KEY], u[KEY].float() / 255.0)
    assert NEXT not in u.keys(include_nested=True)


@pytest.mark.parametrize("bad", [torch.float16, torch.float64, torch.int64, "uint8", np.uint8, None])
def test_bad_video_dtype_is_refused_before_reading(pusht, tmp_path, bad):
    with pytest.raises(ValueError, match=r"video_dtype must be torch\.float32 .* or torch\.uint8") as err:
        load_lerobot(pusht, video_dtype=bad, storage="memmap", cache_dir=tmp_path / "cache", progress=False)
    assert repr(bad) in str(err.value)
    assert not (tmp_path / "cache").exists()  # refused before anything was built


@pytest.mark.parametrize("bad", ["no", 0, 1, None])
def test_bad_next_video_is_refused_before_reading(pusht, tmp_path, bad):
    with pytest.raises(ValueError, match=r"next_video must be True .* or False") as err:
        load_lerobot(pusht, next_video=bad, storage="memmap", cache_dir=tmp_path / "cache", progress=False)
    assert repr(bad) in str(err.value)
    assert not (tmp_path / "cache").exists()
