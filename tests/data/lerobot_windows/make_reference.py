"""Dump lerobot's own LeRobotDataset windows (delta_timestamps) on tests/data/lerobot, as reference outputs.

Run in a separate venv holding lerobot 0.4.4 (see README.md here), never in the project's venv:

    HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 /tmp/lerobot-venv/bin/python tests/data/lerobot_windows/make_reference.py
"""

import json
from pathlib import Path

import lerobot
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.utils import check_delta_timestamps

HERE = Path(__file__).resolve().parent
DATA = HERE.parent / "lerobot"
CASES = {
    "reach": dict(dataset="reach", episodes=None, delta_timestamps={
        "observation.state": [-0.2, -0.12, -0.04, 0.0],
        "action": [i / 25 for i in range(10)],
        "next.reward": [-0.04, 0.0, 0.04],
    }),
    "reach_subset": dict(dataset="reach", episodes=[3, 7, 12], delta_timestamps={
        "observation.state": [-0.08, -0.04, 0.0],
        "action": [0.0, 0.04, 0.08, 0.12, 0.16],
    }),
    "pusht_video": dict(dataset="pusht_video", episodes=None, delta_timestamps={
        "observation.state": [-0.2, -0.1, 0.0],
        "action": [i / 10 for i in range(10)],
        "next.success": [0.0, 0.1],
    }),
}
# offsets probed against lerobot's tolerance check (1e-4 s), at each dataset's fps
PROBES = [0.0, 0.04, 0.04 + 5e-5, 0.04 + 2e-4, 0.1, 0.1 + 9e-5, 0.1 + 1.1e-4, -0.3, -0.02, 0.05, 1.0]


def positions(ds) -> list[int]:
    """Rows (0..len-1) at each episode's first three frames, middle and last three frames."""
    out, start = [], 0
    for ep in sorted(ds.meta.episodes["episode_index"]) if ds.episodes is None else ds.episodes:
        length = ds.meta.episodes[ep]["length"]
        out += [start + i for i in (0, 1, 2, length // 2, length - 3, length - 2, length - 1)]
        start += length
    return out


def main():
    manifest = {"lerobot": lerobot.__version__, "cases": {}, "tolerance": {}}
    for name, case in CASES.items():
        ds = LeRobotDataset(f"local/{case['dataset']}", root=DATA / case["dataset"], episodes=case["episodes"],
                            delta_timestamps=case["delta_timestamps"], video_backend="pyav")
        ds._query_videos = lambda timestamps, ep_idx: {}  # non-video features only (frames are checked elsewhere)
        rows = positions(ds)
        arrays = {}
        for key in [*case["delta_timestamps"], *(f"{k}_is_pad" for k in case["delta_timestamps"]),
                    "index", "episode_index", "frame_index"]:
            arrays[key] = np.stack([ds[i][key].numpy() for i in rows])
        np.savez_compressed(HERE / f"{name}.npz", rows=np.array(rows), **arrays)
        manifest["cases"][name] = {**case, "rows": rows, "fps": ds.fps}
    for fps in (10, 25):
        manifest["tolerance"][str(fps)] = {repr(p): check_delta_timestamps({"k": [p]}, fps, 1e-4, False)
                                           for p in PROBES}
    (HERE / "cases.json").write_text(json.dumps(manifest, indent=1) + "\n")


if __name__ == "__main__":
    main()
