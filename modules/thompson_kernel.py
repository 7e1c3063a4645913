"""A fused CPU kernel for Bernoulli Thompson sampling: exact ``Beta(a, b)`` draws for every arm and the argmax per
instance in one C++ call (built on first use with ``torch.utils.cpp_extension.load_inline``).

Why: Thompson sampling over 1000 instances x 10 arms needs 10^4 fresh Beta draws per step. As tensor ops (Cheng's
BB in ``thompson.sample_beta``) that is ~60 small ops and ~22,000 mt19937 uniforms, ~1 ms on one CPU thread, almost
all dispatch and generator cost. Here one loop runs BB's first proposal for every entry, vectorised by the compiler
(``#pragma omp simd`` with glibc's vector ``logf`` / ``expm1f`` / ``log1pf``); the ~11% rejected entries get one
more proposal each per round (the same vectorised loop over their indices) until every entry is accepted, so each
draw is exact; a last loop takes the argmax of each row.

The algorithm is the one of ``thompson._bb_propose`` (Cheng 1978, "Generating beta variates with nonintegral shape
parameters", algorithm BB, for ``min(a, b) >= 1``), in float32. Uniforms: SplitMix64 (Steele, Lea & Flood 2014,
"Fast splittable pseudorandom number generators"; it passes TestU01's BigCrush) at a counter,
``z = mix64(seed + i * 0x9E3779B97F4A7C15)``, whose bits 40-63 and 8-31 give two uniforms ``(k + 1/2) 2^-24`` in
``(0, 1)`` (float32 resolution, as ``torch.rand``); the first pass and the retries use two seeds drawn per call from
the caller's ``torch.Generator``, so a seeded agent replays exactly.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .._native import SPLITMIX64, LazyExtension, random_keys

__all__ = ["beta_argmax", "thompson_argmax"]

_SOURCE = SPLITMIX64 + r"""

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
"""

# -ffast-math lets gcc call glibc's vector math (libmvec); every input is finite here (u1, u2 in (0, 1), a, b >= 1).
_FLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp-simd"]
_kernel = LazyExtension("rlblocks_thompson_bb", _SOURCE, ["beta_argmax"], _FLAGS, ["-lmvec"],
                        what="ThompsonSampling(sampler='fused')", fallback="use sampler='cheng' otherwise")


def beta_argmax(a: Tensor, b: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """``theta ~ Beta(a, b)`` for every entry of ``a, b [*B, K]`` (CPU, computed in float32; ``a, b >= 1``) and
    ``argmax_k theta[..., k]`` ``[*B]`` (int64), from one call of the fused kernel. Two seeds are drawn from
    ``generator`` per call (``None``: torch's global generator)."""
    if a.shape != b.shape or a.ndim < 1:
        raise ValueError(f"a and b must have the same shape [*B, K]; got {tuple(a.shape)} and {tuple(b.shape)}")
    if a.device.type != "cpu" or b.device.type != "cpu":
        raise ValueError("the fused Thompson kernel runs on CPU; on other devices use sample_beta (sampler='cheng')")
    lead, k = a.shape[:-1], a.shape[-1]
    a2, b2 = _rows(a, k), _rows(b, k)
    if a2.numel() and not float(torch.minimum(a2, b2).amin()) >= 1:
        raise ValueError("the fused kernel samples Beta(a, b) with a, b >= 1 (Cheng's BB); got a smaller or NaN "
                         "parameter: use sample_beta, which also covers min(a, b) < 1")
    return _call(a2, b2, 0.0, 0.0, False, generator, lead)


def thompson_argmax(counts: Tensor, sums: Tensor, alpha: float, beta: float,
                    generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """``beta_argmax`` of the Beta-Bernoulli posterior ``Beta(alpha + S, beta + n - S)`` from the pull counts ``n``
    and reward sums ``S`` ``[*B, K]`` (the parameters are formed inside the kernel; ``alpha, beta >= 1`` and
    ``0 <= S <= n`` are the caller's to guarantee)."""
    if counts.shape != sums.shape or counts.ndim < 1 or counts.device.type != "cpu":
        raise ValueError(f"counts and sums must be CPU tensors of one shape [*B, K]; got {tuple(counts.shape)} and "
                         f"{tuple(sums.shape)} on {counts.device}")
    lead, k = counts.shape[:-1], counts.shape[-1]
    return _call(_rows(sums, k), _rows(counts, k), float(alpha), float(beta), True, generator, lead)


def _rows(x: Tensor, k: int) -> Tensor:
    """``x`` as a contiguous float32 ``[N, K]`` (a view when it already is one: the hot path)."""
    if x.dtype is torch.float32 and x.is_contiguous() and not x.requires_grad:
        return x.view(-1, k)
    return x.detach().to(torch.float32).reshape(-1, k).contiguous()


def _call(a: Tensor, b: Tensor, prior_a: float, prior_b: float, counts: bool, generator, lead):
    s1, s2 = random_keys(2, generator)
    x, action = _kernel().beta_argmax(a, b, prior_a, prior_b, counts, s1, s2)
    return x.view(*lead, a.shape[-1]), action.view(lead)
