"""Video frames of LeRobot datasets: lazy decoding through kept-open decoders, and h264 encoding (PyAV).

The reader stores, for each video feature, a reference per frame (which mp4, which timestamp in it) and
:class:`LeRobotFrames` decodes the referenced frames when a batch is sampled, as ``float32 [C, H, W]`` in
[0, 1] (the layout and range of lerobot's own dataset class, which its image statistics assume).

Decoding a batch: the references (frames, successors, windows) are deduplicated, grouped by file and sorted by time;
each file's decoder comes from a :class:`DecoderCache` (kept open between batches, least recently used closed past
its size, reopened when the file changes on disk or in another process) and decodes forward, seeking only where a
keyframe lies between its position and the next wanted frame. Backends: PyAV (``pip install rlblocks[video]``, the
default) or torchcodec (``backend="torchcodec"``; needs torchcodec and the system FFmpeg libraries).
"""

from __future__ import annotations

import bisect
import os
import threading
from collections import OrderedDict
from fractions import Fraction
from pathlib import Path

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDictBase
from torchrl.envs import Transform

from .format import LeRobotFormatError

VIDEO_REF = "video_ref"
#: the decoding backends :class:`DecoderCache` takes; ``"pyav"`` is the default
BACKENDS = ("pyav", "torchcodec")
#: how many decoders a :class:`DecoderCache` keeps open by default (per process)
CACHE_SIZE = 16
#: frames of at most this many pixels are converted to RGB on one thread (larger ones on FFmpeg's automatic count)
SMALL_FRAME = 640 * 480
#: references per decode call up to which they are grouped in plain Python (numpy's per-call overhead dominates there)
SMALL_BATCH = 64
#: the pixel dtypes :class:`LeRobotFrames` outputs: ``float32`` in [0, 1] (the default) or ``uint8`` as stored
VIDEO_DTYPES = (torch.float32, torch.uint8)


def check_video_options(dtype, next_video) -> None:
    """Raise ``ValueError`` (naming the accepted values) for a video ``dtype`` or ``next_video`` flag out of range."""
    if not isinstance(dtype, torch.dtype) or dtype not in VIDEO_DTYPES:
        raise ValueError(f"video_dtype must be torch.float32 (frames in [0, 1], the default) or torch.uint8 (frames as "
                         f"stored, 0..255), got {dtype!r}.")
    if not isinstance(next_video, bool):
        raise ValueError(f"next_video must be True (decode the successor frames at ('next', key), the default) or "
                         f"False (leave them out), got {next_video!r}.")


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


def require_torchcodec():
    """Import torchcodec's ``VideoDecoder`` or fail with the install line."""
    try:
        from torchcodec.decoders import VideoDecoder
    except (ImportError, RuntimeError, OSError) as err:  # torchcodec raises RuntimeError when FFmpeg's libs are absent
        raise ImportError(
            "video_backend='torchcodec' needs torchcodec and the system FFmpeg libraries (`pip install torchcodec` "
            f"and e.g. `apt-get install ffmpeg`); it failed to load ({type(err).__name__}: {str(err)[:200]}). Use "
            "video_backend='pyav' (the default) instead."
        ) from err
    return VideoDecoder


class PyAVDecoder:
    """One video file kept open in PyAV: decodes frames at sorted times, seeking only past keyframes.

    A wanted time ``t`` is served by decoding forward from the current position unless ``t`` lies behind it or a
    keyframe more than two frames ahead of it precedes ``t`` (then one seek to that keyframe, by its exact timestamp).
    Each frame must lie within half a frame (``0.5 / fps``) of its time. Frames of at most :data:`SMALL_FRAME` pixels
    are decoded on one thread.
    """

    def __init__(self, path: Path, fps: float):
        av = require_av()
        self.path, self.tol, self._av = Path(path), 0.5 / fps, av
        self.lock = threading.Lock()
        try:
            self.container = av.open(str(path))
            if not self.container.streams.video:
                raise LeRobotFormatError(f"{path}: holds no video stream.")
            self.stream = self.container.streams.video[0]
            ctx = self.stream.codec_context
            if ctx.width * ctx.height <= SMALL_FRAME:
                # one decoding thread for small frames: handing a 96x96 frame between threads costs more than decoding
                # it, and FFmpeg's output is bit-exact whatever the thread count
                ctx.thread_count = 1
            base = self.stream.time_base
            self._base = float(base)
            #: presentation timestamps of the keyframes (in ``time_base`` units, sorted), from one pass over the packets
            self._key_pts = sorted(int(p.pts) for p in self.container.demux(self.stream)
                                   if p.is_keyframe and p.pts is not None)
            #: the same in seconds
            self.keyframes = [float(pts * base) for pts in self._key_pts]
        except av.error.FFmpegError as err:
            raise self._error(err) from err
        self._frames, self._frame, self._frame_t, self._rgb = None, None, -np.inf, None
        self._reformatter = av.video.reformatter.VideoReformatter()

    def _error(self, err) -> LeRobotFormatError:
        return LeRobotFormatError(f"{self.path}: PyAV cannot decode it ({type(err).__name__}: {err}); the file is "
                                  "truncated or corrupt.")

    def _seek(self, t: float) -> None:
        """Seek to the keyframe at or before ``t`` by its exact timestamp (a float rounded down can land one early)."""
        i = bisect.bisect_right(self.keyframes, t) - 1
        target = self._key_pts[i] if i >= 0 else (max(round(t / self._base), 0) if np.isfinite(t) else 0)
        self.container.seek(target, stream=self.stream, backward=True)
        self._frames, self._frame, self._frame_t = self.container.decode(self.stream), None, -np.inf
        self._rgb = None

    def _keyframe_before(self, t: float) -> float:
        i = bisect.bisect_right(self.keyframes, t + self.tol) - 1
        return self.keyframes[i] if i >= 0 else -np.inf

    def frames(self, times: np.ndarray) -> np.ndarray:
        """Frames at ``times`` (seconds, sorted ascending) as ``uint8 [n, H, W, 3]``."""
        out = None  # allocated at the first frame: each frame is copied once, into it
        try:
            for i, t in enumerate(map(float, times)):
                if self._frame is not None and abs(self._frame_t - t) <= self.tol:  # the frame just decoded again
                    out = self._put(out, i, len(times))
                    continue
                # seek when t is behind, or when a keyframe past the next two frames lets decoding skip frames
                # (no keyframe search when t is at most the frame after next: t + tol <= frame_t + 5 tol)
                far = t > self._frame_t + 4 * self.tol
                if (self._frames is None or t < self._frame_t - self.tol
                        or (far and self._keyframe_before(t) > self._frame_t + 5 * self.tol)):
                    self._seek(self._keyframe_before(t) if self.keyframes else t)
                if not self._advance(t):  # the seek landed past t (an odd index): decode from the start instead
                    self._seek(0.0)
                    if not self._advance(t):
                        raise LeRobotFormatError(f"{self.path}: no frame within {self.tol:.4f} s of {t:.4f} s "
                                                 f"(nearest {self._frame_t:.4f} s).")
                out = self._put(out, i, len(times))
        except self._av.error.FFmpegError as err:
            self._frames = None
            raise self._error(err) from err
        except LeRobotFormatError:
            self._frames = None
            raise
        return out if out is not None else np.empty((0, 0, 0, 3), np.uint8)

    def _put(self, out: np.ndarray | None, i: int, n: int) -> np.ndarray:
        """``out[i]`` = the current frame (``out`` made ``[n, H, W, 3]`` when None)."""
        rgb = self._array()
        if out is None:
            out = np.empty((n, *rgb.shape), np.uint8)
        out[i] = rgb
        return out

    def _array(self) -> np.ndarray:
        if self._rgb is None:
            # our own reformatter, not PyAV's per-thread one: that one's scaler threads, if made before a fork, hang
            # the child (a DataLoader worker) on its first conversion
            # (one scaler thread for small frames: starting threads costs ~20x the conversion of a 96x96 frame)
            threads = 1 if self._frame.width * self._frame.height <= SMALL_FRAME else 0
            plane = self._reformatter.reformat(self._frame, format="rgb24", threads=threads).planes[0]
            # a view of the RGB frame's rows (padded to ``line_size``): copied once, by ``_put``, not by to_ndarray too
            rows = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)
            self._rgb = rows[:, :plane.width * 3].reshape(plane.height, plane.width, 3)
        return self._rgb

    def _advance(self, t: float) -> bool:
        """Decode forward to the frame at ``t``; False when the decoder is already past it."""
        while self._frame is None or self._frame_t < t - self.tol:
            self._frame = next(self._frames, None)
            if self._frame is None:
                self._frames = None
                raise LeRobotFormatError(f"{self.path}: no frame at {t:.4f} s (the video ends earlier); the file is "
                                         "truncated.")
            self._frame_t, self._rgb = self._frame.pts * self._base, None
        return abs(self._frame_t - t) <= self.tol

    def close(self) -> None:
        self._frames = None
        self.container.close()


class TorchCodecDecoder:
    """One video file kept open in torchcodec (``seek_mode="exact"``); same contract as :class:`PyAVDecoder`."""

    def __init__(self, path: Path, fps: float):
        VideoDecoder = require_torchcodec()
        self.path, self.tol, self.lock = Path(path), 0.5 / fps, threading.Lock()
        try:
            self.decoder = VideoDecoder(str(path), seek_mode="exact", dimension_order="NHWC", num_ffmpeg_threads=1)
        except (RuntimeError, ValueError) as err:
            raise LeRobotFormatError(f"{path}: torchcodec cannot decode it ({type(err).__name__}: {err}); the file is "
                                     "truncated or corrupt.") from err

    def frames(self, times: np.ndarray) -> np.ndarray:
        """Frames at ``times`` (seconds, sorted ascending) as ``uint8 [n, H, W, 3]``."""
        times = np.asarray(times, np.float64)
        # a frame is "played at" [pts, pts + duration): ask a quarter frame in, so float rounding of t cannot fall back
        try:
            batch = self.decoder.get_frames_played_at(seconds=(times + self.tol / 2).tolist())
        except (RuntimeError, IndexError, ValueError) as err:
            raise LeRobotFormatError(f"{self.path}: no frames at {times.min():.4f}..{times.max():.4f} s ({err}); the "
                                     "file is truncated or corrupt.") from err
        got = batch.pts_seconds.numpy()
        far = np.abs(got - times) > self.tol
        if far.any():
            i = int(np.argmax(far))
            raise LeRobotFormatError(f"{self.path}: no frame within {self.tol:.4f} s of {times[i]:.4f} s (nearest "
                                     f"{got[i]:.4f} s).")
        return batch.data.numpy()

    def close(self) -> None:
        self.decoder = None


#: decoders a forked child inherited from its parent: unusable there, and kept so that they are never freed there
_INHERITED: list = []


class DecoderCache:
    """Open video decoders, one per file, in this process; the least recently used is dropped past ``size``.

    An entry is keyed by the file's path, size and modification time (a file changed on disk gets a fresh decoder)
    and belongs to the process that opened it: in a forked child (a ``DataLoader`` worker) the cache starts empty, and
    a pickled cache (a spawned child) carries only its settings. Decoding holds each decoder's lock, so the prefetch
    threads of a replay buffer may share one cache.
    """

    def __init__(self, size: int = CACHE_SIZE, backend: str = "pyav"):
        if backend not in BACKENDS:
            raise ValueError(f"video backend must be one of {BACKENDS}, got {backend!r}.")
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"decoder cache size must be a positive int (decoders kept open), got {size!r}.")
        self.size, self.backend = size, backend
        self._reset()

    def _reset(self) -> None:
        self._pid, self._lock, self._entries = os.getpid(), threading.Lock(), OrderedDict()

    def _forked(self) -> None:
        # The parent's decoders are kept, never freed here: freeing one joins codec threads that a forked child lacks.
        _INHERITED.append(self._entries)
        self._reset()

    def __getstate__(self):
        return {"size": self.size, "backend": self.backend}

    def __setstate__(self, state):
        self.size, self.backend = state["size"], state["backend"]
        self._reset()

    def __len__(self) -> int:
        return len(self._entries) if self._pid == os.getpid() else 0

    def get(self, path: Path, fps: float):
        """The open decoder of ``path`` (opened now when absent, stale, or opened by another process)."""
        try:
            stat = os.stat(path)
        except FileNotFoundError as err:
            raise LeRobotFormatError(f"{path} not found (it was there when the dataset was loaded); re-download the "
                                     "dataset, or load without video (video=False).") from err
        key = (str(path), fps)
        if self._pid != os.getpid():  # forked: the parent's decoders (and a lock it may hold) are not ours
            self._forked()
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None and entry[0] == (stat.st_size, stat.st_mtime_ns):
                self._entries.move_to_end(key)
                return entry[1]
        decoder = (PyAVDecoder if self.backend == "pyav" else TorchCodecDecoder)(path, fps)
        with self._lock:
            self._entries[key] = ((stat.st_size, stat.st_mtime_ns), decoder)
            self._entries.move_to_end(key)
            while len(self._entries) > self.size:
                self._entries.popitem(last=False)  # dropped, not closed: a prefetch thread may still be using it
        return decoder

    def clear(self) -> None:
        """Drop every decoder (they close when no thread uses them any more)."""
        with self._lock:
            self._entries.clear()


def decode_frames(path: Path, times: np.ndarray, fps: float, cache: DecoderCache | None = None) -> np.ndarray:
    """Frames of ``path`` at ``times`` (seconds, any order) as ``uint8 [n, H, W, 3]``; each within half a frame.

    Decodes through ``cache`` (a decoder kept open) when given, else opens the file for this call. A file that cannot
    be read, or that lacks a frame, raises :class:`LeRobotFormatError` naming the path.
    """
    times = np.asarray(times, np.float64)
    order = np.argsort(times, kind="stable")
    decoder = cache.get(path, fps) if cache is not None else PyAVDecoder(path, fps)
    with decoder.lock:
        decoded = decoder.frames(times[order])
    if cache is None:
        decoder.close()
    out = np.empty_like(decoded)
    out[order] = decoded
    return out


class LeRobotFrames(Transform):
    """Replay-buffer transform that adds the task strings and decodes video frames of a sampled batch.

    Every ``("video_ref", *key)`` and ``("next", "video_ref", *key)`` reference of a video feature (of any batch shape,
    windows included) is decoded in one grouped pass per feature: each distinct (file, time) once, file by file in
    time order, through :attr:`cache`. With ``next_video=False`` the successor references are dropped undecoded
    (no ``("next", *key)`` entry).

    Args:
        tasks: task strings indexed by ``task_index``.
        videos: TorchRL key of each video feature.
        video_files: the mp4 paths that the stored ``("video_ref", *key, "file")`` indices point into.
        fps: the dataset frame rate (sets the timestamp tolerance).
        backend: ``"pyav"`` (default) or ``"torchcodec"``.
        cache_size: decoders kept open per process.
        dtype: ``torch.float32`` (default: ``x / 255`` in [0, 1]) or ``torch.uint8`` (the decoded values, no
            conversion); the ``[C, H, W]`` layout is the same.
        next_video: decode the successor frames (default) or drop their references.
    """

    def __init__(self, tasks: list[str], videos: list, video_files: list[Path], fps: float, *, backend: str = "pyav",
                 cache_size: int = CACHE_SIZE, dtype: torch.dtype = torch.float32, next_video: bool = True):
        super().__init__(in_keys=[], out_keys=[])
        check_video_options(dtype, next_video)
        self.tasks, self.videos, self.video_files, self.fps = list(tasks), list(videos), list(video_files), fps
        self.cache = DecoderCache(cache_size, backend)
        self.dtype, self.next_video = dtype, next_video

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = tensordict.keys(include_nested=True)
        found = []  # (key, [(prefix, reference TensorDict)]) of each video feature present
        prefixes = ((), ("next",)) if self.next_video else ((),)
        for key in self.videos:
            key = key if isinstance(key, tuple) else (key,)
            refs = [(prefix, tensordict.get((*prefix, VIDEO_REF, *key))) for prefix in prefixes
                    if (*prefix, VIDEO_REF, *key) in keys]
            if refs:
                found.append((key, refs))
        # A buffer may hand over its storage itself (rb[:]): work on a shallow copy so no transform writes into it
        # (the references dropped first, so that the copy has fewer levels to make).
        if VIDEO_REF in tensordict.keys() or ("next", VIDEO_REF) in keys:
            tensordict = tensordict.exclude(VIDEO_REF, ("next", VIDEO_REF))
        tensordict = tensordict.copy()
        if "task_index" in tensordict.keys():
            index = tensordict["task_index"]
            picked = self._task_array()[index.cpu().numpy()]
            strings = picked.tolist() if isinstance(picked, np.ndarray) else str(picked)
            # a single frame (rb[i]) has a 0-dim index: one string, not a stack
            tensordict.set("task", strings if isinstance(strings, str) else NonTensorStack.from_list(strings))
        episode = tensordict.get("episode", None)
        for key, refs in found:
            pixels = self.decode([ref for _, ref in refs], key, episode)
            for (prefix, _), value in zip(refs, pixels, strict=True):
                tensordict.set((*prefix, *key), value)
        return tensordict

    _call = forward

    def _task_array(self) -> np.ndarray:
        """The task strings as an object array (made once: indexing it by ``task_index`` picks a batch's strings)."""
        tasks = self.__dict__.get("_tasks_np")
        if tasks is None or len(tasks) != len(self.tasks):
            tasks = self.__dict__["_tasks_np"] = np.array(self.tasks, dtype=object)
        return tasks

    def decode(self, refs: list[TensorDictBase], key: tuple = (), episode: torch.Tensor | None = None
               ) -> list[torch.Tensor]:
        """The frames of each reference TensorDict (``file``, ``time`` entries) as ``[*shape, C, H, W]`` of
        :attr:`dtype` (``float32`` in [0, 1] by default)."""
        files = np.concatenate([ref["file"].reshape(-1).cpu().numpy() for ref in refs])
        times = np.concatenate([ref["time"].reshape(-1).cpu().numpy() for ref in refs])
        df = np.diff(files)
        if len(files) > 1 and ((df > 0) | ((df == 0) & (np.diff(times) > 0))).all():  # distinct, in order (sequential)
            inverse, u_files, u_times = np.arange(len(files)), files, times
        elif len(files) <= SMALL_BATCH:  # a few frames (rb[i], small batches): Python's sort beats numpy's overhead
            pairs = list(zip(files.tolist(), times.tolist(), strict=True))
            distinct = sorted(set(pairs))
            where = {p: i for i, p in enumerate(distinct)}
            inverse = np.array([where[p] for p in pairs], np.int64)
            u_files = np.array([f for f, _ in distinct], np.int64)
            u_times = np.array([t for _, t in distinct], np.float64)
        else:
            order = np.lexsort((times, files))
            f_sorted, t_sorted = files[order], times[order]
            new = np.ones(len(order), bool)
            new[1:] = (f_sorted[1:] != f_sorted[:-1]) | (t_sorted[1:] != t_sorted[:-1])
            inverse = np.empty(len(order), np.int64)
            inverse[order] = np.cumsum(new) - 1
            u_files, u_times = f_sorted[new], t_sorted[new]
        bounds = np.r_[0, np.nonzero(u_files[1:] != u_files[:-1])[0] + 1, len(u_files)]
        frames = None
        if len(bounds) == 2 and len(u_files):  # one file: its frames as decoded (an array of this call's), uncopied
            bounds = bounds[:1]
            frames = self._decode_file(int(u_files[0]), u_times, refs, key, episode)
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
            f = int(u_files[lo])
            decoded = self._decode_file(f, u_times[lo:hi], refs, key, episode)
            if frames is None:
                frames = np.empty((len(u_files), *decoded.shape[1:]), np.uint8)
            if decoded.shape[1:] != frames.shape[1:]:
                raise LeRobotFormatError(f"video {key}: {self.video_files[f]} holds frames of {decoded.shape[1:]} but "
                                         f"other files of the feature hold {frames.shape[1:]}; re-encode it.")
            frames[lo:hi] = decoded
        # Each output converted from the uint8 frames it holds (x.float() / 255 in float32), into memory of its own: no
        # two outputs share memory (an in-place edit of one never shows in another), and no frame is converted to
        # float and then copied again. Layouts as before: the first output, when its frames are distinct and in order
        # (a sequential read), in the frames' own [N, H, W, C] memory order; the others contiguous [N, C, H, W].
        # uint8 outputs: the same layouts, the first one a view of ``frames`` (made for this call only, so shared by
        # no other output: a later one indexes into a copy).
        as_uint8 = self.dtype == torch.uint8
        out, start = [], 0
        for k, ref in enumerate(refs):
            n = ref.batch_size.numel()
            seg = inverse[start:start + n]
            if k == 0 and n and (np.diff(seg) == 1).all():
                pixels = torch.from_numpy(frames[int(seg[0]):int(seg[0]) + n]).permute(0, 3, 1, 2)
            else:
                pixels = torch.from_numpy(frames[seg]).permute(0, 3, 1, 2).contiguous()
            if not as_uint8:
                pixels = pixels.float().div_(255.0)
            out.append(pixels.reshape(*ref.batch_size, *pixels.shape[1:]).to(ref.device))
            start += n
        return out

    def _decode_file(self, f: int, times: np.ndarray, refs, key, episode) -> np.ndarray:
        """The frames of video file ``f`` at sorted ``times``; a decoding error names the episodes referring to it."""
        try:
            decoder = self.cache.get(self.video_files[f], self.fps)
            with decoder.lock:
                return decoder.frames(times)
        except LeRobotFormatError as err:
            eps = _episodes_of(refs, episode, f)
            raise LeRobotFormatError(
                f"video {key} of episodes {eps}: {err} Re-download the dataset or re-record those episodes; or "
                "load without video (video=False) or without those episodes (episodes=[...])."
            ) from err


def _episodes_of(refs: list[TensorDictBase], episode: torch.Tensor | None, file: int) -> list | str:
    """The episodes whose references point into ``file`` (for error messages)."""
    if episode is None:
        return "?"
    found = set()
    for ref in refs:
        ep = episode.reshape(tuple(episode.shape) + (1,) * (ref.batch_dims - episode.dim())).expand(ref.batch_size)
        found.update(ep[ref["file"] == file].reshape(-1).tolist())
    return sorted(found)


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
