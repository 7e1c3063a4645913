// The structure-preserving doubling iteration of the discrete algebraic Riccati equation, one system at a time in
// the cache (planning/lqr_doubling.py; a plain shared library, no torch headers, built on first use by
// rlblocks._native.SharedLibrary and called through ctypes). The same iteration and stopping rules as the batched
// torch path there; here a system's A, G, H (n x n, float64, row-major) and its workspace stay in L1 for all its
// steps instead of streaming through batched LAPACK calls of ~2 us each.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

namespace {

// C = A B (n x n, row-major), k-outer so that the innermost loop runs along contiguous rows.
template <int NC>
inline void matmul(const double* A, const double* B, double* C, int64_t n_) {
  const int64_t n = NC ? NC : n_;
  for (int64_t i = 0; i < n; ++i) {
    double* c = C + i * n;
    for (int64_t j = 0; j < n; ++j) c[j] = 0.0;
    for (int64_t k = 0; k < n; ++k) {
      const double a = A[i * n + k];
      const double* b = B + k * n;
      for (int64_t j = 0; j < n; ++j) c[j] += a * b[j];
    }
  }
}

// C = A^T B.
template <int NC>
inline void matmul_tn(const double* A, const double* B, double* C, int64_t n_) {
  const int64_t n = NC ? NC : n_;
  for (int64_t i = 0; i < n * n; ++i) C[i] = 0.0;
  for (int64_t k = 0; k < n; ++k) {
    const double* a = A + k * n;
    const double* b = B + k * n;
    for (int64_t i = 0; i < n; ++i) {
      const double x = a[i];
      double* c = C + i * n;
      for (int64_t j = 0; j < n; ++j) c[j] += x * b[j];
    }
  }
}

// Solve W X = R in place (W n x n, R n x r, both row-major) by LU with partial pivoting; W is overwritten. A zero
// pivot (W singular, which happens only after an overflow) gives inf / NaN, as LAPACK's would.
template <int NC>
inline void lu_solve_inplace(double* W, double* R, int64_t n_, int64_t r_) {
  const int64_t n = NC ? NC : n_, r = NC ? 2 * NC : r_;
  for (int64_t k = 0; k < n; ++k) {
    int64_t p = k;
    double best = std::fabs(W[k * n + k]);
    for (int64_t i = k + 1; i < n; ++i) {
      const double v = std::fabs(W[i * n + k]);
      if (v > best) best = v, p = i;
    }
    if (p != k) {
      for (int64_t j = 0; j < n; ++j) std::swap(W[k * n + j], W[p * n + j]);
      for (int64_t j = 0; j < r; ++j) std::swap(R[k * r + j], R[p * r + j]);
    }
    const double inv = 1.0 / W[k * n + k];
    for (int64_t i = k + 1; i < n; ++i) {
      const double f = W[i * n + k] * inv;
      if (f == 0.0) continue;
      W[i * n + k] = f;
      for (int64_t j = k + 1; j < n; ++j) W[i * n + j] -= f * W[k * n + j];
      for (int64_t j = 0; j < r; ++j) R[i * r + j] -= f * R[k * r + j];
    }
  }
  for (int64_t k = n - 1; k >= 0; --k) {
    const double inv = 1.0 / W[k * n + k];
    double* rk = R + k * r;
    for (int64_t j = 0; j < r; ++j) rk[j] *= inv;
    for (int64_t i = 0; i < k; ++i) {
      const double f = W[i * n + k];
      if (f == 0.0) continue;
      double* ri = R + i * r;
      for (int64_t j = 0; j < r; ++j) ri[j] -= f * rk[j];
    }
  }
}

// max(1, max_i |M_ii|), or NaN when a diagonal entry is not finite (an overflowed system).
template <int NC>
inline double diag_scale(const double* M, int64_t n_) {
  const int64_t n = NC ? NC : n_;
  double s = 1.0;
  for (int64_t i = 0; i < n; ++i) {
    const double v = std::fabs(M[i * n + i]);
    if (!std::isfinite(v)) return std::numeric_limits<double>::quiet_NaN();
    if (v > s) s = v;
  }
  return s;
}

struct Result {
  int64_t iters;
  bool done;
};

// One system: A (not transposed), G, H in; H_out written. Returns the step count and whether it converged.
template <int NC>
Result solve_one(const double* AT0, const double* G0, const double* H0, double* H_out, int64_t n_, double tol,
                 int64_t max_iters, std::vector<double>& work) {
  const int64_t n = NC ? NC : n_;
  const int64_t nn = n * n;
  double* A = work.data();
  double* G = A + nn;
  double* H = G + nn;
  double* ATH = H + nn;
  double* W = ATH + nn;
  double* X = W + nn;             // n x 2n: [W^-1 A | W^-1 G]
  double* T1 = X + 2 * nn;        // scratch n x n
  double* T2 = T1 + nn;           // scratch n x n
  double* XA = T2 + nn;           // W^-1 A, n x n
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j < n; ++j) A[i * n + j] = AT0[j * n + i];
  for (int64_t i = 0; i < nn; ++i) G[i] = G0[i], H[i] = H0[i];
  auto finish = [&](const double* Hk, int64_t steps, bool converged) {
    for (int64_t i = 0; i < nn; ++i) H_out[i] = Hk[i];
    return Result{steps, converged};
  };
  for (int64_t step = 0; step <= max_iters; ++step) {
    matmul_tn<NC>(A, H, ATH, n);  // A_k^T H_k
    double a = 0.0;
    for (int64_t i = 0; i < nn; ++i) a += A[i] * A[i];
    // H* - H_k <= A_k^T H* A_k (PSD order): max |H* - H_k| <= max_i (A_k^T H_k A_k)_ii + a^2 ||H_k||_F / (1 - a)
    if (a <= 1e4 * tol / double(n)) {
      const double scale = diag_scale<NC>(H, n);
      double fro = 0.0;
      for (int64_t i = 0; i < nn; ++i) fro += H[i] * H[i];
      const double room = 1.0 - a;
      const double tail = a * a * std::sqrt(fro) / (room > 0.0 ? room : 0.0);
      double bound = -std::numeric_limits<double>::infinity();
      for (int64_t i = 0; i < n; ++i) {
        double d = 0.0;
        for (int64_t j = 0; j < n; ++j) d += ATH[i * n + j] * A[j * n + i];
        if (!(d <= bound)) bound = d;  // NaN wins, as torch's amax
      }
      bound += tail;
      if (bound <= tol * scale && a < 1.0) return finish(H, step, true);
    }
    if (step == max_iters) return finish(H, step, false);
    // W = I + G_k H_k; X = W^-1 [A_k | G_k]
    matmul<NC>(G, H, W, n);
    for (int64_t i = 0; i < n; ++i) W[i * n + i] += 1.0;
    for (int64_t i = 0; i < n; ++i)
      for (int64_t j = 0; j < n; ++j) X[i * 2 * n + j] = A[i * n + j], X[i * 2 * n + n + j] = G[i * n + j];
    lu_solve_inplace<NC>(W, X, n, 2 * n);
    for (int64_t i = 0; i < n; ++i)
      for (int64_t j = 0; j < n; ++j) XA[i * n + j] = X[i * 2 * n + j], T2[i * n + j] = X[i * 2 * n + n + j];
    // G_{k+1} = G_k + A_k (W^-1 G_k) A_k^T
    matmul<NC>(A, T2, T1, n);  // A X_G
    for (int64_t i = 0; i < n; ++i) {
      const double* t = T1 + i * n;
      for (int64_t j = 0; j < n; ++j) {
        const double* aj = A + j * n;
        double s = 0.0;
        for (int64_t k = 0; k < n; ++k) s += t[k] * aj[k];
        G[i * n + j] += s;
      }
    }
    // dH = A_k^T H_k X_A (into T1); A_{k+1} = A_k X_A (into T2)
    matmul<NC>(ATH, XA, T1, n);
    matmul<NC>(A, XA, T2, n);
    double dmax = 0.0;
    bool dfinite = true;
    for (int64_t i = 0; i < nn; ++i) {
      H[i] += T1[i];
      const double v = std::fabs(T1[i]);
      if (!std::isfinite(v)) dfinite = false;
      else if (v > dmax) dmax = v;
    }
    for (int64_t i = 0; i < nn; ++i) A[i] = T2[i];
    const double scale = diag_scale<NC>(H, n);
    if (std::isnan(scale)) return finish(H, step + 1, false);  // overflowed: leaves unconverged
    if (dfinite && dmax <= tol * scale) return finish(H, step + 1, true);
  }
  return finish(H, max_iters, false);  // not reached
}

}  // namespace

// at, g, h: N systems' A_k^T, G_k, H_k, each n x n row-major float64, contiguous. Writes each system's final H into
// out, whether it converged into done and its step count into iters; systems are split over `threads` OpenMP
// threads (1: none).
extern "C" void lqr_doubling(const double* at, const double* g, const double* h, double* out, bool* done,
                             int64_t* iters, int64_t N, int64_t n, double tol, int64_t max_iters, int threads) {
  const int64_t nn = n * n;
#pragma omp parallel num_threads(threads) if (threads > 1)
  {
    std::vector<double> work(10 * nn);
#pragma omp for schedule(static)
    for (int64_t s = 0; s < N; ++s) {
      const double *a_s = at + s * nn, *g_s = g + s * nn, *h_s = h + s * nn;
      double* o_s = out + s * nn;
      Result r;
      switch (n) {  // the common sizes compiled with n known (unrolled, vectorised loops); others at run time
#define RLBLOCKS_SIZE(K) \
  case K: r = solve_one<K>(a_s, g_s, h_s, o_s, n, tol, max_iters, work); break;
        RLBLOCKS_SIZE(1) RLBLOCKS_SIZE(2) RLBLOCKS_SIZE(3) RLBLOCKS_SIZE(4) RLBLOCKS_SIZE(5) RLBLOCKS_SIZE(6)
        RLBLOCKS_SIZE(8) RLBLOCKS_SIZE(10) RLBLOCKS_SIZE(12) RLBLOCKS_SIZE(16)
#undef RLBLOCKS_SIZE
        default: r = solve_one<0>(a_s, g_s, h_s, o_s, n, tol, max_iters, work);
      }
      iters[s] = r.iters;
      done[s] = r.done;
    }
  }
}

// The stationary gains of converged P (the same kernel file: the other half of lqr's infinite-horizon hot path).
// p, a, b, c, d: N systems' P [n, n], A [n, n], B [n, m], C [n, n], D [m, m] (row-major float64, contiguous);
// nt: N^T [m, n] per system, or null; gamma [N]. Per system, with M = [A | B]:
//   Qxx = C + g A^T P A,  Quu = D + g B^T P B,  Qux = g B^T P A (+ N^T),  K = Quu^-1 Qux (Cholesky),
//   residual = max |Qxx - Qux^T K - P| / max(1, max |P|).
// Writes K [m, n] and the residual; ok[s] = false where Quu is not positive definite (the caller redoes those in
// torch, which raises its own error).
extern "C" void lqr_gains(const double* p, const double* a, const double* b, const double* c, const double* d,
                          const double* nt, const double* gamma, double* k_out, double* residual, bool* ok,
                          int64_t N, int64_t n, int64_t m, int threads) {
#pragma omp parallel num_threads(threads) if (threads > 1)
  {
    std::vector<double> PA(n * n), PB(n * m), Quu(m * m), Qux(m * n), K(m * n);
#pragma omp for schedule(static)
    for (int64_t s = 0; s < N; ++s) {
      const double *P = p + s * n * n, *A = a + s * n * n, *B = b + s * n * m, *C = c + s * n * n,
                   *D = d + s * m * m;
      const double g = gamma[s];
      // PA = P A, PB = P B (k-outer, rows contiguous)
      for (int64_t i = 0; i < n; ++i) {
        double* pa = PA.data() + i * n;
        double* pb = PB.data() + i * m;
        for (int64_t j = 0; j < n; ++j) pa[j] = 0.0;
        for (int64_t j = 0; j < m; ++j) pb[j] = 0.0;
        for (int64_t k = 0; k < n; ++k) {
          const double x = P[i * n + k];
          for (int64_t j = 0; j < n; ++j) pa[j] += x * A[k * n + j];
          for (int64_t j = 0; j < m; ++j) pb[j] += x * B[k * m + j];
        }
      }
      // Quu = D + g B^T P B, Qux = g B^T P A (+ N^T)
      for (int64_t i = 0; i < m; ++i) {
        for (int64_t j = 0; j < m; ++j) {
          double t = 0.0;
          for (int64_t k = 0; k < n; ++k) t += B[k * m + i] * PB[k * m + j];
          Quu[i * m + j] = D[i * m + j] + g * t;
        }
        for (int64_t j = 0; j < n; ++j) {
          double t = 0.0;
          for (int64_t k = 0; k < n; ++k) t += B[k * m + i] * PA[k * n + j];
          Qux[i * n + j] = g * t + (nt != nullptr ? nt[s * m * n + i * n + j] : 0.0);
        }
      }
      // Cholesky Quu = L L^T in place (lower triangle), then K = L^-T L^-1 Qux
      bool pd = true;
      for (int64_t j = 0; j < m && pd; ++j) {
        double diag = Quu[j * m + j];
        for (int64_t k = 0; k < j; ++k) diag -= Quu[j * m + k] * Quu[j * m + k];
        if (!(diag > 0.0)) {
          pd = false;
          break;
        }
        const double l = std::sqrt(diag);
        Quu[j * m + j] = l;
        for (int64_t i = j + 1; i < m; ++i) {
          double t = Quu[i * m + j];
          for (int64_t k = 0; k < j; ++k) t -= Quu[i * m + k] * Quu[j * m + k];
          Quu[i * m + j] = t / l;
        }
      }
      ok[s] = pd;
      if (!pd) continue;
      for (int64_t i = 0; i < m * n; ++i) K[i] = Qux[i];
      for (int64_t i = 0; i < m; ++i) {  // forward: L Y = Qux
        for (int64_t k = 0; k < i; ++k) {
          const double f = Quu[i * m + k];
          for (int64_t j = 0; j < n; ++j) K[i * n + j] -= f * K[k * n + j];
        }
        const double inv = 1.0 / Quu[i * m + i];
        for (int64_t j = 0; j < n; ++j) K[i * n + j] *= inv;
      }
      for (int64_t i = m - 1; i >= 0; --i) {  // backward: L^T K = Y
        for (int64_t k = i + 1; k < m; ++k) {
          const double f = Quu[k * m + i];
          for (int64_t j = 0; j < n; ++j) K[i * n + j] -= f * K[k * n + j];
        }
        const double inv = 1.0 / Quu[i * m + i];
        for (int64_t j = 0; j < n; ++j) K[i * n + j] *= inv;
      }
      // residual: Qxx - Qux^T K - P, Qxx = C + g A^T P A
      double worst = 0.0, pmax = 1.0;
      for (int64_t i = 0; i < n; ++i) {
        for (int64_t j = 0; j < n; ++j) {
          double apa = 0.0;
          for (int64_t k = 0; k < n; ++k) apa += A[k * n + i] * PA[k * n + j];
          double qk = 0.0;
          for (int64_t k = 0; k < m; ++k) qk += Qux[k * n + i] * K[k * n + j];
          const double r = std::fabs(C[i * n + j] + g * apa - qk - P[i * n + j]);
          if (!(r <= worst)) worst = r;  // NaN wins
          const double v = std::fabs(P[i * n + j]);
          if (v > pmax) pmax = v;
        }
      }
      residual[s] = worst / pmax;
      double* ko = k_out + s * m * n;
      for (int64_t i = 0; i < m * n; ++i) ko[i] = K[i];
    }
  }
}
