"""Video features: lazy decoding on sampling equals a plain sequential PyAV decode of the mp4."""

import json
import sys

import numpy as np
import pytest
import torch

from rlblocks.imitation.lerobot import load_lerobot
from rlblocks.imitation.lerobot.video import VideoEncoder


def _all_frames(path) -> np.ndarray:
    av = pytest.importorskip("av")
    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def _as_float_chw(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0


def test_sampled_frames_are_the_video_frames(pusht, lr):
    frames = _all_frames(pusht / "videos" / "observation.image" / "chunk-000" / "file-000.mp4")
    fps = json.loads((pusht / "meta" / "info.json").read_text())["fps"]
    start = {r["episode_index"]: r["videos/observation.image/from_timestamp"] for r in lr.episode_rows(pusht)}
    length = {r["episode_index"]: r["length"] for r in lr.episode_rows(pusht)}
    rb = load_lerobot(pusht, batch_size=24)
    torch.manual_seed(1)
    batch = rb.sample()
    assert batch["observation", "image"].shape == (24, 3, 96, 96)
    assert batch["observation", "image"].dtype == torch.float32
    for i in range(24):
        e, f = int(batch["episode"][i]), int(batch["frame"][i])
        pos = round(start[e] * fps) + f
        torch.testing.assert_close(batch["observation", "image"][i], _as_float_chw(frames[pos : pos + 1])[0])
        nxt = pos if f == length[e] - 1 else pos + 1
        torch.testing.assert_close(batch["next", "observation", "image"][i], _as_float_chw(frames[nxt : nxt + 1])[0])
    assert "video_ref" not in batch.keys()


def test_whole_dataset_decodes_in_order(pusht):
    frames = _all_frames(pusht / "videos" / "observation.image" / "chunk-000" / "file-000.mp4")
    td = load_lerobot(pusht)[:]
    torch.testing.assert_close(td["observation", "image"], _as_float_chw(frames))


def test_without_pyav_sampling_names_the_extra(pusht, monkeypatch):
    monkeypatch.setitem(sys.modules, "av", None)
    rb = load_lerobot(pusht, batch_size=4)  # loading needs no decoder; the state data is usable
    with pytest.raises(ImportError, match=r"pip install rlblocks\[video\]"):
        rb.sample()
    td = load_lerobot(pusht, video=False)[:]
    assert ("observation", "image") not in td.keys(include_nested=True)
    assert td["observation", "state"].shape == (160, 2)


def test_v21_per_episode_videos(pusht, tmp_path, lr):
    """v2.1 keeps one mp4 per episode, timestamps from 0: build such a copy and read it back."""
    import pyarrow.parquet as pq

    pytest.importorskip("av")
    root = tmp_path / "pusht_v21"
    (root / "meta").mkdir(parents=True)
    info = json.loads((pusht / "meta" / "info.json").read_text())
    info.update(codebase_version="v2.1", data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": lr.tasks_of(pusht)[0]}) + "\n")
    frames = _all_frames(pusht / "videos" / "observation.image" / "chunk-000" / "file-000.mp4")
    table = lr.frames_table(pusht)
    with open(root / "meta" / "episodes.jsonl", "w") as fh:
        for row in lr.episode_rows(pusht):
            e, a, n = row["episode_index"], row["dataset_from_index"], row["length"]
            fh.write(json.dumps({"episode_index": e, "tasks": row["tasks"], "length": n}) + "\n")
            (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
            pq.write_table(table.slice(a, n), root / "data" / "chunk-000" / f"episode_{e:06d}.parquet")
            enc = VideoEncoder(root / "videos" / "chunk-000" / "observation.image" / f"episode_{e:06d}.mp4",
                               info["fps"], 96, 96)
            enc.write(frames[a : a + n])
            enc.close()
    td = load_lerobot(root)[:]
    assert td["observation", "image"].shape == (160, 3, 96, 96)
    for row in lr.episode_rows(pusht):
        e, a, n = row["episode_index"], row["dataset_from_index"], row["length"]
        own = _all_frames(root / "videos" / "chunk-000" / "observation.image" / f"episode_{e:06d}.mp4")
        torch.testing.assert_close(td["observation", "image"][a : a + n], _as_float_chw(own))
