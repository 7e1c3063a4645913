"""Stochastic multi-armed and linear contextual bandits as batched, continuing TorchRL environments.

A batch ``[*B]`` of independent instances with ``K`` arms each. Pulling arm ``a_t`` pays

* ``BanditEnv``: ``r_t ~ Bernoulli(mu_a)`` or ``r_t ~ N(mu_a, sigma^2)`` (Lattimore & Szepesvari 2020, ch. 4);
* ``ContextualBanditEnv``: ``r_t = x_t^T theta_a + eps_t``, ``eps_t ~ N(0, sigma^2)``, with a fresh context ``x_t``
  every step (the disjoint linear model of Li et al. 2010, "A contextual-bandit approach to personalized news").

Regret. With ``mu*_t = max_a mu_{a,t}``, the expected (pseudo-)regret is ``R_T = sum_t (mu*_t - mu_{a_t,t})`` and the
realized regret ``sum_t (mu*_t - r_t)``. Every step writes ``("next", "optimal_mean") = mu*_t`` and
``("next", "chosen_mean") = mu_{a_t,t}`` (shape ``[*B, 1]`` like the reward) for the decision just made, so a collected
rollout gives ``R_T = (td["next", "optimal_mean"] - td["next", "chosen_mean"]).sum(time_dim)``.

Episodes are continuing: ``done`` and ``terminated`` are always False, so a Collector never resets; ``reset()`` only
(re)samples the context and writes zeros for the two means (no decision made yet). TorchRL's time convention: the
context an action was chosen for is ``"observation"`` at the root, its consequences under ``"next"``.

Randomness comes from one ``torch.Generator`` on the env's device, seeded by ``seed`` or ``set_seed`` (``seed=None``
draws the seed from torch's global RNG, so ``torch.manual_seed`` makes runs reproducible). With
``common_random_numbers=True`` a ``BanditEnv`` draws noise for every arm each step and pays the chosen arm's, so two
agents run from the same seed face the same reward table ``[T, *B, K]`` (a paired comparison); otherwise only the
chosen arm's noise is drawn (``[*B]`` numbers a step, faster).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from . import bandit_kernels
from ._bandit_base import _as_float, _BanditBase, _draw_seed
from .contextual_bandit import ContextualBanditEnv

__all__ = ["BanditEnv", "ContextualBanditEnv"]


class BanditEnv(_BanditBase):
    """A batch of stochastic K-armed bandits with Bernoulli or Gaussian arms.

    Args:
        means: ``[*B, K]`` arm means ``mu_{b,a}`` (in [0, 1] for Bernoulli arms); its device is the env's.
        distribution: ``"bernoulli"`` (``r ~ Bernoulli(mu_a)``) or ``"gaussian"`` (``r ~ N(mu_a, noise_std^2)``).
        noise_std: the Gaussian arms' standard deviation sigma.
        common_random_numbers: draw the noise of all ``K`` arms every step (see the module docstring).
        seed: seeds the env's ``torch.Generator``; ``None`` draws it from torch's global RNG.
        fused: Bernoulli pulls on CPU in one C++ call (``bandit_kernels``, built on first use), from a SplitMix64
            stream keyed by a number drawn from the generator: the same law as the tensor path, another stream.

    ``pull(action)`` is the tensor fast path behind ``step``; ``optimal_mean [*B]`` and ``gaps [*B, K]`` are exposed.
    """

    def __init__(self, means: Tensor | Sequence, *, distribution: str = "bernoulli", noise_std: float = 1.0,
                 common_random_numbers: bool = False, seed: int | None = None, device=None, fused: bool = False):
        means = _as_float(means, device)
        if means.ndim < 1 or means.shape[-1] < 2:
            raise ValueError(f"means must be [*B, K] with K >= 2 arms; got shape {tuple(means.shape)}")
        if distribution not in ("bernoulli", "gaussian"):
            raise ValueError(f"distribution must be 'bernoulli' or 'gaussian'; got {distribution!r}")
        if distribution == "bernoulli" and ((means < 0) | (means > 1)).any():
            raise ValueError("Bernoulli arm means must lie in [0, 1]; use distribution='gaussian' for other means")
        if not noise_std > 0:
            raise ValueError(f"noise_std must be > 0; got {noise_std}")
        super().__init__(means.shape[:-1], means.shape[-1], means.dtype, means.device, seed)
        self.distribution, self.noise_std, self.common_random_numbers = distribution, float(noise_std), \
            bool(common_random_numbers)
        self.register_buffer("means", means)
        self._optimal = None
        if fused and (distribution != "bernoulli" or common_random_numbers):
            raise ValueError("fused=True pulls Bernoulli arms without common random numbers; build this env with "
                             "fused=False")
        self._init_fused(fused)

    @classmethod
    def with_gap(cls, num_arms: int, gap: float, batch_size: Sequence[int] = (), *, best_mean: float = 0.5,
                 seed: int | None = None, device=None, **kwargs) -> BanditEnv:
        """One best arm of mean ``best_mean`` and ``K - 1`` arms of mean ``best_mean - gap``, the best arm at a
        uniformly random index per instance (drawn from ``seed``), so lowest-index tie-breaking gains nothing."""
        if not 0 < gap <= best_mean:
            raise ValueError(f"need 0 < gap <= best_mean; got gap={gap}, best_mean={best_mean}")
        g = torch.Generator().manual_seed(_draw_seed() if seed is None else seed + 1)
        means = torch.full((*batch_size, num_arms), best_mean - gap)
        best = torch.randint(num_arms, tuple(batch_size), generator=g)
        means.scatter_(-1, best.unsqueeze(-1), best_mean)
        return cls(means, seed=seed, device=device, **kwargs)

    @property
    def optimal_mean(self) -> Tensor:
        """``mu* = max_a mu_a``, shaped ``[*B]``."""
        return self.means.amax(-1)

    @property
    def gaps(self) -> Tensor:
        """``Delta_a = mu* - mu_a``, shaped ``[*B, K]``."""
        return self.optimal_mean.unsqueeze(-1) - self.means

    def pull(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Pull ``action [*B]`` everywhere; returns ``(reward, chosen_mean, optimal_mean)``, each ``[*B]``."""
        means = self._buffers["means"]  # _buffers: Module.__getattr__ is slow in a hot loop
        if self.fused and action.shape == self._shape:
            pulled = self._pull_fused(means, action)
            if pulled is not None:
                return (*pulled, self._optimal_of(means))
        a = self._check_action(action).unsqueeze(-1)
        g = self._gen()
        chosen = means.gather(-1, a).squeeze(-1)
        if self.common_random_numbers:
            draw = torch.rand if self.distribution == "bernoulli" else torch.randn
            noise = draw(means.shape, generator=g, device=self.device, dtype=means.dtype).gather(-1, a).squeeze(-1)
            reward = (noise < chosen).to(means.dtype) if self.distribution == "bernoulli" else \
                chosen + self.noise_std * noise
        elif self.distribution == "bernoulli":  # faster than torch.bernoulli on CPU
            u = torch.rand(chosen.shape, generator=g, device=self.device, dtype=means.dtype)
            reward = torch.lt(u, chosen, out=u)  # 1{u < mu_a} written over u: one op, no bool temporary
        else:
            reward = torch.randn(chosen.shape, generator=g, device=self.device, dtype=means.dtype)
            reward = reward.mul_(self.noise_std).add_(chosen)
        return reward, chosen, self._optimal_of(means)

    def _optimal_of(self, means: Tensor) -> Tensor:
        if self._optimal is None or self._optimal[0] != (means._version, means.device):  # cache mu* [*B]
            self._optimal = ((means._version, means.device), means.amax(-1))
        return self._optimal[1]

    def _pull_fused(self, means: Tensor, action: Tensor) -> tuple[Tensor, Tensor] | None:
        stream = self._stream or self._new_stream()
        pulled = bandit_kernels.bernoulli_pull(means, action, stream[0], stream[1])
        if pulled is not None:
            stream[1] += pulled[0].numel()
        return pulled
