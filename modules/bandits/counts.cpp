// The bandit agents' fused count kernels (modules/bandits/fused.py): observe_counts (the one-step update of every
// instance, after checking every entry) and ucb_select (UCB1's choice), built on first use by
// rlblocks._native.LazyExtension.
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
