"""Temporal windows of LeRobot features, as ``LeRobotDataset(delta_timestamps=...)`` gives them.

``delta_timestamps`` maps a feature to offsets in seconds (``{"observation.state": [-0.1, 0.0], "action": [0.0, 0.1,
..., 0.9]}``). Each offset must be a whole number of frames at the dataset's fps within lerobot's tolerance
(``|d * fps - round(d * fps)| / fps <= 1e-4`` s) and becomes ``round(d * fps)`` frames. A sampled frame then holds,
at the feature's key, the frames at those offsets ``[*batch, T, *shape]``, clamped to its episode (an offset before
the first frame repeats the first frame, one past the last repeats the last), and at ``<key>_is_pad`` a bool
``[*batch, T]`` that is True where the offset left the episode: lerobot 0.4's ``_get_query_indices`` rule.

A video feature's window is gathered as frame references (``("video_ref", *key)`` of shape ``[*batch, T]``), which
:class:`~rlblocks.imitation.lerobot.video.LeRobotFrames` then decodes with the batch's other frames (this transform
runs before it), to ``float32 [*batch, T, C, H, W]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform

from .video import VIDEO_REF

#: lerobot's default ``tolerance_s`` (``LeRobotDataset``): how far an offset may be from a whole frame.
TOLERANCE_S = 1e-4


def delta_indices(delta_timestamps: dict[str, Sequence[float]], fps: float,
                  tolerance_s: float = TOLERANCE_S) -> dict[str, list[int]]:
    """Offsets in seconds -> offsets in frames, refusing those off the frame grid by more than ``tolerance_s``."""
    if not isinstance(delta_timestamps, dict) or not delta_timestamps:
        raise ValueError(f"delta_timestamps must be a non-empty dict of feature -> offsets in seconds, got "
                         f"{delta_timestamps!r}; e.g. {{'action': [0.0, {1 / fps:g}]}}.")
    out, off_grid = {}, {}
    for name, offsets in delta_timestamps.items():
        if isinstance(offsets, str | bytes) or not isinstance(offsets, Sequence) or not offsets:
            raise ValueError(f"delta_timestamps[{name!r}] must be a non-empty list of offsets in seconds, got "
                             f"{offsets!r}.")
        bad = [d for d in offsets if isinstance(d, bool) or not isinstance(d, int | float) or not math.isfinite(d)]
        if bad:
            raise ValueError(f"delta_timestamps[{name!r}] holds {bad}, not finite numbers of seconds.")
        off = [d for d in offsets if abs(d * fps - round(d * fps)) / fps > tolerance_s]
        if off:
            off_grid[name] = off
        out[name] = [round(d * fps) for d in offsets]
    if off_grid:
        near = {k: [round(d * fps) / fps for d in v] for k, v in off_grid.items()}
        raise ValueError(f"delta_timestamps {off_grid} are not multiples of 1/{fps:g} s (the dataset's fps) within "
                         f"{tolerance_s:g} s; use whole frames, e.g. {near}.")
    return out


def window_rows(position: torch.Tensor, length: torch.Tensor, start: torch.Tensor,
                offsets: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Storage rows of the frames at ``offsets`` from each frame, clamped to its episode, and the padding mask.

    Args:
        position: the frame's place in its episode (0 = first), any shape ``B``.
        length, start: its episode's length and first storage row (shape ``B``).
        offsets: frame offsets, ``T`` of them.

    Returns:
        rows ``[*B, T]`` and is_pad ``[*B, T]``.
    """
    delta = torch.as_tensor(list(offsets), dtype=torch.int64, device=position.device)
    target = position.unsqueeze(-1) + delta
    length = length.unsqueeze(-1)
    is_pad = (target < 0) | (target >= length)
    rows = start.unsqueeze(-1) + torch.minimum(target.clamp_min(0), length - 1)
    return rows, is_pad


class LeRobotWindows(Transform):
    """Replay-buffer transform adding temporal windows and ``<key>_is_pad`` masks to sampled frames.

    It locates each sampled frame by its ``episode`` and ``frame`` entries and gathers the window from ``source``,
    the stored frames of the dataset (sorted by episode, then frame, as ``load_lerobot`` stores them).

    Args:
        source: the stored TensorDict (in memory or memory-mapped); only the windowed keys are read from it.
        keys: TorchRL key of each windowed feature, with its frame offsets.
        episodes: episode index of each stored episode, in storage order.
        lengths: their lengths (frames).
        first_frames: their first ``frame`` value (0 in datasets lerobot writes).
        videos: the keys of video features (stored as ``("video_ref", *key)`` references); their windows are
            references, decoded by the ``LeRobotFrames`` transform after this one.
    """

    def __init__(self, source: TensorDictBase, keys: dict, episodes: Sequence[int], lengths: Sequence[int],
                 first_frames: Sequence[int], *, videos: Sequence = ()):
        super().__init__(in_keys=[], out_keys=[])
        self.offsets = dict(keys)
        videos = {_as_tuple(k) for k in videos}
        #: where each windowed key's stored values live in ``source`` (a video's frame references)
        self.stored = {k: (VIDEO_REF, *_as_tuple(k)) if _as_tuple(k) in videos else k for k in self.offsets}
        self.source = source.select(*self.stored.values())
        episodes = torch.as_tensor(list(episodes), dtype=torch.int64)
        lengths = torch.as_tensor(list(lengths), dtype=torch.int64)
        size = int(episodes.max()) + 1 if len(episodes) else 0
        self.start = torch.full((size,), -1, dtype=torch.int64)
        self.length = torch.zeros(size, dtype=torch.int64)
        self.first = torch.zeros(size, dtype=torch.int64)
        self.start[episodes] = torch.cumsum(lengths, 0) - lengths
        self.length[episodes] = lengths
        self.first[episodes] = torch.as_tensor(list(first_frames), dtype=torch.int64)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = tensordict.copy()  # a buffer may hand over its storage itself (rb[:]): never write into it
        episode, frame = tensordict.get("episode").cpu(), tensordict.get("frame").cpu()
        known = (episode >= 0) & (episode < len(self.start))
        known[known.clone()] = self.start[episode[known]] >= 0
        if not known.all():
            raise KeyError(f"episodes {episode[~known].unique().tolist()[:10]} are not among the loaded episodes; "
                           "windows (delta_timestamps) apply to the dataset's own frames only.")
        position = frame - self.first[episode]
        for key, offsets in self.offsets.items():
            rows, is_pad = window_rows(position, self.length[episode], self.start[episode], offsets)
            values = self.source.get(self.stored[key])[rows.reshape(-1)]
            values = values.reshape(*rows.shape, *values.shape[1:])
            if tensordict.device is not None:
                values, is_pad = values.to(tensordict.device), is_pad.to(tensordict.device)
            tensordict.set(self.stored[key], values)
            tensordict.set(pad_key(key), is_pad)
        return tensordict

    _call = forward


def pad_key(key):
    """The padding-mask key of a windowed key: ``("observation", "state") -> ("observation", "state_is_pad")``."""
    return (*key[:-1], f"{key[-1]}_is_pad") if isinstance(key, tuple) else f"{key}_is_pad"


def _as_tuple(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)
