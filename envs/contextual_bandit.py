"""The batched linear contextual bandit (Li et al. 2010's disjoint model) as a TorchRL environment; the
conventions (regret entries, continuing episodes, seeding, ``fused``) are those of ``bandits.py``."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from . import bandit_kernels
from ._bandit_base import _as_float, _BanditBase, _draw_seed

__all__ = ["ContextualBanditEnv"]


class ContextualBanditEnv(_BanditBase):
    """A batch of linear contextual bandits ``r = x^T theta_a + N(0, noise_std^2)`` with i.i.d. contexts.

    Args:
        theta: ``[*B, K, d]`` arm parameters; its device is the env's.
        noise_std: the reward noise sigma.
        context_distribution: ``"sphere"`` (``x`` uniform on the unit sphere, so ``||x|| = 1`` as in LinUCB's analysis)
            or ``"gaussian"`` (``x ~ N(0, I_d / d)``).
        seed: seeds the env's ``torch.Generator``; ``None`` draws it from torch's global RNG.
        fused: pulls on CPU (the means of every arm, the reward, the next context) in one C++ call
            (``bandit_kernels.contextual_pull``, built on first use), from a SplitMix64 stream keyed by a number drawn
            from the generator: the same law as the tensor path, another stream.

    The context lives in the env (``context``), is written as ``"observation"`` and is redrawn after every pull.
    """

    def __init__(self, theta: Tensor, *, noise_std: float = 0.1, context_distribution: str = "sphere",
                 seed: int | None = None, device=None, fused: bool = False):
        theta = _as_float(theta, device)
        if theta.ndim < 2 or theta.shape[-2] < 2:
            raise ValueError(f"theta must be [*B, K, d] with K >= 2 arms; got shape {tuple(theta.shape)}")
        if context_distribution not in ("sphere", "gaussian"):
            raise ValueError(f"context_distribution must be 'sphere' or 'gaussian'; got {context_distribution!r}")
        if not noise_std >= 0:
            raise ValueError(f"noise_std must be >= 0; got {noise_std}")
        super().__init__(theta.shape[:-2], theta.shape[-2], theta.dtype, theta.device, seed,
                         context_dim=theta.shape[-1])
        self.noise_std, self.context_distribution = float(noise_std), context_distribution
        self.register_buffer("theta", theta)
        self.register_buffer("_context", None)  # a buffer, so that .to(device) moves it
        self._new_context()
        self._theta_t = self._context_t = None  # the fused kernel's arm-major copies (see _pull_fused)
        self._init_fused(fused)

    @classmethod
    def random(cls, num_arms: int, dim: int, batch_size: Sequence[int] = (), *, seed: int | None = None,
               device=None, dtype: torch.dtype | None = None, **kwargs) -> ContextualBanditEnv:
        """Arm parameters uniform on the unit sphere (drawn from ``seed``), so means ``x^T theta_a`` lie in [-1, 1]."""
        g = torch.Generator().manual_seed(_draw_seed() if seed is None else seed + 1)
        theta = torch.randn((*batch_size, num_arms, dim), generator=g, dtype=dtype or torch.get_default_dtype())
        return cls(theta / theta.norm(dim=-1, keepdim=True), seed=seed, device=device, **kwargs)

    @property
    def dim(self) -> int:
        return self._buffers["theta"].shape[-1]

    @property
    def context(self) -> Tensor:
        return self._buffers["_context"]

    def _new_context(self) -> None:
        theta = self._buffers["theta"]
        x = torch.randn((*self._shape, theta.shape[-1]), generator=self._gen(), device=theta.device, dtype=theta.dtype)
        x = x / x.norm(dim=-1, keepdim=True) if self.context_distribution == "sphere" else x / theta.shape[-1]**0.5
        self._buffers["_context"] = x

    def _pull_fused(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor] | None:
        """``bandit_kernels.contextual_pull`` on arm-major copies of theta (kept while theta is unchanged) and of the
        context (the kernel returns the next one's with it)."""
        theta, x = self._buffers["theta"], self._buffers["_context"]
        key = (theta._version, theta.data_ptr(), theta.shape)
        if self._theta_t is None or self._theta_t[0] != key:
            n = x.numel() // x.shape[-1]
            self.__dict__["_theta_t"] = (key, theta.reshape(n, *theta.shape[-2:]).permute(1, 2, 0).contiguous())
        if self._context_t is None or self._context_t[0] is not x or self._context_t[1] != x._version:
            self.__dict__["_context_t"] = (x, x._version, x.reshape(-1, x.shape[-1]).t().contiguous())
        stream = self._stream or self._new_stream()
        pulled = bandit_kernels.contextual_pull(self._theta_t[1], self._context_t[2], action.reshape(-1),
                                                self.noise_std, self.context_distribution == "sphere", *stream)
        if pulled is None:
            return None
        reward, chosen, optimal, nxt, nxt_t = pulled
        stream[1] += (nxt.numel() + reward.numel() + 1) // 2  # the normal pairs used
        nxt = nxt.view(x.shape)
        self._buffers["_context"] = nxt
        self.__dict__["_context_t"] = (nxt, nxt._version, nxt_t)  # not Module.__setattr__ in the hot loop
        return reward.view(self._shape), chosen.view(self._shape), optimal.view(self._shape)

    def expected_rewards(self, context: Tensor | None = None) -> Tensor:
        """``mu_a = x^T theta_a`` for every arm, ``[*B, K]`` (at the current context unless one is given)."""
        x = self._buffers["_context"] if context is None else context
        return (self._buffers["theta"] @ x.unsqueeze(-1)).squeeze(-1)

    def pull(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Pull ``action [*B]`` at the current context; returns ``(reward, chosen_mean, optimal_mean)`` ``[*B]`` and
        draws the next context."""
        if self.fused and action.shape == self._shape:
            pulled = self._pull_fused(action)
            if pulled is not None:
                return pulled
        a = self._check_action(action).unsqueeze(-1)
        mu = self.expected_rewards()
        chosen = mu.gather(-1, a).squeeze(-1)
        noise = torch.randn(chosen.shape, generator=self._gen(), device=self.device, dtype=chosen.dtype)
        reward = torch.add(chosen, noise, alpha=self.noise_std)
        optimal = mu.amax(-1)
        self._new_context()
        return reward, chosen, optimal
