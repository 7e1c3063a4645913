"""A long chain with a distractor: the sparse-reward exploration benchmark of the course (``ppo-bonus``).

States ``0 .. n-1``, start at 0. Action 0 (left) moves to ``max(s - 1, 0)``; action 1 (right) moves to
``min(s + 1, n - 1)`` (with probability ``1 - slip``; otherwise the other move). Going left at the left end pays
``small_reward``, going right at the right end pays ``large_reward``, nothing else pays: a dithering agent finds
the small reward at once and the large one only after ``n - 1`` right moves in a row-ish (Strens 2000's chain,
Osband et al. 2016's "deep exploration" chain). Wrap in :class:`~rlblocks.envs.TabularMDPEnv` with a
``StepCounter`` horizon.
"""

from __future__ import annotations

import torch

from ..planning.tabular import TabularMDP

__all__ = ["chain"]


def chain(
    n: int = 20,
    *,
    small_reward: float = 0.01,
    large_reward: float = 1.0,
    slip: float = 0.0,
    gamma: float = 0.99,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> TabularMDP:
    """The chain MDP as a :class:`~rlblocks.planning.TabularMDP` (2 actions: 0 left, 1 right)."""
    if n < 2:
        raise ValueError(f"chain needs n >= 2 states; got {n}")
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must be a probability in [0, 1]; got {slip}")
    s = torch.arange(n)
    left, right = (s - 1).clamp_min(0), (s + 1).clamp_max(n - 1)
    P = torch.zeros(n, 2, n, dtype=torch.float64)
    for a, (intended, other) in enumerate(((left, right), (right, left))):
        P[s, a, intended] += 1.0 - slip
        P[s, a, other] += slip
    R = torch.zeros(n, 2, dtype=torch.float64)
    R[0, 0], R[n - 1, 1] = small_reward, large_reward
    initial = torch.zeros(n, dtype=torch.float64)
    initial[0] = 1.0
    return TabularMDP(
        P.to(dtype=dtype, device=device), R.to(dtype=dtype, device=device), gamma,
        initial.to(dtype=dtype, device=device), meta={"name": "chain", "n": n},
    )
