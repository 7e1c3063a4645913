"""Fused CPU kernels for the count-based bandit agents (``BanditAgent(fused=True)``): the observe update and UCB1's
choice, each one C++ call over the batch instead of several small tensor ops (built on first use, see ``_native``).

* ``observe_counts``: ``n[i, a_i] += 1``, ``S[i, a_i] += r_i`` for every instance ``i``, after checking every entry:
  an arm index outside ``[0, K)``, a non-finite reward, or (``bounds=(lo, hi)``) a reward outside ``[lo, hi]`` raises
  a ``ValueError`` that names the instance, and nothing is written. The tensor path (``BanditAgent.observe``) makes the
  same checks with the same messages before its two ``scatter_add_``.
* ``UCBIndex.argmax``: UCB1's choice (Auer et al. 2002) ``argmax_a S_a / n_a + w / sqrt(n_a)`` per instance with
  ``w = c sqrt(2 ln t)``, the lowest unplayed arm first, the lowest index among exact ties. The two halves of the
  index, ``S_a / n_a`` and ``1 / sqrt(n_a)``, live in a table beside the buffers that ``observe_counts`` updates for
  the chosen arms only, so a choice is one multiply-add and compare per arm (one SIMD lane per instance).

Arithmetic is IEEE-exact in the buffers' dtype (no ``-ffast-math``, no FMA contraction). The tensor path of
``UCB1.select`` maximises the same index divided by ``w``; the two give the same arm except where two different
arms' indices agree to the last bits of the dtype (never seen in float64).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._native import LazyExtension, arm_index_error, native_available

__all__ = ["UCBIndex", "load", "native_available", "observe_counts"]

_SOURCE = r"""
#include <torch/extension.h>
#include <cmath>
#include <cstdint>
#include <limits>

// table [2, K, N] (arm-major, one lane per instance): m = S / max(n, 1) and q = 1 / sqrt(n) (+inf where n = 0).
template <typename T>
static void index_rows(const T* n, const T* s, T* m, T* q, int64_t rows, int64_t k) {
  for (int64_t r = 0; r < rows; ++r) {
    for (int64_t j = 0; j < k; ++j) {
      const T c = n[r * k + j];
      m[j * rows + r] = s[r * k + j] / (c > T(1) ? c : T(1));
      q[j * rows + r] = T(1) / std::sqrt(c);
    }
  }
}

// Returns -1 after updating every row (and the table, when given), or the first row whose entry is bad (nothing
// written then).
template <typename T>
static int64_t observe_rows(T* n, T* s, T* m, T* q, const int64_t* a, const T* x, int64_t rows, int64_t k,
                            bool bounded, T lo, T hi) {
  for (int64_t r = 0; r < rows; ++r) {
    const int64_t j = a[r];
    const T v = x[r];
    if (j < 0 || j >= k || !std::isfinite(v) || (bounded && (v < lo || v > hi))) return r;
  }
  // int32 indices (the callers keep N K < 2^31): gcc gathers and scatters floats with them, not with int64
  const int32_t k32 = (int32_t)k, rows32 = (int32_t)rows;
  #pragma omp simd
  for (int32_t r = 0; r < rows32; ++r) {
    const int32_t j = (int32_t)a[r], i = r * k32 + j;
    const T c = n[i] + T(1), t = s[i] + x[r];
    n[i] = c;
    s[i] = t;
    if (m != nullptr) {
      m[j * rows32 + r] = t / c;
      q[j * rows32 + r] = T(1) / std::sqrt(c);
    }
  }
  return -1;
}

// argmax_a m_a + w q_a per instance; the first maximal arm (q = +inf, unplayed, comes first). Blocks of 64
// instances: the running best of each lives in a small array, and each arm's pass over a block is one SIMD loop.
template <typename T>
static void argmax_rows(const T* m, const T* q, int64_t* out, int64_t rows, int64_t k, T w) {
  constexpr int64_t L = 64;
  T top[L];
  int32_t best[L];
  for (int64_t r0 = 0; r0 < rows; r0 += L) {
    const int64_t n = rows - r0 < L ? rows - r0 : L;
    #pragma omp simd
    for (int64_t r = 0; r < n; ++r) {
      top[r] = m[r0 + r] + w * q[r0 + r];
      best[r] = 0;
    }
    for (int64_t j = 1; j < k; ++j) {
      const T* mj = m + j * rows + r0;
      const T* qj = q + j * rows + r0;
      #pragma omp simd
      for (int64_t r = 0; r < n; ++r) {
        const T v = mj[r] + w * qj[r];
        const bool better = v > top[r];
        top[r] = better ? v : top[r];
        best[r] = better ? (int32_t)j : best[r];
      }
    }
    for (int64_t r = 0; r < n; ++r) out[r0 + r] = best[r];
  }
}

// The buffers the kernels take as they are: CPU, float32 / float64, contiguous, counts and sums alike, < 2^31 entries.
static bool fits(const torch::Tensor& counts, const torch::Tensor& sums) {
  const auto t = counts.scalar_type();
  return counts.device().is_cpu() && (t == torch::kFloat || t == torch::kDouble) && counts.dim() >= 1 &&
         counts.numel() < ((int64_t)1 << 31) &&
         counts.is_contiguous() && sums.device().is_cpu() && sums.scalar_type() == t && sums.is_contiguous() &&
         sums.sizes() == counts.sizes();
}

// stamp [4] int64: the versions and storages of counts and sums when the table last mirrored them.
static bool mirrors(const torch::Tensor& counts, const torch::Tensor& sums, const torch::Tensor& stamp) {
  const int64_t* p = stamp.data_ptr<int64_t>();
  return p[0] == (int64_t)counts._version() && p[1] == (int64_t)sums._version() &&
         p[2] == (int64_t)(intptr_t)counts.data_ptr() && p[3] == (int64_t)(intptr_t)sums.data_ptr();
}

static void restamp(const torch::Tensor& counts, const torch::Tensor& sums, torch::Tensor& stamp) {
  int64_t* p = stamp.data_ptr<int64_t>();
  p[0] = (int64_t)counts._version();
  p[1] = (int64_t)sums._version();
  p[2] = (int64_t)(intptr_t)counts.data_ptr();
  p[3] = (int64_t)(intptr_t)sums.data_ptr();
}

// -2: not for the kernel (layout, dtype, device or shape; nothing done); -1: done; r >= 0: row r is bad (nothing
// written). table / stamp: UCB's index, updated for the chosen arms when it mirrors the buffers.
int64_t observe_counts(torch::Tensor counts, torch::Tensor sums, torch::Tensor action, torch::Tensor reward,
                       bool bounded, double lo, double hi, c10::optional<torch::Tensor> table,
                       c10::optional<torch::Tensor> stamp) {
  if (!fits(counts, sums)) return -2;
  const int64_t k = counts.size(-1), rows = counts.numel() / k;
  if (action.scalar_type() != torch::kLong || !action.device().is_cpu() || !action.is_contiguous() ||
      action.numel() != rows || reward.scalar_type() != counts.scalar_type() || !reward.device().is_cpu() ||
      !reward.is_contiguous() || reward.numel() != rows) return -2;
  const bool index = table.has_value() && stamp.has_value() && mirrors(counts, sums, *stamp);
  int64_t bad = -1;
  AT_DISPATCH_FLOATING_TYPES(counts.scalar_type(), "observe_counts", [&] {
    scalar_t* m = index ? table->data_ptr<scalar_t>() : nullptr;
    bad = observe_rows<scalar_t>(counts.data_ptr<scalar_t>(), sums.data_ptr<scalar_t>(), m,
                                 m == nullptr ? nullptr : m + rows * k, action.data_ptr<int64_t>(),
                                 reward.data_ptr<scalar_t>(), rows, k, bounded, (scalar_t)lo, (scalar_t)hi);
  });
  if (bad == -1) {  // written through raw pointers: bump the versions as an in-place op would
    counts.unsafeGetTensorImpl()->bump_version();
    sums.unsafeGetTensorImpl()->bump_version();
    if (index) restamp(counts, sums, *stamp);
  }
  return bad;
}

// UCB1's arms [*B], or an undefined tensor (None) when the buffers are not for the kernel. Rebuilds the table
// (resized to [2, K, N]) unless it mirrors the buffers.
torch::Tensor ucb_select(torch::Tensor counts, torch::Tensor sums, torch::Tensor table, torch::Tensor stamp,
                         double width) {
  if (!fits(counts, sums)) return torch::Tensor();
  TORCH_CHECK(table.scalar_type() == counts.scalar_type(), "table: the dtype of counts");
  const int64_t k = counts.size(-1), rows = counts.numel() / k;
  if (!mirrors(counts, sums, stamp) || table.numel() != 2 * rows * k) {
    table.resize_({2, k, rows});
    AT_DISPATCH_FLOATING_TYPES(counts.scalar_type(), "ucb_index", [&] {
      scalar_t* m = table.data_ptr<scalar_t>();
      index_rows<scalar_t>(counts.data_ptr<scalar_t>(), sums.data_ptr<scalar_t>(), m, m + rows * k, rows, k);
    });
    restamp(counts, sums, stamp);
  }
  auto lead = counts.sizes().vec();
  lead.pop_back();
  auto out = torch::empty(lead, counts.options().dtype(torch::kLong));
  AT_DISPATCH_FLOATING_TYPES(counts.scalar_type(), "ucb_argmax", [&] {
    const scalar_t* m = table.data_ptr<scalar_t>();
    argmax_rows<scalar_t>(m, m + rows * k, out.data_ptr<int64_t>(), rows, k, (scalar_t)width);
  });
  return out;
}
"""

# No -ffast-math: the checks need NaN and inf, and the index IEEE-exact arithmetic (-ffp-contract=off: no FMA, so
# every lane rounds alike). -fno-math-errno only lets sqrt be one instruction (errno is never read).
_FLAGS = ["-O3", "-march=native", "-fno-math-errno", "-ffp-contract=off", "-fopenmp-simd"]
_kernels = LazyExtension("rlblocks_count_kernels", _SOURCE, ["observe_counts", "ucb_select"], _FLAGS,
                         what="a bandit agent with fused=True", fallback="build it with fused=False otherwise")


def load() -> None:
    """Build (or load from torch's extension cache) the kernels now; raises when they cannot be built here."""
    _kernels()


class UCBIndex:
    """The two halves of the UCB index, ``m_a = S_a / max(n_a, 1)`` and ``q_a = 1 / sqrt(n_a)`` (``+inf`` for
    unplayed arms), kept arm-major ``[2, K, N]`` beside an agent's ``counts``/``sums``: ``observe_counts`` updates
    only the chosen arms' entries, so a choice ``argmax_a m_a + w q_a`` costs one multiply-add and compare per arm,
    no division or square root. ``stamp`` holds the buffers' versions and storages when the table last mirrored them;
    when they changed by any other means (``reset``, ``load_state_dict``, the tensor path, ``.to()``), the next
    ``select`` rebuilds the table."""

    def __init__(self, dtype: torch.dtype = torch.float32) -> None:
        self.table = torch.empty(0, dtype=dtype)
        self.stamp = torch.full((4,), -1, dtype=torch.int64)

    def select(self, counts: Tensor, sums: Tensor, width: float) -> Tensor | None:
        """``argmax_a S_a / n_a + width / sqrt(n_a)`` ``[*B]`` (int64) for buffers ``[*B, K]``: unplayed arms first,
        the lowest index among exact ties, in the buffers' dtype; None where the kernel does not apply (a device
        other than CPU, another dtype, a non-contiguous buffer)."""
        if self.table.dtype != counts.dtype:
            self.table = torch.empty(0, dtype=counts.dtype)
        return _kernels().ucb_select(counts, sums, self.table, self.stamp, width)


def observe_counts(counts: Tensor, sums: Tensor, action: Tensor, reward: Tensor,
                   bounds: tuple[float, float] | None = None, index: UCBIndex | None = None,
                   hint: str = "") -> bool:
    """``counts[..., a] += 1``, ``sums[..., a] += reward`` in place for one step, ``action, reward`` with one entry
    per instance of the buffers ``[*B, K]``, and the chosen arms' entries of ``index`` when it mirrors the buffers.
    Returns False, doing nothing, where the kernel does not apply (see ``UCBIndex.select``; or not one step). Raises
    ``ValueError`` (and writes nothing) on an arm outside ``[0, K)``, a non-finite reward, or a reward outside
    ``bounds`` (``hint`` is appended to that message)."""
    lo, hi = bounds if bounds is not None else (0.0, 0.0)
    table, stamp = (index.table, index.stamp) if index is not None else (None, None)
    kernel = _kernels().observe_counts
    bad = kernel(counts, sums, action, reward, bounds is not None, lo, hi, table, stamp)
    if bad == -2 and action.numel() == reward.numel() == counts.numel() // counts.shape[-1] and \
            action.device == reward.device == counts.device:  # another dtype or layout: convert, and try again
        action, reward = action.long().contiguous(), reward.to(counts.dtype).contiguous()
        bad = kernel(counts, sums, action, reward, bounds is not None, lo, hi, table, stamp)
    if bad >= 0:
        k, (arm, value) = counts.shape[-1], (int(action.reshape(-1)[bad]), float(reward.reshape(-1)[bad]))
        if not 0 <= arm < k:
            raise arm_index_error(action, bad, k, counts.shape[:-1])
        where = f"instance {bad} (flat index into batch_size {tuple(counts.shape[:-1])})"
        if bounds is not None and math.isfinite(value):
            raise ValueError(f"reward {value} at {where} lies outside [{lo}, {hi}], which this agent needs{hint}")
        raise ValueError(f"reward {value} at {where} is not finite: check the environment's reward")
    return bad == -1
