"""LeRobot datasets of growing size: rlblocks' ``load_lerobot`` (in memory and memory-mapped) vs lerobot's
``LeRobotDataset``, same files, same run.

Writes synthetic LeRobot v3.0 datasets with :class:`LeRobotWriter` into a scratch folder (default
``/tmp/rlblocks-lerobot-io``): ``state-1e5``, ``state-1e6``, ``state-1e7`` (episodes of 1000 frames; 50-float state,
6-float action, reward, terminated) and ``video-2e4`` (the same plus a 96x96 h264 video feature, episodes of 500
frames). A dataset already there is reused when its ``bench-spec.json`` matches; otherwise the script stops and
names ``--rewrite``. Then each measurement runs in a fresh one-thread subprocess (so its peak RSS, ``VmHWM`` from
``/proc/self/status``, is that load's); the first loads (cache builds) once, the others ``--rounds`` times
interleaved (memory, memmap reuse, lerobot reuse, memory, ...), reported as medians, with ours / lerobot as the median
of the per-round ratios (the machine is shared: ratios within a round are the steadier figure):

- load: ``load_lerobot(root)`` (memory), ``load_lerobot(root, storage="memmap")`` (first: builds the cache; reuse:
  opens it), ``LeRobotDataset(repo_id, root=root)`` (first: ``datasets`` converts the parquet files into its arrow
  cache, ``HF_DATASETS_CACHE`` under the scratch folder; reuse: maps that cache);
- random sampling, frames/s: ours ``rb.sample()`` of 256 (uniform); lerobot a shuffled ``DataLoader(batch_size=256,
  num_workers=0)``, its training path;
- single-frame access, frames/s: ``rb[i]`` / ``ds[i]`` at random ``i`` (with video: the decoded frame; ours also
  decodes the successor ``("next", key)``);
- batched video decode, frames/s: ours ``rb.sample()`` of 32 (PyAV, the default); lerobot 32 ``ds[i]`` (torchcodec:
  its PyAV path needs torchvision's removed ``VideoReader``);
- on the video dataset, also ours with ``next_video=False`` ("no next"): lerobot's own output, one float32 frame an
  index (the default decodes each frame's successor too, twice the frames).

Peak RSS is reported above the interpreter's own peak after its imports (torch alone maps ~500 MiB); it counts the
pages of memory-mapped files a process touched (page cache: shared, and reclaimed under pressure), so the private
memory at the end (``RssAnon``, also above the imports) is given beside it. lerobot runs in
its own venv (``--lerobot-python``; lerobot 0.4.4 --no-deps beside torch 2.14, see /work/shared/DESIGN.md), opened
offline (``HF_HUB_OFFLINE=1``). ``--memory-max`` (default 10^6) skips the in-memory load above that many frames
(10^7 x 56 floats, next observation included, is ~5 GB of tensors plus the arrow table while reading).

``--baseline DIR`` adds the loads of another rlblocks (``DIR/rlblocks``: e.g. an earlier commit unpacked with ``git
archive``) to the same interleaved rounds, so before/after come from one run. Single-frame and video rates are also
given by each process's CPU time (steadier than the wall clock on a shared machine).

    .venv/bin/python bench/lerobot_io.py                          # all four datasets
    .venv/bin/python bench/lerobot_io.py --sizes 100000 --video-frames 4000 --scratch /tmp/lrio-small  # smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from rlblocks.imitation.lerobot import LeRobotWriter

STATE_DIM, ACTION_DIM, FPS = 50, 6, 30

_STATUS = """
def status():
    fields = dict(line.split(":", 1) for line in open("/proc/self/status"))
    return {k: int(fields[k].split()[0]) // 1024 for k in ("VmHWM", "VmRSS", "RssAnon", "RssFile")}
"""

OURS_SIDE = _STATUS + r"""
import json, sys, time
import numpy as np, torch
from rlblocks.imitation.lerobot import load_lerobot
torch.set_num_threads(1)
root, cache, storage, video, n_batches, n_single, n_video = sys.argv[1], sys.argv[2], sys.argv[3], \
    sys.argv[4] == "1", *map(int, sys.argv[5:8])
next_video = sys.argv[8] == "1" if len(sys.argv) > 8 else True
base = status()
t = time.perf_counter()
rb = load_lerobot(root, storage=storage, cache_dir=cache, batch_size=256, progress=False,
                  **({} if next_video else {"next_video": False}))
out = {"load_s": time.perf_counter() - t, "built": rb.meta.cache_built, "n": len(rb)}
loaded = status()
rng = np.random.default_rng(0)
if not video:
    rb.sample()
    t = time.perf_counter()
    for _ in range(n_batches):
        rb.sample()
    out["sample_fps"] = n_batches * 256 / (time.perf_counter() - t)
rb[0]
t, c = time.perf_counter(), time.process_time()
for i in rng.integers(0, len(rb), n_single):
    rb[int(i)]
out["single_fps"], out["single_cpu_fps"] = n_single / (time.perf_counter() - t), n_single / (time.process_time() - c)
if video:
    rb.sample(32)
    t, c = time.perf_counter(), time.process_time()
    for _ in range(n_video):
        rb.sample(32)
    out["video32_fps"], out["video32_cpu_fps"] = n_video * 32 / (time.perf_counter() - t), \
        n_video * 32 / (time.process_time() - c)
end = status()
out.update(peak_load=loaded["VmHWM"] - base["VmHWM"], peak_end=end["VmHWM"] - base["VmHWM"],
           anon_end=end["RssAnon"] - base["RssAnon"], base=base["VmHWM"])
print(json.dumps(out))
"""

LEROBOT_SIDE = _STATUS + r"""
import json, sys, time
import numpy as np, torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
torch.set_num_threads(1)
root, video, n_batches, n_single, n_video = sys.argv[1], sys.argv[2] == "1", *map(int, sys.argv[3:6])
base = status()
t = time.perf_counter()
ds = LeRobotDataset("local/bench", root=root, video_backend="torchcodec")
out = {"load_s": time.perf_counter() - t, "n": len(ds)}
loaded = status()
rng = np.random.default_rng(0)
if not video:
    loader = iter(torch.utils.data.DataLoader(ds, batch_size=256, shuffle=True, num_workers=0,
                                              generator=torch.Generator().manual_seed(0)))
    next(loader)
    t = time.perf_counter()
    for _ in range(n_batches):
        next(loader)
    out["sample_fps"] = n_batches * 256 / (time.perf_counter() - t)
ds[0]
t, c = time.perf_counter(), time.process_time()
for i in rng.integers(0, len(ds), n_single):
    ds[int(i)]
out["single_fps"], out["single_cpu_fps"] = n_single / (time.perf_counter() - t), n_single / (time.process_time() - c)
if video:
    t, c = time.perf_counter(), time.process_time()
    for _ in range(n_video):
        for i in rng.integers(0, len(ds), 32):
            ds[int(i)]
    out["video32_fps"], out["video32_cpu_fps"] = n_video * 32 / (time.perf_counter() - t), \
        n_video * 32 / (time.process_time() - c)
end = status()
out.update(peak_load=loaded["VmHWM"] - base["VmHWM"], peak_end=end["VmHWM"] - base["VmHWM"],
           anon_end=end["RssAnon"] - base["RssAnon"], base=base["VmHWM"])
print(json.dumps(out))
"""


def spec_of(frames: int, video: bool) -> dict:
    return {"frames": frames, "video": video, "state_dim": STATE_DIM, "action_dim": ACTION_DIM, "fps": FPS,
            "episode_len": 500 if video else 1000, "layout": 1}


def episode(T: int, seed: int, video: bool) -> TensorDict:
    """One synthetic episode: Gaussian state/action/reward; with video, a bright square moving over a gradient."""
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({"observation": torch.randn(T, STATE_DIM, generator=g),
                     "action": torch.randn(T, ACTION_DIM, generator=g),
                     ("next", "reward"): torch.randn(T, 1, generator=g),
                     ("next", "terminated"): torch.zeros(T, 1, dtype=torch.bool)}, batch_size=[T])
    if video:
        side = 96
        ramp = torch.arange(side, dtype=torch.int32)
        pixels = ((ramp[:, None] + ramp[None, :] + seed * 7) % 256).to(torch.uint8)
        pixels = pixels[None, :, :, None].expand(T, side, side, 3).clone()
        pixels[..., 1] = 255 - pixels[..., 1]
        t = torch.arange(T)
        x, y = (t * 2 + seed) % (side - 16), (t * 3 + seed) % (side - 16)
        for i in range(T):
            pixels[i, int(y[i]):int(y[i]) + 16, int(x[i]):int(x[i]) + 16] = torch.tensor([250, 40, 40],
                                                                                     dtype=torch.uint8)
        td["pixels"] = pixels
    return td


def ensure_dataset(root: Path, frames: int, video: bool, rewrite: bool) -> float | None:
    """Write the dataset at ``root`` unless a matching one is there; seconds the write took (None: reused)."""
    spec, marker = spec_of(frames, video), root / "bench-spec.json"
    if root.exists():
        if marker.is_file() and json.loads(marker.read_text()) == spec and (root / "meta" / "info.json").is_file():
            return None
        if not rewrite:
            raise SystemExit(f"{root} exists but is not this benchmark's dataset of {frames} frames (its "
                             f"bench-spec.json differs or is missing); pass --rewrite to replace it, or another "
                             "--scratch.")
    T = spec["episode_len"]
    if frames % T:
        raise SystemExit(f"--sizes / --video-frames must be multiples of the episode length {T}, got {frames}")
    t = time.perf_counter()
    with LeRobotWriter(root, fps=FPS, fsync=False, overwrite=root.exists()) as writer:
        for e in range(frames // T):
            writer.add_episode(episode(T, e, video), task="synthetic")
    marker.write_text(json.dumps(spec))
    return time.perf_counter() - t


def run_side(cmd: list[str], env: dict) -> dict:
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode:
        return {"error": out.stderr.strip().splitlines()[-1][:200] if out.stderr.strip() else f"rc {out.returncode}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure(root: Path, scratch: Path, video: bool, args) -> dict[str, list[dict]]:
    """Every measurement of one dataset: each loader's runs (the first loads once; the others ``--rounds`` times,
    interleaved: memory, memmap reuse, lerobot reuse, memory, ...)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
           "HF_DATASETS_CACHE": str(scratch / "hf-datasets-cache"), "HF_LEROBOT_HOME": str(scratch / "hf-lerobot")}
    counts = [str(args.batches), str(args.single), str(args.video_batches)]
    cache, flag = scratch / "memmap-cache", "1" if video else "0"
    ours = [sys.executable, "-c", OURS_SIDE, str(root), str(cache)]
    before_env = {**env, "PYTHONPATH": args.baseline} if args.baseline else None
    lerobot = [args.lerobot_python, "-c", LEROBOT_SIDE, str(root), flag, *counts]
    frames = json.loads((root / "bench-spec.json").read_text())["frames"]
    with_lerobot = Path(args.lerobot_python).exists() and frames <= args.lerobot_max
    rows: dict[str, list[dict]] = {}
    _drop_entries(cache, root)
    rows["rlblocks memmap, first"] = [run_side([*ours, "memmap", flag, *counts], env)]
    if with_lerobot:
        shutil.rmtree(scratch / "hf-datasets-cache", ignore_errors=True)
        rows["lerobot 0.4.4, first"] = [run_side(lerobot, env)]
    for _ in range(args.rounds):
        for label, side_env in (("rlblocks", env), ("rlblocks baseline", before_env)):
            if side_env is None:
                continue
            if frames <= args.memory_max:
                rows.setdefault(f"{label} memory", []).append(run_side([*ours, "memory", flag, *counts], side_env))
            rows.setdefault(f"{label} memmap, reuse", []).append(run_side([*ours, "memmap", flag, *counts], side_env))
        if video:  # lerobot's own output: one float32 frame an index, no successor (next_video=False)
            if frames <= args.memory_max:
                rows.setdefault("rlblocks memory, no next", []).append(
                    run_side([*ours, "memory", flag, *counts, "0"], env))
            rows.setdefault("rlblocks memmap, reuse, no next", []).append(
                run_side([*ours, "memmap", flag, *counts, "0"], env))
        if with_lerobot:
            rows.setdefault("lerobot 0.4.4, reuse", []).append(run_side(lerobot, env))
    shutil.rmtree(scratch / "hf-datasets-cache", ignore_errors=True)
    order = ("rlblocks memory", "rlblocks memmap, first", "rlblocks memmap, reuse", "rlblocks memory, no next",
             "rlblocks memmap, reuse, no next", "rlblocks baseline memory", "rlblocks baseline memmap, reuse",
             "lerobot 0.4.4, first", "lerobot 0.4.4, reuse")
    return {k: rows[k] for k in order if k in rows}


def _drop_entries(cache: Path, root: Path) -> None:
    """Remove this benchmark's memmap cache entries of ``root`` (inside the scratch folder), so that 'first' builds."""
    if cache.is_dir():
        for entry in cache.iterdir():
            if entry.name.startswith(f"{root.name}-"):
                shutil.rmtree(entry)


def _median(runs: list[dict]) -> dict:
    """The median of each measurement over the runs; a failed run instead, if any failed."""
    failed = [r for r in runs if "error" in r]
    if failed:
        return failed[0]
    return {k: statistics.median(r[k] for r in runs) for k in runs[0] if isinstance(runs[0][k], int | float)}


def table(results: dict[str, dict[str, list[dict]]]) -> str:
    head = ("| dataset | loader | load s | peak RSS MiB: load / end (private at end) | frames/s: random 256-batches | "
            "single `[i]` | video batch of 32 | single (CPU) | video 32 (CPU) |")
    lines = [head, "|---|---|---|---|---|---|---|---|---|"]
    for name, rows in results.items():
        for loader, runs in rows.items():
            r = _median(runs)
            if "error" in r:
                lines.append(f"| {name} | {loader} | failed: {r['error']} | | | | | | |")
                continue
            cells = [f"{r[key]:,.0f}" if key in r else "" for key in ("sample_fps", "single_fps", "video32_fps",
                                                                       "single_cpu_fps", "video32_cpu_fps")]
            lines.append(f"| {name} | {loader} | {r['load_s']:.2f} | {r['peak_load']:,.0f} / {r['peak_end']:,.0f} "
                         f"({r['anon_end']:,.0f}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ratios(results: dict[str, dict[str, list[dict]]]) -> str:
    """ours / lerobot per dataset, reuse against reuse: the median of the per-round ratios, and their range."""
    lines = []
    for name, rows in results.items():
        peer = rows.get("lerobot 0.4.4, reuse", [])
        if not peer or any("error" in r for r in peer):
            continue
        for loader in ("rlblocks memory", "rlblocks memmap, reuse", "rlblocks memory, no next",
                       "rlblocks memmap, reuse, no next", "rlblocks baseline memory",
                       "rlblocks baseline memmap, reuse"):
            runs = rows.get(loader, [])
            if len(runs) != len(peer) or any("error" in r for r in runs):
                continue
            parts = []
            for key, what in (("load_s", "load time"), ("sample_fps", "random batches"), ("single_fps", "single"),
                              ("video32_fps", "video32"), ("single_cpu_fps", "single (CPU)"),
                              ("video32_cpu_fps", "video32 (CPU)")):
                if key in runs[0] and key in peer[0]:
                    per = [a[key] / b[key] for a, b in zip(runs, peer, strict=True)]
                    parts.append(f"{what} {statistics.median(per):.2f}x [{min(per):.2f}-{max(per):.2f}]")
            lines.append(f"- {name}, {loader} / lerobot reuse: " + ", ".join(parts))
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scratch", type=Path, default=Path("/tmp/rlblocks-lerobot-io"))
    parser.add_argument("--sizes", type=int, nargs="*", default=[100_000, 1_000_000, 10_000_000])
    parser.add_argument("--video-frames", type=int, default=20_000, help="0: no video dataset")
    parser.add_argument("--memory-max", type=int, default=1_000_000, help="largest dataset loaded in memory")
    parser.add_argument("--lerobot-max", type=int, default=10_000_000, help="largest dataset lerobot loads")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the loads that reuse a cache")
    parser.add_argument("--batches", type=int, default=20, help="random 256-batches timed")
    parser.add_argument("--single", type=int, default=300, help="single-frame accesses timed")
    parser.add_argument("--video-batches", type=int, default=15, help="video 32-batches timed")
    parser.add_argument("--lerobot-python", default="/tmp/lerobot-venv/bin/python")
    parser.add_argument("--baseline", help="a folder holding another rlblocks package (rlblocks/, e.g. an earlier "
                        "commit unpacked with git archive): its loads run too (PYTHONPATH), in the same rounds")
    parser.add_argument("--rewrite", action="store_true", help="replace a scratch dataset that differs")
    parser.add_argument("--drop", action="store_true", help="delete each dataset once measured (disk)")
    parser.add_argument("--out", type=Path, help="also write the markdown report here (and the raw numbers beside it, "
                        ".json)")
    args = parser.parse_args()
    args.scratch.mkdir(parents=True, exist_ok=True)
    plan = [(f"state-{n:.0e}".replace("+0", ""), n, False) for n in args.sizes]
    if args.video_frames:
        plan.append((f"video-{args.video_frames:.0e}".replace("+0", ""), args.video_frames, True))
    results, notes, load = {}, [], [os.getloadavg()]
    for name, frames, video in plan:
        root = args.scratch / "datasets" / name
        wrote = ensure_dataset(root, frames, video, args.rewrite)
        size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 2**20
        notes.append(f"{name}: {frames:,} frames, {size:,.0f} MiB on disk, "
                     + (f"written in {wrote:.0f} s" if wrote is not None else "reused"))
        print(notes[-1], flush=True)
        results[name] = measure(root, args.scratch, video, args)
        load.append(os.getloadavg())
        print(table({name: results[name]}), flush=True)
        if args.drop:
            shutil.rmtree(root)
            _drop_entries(args.scratch / "memmap-cache", root)
    report = "\n".join([
        f"Command: `{' '.join(['python', *sys.argv])}`", "",
        f"Scratch folder {args.scratch}; {os.cpu_count()} cores (shared); load average (1 min) "
        f"{min(x[0] for x in load):.1f}..{max(x[0] for x in load):.1f}; one thread per measurement, each in its own "
        "subprocess; peak RSS above the interpreter's peak after its imports.", "",
        *[f"- {n}" for n in notes], "", table(results), "", ratios(results)])
    print("\n" + report)
    if args.out:
        args.out.write_text(report + "\n")
        args.out.with_suffix(".json").write_text(json.dumps({"notes": notes, "load": load, "results": results}))


if __name__ == "__main__":
    main()
