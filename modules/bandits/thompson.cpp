// Fused Bernoulli Thompson sampling (modules/bandits/fused.py): exact Beta(a, b) draws by Cheng's BB for every arm
// and the argmax per instance in one call, built on first use by rlblocks._native.LazyExtension.
#include "splitmix64.h"

static const uint64_t GOLDEN = 0x9E3779B97F4A7C15ULL;
static const float SCALE = 5.9604644775390625e-08f;  // 2^-24
static const float NEG_LOG4 = -1.3862943611198906f;

// One BB proposal from the 64-bit word z: writes the candidate, returns whether it is accepted.
static inline bool bb_propose(float a, float b, uint64_t z, float* out) {
  float lo = a < b ? a : b, hi = a < b ? b : a;
  float alpha = lo + hi;
  float den = 2.0f * lo * hi - alpha;  // 0 only at a = b = 1, where beta = 1
  float beta = den > 0.0f ? std::sqrt((alpha - 2.0f) / den) : 1.0f;
  float gamma = lo + 1.0f / beta;
  float u1 = ((float)(z >> 40) + 0.5f) * SCALE;
  float u2 = ((float)((z >> 8) & 0xFFFFFFu) + 0.5f) * SCALE;
  float v = beta * std::log(u1 / (1.0f - u1));
  float e = lo * std::expm1(v);  // W - lo
  // log(U1^2 U2) in one logarithm: U1^2 U2 >= 2^-75 stays a normal float32.
  float test = alpha * std::log1p(e / alpha) - gamma * v + std::log(u1 * u1 * u2);
  *out = (a > b ? hi : e + lo) / (e + alpha);
  return test < NEG_LOG4;
}

// Beta(a, b) draws and the argmax per row. With counts = true the inputs are (S, n) and the parameters are
// a = S + prior_a, b = n - S + prior_b (Thompson's posterior, computed in the loops).
std::vector<torch::Tensor> beta_argmax(torch::Tensor a, torch::Tensor b, double prior_a, double prior_b, bool counts,
                                       int64_t seed, int64_t retry_seed) {
  TORCH_CHECK(a.device().is_cpu() && a.scalar_type() == torch::kFloat && a.is_contiguous() && a.dim() == 2,
              "a must be a contiguous float32 CPU tensor [N, K]");
  TORCH_CHECK(b.sizes() == a.sizes() && b.device().is_cpu() && b.scalar_type() == torch::kFloat &&
              b.is_contiguous(), "b must match a");
  const float pa0 = counts ? (float)prior_a : 0.0f, pb0 = counts ? (float)prior_b : 0.0f, ka = counts ? -1.0f : 0.0f;
  const int64_t n = a.numel(), k = a.size(1), rows = a.size(0);
  TORCH_CHECK(n < ((int64_t)1 << 31), "at most 2^31 - 1 entries per call");
  auto x = torch::empty_like(a);
  auto accepted = torch::empty({n}, a.options().dtype(torch::kUInt8));
  auto action = torch::empty({rows}, a.options().dtype(torch::kLong));
  const float* pa = a.data_ptr<float>();
  const float* pb = b.data_ptr<float>();
  float* px = x.data_ptr<float>();
  uint8_t* pok = accepted.data_ptr<uint8_t>();
  const uint64_t s = (uint64_t)seed, s2 = (uint64_t)retry_seed;
  #pragma omp simd
  for (int64_t i = 0; i < n; ++i) {
    float c;
    pok[i] = bb_propose(pa[i] + pa0, pb[i] + ka * pa[i] + pb0, mix64(s + (uint64_t)i * GOLDEN), &c);
    px[i] = c;
  }
  // Rejected entries: one more proposal each per round (vectorised over their int32 indices), until none is left.
  std::vector<int32_t> todo;
  for (int64_t i = 0; i < n; ++i) {
    if (!pok[i]) todo.push_back((int32_t)i);
  }
  std::vector<float> cand;
  std::vector<uint8_t> hit;
  uint64_t counter = 0;
  while (!todo.empty()) {
    const int64_t m = (int64_t)todo.size();
    cand.resize(m);
    hit.resize(m);
    const int32_t* pt = todo.data();
    float* pc = cand.data();
    uint8_t* ph = hit.data();
    #pragma omp simd
    for (int64_t j = 0; j < m; ++j) {
      const int32_t i = pt[j];
      float c;
      ph[j] = bb_propose(pa[i] + pa0, pb[i] + ka * pa[i] + pb0, mix64(s2 + (counter + (uint64_t)j) * GOLDEN), &c);
      pc[j] = c;
    }
    counter += (uint64_t)m;
    int64_t left = 0;
    for (int64_t j = 0; j < m; ++j) {
      if (ph[j]) px[pt[j]] = pc[j];
      else todo[left++] = pt[j];
    }
    todo.resize(left);
  }
  int64_t* pact = action.data_ptr<int64_t>();
  for (int64_t r = 0; r < rows; ++r) {
    const float* row = px + r * k;
    int64_t best = 0;
    float top = row[0];
    for (int64_t j = 1; j < k; ++j) {
      if (row[j] > top) { top = row[j]; best = j; }
    }
    pact[r] = best;
  }
  return {x, action};
}
