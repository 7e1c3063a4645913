"""Write tests/data/lerobot/image_small with lerobot 0.4.4's own LeRobotDataset (an ``image`` feature, PNG in parquet).

Runs only in a venv with lerobot 0.4.4 (see /work/shared/DESIGN.md, "Facts checked 2026-12-18"), offline::

    HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 /tmp/lerobot-venv/bin/python tests/data/lerobot/make_image_small.py

Three episodes (9, 12 and 16 frames) of a 32x32 RGB image (a gradient, a moving square and a noisy patch, so
that the PNGs are neither trivial nor large), a 2-D state and a 2-D action, at 10 fps.
"""

import shutil
import sys
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

OUT = Path(__file__).resolve().parent / "image_small"
FEATURES = {
    "observation.image": {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    "action": {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]},
}


def frame_image(rng: np.random.Generator, episode: int, t: int) -> np.ndarray:
    y, x = np.mgrid[0:32, 0:32]
    img = np.zeros((32, 32, 3), np.uint8)
    img[..., 0] = (x * 8 + episode * 40) % 256
    img[..., 1] = (y * 8) % 256
    img[..., 2] = 64 * episode
    r, c = (2 + t) % 24, (3 + 2 * t) % 24
    img[r:r + 8, c:c + 8] = [255, 255 - 20 * t % 256, 30 * episode]
    img[24:30, 2:8] = rng.integers(0, 256, (6, 6, 3), dtype=np.uint8)
    return img


def main() -> None:
    if OUT.exists():
        if "--force" not in sys.argv:
            raise SystemExit(f"{OUT} exists; pass --force to rewrite it.")
        shutil.rmtree(OUT)
    rng = np.random.default_rng(0)
    ds = LeRobotDataset.create("rlblocks/image_small", fps=10, features=FEATURES, root=OUT, use_videos=False,
                               robot_type="synthetic")
    for episode, length in enumerate((9, 12, 16)):
        state = rng.normal(size=2).astype(np.float32)
        for t in range(length):
            action = rng.uniform(-1, 1, size=2).astype(np.float32)
            ds.add_frame({"observation.image": frame_image(rng, episode, t), "observation.state": state.copy(),
                          "action": action, "task": ["reach", "push"][episode % 2]})
            state = state + 0.1 * action
        ds.save_episode()
    ds.finalize()
    print("wrote", OUT)


if __name__ == "__main__":
    main()
