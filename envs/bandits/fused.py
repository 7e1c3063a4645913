"""The bandit envs' fast layer: ``BanditEnv(fused=True)`` and ``ContextualBanditEnv(fused=True)`` build these
subclasses, whose ``pull`` is one C++ call (``pulls.cpp``, built on first use by ``rlblocks._native``):

* ``bernoulli_pull`` (``FusedBanditEnv``): one pull of every instance (the arm check, ``mu_{a_i}``, the reward);
* ``contextual_pull`` (``FusedContextualBanditEnv``): ``mu_a = x^T theta_a`` for every arm, the reward
  ``mu_{a_i} + sigma z``, ``mu*`` and the next context, in one call; normals by Box-Muller (Box & Muller 1958) in
  double from the same kind of stream, vectorised with glibc's vector ``log`` / ``sin`` / ``cos``.

Uniforms come from SplitMix64 (Steele, Lea & Flood 2014, "Fast splittable pseudorandom number generators"; it
passes TestU01's BigCrush) at a counter: the ``j``-th number of the stream is ``z_j = mix64(key + j * 0x9E3779B97F4A
7C15)``, and ``u_j = (z_j >> 11) 2^-53`` is uniform on the 2^53 multiples of ``2^-53`` in ``[0, 1)``, so
``P(r = 1) = P(u < mu) = ceil(mu 2^53) / 2^53``. A call for ``N`` instances uses numbers ``counter .. counter + N - 1``
and the env advances its counter (``_stream = [key, counter]``, the key drawn from the env's generator at the first
pull after seeding) by ``N``: the stream is a pure function of ``(key, counter)``, so a seeded env replays exactly.
The plain classes (``torch.rand`` on the env's generator) draw another stream of the same law. Inputs the kernels do
not take (another device or dtype, a non-contiguous buffer) go through the plain ``pull``.
"""

from __future__ import annotations

from pathlib import Path

from torch import Tensor

from ..._native import LazyExtension, arm_index_error, random_keys
from .env import BanditEnv, ContextualBanditEnv

__all__ = ["FusedBanditEnv", "FusedContextualBanditEnv", "bernoulli_pull", "contextual_pull", "load"]

# -ffast-math lets gcc call glibc's vector log / sin / cos (libmvec) in the Box-Muller loop; every input there is
# finite (u1 in (0, 1)), and the Bernoulli comparison is exact either way.
_FLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp-simd"]
_kernels = LazyExtension("rlblocks_bandit_env", Path(__file__).with_name("pulls.cpp"),
                         ["bernoulli_pull", "contextual_pull"], _FLAGS, ["-lmvec"],
                         what="a bandit env with fused=True", fallback="build it with fused=False otherwise")


def load() -> None:
    """Build (or load from torch's extension cache) the kernels now; raises when they cannot be built here."""
    _kernels()


def bernoulli_pull(means: Tensor, action: Tensor, key: int, counter: int) -> tuple[Tensor, Tensor] | None:
    """``(reward, mu_a)`` ``[*B]`` for ``means [*B, K]`` (CPU, float32/float64, contiguous) and ``action [*B]``
    (int64, contiguous), from numbers ``counter .. counter + N - 1`` of the stream ``key``; None where the kernel
    does not apply. An arm outside ``[0, K)`` raises ``ValueError`` and draws nothing."""
    out = _kernels().bernoulli_pull(means, action, key, counter)
    if len(out) == 2:
        return out[0], out[1]
    if out:
        raise arm_index_error(action, int(out[0]), means.shape[-1], means.shape[:-1])
    return None


def contextual_pull(theta_t: Tensor, context_t: Tensor, action: Tensor, noise_std: float, sphere: bool, key: int,
                    counter: int) -> tuple[Tensor, ...] | None:
    """``(reward, mu_a, mu*, next context [N, d], its transpose [d, N])`` ``[N]`` for ``theta_t [K, d, N]`` (theta
    arm-major), the context's transpose ``context_t [d, N]`` and ``action [N]`` (CPU, float32/float64, contiguous):
    ``mu_a = x^T theta_a``, ``reward = mu_a + noise_std z_0`` and the next context ``z / ||z||`` (``sphere``) or
    ``z / sqrt(d)``, from the normals of pairs ``counter ..`` of the stream ``key`` (the caller advances its counter
    by ``ceil(N (d + 1) / 2)``); None where the kernel does not apply. An arm outside ``[0, K)`` raises
    ``ValueError`` and draws nothing."""
    out = _kernels().contextual_pull(theta_t, context_t, action, noise_std, sphere, key, counter)
    if len(out) == 5:
        return tuple(out)
    if out:
        raise arm_index_error(action, int(out[0]), theta_t.shape[0], action.shape)
    return None


class _Stream:
    """The SplitMix64 ``_stream = [key, counter]`` of a fused env: reset with the seed, keyed at the first pull."""

    def _set_seed(self, seed: int | None) -> None:
        self._stream = None
        super()._set_seed(seed)

    def _keyed_stream(self) -> list[int]:
        if self._stream is None:
            generator = self.generator  # first: moving devices reseeds (and resets the stream)
            self._stream = [random_keys(1, generator, self.device)[0], 0]
        return self._stream


class FusedBanditEnv(_Stream, BanditEnv):
    """``BanditEnv`` with Bernoulli pulls on CPU in one C++ call (``bernoulli_pull``); Bernoulli arms only, without
    common random numbers. ``optimal_mean`` per pull is cached while ``means`` is unchanged."""

    fused = True

    @classmethod
    def fused_variant(cls) -> type:
        return cls

    def __init__(self, means, *, distribution: str = "bernoulli", common_random_numbers: bool = False,
                 fused: bool = True, **kwargs):
        if not fused:
            raise ValueError("FusedBanditEnv always pulls in C++: build BanditEnv(..., fused=False) for tensor pulls")
        if distribution != "bernoulli" or common_random_numbers:
            raise ValueError("fused=True pulls Bernoulli arms without common random numbers; build this env with "
                             "fused=False")
        super().__init__(means, distribution=distribution, common_random_numbers=common_random_numbers, **kwargs)
        load()  # build (or load) the C++ pulls now, so that a missing compiler is said at construction
        self._optimal = None

    def pull(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        means = self._buffers["means"]  # _buffers: Module.__getattr__ costs ~1 us a lookup, ~2% of a fused step
        if action.shape == self.batch_shape:
            stream = self._keyed_stream()
            pulled = bernoulli_pull(means, action, stream[0], stream[1])
            if pulled is not None:
                stream[1] += pulled[0].numel()
                if self._optimal is None or self._optimal[0] != (means._version, means.device):  # cache mu* [*B]
                    self._optimal = ((means._version, means.device), means.amax(-1))
                return (*pulled, self._optimal[1])
        return super().pull(action)


class FusedContextualBanditEnv(_Stream, ContextualBanditEnv):
    """``ContextualBanditEnv`` with pulls on CPU in one C++ call (``contextual_pull``) on arm-major copies of theta
    (kept while theta is unchanged) and of the context (the kernel returns the next one's with it)."""

    fused = True

    @classmethod
    def fused_variant(cls) -> type:
        return cls

    def __init__(self, theta, *, fused: bool = True, **kwargs):
        if not fused:
            raise ValueError("FusedContextualBanditEnv always pulls in C++: build ContextualBanditEnv(..., "
                             "fused=False) for the tensor path")
        super().__init__(theta, **kwargs)
        self._theta_t = self._context_t = None
        load()  # build (or load) the C++ pulls now, so that a missing compiler is said at construction

    def pull(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        if action.shape == self.batch_shape:
            pulled = self._pull_fused(action)
            if pulled is not None:
                return pulled
        return super().pull(action)

    def _pull_fused(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor] | None:
        # __dict__ / _buffers: Module.__getattr__ / __setattr__ cost microseconds a call in this hot loop
        theta, x = self._buffers["theta"], self._buffers["context"]
        key = (theta._version, theta.data_ptr(), theta.shape)
        if self._theta_t is None or self._theta_t[0] != key:
            n = x.numel() // x.shape[-1]
            self.__dict__["_theta_t"] = (key, theta.reshape(n, *theta.shape[-2:]).permute(1, 2, 0).contiguous())
        if self._context_t is None or self._context_t[0] is not x or self._context_t[1] != x._version:
            self.__dict__["_context_t"] = (x, x._version, x.reshape(-1, x.shape[-1]).t().contiguous())
        stream = self._keyed_stream()
        pulled = contextual_pull(self._theta_t[1], self._context_t[2], action.reshape(-1), self.noise_std,
                                 self.context_distribution == "sphere", *stream)
        if pulled is None:
            return None
        reward, chosen, optimal, nxt, nxt_t = pulled
        stream[1] += (nxt.numel() + reward.numel() + 1) // 2  # the normal pairs used
        nxt = nxt.view(x.shape)
        self._buffers["context"] = nxt
        self.__dict__["_context_t"] = (nxt, nxt._version, nxt_t)
        shape = self.batch_shape
        return reward.view(shape), chosen.view(shape), optimal.view(shape)
