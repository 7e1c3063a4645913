"""Shape helpers of the policy-gradient losses: per-sample quantities brought to the data's batch shape.

Log-probabilities, entropies and KLs of a plain ``Normal`` come per action dimension; advantages, values and targets
come as ``[*B]`` or ``[*B, 1]``. These put each into the ``[*B]`` / ``[*B, 1]`` shape the losses work in, and say
what was expected when a shape does not fit.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch import distributions as D

__all__ = ["as_column", "entropy_column", "sum_to_batch"]


def sum_to_batch(x: Tensor, batch_shape: torch.Size, what: str) -> Tensor:
    """Sum trailing (per-dimension) entries so that ``x`` has ``batch_shape`` (a plain ``Normal``'s log-prob)."""
    while x.dim() > len(batch_shape):
        x = x.sum(-1)
    if x.shape != batch_shape:
        raise ValueError(
            f"{what} has shape {tuple(x.shape)}, which does not match the data's batch shape {tuple(batch_shape)}"
        )
    return x


def as_column(x: Tensor, batch_shape: torch.Size, what: str) -> Tensor:
    """``x`` (``[*B]`` or ``[*B, 1]``, ``B`` the data's batch shape) as ``[*B, 1]``; any other shape raises."""
    if x.shape == batch_shape:
        x = x.unsqueeze(-1)
    if x.shape != (*batch_shape, 1):
        raise ValueError(
            f"{what} must be shaped [*B, 1] or [*B] with B the data's batch shape {tuple(batch_shape)}; "
            f"got {tuple(x.shape)}"
        )
    return x


def entropy_column(dist: D.Distribution, batch_shape: torch.Size, num_samples: int = 1, column: bool = True) -> Tensor:
    """``H[pi(.|s)]`` as ``[*B, 1]`` (``[*B]`` with ``column=False``): closed form when the distribution has one
    (Categorical, Normal), else the Monte Carlo estimate ``-log pi(a~|s)`` (TanhNormal), reparameterised when
    possible."""
    try:
        ent = dist.entropy()
    except NotImplementedError:
        x = dist.rsample((num_samples,)) if dist.has_rsample else dist.sample((num_samples,))
        ent = -dist.log_prob(x).mean(0)
    ent = sum_to_batch(ent, batch_shape, "entropy")
    return ent.unsqueeze(-1) if column else ent
