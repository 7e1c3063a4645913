"""Epsilon-greedy, batched (Sutton & Barto 2018, sec. 2.2-2.3); the conventions are ``agent.py``'s."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .agent import BanditAgent

__all__ = ["EpsilonGreedy"]


class EpsilonGreedy(BanditAgent):
    """Epsilon-greedy (Sutton & Barto 2018, sec. 2.2-2.3): with probability ``epsilon`` a uniformly random arm, else
    ``argmax_a Q_a`` with ``Q_a = S_a / n_a`` and ``Q_a = initial_value`` for arms never pulled (optimistic if large).
    Ties default to random, so the greedy choice among equal estimates is not always arm 0."""

    default_ties = "random"

    @classmethod
    def fused_variant(cls) -> type:
        if cls is not EpsilonGreedy:  # a subclass would lose its own code in FusedEpsilonGreedy
            return super().fused_variant()
        from .fused import FusedEpsilonGreedy

        return FusedEpsilonGreedy

    def __init__(self, num_arms: int, batch_size: Sequence[int] = (), *, epsilon: float = 0.1,
                 initial_value: float = 0.0, **kwargs):
        if not 0 <= epsilon <= 1:
            raise ValueError(f"epsilon must lie in [0, 1]; got {epsilon}")
        super().__init__(num_arms, batch_size, **kwargs)
        self.epsilon, self.initial_value = float(epsilon), float(initial_value)

    def scores(self, context: Tensor | None = None) -> Tensor:
        return torch.where(self.counts > 0, self.means, self.initial_value)

    def select(self, context: Tensor | None = None) -> Tensor:
        greedy = self.argmax(self.scores())
        if self.epsilon == 0:
            return greedy
        g = self.generator
        explore = torch.rand(self.batch_size, generator=g, device=self.device) < self.epsilon
        uniform = torch.randint(self.num_arms, self.batch_size, generator=g, device=self.device)
        return torch.where(explore, uniform, greedy)
