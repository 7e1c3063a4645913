"""Video frames of a LeRobot dataset: rlblocks' ``load_lerobot`` vs lerobot's ``LeRobotDataset`` vs raw PyAV.

Same files, same run, rounds interleaved (ours, lerobot, raw PyAV, ...), each side in a fresh one-thread subprocess
(raw PyAV in this process); the median round is reported:

- single: ``rb[i]`` / ``ds[i]`` at random i (ours decodes the frame and its successor ``("next", key)``);
- batch32: random batches of 32 (ours ``rb.sample()``; lerobot has no batch access: 32 ``ds[i]``, as a
  ``DataLoader(num_workers=0)`` does);
- sequential: every frame in order, 32 at a time (ours ``rb[i:i+32]``, frames and successors as float32), against
  raw PyAV decoding the whole file to uint8 RGB (``container.decode`` + ``to_ndarray("rgb24")`` or a 1-thread
  reformatter, the faster); the opt-in outputs as rows of their own (``--variants``, all three reads): ``uint8``
  (``video_dtype=torch.uint8``), ``no next`` (``next_video=False``: one decoded frame per index, as lerobot's
  ``ds[i]`` returns) and both.

lerobot cannot be installed beside torch 2.14: its side runs in another venv (``--lerobot-python``, holding
lerobot 0.4.4 --no-deps, its dataset packages and torchcodec; see /work/shared/DESIGN.md) in a subprocess.
``--baseline DIR`` adds rows for another rlblocks (``DIR/rlblocks``, e.g. an earlier commit unpacked with
``git archive``), run in a subprocess with ``PYTHONPATH=DIR`` in the same interleaved rounds: before/after in one run.

    .venv/bin/python bench/lerobot_video.py [--dataset tests/data/lerobot/pusht_video] [--rounds 3] [--baseline DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from rlblocks.imitation.lerobot import load_lerobot

ROOT = Path(__file__).resolve().parents[1]
#: the sequential reads of load_lerobot's opt-in video outputs: row label -> its load_lerobot options (as strings)
VARIANTS = {"uint8": {"video_dtype": "uint8"}, "no next": {"next_video": False},
            "uint8, no next": {"video_dtype": "uint8", "next_video": False}}
#: frames a sequential read decodes at least (passes over a small dataset: 160 frames are ~10 ms of decoding)
SEQUENTIAL_FRAMES = 2000
LEROBOT_SIDE = r"""
import json, sys, time
import numpy as np, torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
torch.set_num_threads(1)
root, n_single, n_batches, backend = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
ds = LeRobotDataset("local/bench", root=root, video_backend=backend)
rng = np.random.default_rng(0)
ds[0]
out = {}
def timed(name, n, fn):
    w, c = time.perf_counter(), time.process_time()
    fn()
    out[name], out[name + "_cpu"] = n / (time.perf_counter() - w), n / (time.process_time() - c)
timed("single", n_single, lambda: [ds[int(i)] for i in rng.integers(0, len(ds), n_single)])
timed("batch32", n_batches * 32, lambda: [[ds[int(i)] for i in rng.integers(0, len(ds), 32)] for _ in range(n_batches)])
print(json.dumps(out))
"""


def _timed(out: dict, name: str, n: int, fn) -> None:
    """``out[name]``: ``n / seconds`` of ``fn()`` by the wall clock; ``out[name + "_cpu"]``: by this process's CPU time
    (all its threads: steadier than the wall clock on a loaded machine)."""
    w, c = time.perf_counter(), time.process_time()
    fn()
    out[name], out[name + "_cpu"] = n / (time.perf_counter() - w), n / (time.process_time() - c)


def ours(root: Path, backend: str, n_single: int, n_batches: int, storage: str = "memory",
         cache_dir: str | None = None, variants: str = "") -> dict:
    """Frames/s of single, batch32 and sequential reads; ``"single <variant>"``, ``"batch32 <variant>"`` and
    ``"sequential <variant>"`` for each of the ``variants`` (:data:`VARIANTS` labels separated by ``;``) as well: the
    same reads at the same random indices, on the opt-in outputs."""
    rb = load_lerobot(root, batch_size=32, video_backend=backend, progress=False, storage=storage, cache_dir=cache_dir)
    rng = np.random.default_rng(0)
    rb[0]
    out: dict = {}
    _timed(out, "single", n_single, lambda: [rb[int(i)] for i in rng.integers(0, len(rb), n_single)])
    _timed(out, "batch32", n_batches * 32, lambda: [rb.sample() for _ in range(n_batches)])
    _timed(out, "sequential", _passes(len(rb)) * len(rb), lambda: _sequential(rb))
    for label in filter(None, variants.split(";")):
        options = {k: getattr(torch, v) if k == "video_dtype" else v for k, v in VARIANTS[label].items()}
        lean = load_lerobot(root, batch_size=32, video_backend=backend, progress=False, storage=storage,
                            cache_dir=cache_dir, **options)
        lean[0:32]
        at = np.random.default_rng(0).integers(0, len(lean), n_single)  # the default row's indices
        _timed(out, f"single {label}", n_single, lambda rb=lean, at=at: [rb[int(i)] for i in at])
        _timed(out, f"batch32 {label}", n_batches * 32, lambda rb=lean: [rb.sample() for _ in range(n_batches)])
        _timed(out, f"sequential {label}", _passes(len(lean)) * len(lean), lambda rb=lean: _sequential(rb))
    return out


def _passes(n: int) -> int:
    """Passes over ``n`` frames that make a sequential read of at least :data:`SEQUENTIAL_FRAMES` frames."""
    return -(-SEQUENTIAL_FRAMES // n)


def _sequential(rb) -> None:
    """Every frame of ``rb`` in order, ``rb[i:i + 32]``, :func:`_passes` times over (an epoch loop)."""
    for _ in range(_passes(len(rb))):
        for i in range(0, len(rb), 32):
            rb[i:i + 32]


def ours_in(baseline: str | None, root: Path, backend: str, n_single: int, n_batches: int, storage: str,
            cache_dir: str, variants: str = "") -> dict:
    """:func:`ours` in a fresh one-thread subprocess; importing the rlblocks under ``baseline`` (``PYTHONPATH``) when
    given, else this one."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if baseline:
        env["PYTHONPATH"] = baseline
    code = ("import json, sys, torch; sys.path.insert(0, sys.argv[1]); torch.set_num_threads(1); "
            "from lerobot_video import ours; print(json.dumps(ours(*sys.argv[2:4], int(sys.argv[4]), "
            "int(sys.argv[5]), *sys.argv[6:9])))")
    out = subprocess.run([sys.executable, "-c", code, str(Path(__file__).parent), str(root), backend, str(n_single),
                          str(n_batches), storage, cache_dir, variants], capture_output=True, text=True, env=env,
                         check=False, cwd="/")
    if out.returncode:
        raise RuntimeError(f"baseline side failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def raw_pyav(files: list[Path]) -> dict:
    """Decode every frame to ``uint8`` RGB (passes over the files until :data:`SEQUENTIAL_FRAMES` frames), the fastest
    of PyAV's defaults (``to_ndarray``), a 1-thread reformatter, and that plus a 1-thread decoder (each best by the wall
    clock and by CPU time, separately)."""
    import av
    from av.video.reformatter import VideoReformatter

    runs = []
    for mode in ("default", "1-thread rgb", "1-thread decode and rgb"):
        n, t, c = 0, time.perf_counter(), time.process_time()
        while n < SEQUENTIAL_FRAMES:
            for path in files:
                with av.open(str(path)) as container:
                    stream, scaler = container.streams.video[0], VideoReformatter()
                    if mode == "1-thread decode and rgb":
                        stream.codec_context.thread_count = 1
                    for frame in container.decode(stream):
                        if mode == "default":
                            frame.to_ndarray(format="rgb24")
                        else:
                            scaler.reformat(frame, format="rgb24", threads=1).to_ndarray()
                        n += 1
        runs.append((n / (time.perf_counter() - t), n / (time.process_time() - c)))
    return {"sequential": max(r[0] for r in runs), "sequential_cpu": max(r[1] for r in runs)}


def lerobot(python: str, root: Path, n_single: int, n_batches: int, backend: str) -> dict:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    out = subprocess.run([python, "-c", LEROBOT_SIDE, str(root), str(n_single), str(n_batches), backend],
                         capture_output=True, text=True, env=env, check=False)
    if out.returncode:
        raise RuntimeError(f"lerobot side failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=ROOT / "tests" / "data" / "lerobot" / "pusht_video")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--n-single", type=int, default=300)
    parser.add_argument("--n-batches", type=int, default=15)
    parser.add_argument("--lerobot-python", default="/tmp/lerobot-venv/bin/python")
    parser.add_argument("--baseline", help="a folder holding another rlblocks package (rlblocks/): its rows too")
    parser.add_argument("--lerobot-backend", default="torchcodec", help="lerobot 0.4.4's pyav path needs "
                        "torchvision's removed VideoReader, so torchcodec is the one that runs")
    parser.add_argument("--storages", nargs="+", default=["memory", "memmap"], choices=["memory", "memmap"])
    parser.add_argument("--backends", nargs="+", default=["pyav", "torchcodec"], choices=["pyav", "torchcodec"])
    parser.add_argument("--cache-dir", default="/tmp/rlblocks-lerobot-video-cache", help="memmap caches (scratch)")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS),
                        help="opt-in outputs whose reads get rows of their own (not for --baseline)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    files = load_lerobot(args.dataset, progress=False).meta.video_files
    backends = [b for b in args.backends if b == "pyav" or _torchcodec_works()]
    rows: dict[str, list[dict]] = {}
    load = [os.getloadavg()]
    for _ in range(args.rounds):
        for backend in backends:
            for storage in args.storages:
                for label, where in (("", None), ("baseline ", args.baseline)):
                    if label and not where:
                        continue
                    got = ours_in(where, args.dataset.resolve(), backend, args.n_single, args.n_batches, storage,
                                  args.cache_dir, "" if label else ";".join(args.variants))
                    name = f"rlblocks {label}{storage} ({backend})"
                    for variant in (args.variants if not label else []):
                        rows.setdefault(f"{name}, {variant}", []).append(
                            {f"{read}{clock}": got.pop(f"{read} {variant}{clock}") for read in
                             ("single", "batch32", "sequential") for clock in ("", "_cpu")})
                    rows.setdefault(name, []).append(got)
        if Path(args.lerobot_python).exists():
            rows.setdefault(f"lerobot 0.4.4 ({args.lerobot_backend})", []).append(
                lerobot(args.lerobot_python, args.dataset, args.n_single, args.n_batches, args.lerobot_backend))
        rows.setdefault("raw PyAV", []).append(raw_pyav(files))
        load.append(os.getloadavg())
    print(f"dataset {args.dataset.name}: {sum(1 for _ in files)} video file(s); {args.rounds} interleaved rounds, "
          f"median; 1 thread each; load average (1 min) {min(x[0] for x in load):.1f}..{max(x[0] for x in load):.1f} "
          f"on {os.cpu_count()} cores (a shared machine)")
    peer = next((k for k in rows if k.startswith("lerobot")), None)
    for clock in ("", "_cpu"):
        what = "wall clock" if not clock else "CPU time of the process"
        print(f"\nframes/s by the {what}:\n")
        print(f"| {'frames/s':36} | {'single rb[i]':>12} | {'batch of 32':>12} | {'sequential':>12} |")
        print(f"|{'-' * 38}|{'-' * 14}|{'-' * 14}|{'-' * 14}|")
        for name, runs in rows.items():
            cells = [statistics.median(r[k + clock] for r in runs) if k + clock in runs[0] else None
                     for k in ("single", "batch32", "sequential")]
            print(f"| {name:36} | " + " | ".join(f"{c:12.0f}" if c is not None else f"{'-':>12}" for c in cells)
                  + " |")
        print()
        # the load moves between rounds: ratios within a round are the steadier comparison
        for name in (k for k in rows if k.startswith("rlblocks")):
            ours_runs = rows[name]
            parts = [f"sequential / raw PyAV {_ratio(ours_runs, rows['raw PyAV'], 'sequential' + clock)}"]
            if peer is not None and "single" in ours_runs[0]:
                parts = [f"single / lerobot {_ratio(ours_runs, rows[peer], 'single' + clock)}",
                         f"batch32 / lerobot {_ratio(ours_runs, rows[peer], 'batch32' + clock)}", *parts]
            print(f"- {name}: " + "; ".join(parts))
    print("\n(ratios: median of the per-round ratios, [each round's])")


def _torchcodec_works() -> bool:
    try:
        from torchcodec.decoders import VideoDecoder  # noqa: F401
    except (ImportError, RuntimeError, OSError):
        return False
    return True


def _ratio(a: list[dict], b: list[dict], key: str) -> str:
    per_round = [x[key] / y[key] for x, y in zip(a, b, strict=True)]
    return f"{statistics.median(per_round):.2f}x [{', '.join(f'{r:.2f}' for r in per_round)}]"


if __name__ == "__main__":
    main()
