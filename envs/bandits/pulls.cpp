// The bandit envs' fused pulls (envs/bandits/fused.py; conventions and the stream in its docstring), built on first
// use by rlblocks._native.LazyExtension: bernoulli_pull (BanditEnv) and contextual_pull (ContextualBanditEnv).
#include "splitmix64.h"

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

// Standard normals out[0 .. 2 pairs) by Box-Muller in double: pair p takes the words z = mix64(base + p G) and
// w = mix64(z), u1 = ((z >> 11) + 1/2) 2^-53 in (0, 1), u2 = (w >> 11) 2^-53, and gives r cos(2 pi u2) and
// r sin(2 pi u2) with r = sqrt(-2 ln u1), as out[p] and out[pairs + p] (|normal| <= 8.6: the tail beyond has
// probability 1e-17).
static void normals(double* out, int64_t pairs, uint64_t base) {
  #pragma omp simd
  for (int64_t p = 0; p < pairs; ++p) {
    const uint64_t z = mix64(base + (uint64_t)p * 0x9E3779B97F4A7C15ULL);
    const uint64_t w = mix64(z);
    const double u1 = ((double)(z >> 11) + 0.5) * 0x1.0p-53;
    const double u2 = (double)(w >> 11) * 0x1.0p-53;
    const double r = std::sqrt(-2.0 * std::log(u1));
    const double angle = 6.283185307179586 * u2;
    out[p] = r * std::cos(angle);  // the halves apart: gcc vectorises cos, not an interleaved sincos
    out[pairs + p] = r * std::cos(angle - 1.5707963267948966);
  }
}

// Lanes are instances: theta_t [K, d, N] and x_t [d, N] (arm-major copies), so mu_j = sum_c theta_t[j, c] x_t[c]
// is d contiguous multiply-adds over N per arm.
template <typename T>
static void contextual_rows(const T* theta_t, const T* x_t, const int64_t* a, const double* z, T* reward, T* chosen,
                            T* optimal, T* next, T* next_t, int64_t rows, int64_t k, int64_t d, T noise_std,
                            bool sphere) {
  std::vector<T> mu(rows);
  T* m = mu.data();
  for (int64_t j = 0; j < k; ++j) {
    #pragma omp simd
    for (int64_t i = 0; i < rows; ++i) m[i] = 0;
    for (int64_t c = 0; c < d; ++c) {
      const T* th = theta_t + (j * d + c) * rows;
      const T* xc = x_t + c * rows;
      #pragma omp simd
      for (int64_t i = 0; i < rows; ++i) m[i] += th[i] * xc[i];
    }
    #pragma omp simd
    for (int64_t i = 0; i < rows; ++i) {
      optimal[i] = (j == 0 || m[i] > optimal[i]) ? m[i] : optimal[i];
      chosen[i] = a[i] == j ? m[i] : chosen[i];
    }
  }
  #pragma omp simd
  for (int64_t i = 0; i < rows; ++i) reward[i] = chosen[i] + noise_std * (T)z[i];
  const double* zc = z + rows;
  const double scale = 1.0 / std::sqrt((double)d);
  for (int64_t i = 0; i < rows; ++i) {
    const double* zi = zc + i * d;
    double norm = 0;
    for (int64_t c = 0; c < d; ++c) norm += zi[c] * zi[c];
    const double f = sphere ? 1.0 / std::sqrt(norm) : scale;
    for (int64_t c = 0; c < d; ++c) {
      const T v = (T)(zi[c] * f);
      next[i * d + c] = v;
      next_t[c * rows + i] = v;
    }
  }
}

// {reward, chosen, optimal, next context [*B, d], its transpose [d, N]} for a pull of every instance at the context
// whose transpose is x_t [d, N], with theta_t = theta as [K, d, N]; {} when the inputs are not for the kernel; {bad
// row} when an arm index is outside [0, K). Uses the normal pairs counter .. counter + ceil(N (d + 1) / 2) - 1 (the
// caller advances its counter by that many).
std::vector<torch::Tensor> contextual_pull(torch::Tensor theta_t, torch::Tensor x_t, torch::Tensor action,
                                           double noise_std, bool sphere, int64_t key, int64_t counter) {
  const auto t = theta_t.scalar_type();
  if (!theta_t.device().is_cpu() || !(t == torch::kFloat || t == torch::kDouble) || !theta_t.is_contiguous() ||
      theta_t.dim() != 3 || !x_t.device().is_cpu() || x_t.scalar_type() != t || !x_t.is_contiguous() ||
      x_t.dim() != 2) return {};
  const int64_t k = theta_t.size(0), d = theta_t.size(1), rows = theta_t.size(2);
  if (x_t.size(0) != d || x_t.size(1) != rows || action.scalar_type() != torch::kLong || !action.device().is_cpu() ||
      !action.is_contiguous() || action.numel() != rows) return {};
  const int64_t* a = action.data_ptr<int64_t>();
  for (int64_t i = 0; i < rows; ++i) {
    if (a[i] < 0 || a[i] >= k) return {torch::full({1}, i, action.options())};
  }
  const int64_t pairs = (rows * (d + 1) + 1) / 2;
  std::vector<double> z(2 * pairs);
  normals(z.data(), pairs, (uint64_t)key + (uint64_t)counter * 0x9E3779B97F4A7C15ULL);
  auto reward = torch::empty({rows}, theta_t.options());
  auto chosen = torch::empty({rows}, theta_t.options());
  auto optimal = torch::empty({rows}, theta_t.options());
  auto next = torch::empty({rows, d}, theta_t.options());
  auto next_t = torch::empty({d, rows}, theta_t.options());
  AT_DISPATCH_FLOATING_TYPES(t, "contextual_pull", [&] {
    contextual_rows<scalar_t>(theta_t.data_ptr<scalar_t>(), x_t.data_ptr<scalar_t>(), a, z.data(),
                              reward.data_ptr<scalar_t>(), chosen.data_ptr<scalar_t>(), optimal.data_ptr<scalar_t>(),
                              next.data_ptr<scalar_t>(), next_t.data_ptr<scalar_t>(), rows, k, d, (scalar_t)noise_std,
                              sphere);
  });
  return {reward, chosen, optimal, next, next_t};
}
