"""Video frames of LeRobot datasets through PyAV (``pip install rlblocks[video]``): lazy decoding and h264 encoding.

The reader stores, for each video feature, a reference per frame (which mp4, which timestamp in it) and
:class:`LeRobotFrames` decodes the referenced frames when a batch is sampled, as ``float32 [C, H, W]`` in
[0, 1] (the layout and range of lerobot's own dataset class, which its image statistics assume).
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDictBase
from torchrl.envs import Transform

from .lerobot_format import LeRobotFormatError

VIDEO_REF = "video_ref"


def require_av():
    """Import PyAV or fail with the install line."""
    try:
        import av
    except ImportError as err:
        raise ImportError(
            "decoding or encoding LeRobot video features needs PyAV: `pip install rlblocks[video]` (or `pip install "
            "av`); pass video=False to load_lerobot to skip the video features."
        ) from err
    return av


def decode_frames(path: Path, times: np.ndarray, fps: float) -> np.ndarray:
    """Frames of ``path`` at ``times`` (seconds) as ``uint8 [n, H, W, 3]``; each must lie within half a frame.

    A file that PyAV cannot read, or that lacks a frame, raises :class:`LeRobotFormatError` naming the path.
    """
    av = require_av()
    tol = 0.5 / fps
    out: list = [None] * len(times)
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise LeRobotFormatError(f"{path}: holds no video stream.")
            stream = container.streams.video[0]
            frames, frame, frame_t = None, None, -np.inf
            for i in np.argsort(times, kind="stable"):
                t = float(times[i])
                if frames is None or t < frame_t - tol or t > frame_t + 2.0:
                    container.seek(max(int(t / stream.time_base), 0), stream=stream, backward=True)
                    frames, frame, frame_t = container.decode(stream), None, -np.inf
                while frame is None or frame_t < t - tol:
                    frame = next(frames, None)
                    if frame is None:
                        raise LeRobotFormatError(f"{path}: no frame at {t:.4f} s (the video ends earlier); the file "
                                                 "is truncated.")
                    frame_t = float(frame.pts * stream.time_base)
                if abs(frame_t - t) > tol:
                    raise LeRobotFormatError(f"{path}: no frame within {tol:.4f} s of {t:.4f} s (nearest "
                                             f"{frame_t:.4f} s).")
                out[i] = frame.to_ndarray(format="rgb24")
    except av.error.FFmpegError as err:
        raise LeRobotFormatError(f"{path}: PyAV cannot decode it ({type(err).__name__}: {err}); the file is truncated "
                                 "or corrupt.") from err
    return np.stack(out)


class LeRobotFrames(Transform):
    """Replay-buffer transform that adds the task strings and decodes video frames of a sampled batch.

    Args:
        tasks: task strings indexed by ``task_index``.
        videos: TorchRL key of each video feature.
        video_files: the mp4 paths that the stored ``("video_ref", *key, "file")`` indices point into.
        fps: the dataset frame rate (sets the timestamp tolerance).
    """

    def __init__(self, tasks: list[str], videos: list, video_files: list[Path], fps: float):
        super().__init__(in_keys=[], out_keys=[])
        self.tasks, self.videos, self.video_files, self.fps = list(tasks), list(videos), list(video_files), fps

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # A buffer may hand over its storage itself (rb[:]): work on a shallow copy so no transform writes into it.
        tensordict = tensordict.copy()
        if "task_index" in tensordict.keys():
            index = tensordict["task_index"]
            picked = np.array(self.tasks, dtype=object)[index.cpu().numpy()]
            strings = picked.tolist() if isinstance(picked, np.ndarray) else str(picked)
            # a single frame (rb[i]) has a 0-dim index: one string, not a stack
            tensordict.set("task", strings if isinstance(strings, str) else NonTensorStack.from_list(strings))
        for key in self.videos:
            key = key if isinstance(key, tuple) else (key,)
            for prefix in ((), ("next",)):
                ref = (*prefix, VIDEO_REF, *key)
                if ref not in tensordict.keys(include_nested=True):
                    continue
                tensordict.set((*prefix, *key), self._decode(tensordict.get(ref), key, tensordict.get("episode", None)))
        if VIDEO_REF in tensordict.keys():
            tensordict = tensordict.exclude(VIDEO_REF, ("next", VIDEO_REF))
        return tensordict

    _call = forward

    def _decode(self, ref: TensorDictBase, key: tuple, episode: torch.Tensor | None = None) -> torch.Tensor:
        shape = ref.batch_size
        files, times = ref["file"].reshape(-1).cpu().numpy(), ref["time"].reshape(-1).cpu().numpy()
        frames = None
        for f in np.unique(files):
            rows = np.nonzero(files == f)[0]
            try:
                decoded = decode_frames(self.video_files[int(f)], times[rows], self.fps)
            except LeRobotFormatError as err:
                eps = "?" if episode is None else sorted(set(episode.reshape(-1).cpu().numpy()[rows].tolist()))
                raise LeRobotFormatError(
                    f"video {key} of episodes {eps}: {err} Re-download the dataset or re-record those episodes; or "
                    "load without video (video=False) or without those episodes (episodes=[...])."
                ) from err
            if frames is None:
                frames = np.empty((len(files), *decoded.shape[1:]), np.uint8)
            frames[rows] = decoded
        pixels = torch.from_numpy(frames).permute(0, 3, 1, 2).float().div_(255.0)
        return pixels.reshape(*shape, *pixels.shape[1:]).to(ref.device)


class VideoEncoder:
    """Append ``uint8 [T, H, W, 3]`` frames to an h264/yuv420p mp4 (lerobot's layout: keyframe every 2, crf 30)."""

    def __init__(self, path: Path, fps: int, width: int, height: int, *, codec: str = "libx264", gop: int = 2):
        av = require_av()
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.frames, self._av = path, 0, av
        self.container = av.open(str(path), mode="w")
        self.stream = self.container.add_stream(codec, rate=fps)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        self.stream.codec_context.time_base = Fraction(1, fps)
        self.stream.options = {"g": str(gop), "crf": "30"}

    def write(self, frames: np.ndarray) -> None:
        for image in frames:
            frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = self.frames
            self.frames += 1
            for packet in self.stream.encode(frame):
                self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode(None):
            self.container.mux(packet)
        self.container.close()


def probe_video_info(path: Path) -> dict:
    """The ``info`` block lerobot stores for a video feature in info.json."""
    av = require_av()
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        ctx = stream.codec_context
        return {
            "video.height": ctx.height,
            "video.width": ctx.width,
            "video.codec": ctx.name,
            "video.pix_fmt": ctx.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(round(float(stream.average_rate))),
            "video.channels": 3,
            "has_audio": len(container.streams.audio) > 0,
        }


def concat_videos(out, parts: list[tuple[Path, int]], fps: int) -> None:
    """Write to ``out`` (an mp4) the first ``n`` frames of each ``(path, n)`` in ``parts``, one after the other.

    Remuxes the packets (no re-encoding): every part must hold the same codec parameters (the writer's h264
    encodes at one size do), and each part's packets are shifted by the frames before it (``n / fps`` seconds).
    """
    av = require_av()
    offset = Fraction(0)
    with av.open(str(out), mode="w", format="mp4") as output:
        stream = None
        for path, n in parts:
            end = Fraction(n, fps) - Fraction(1, 2 * fps)  # frames at or after n / fps belong to no committed episode
            with av.open(str(path)) as source:
                src = source.streams.video[0]
                if stream is None:
                    stream = output.add_stream_from_template(src)
                base = src.time_base
                shift = round(offset / base)
                for packet in source.demux(src):
                    if packet.dts is None or packet.pts is None:  # the demuxer's end-of-stream flush packet
                        continue
                    if packet.pts * base > end:
                        continue
                    packet.pts, packet.dts = packet.pts + shift, packet.dts + shift
                    packet.stream = stream
                    output.mux(packet)
            offset += Fraction(n, fps)
