"""A fused CPU kernel for ``BanditEnv(fused=True)``: one Bernoulli pull of every instance in one C++ call (the arm
check, ``mu_{a_i}`` and the reward), built on first use (see ``rlblocks._native``).

Uniforms come from SplitMix64 (Steele, Lea & Flood 2014, "Fast splittable pseudorandom number generators"; it
passes TestU01's BigCrush) at a counter: the ``j``-th number of the stream is ``z_j = mix64(key + j * 0x9E3779B97F4A
7C15)``, and ``u_j = (z_j >> 11) 2^-53`` is uniform on the 2^53 multiples of ``2^-53`` in ``[0, 1)``, so
``P(r = 1) = P(u < mu) = ceil(mu 2^53) / 2^53``. A call for ``N`` instances uses numbers ``counter .. counter + N - 1``
and the caller advances its counter by ``N``: the stream is a pure function of ``(key, counter)``, so a seeded env
replays exactly. The tensor path (``torch.rand`` on the env's generator) draws another stream of the same law.
"""

from __future__ import annotations

from torch import Tensor

from .._native import build

__all__ = ["bernoulli_pull", "load"]

_SOURCE = r"""
#include <torch/extension.h>
#include <cstdint>

static inline uint64_t mix64(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
  return z ^ (z >> 31);
}

template <typename T>
static void pull_rows(const T* m, const int64_t* a, T* r, T* c, int64_t rows, int64_t k, uint64_t base) {
  #pragma omp simd
  for (int64_t i = 0; i < rows; ++i) {
    const T mu = m[(int32_t)i * (int32_t)k + (int32_t)a[i]];  // int32 indices: gcc gathers floats with them
    const double u = (double)(mix64(base + (uint64_t)i * 0x9E3779B97F4A7C15ULL) >> 11) * 0x1.0p-53;
    c[i] = mu;
    r[i] = u < (double)mu ? T(1) : T(0);
  }
}

// {reward, chosen} [N] in the dtype of means; {} when the inputs are not for the kernel; {bad row} (int64, one
// entry) when an arm index is outside [0, K) (nothing drawn).
std::vector<torch::Tensor> bernoulli_pull(torch::Tensor means, torch::Tensor action, int64_t key, int64_t counter) {
  const auto t = means.scalar_type();
  if (!means.device().is_cpu() || !(t == torch::kFloat || t == torch::kDouble) || !means.is_contiguous() ||
      means.dim() < 1) return {};
  const int64_t k = means.size(-1), rows = means.numel() / k;
  if (action.scalar_type() != torch::kLong || !action.device().is_cpu() || !action.is_contiguous() ||
      action.numel() != rows || means.numel() >= ((int64_t)1 << 31)) return {};
  const int64_t* a = action.data_ptr<int64_t>();
  for (int64_t i = 0; i < rows; ++i) {
    if (a[i] < 0 || a[i] >= k) return {torch::full({1}, i, action.options())};
  }
  auto lead = means.sizes().vec();
  lead.pop_back();
  auto reward = torch::empty(lead, means.options());
  auto chosen = torch::empty(lead, means.options());
  const uint64_t base = (uint64_t)key + (uint64_t)counter * 0x9E3779B97F4A7C15ULL;
  AT_DISPATCH_FLOATING_TYPES(t, "bernoulli_pull", [&] {
    pull_rows<scalar_t>(means.data_ptr<scalar_t>(), a, reward.data_ptr<scalar_t>(), chosen.data_ptr<scalar_t>(),
                        rows, k, base);
  });
  return {reward, chosen};
}
"""

_FLAGS = ["-O3", "-march=native", "-fopenmp-simd"]
_module = None


def _load():
    global _module
    if _module is None:
        _module = build("rlblocks_bandit_env", _SOURCE, ["bernoulli_pull"], _FLAGS,
                        what="BanditEnv(fused=True)", fallback="build it with fused=False otherwise")
    return _module


def load() -> None:
    """Build (or load from torch's extension cache) the kernel now; raises when it cannot be built here."""
    _load()


def bernoulli_pull(means: Tensor, action: Tensor, key: int, counter: int) -> tuple[Tensor, Tensor] | None:
    """``(reward, mu_a)`` ``[*B]`` for ``means [*B, K]`` (CPU, float32/float64, contiguous) and ``action [*B]``
    (int64, contiguous), from numbers ``counter .. counter + N - 1`` of the stream ``key``; None where the kernel
    does not apply. An arm outside ``[0, K)`` raises ``ValueError`` and draws nothing."""
    out = (_module or _load()).bernoulli_pull(means, action, key, counter)
    if len(out) == 2:
        return out[0], out[1]
    if out:
        i = int(out[0])
        raise ValueError(f"action {int(action.reshape(-1)[i])} at instance {i} (flat index into batch_size "
                         f"{tuple(means.shape[:-1])}) is not an arm index in [0, {means.shape[-1]})")
    return None
