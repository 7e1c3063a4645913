"""Dump lerobot's own video windows (delta_timestamps on observation.image) on tests/data/lerobot/pusht_video.

Run in the separate venv of make_reference.py (README.md here), with torchcodec 1.0 and the system FFmpeg there
(lerobot 0.4.4's "pyav" backend needs torchvision's VideoReader, which torchvision 0.29 no longer has):

    HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 /tmp/lerobot-venv/bin/python \
        tests/data/lerobot_windows/make_video_reference.py

Writes pusht_video_image.npz: ``rows``, ``offsets`` (s), ``image`` (``uint8 [rows, T, C, H, W]``, lerobot's float frames
times 255, which is exact for x / 255), ``image_is_pad``, ``episode_index``, ``frame_index``.
"""

from pathlib import Path

import lerobot
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

HERE = Path(__file__).resolve().parent
OFFSETS = [-0.3, -0.1, 0.0, 0.2]


def main():
    ds = LeRobotDataset("local/pusht_video", root=HERE.parent / "lerobot" / "pusht_video", video_backend="torchcodec",
                        delta_timestamps={"observation.image": OFFSETS})
    rows, start = [], 0
    for ep in sorted(ds.meta.episodes["episode_index"]):
        length = ds.meta.episodes[ep]["length"]
        rows += [start + i for i in (0, 1, 2, 3, length // 2, length - 3, length - 2, length - 1)]
        start += length
    items = [ds[i] for i in rows]
    image = np.stack([it["observation.image"].numpy() for it in items])
    as_u8 = np.round(image * 255).astype(np.uint8)
    assert np.array_equal(as_u8.astype(np.float32) / 255, image), "lerobot's frames are not x / 255 of uint8 x"
    np.savez_compressed(HERE / "pusht_video_image.npz", rows=np.array(rows), offsets=np.array(OFFSETS), image=as_u8,
                        image_is_pad=np.stack([it["observation.image_is_pad"].numpy() for it in items]),
                        episode_index=np.stack([it["episode_index"].numpy() for it in items]),
                        frame_index=np.stack([it["frame_index"].numpy() for it in items]), lerobot=lerobot.__version__)


if __name__ == "__main__":
    main()
