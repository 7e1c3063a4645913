"""UCB1 (Auer, Cesa-Bianchi & Fischer 2002), batched; the conventions are ``agent.py``'s."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from .agent import BanditAgent

__all__ = ["UCB1"]


class UCB1(BanditAgent):
    """UCB1 (Auer, Cesa-Bianchi & Fischer 2002, "Finite-time analysis of the multiarmed bandit problem", Fig. 1).

    Play each arm once (in index order: unplayed arms score ``+inf`` and ``ties="first"``), then
    ``a_t = argmax_a  S_a / n_a + c sqrt(2 ln t / n_a)`` with ``t = sum_a n_a`` the plays so far. With ``c = 1`` and
    rewards in [0, 1], Theorem 1 bounds the expected regret by ``sum_{a: Delta_a > 0} 8 ln T / Delta_a
    + (1 + pi^2 / 3) sum_a Delta_a``. ``c`` is mabwiser's ``alpha``.
    """

    def __init__(self, num_arms: int, batch_size: Sequence[int] = (), *, c: float = 1.0, **kwargs):
        if not c > 0:
            raise ValueError(f"c must be > 0 (c = 0 is greedy: use EpsilonGreedy(epsilon=0)); got {c}")
        super().__init__(num_arms, batch_size, **kwargs)
        self.c = float(c)

    @classmethod
    def fused_variant(cls) -> type:
        if cls is not UCB1:  # a subclass would lose its own code in FusedUCB1
            return super().fused_variant()
        from .fused import FusedUCB1

        return FusedUCB1

    def width(self) -> float:
        """The exploration width ``w = c sqrt(2 ln t)`` of the index ``S_a / n_a + w / sqrt(n_a)``."""
        # t >= 2 inside the log only matters while some arm is unplayed, where n_a = 0 scores +inf anyway.
        return self.c * math.sqrt(2.0 * math.log(max(self.plays, 2)))

    def scores(self, context: Tensor | None = None) -> Tensor:
        return (self.sums / self.counts.clamp_min(1)).add_(self.counts.rsqrt(), alpha=self.width())  # +inf: n_a = 0

    def select(self, context: Tensor | None = None) -> Tensor:
        # argmax_a S_a/n_a + w n_a^(-1/2) = argmax_a n_a^(-1/2) + (S_a/n_a) / w for w > 0: one fused op fewer.
        counts = self.counts
        return self.argmax(torch.addcdiv(counts.rsqrt(), self.sums, counts.clamp_min(1), value=1.0 / self.width()))
