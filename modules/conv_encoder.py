"""A small convolutional image encoder with a spatial-softmax head, and the image + state actor built on it.

:class:`ConvEncoder` maps images ``float [*B, C, H, W]`` in [0, 1] (the layout and range that
:func:`rlblocks.imitation.load_lerobot` decodes video features to, and TorchRL's ``ToTensorImage`` gives env pixels)
to features ``[*B, F]``: a stack of ReLU convolutions, then either

* ``head="spatial_softmax"`` (default; no ReLU after the last convolution, the softmax takes its raw
  responses): the feature points of Levine, Finn, Darrell & Abbeel (2016), "End-to-End
  Training of Deep Visuomotor Policies" (JMLR 17): for each of the last layer's ``K`` maps ``a_k``,
  ``s_k(i, j) = softmax_{ij}(a_k(i, j) / T)`` and the expected image position
  ``(x_k, y_k) = sum_{ij} s_k(i, j) (u_j, v_i)`` with ``u, v`` in [-1, 1] (left to right, top to bottom) and a
  learned temperature ``T``: ``F = 2K`` coordinates, the positions of things in the picture; or
* ``head="flatten"``: the flattened last maps (the DQN encoder of Mnih et al. 2015), ``F = K H' W'``.

:class:`ImageStateMLP` is ``tanh(MLP(concat(encoder(image), state)))``: wrap it as
``TensorDictModule(net, in_keys=["pixels", "observation"], out_keys=["action"])``. Both take any leading batch dims
(a rollout's ``[T]``, a batch's ``[B]``, ``[B, T]``, or none) and run on the device of their parameters.

:class:`RandomShift` is DrQ's image augmentation (Kostrikov, Yarats & Fergus 2021, "Image Augmentation Is All You
Need"; Yarats et al. 2022, DrQ-v2): pad by ``pad`` pixels (replicating the border) and crop back at an independent
random integer offset per image, for the training batches only.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["ConvEncoder", "ImageStateMLP", "RandomShift", "SpatialSoftmax"]

_HEADS = ("spatial_softmax", "flatten")


class SpatialSoftmax(nn.Module):
    """Expected image coordinates of each channel's spatial softmax (Levine et al. 2016): ``[*B, K, H, W] ->
    [*B, 2K]`` laid out ``(x_1, y_1, x_2, y_2, ...)``, ``x`` from -1 (left column) to 1 (right column), ``y`` from
    -1 (top row) to 1 (bottom row).

    Args:
        temperature: the initial softmax temperature ``T`` (default 1).
        learn_temperature: make ``T`` a parameter (default True, as in the paper).
    """

    def __init__(self, *, temperature: float = 1.0, learn_temperature: bool = True):
        super().__init__()
        if not temperature > 0:
            raise ValueError(f"temperature must be positive; got {temperature}")
        log_t = torch.tensor(float(temperature)).log()
        if learn_temperature:
            self.log_temperature = nn.Parameter(log_t)
        else:
            self.register_buffer("log_temperature", log_t)

    def forward(self, maps: Tensor) -> Tensor:
        if maps.ndim < 3:
            raise ValueError(f"SpatialSoftmax takes maps [*B, K, H, W]; got shape {tuple(maps.shape)}")
        *lead, k, h, w = maps.shape
        weights = torch.softmax(maps.reshape(*lead, k, h * w) / self.log_temperature.exp(), dim=-1)
        ys, xs = torch.meshgrid(torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype),
                                torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype), indexing="ij")
        x = (weights * xs.reshape(-1)).sum(-1)
        y = (weights * ys.reshape(-1)).sum(-1)
        return torch.stack([x, y], -1).reshape(*lead, 2 * k)


class ConvEncoder(nn.Module):
    """Convolutions (ReLU between them, and after the last for ``"flatten"``) and a spatial-softmax or flatten head:
    ``float [*B, C, H, W] -> [*B, F]``.

    Args:
        in_channels: image channels ``C`` (default 3, RGB).
        channels: output channels of each convolution (default ``(32, 32, 32)``).
        kernel_sizes: one per convolution (default ``(5, 3, 3)``).
        strides: one per convolution (default ``(2, 1, 1)``); padding keeps ``ceil(size / stride)``.
        head: ``"spatial_softmax"`` (default, ``F = 2 * channels[-1]``) or ``"flatten"`` (needs ``image_size``).
        image_size: ``(H, W)``; required for ``head="flatten"`` (sets ``out_features``), checked on input if given.

    Inputs must be floating point (uint8 env pixels: put TorchRL's ``ToTensorImage`` on the env); a wrong channel
    count or image size raises ``ValueError`` naming the expected one.
    """

    def __init__(self, in_channels: int = 3, *, channels: Sequence[int] = (32, 32, 32),
                 kernel_sizes: Sequence[int] = (5, 3, 3), strides: Sequence[int] = (2, 1, 1),
                 head: str = "spatial_softmax", image_size: Sequence[int] | None = None):
        super().__init__()
        channels, kernel_sizes, strides = list(channels), list(kernel_sizes), list(strides)
        if in_channels < 1 or not channels or min(channels) < 1:
            raise ValueError(f"in_channels and channels must be positive (at least one layer); got {in_channels}, "
                             f"{channels}")
        if not len(channels) == len(kernel_sizes) == len(strides):
            raise ValueError(f"channels, kernel_sizes and strides need one entry per layer; got {len(channels)}, "
                             f"{len(kernel_sizes)}, {len(strides)}")
        if min(kernel_sizes) < 1 or min(strides) < 1:
            raise ValueError(f"kernel_sizes and strides must be positive; got {kernel_sizes}, {strides}")
        if head not in _HEADS:
            raise ValueError(f"head must be one of {_HEADS}; got {head!r}")
        if image_size is not None and (len(image_size) != 2 or min(image_size) < 1):
            raise ValueError(f"image_size is (H, W) with positive sizes; got {image_size}")
        if head == "flatten" and image_size is None:
            raise ValueError("head='flatten' needs image_size=(H, W) to know its output size")
        layers: list[nn.Module] = []
        c = in_channels
        for out, k, s in zip(channels, kernel_sizes, strides, strict=True):
            layers += [nn.Conv2d(c, out, k, stride=s, padding=k // 2), nn.ReLU()]
            c = out
        if head == "spatial_softmax":
            layers.pop()  # the softmax's logits: signed responses, not ReLU's half-zero ones
        self.convs = nn.Sequential(*layers)
        self.head = SpatialSoftmax() if head == "spatial_softmax" else nn.Flatten(-3)
        self.in_channels, self.image_size = in_channels, None if image_size is None else tuple(image_size)
        if head == "spatial_softmax":
            self.out_features = 2 * channels[-1]
        else:
            h, w = self.image_size
            for k, s in zip(kernel_sizes, strides, strict=True):
                h, w = (h + 2 * (k // 2) - k) // s + 1, (w + 2 * (k // 2) - k) // s + 1
            self.out_features = channels[-1] * h * w

    def forward(self, image: Tensor) -> Tensor:
        if not image.is_floating_point():
            raise TypeError(f"ConvEncoder takes float images in [0, 1]; got {image.dtype} (for uint8 env pixels, "
                            "append torchrl.envs.ToTensorImage to the env)")
        if image.ndim < 3 or image.shape[-3] != self.in_channels:
            raise ValueError(f"ConvEncoder takes images [*B, {self.in_channels}, H, W] (channels first); got shape "
                             f"{tuple(image.shape)}")
        if self.image_size is not None and tuple(image.shape[-2:]) != self.image_size:
            raise ValueError(f"ConvEncoder was built for {self.image_size} images; got {tuple(image.shape[-2:])}")
        lead = image.shape[:-3]
        features = self.head(self.convs(image.reshape(-1, *image.shape[-3:])))
        return features.reshape(*lead, self.out_features)


class ImageStateMLP(nn.Module):
    """``action = tanh(MLP(concat(encoder(image), state)))`` in ``[-1, 1]`` (ReLU hidden layers).

    Args:
        encoder: a :class:`ConvEncoder` (or any module ``[*B, C, H, W] -> [*B, encoder.out_features]``).
        state_dim: proprioception dims concatenated after the image features (0: the image only).
        act_dim: action dims.
        hidden: widths of the hidden layers (default ``(256, 256)``).
    """

    def __init__(self, encoder: nn.Module, state_dim: int, act_dim: int, *, hidden: Sequence[int] = (256, 256)):
        super().__init__()
        if state_dim < 0 or act_dim < 1 or any(h < 1 for h in hidden):
            raise ValueError(f"need state_dim >= 0, act_dim >= 1 and positive hidden widths; got {state_dim}, "
                             f"{act_dim}, {list(hidden)}")
        self.encoder, self.state_dim = encoder, state_dim
        sizes = [encoder.out_features + state_dim, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            layers += [nn.Linear(a, b), nn.ReLU()]
        self.mlp = nn.Sequential(*layers, nn.Linear(sizes[-1], act_dim), nn.Tanh())

    def forward(self, image: Tensor, state: Tensor | None = None) -> Tensor:
        features = self.encoder(image)
        if self.state_dim:
            if state is None or state.shape[-1] != self.state_dim or state.shape[:-1] != features.shape[:-1]:
                got = None if state is None else tuple(state.shape)
                raise ValueError(f"ImageStateMLP needs a state [*B, {self.state_dim}] beside images "
                                 f"[*B, C, H, W] with B = {tuple(features.shape[:-1])}; got {got}")
            features = torch.cat([features, state.to(features.dtype)], -1)
        return self.mlp(features)


class RandomShift(nn.Module):
    """DrQ's random shift: ``[*B, C, H, W] -> [*B, C, H, W]``, each image padded by ``pad`` pixels on every side
    (the border replicated) and cropped back to ``H x W`` at offsets ``(dy, dx)`` drawn uniformly from
    ``{0, ..., 2 pad}`` (so it moves by ``pad - dy`` rows and ``pad - dx`` columns). ``pad=0`` returns the input.

    Args:
        pad: the largest shift in pixels (DrQ: 4 for 84 x 84 images).
        generator: the ``torch.Generator`` for the offsets (default: torch's global one).

    Apply it to training batches only (e.g. as a replay-buffer transform), never in the policy that acts.
    """

    def __init__(self, pad: int, *, generator: torch.Generator | None = None):
        super().__init__()
        if int(pad) != pad or pad < 0:
            raise ValueError(f"pad must be a non-negative integer number of pixels; got {pad}")
        self.pad, self.generator = int(pad), generator

    def forward(self, image: Tensor) -> Tensor:
        if not image.is_floating_point() or image.ndim < 3:
            raise ValueError(f"RandomShift takes float images [*B, C, H, W]; got {image.dtype} {tuple(image.shape)}")
        if self.pad == 0:
            return image
        *lead, c, h, w = image.shape
        x = image.reshape(-1, c, h, w)
        n, p = x.shape[0], self.pad
        padded = nn.functional.pad(x, (p, p, p, p), mode="replicate")
        gen_device = self.generator.device if self.generator is not None else "cpu"
        offsets = torch.randint(0, 2 * p + 1, (2, n), generator=self.generator, device=gen_device).to(image.device)
        rows = (offsets[0, :, None] + torch.arange(h, device=image.device)).reshape(n, 1, h, 1)
        cols = (offsets[1, :, None] + torch.arange(w, device=image.device)).reshape(n, 1, 1, w)
        batch = torch.arange(n, device=image.device).reshape(n, 1, 1, 1)
        chans = torch.arange(c, device=image.device).reshape(1, c, 1, 1)
        return padded[batch, chans, rows, cols].reshape(*lead, c, h, w)
