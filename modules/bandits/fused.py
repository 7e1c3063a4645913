"""The bandit agents' fast layer: ``fused=True`` (and ``ThompsonSampling(sampler="fused")``) build these subclasses,
whose hot calls are C++ kernels (``counts.cpp``, ``thompson.cpp``, built on first use by ``rlblocks._native``); the
plain classes they extend are the reference.

Count kernels (``FusedEpsilonGreedy``, ``FusedUCB1``, ``FusedThompsonSampling``'s ``observe``), one C++ call over the
batch instead of several small tensor ops:

* ``observe_counts``: ``n[i, a_i] += 1``, ``S[i, a_i] += r_i`` for every instance ``i``, after checking every entry:
  an arm index outside ``[0, K)``, a non-finite reward, or (``bounds=(lo, hi)``) a reward outside ``[lo, hi]`` raises
  a ``ValueError`` that names the instance, and nothing is written. The tensor path (``BanditAgent.observe``) makes the
  same checks with the same messages before its two ``scatter_add_``.
* ``UCBIndex.select``: UCB1's choice (Auer et al. 2002) ``argmax_a S_a / n_a + w / sqrt(n_a)`` per instance with
  ``w = c sqrt(2 ln t)``, the lowest unplayed arm first, the lowest index among exact ties. The two halves of the
  index, ``S_a / n_a`` and ``1 / sqrt(n_a)``, live in a table beside the buffers that ``observe_counts`` updates for
  the chosen arms only, so a choice is one multiply-add and compare per arm (one SIMD lane per instance).

  Arithmetic is IEEE-exact in the buffers' dtype (no ``-ffast-math``, no FMA contraction). The tensor path of
  ``UCB1.select`` maximises the same index divided by ``w``; the two give the same arm except where two different
  arms' indices agree to the last bits of the dtype (never seen in float64).

Thompson kernel (``beta_argmax``, ``thompson_argmax``: ``FusedThompsonSampling`` with ``sampler="fused"``): exact
``Beta(a, b)`` draws for every arm and the argmax per instance in one C++ call. Why: Thompson sampling over 1000
instances x 10 arms needs 10^4 fresh Beta draws per step. As tensor ops (Cheng's BB in ``thompson.sample_beta``) that
is ~60 small ops and ~22,000 mt19937 uniforms, ~1 ms on one CPU thread, almost all dispatch and generator cost. Here
one loop runs BB's first proposal for every entry, vectorised by the compiler (``#pragma omp simd`` with glibc's
vector ``logf`` / ``expm1f`` / ``log1pf``); the ~11% rejected entries get one more proposal each per round (the same
vectorised loop over their indices) until every entry is accepted, so each draw is exact; a last loop takes the
argmax of each row. The algorithm is the one of ``thompson.sample_beta(method="cheng")`` (Cheng 1978, "Generating
beta variates with nonintegral shape parameters", algorithm BB, for ``min(a, b) >= 1``), in float32. Uniforms:
SplitMix64 (Steele, Lea & Flood 2014; it passes TestU01's BigCrush) at a counter,
``z = mix64(seed + i * 0x9E3779B97F4A7C15)``, whose bits 40-63 and 8-31 give two uniforms ``(k + 1/2) 2^-24`` in
``(0, 1)`` (float32 resolution, as ``torch.rand``); the first pass and the retries use two seeds drawn per call from
the caller's ``torch.Generator``, so a seeded agent replays exactly.

The fused classes read their buffers as ``self._buffers[name]`` and bump ``plays`` through ``self.__dict__``:
``Module.__getattr__`` / ``__setattr__`` cost microseconds a call, a few % of a fused step.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import Tensor

from ..._native import LazyExtension, arm_index_error, native_available, random_keys
from .agent import check_arm_dtype
from .epsilon_greedy import EpsilonGreedy
from .thompson import ThompsonSampling
from .ucb1 import UCB1

__all__ = ["FusedEpsilonGreedy", "FusedThompsonSampling", "FusedUCB1", "UCBIndex", "beta_argmax", "load",
           "native_available", "observe_counts", "thompson_argmax"]

_HERE = Path(__file__).parent

# No -ffast-math: the checks need NaN and inf, and the index IEEE-exact arithmetic (-ffp-contract=off: no FMA, so
# every lane rounds alike). -fno-math-errno only lets sqrt be one instruction (errno is never read).
_FLAGS = ["-O3", "-march=native", "-fno-math-errno", "-ffp-contract=off", "-fopenmp-simd"]
_kernels = LazyExtension("rlblocks_count_kernels", _HERE / "counts.cpp", ["observe_counts", "ucb_select"], _FLAGS,
                         what="a bandit agent with fused=True", fallback="build it with fused=False otherwise")


def load() -> None:
    """Build (or load from torch's extension cache) the count kernels now; raises when they cannot be built here."""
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


# -ffast-math lets gcc call glibc's vector math (libmvec); every input is finite here (u1, u2 in (0, 1), a, b >= 1).
_FAST_FLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp-simd"]
_bb_kernel = LazyExtension("rlblocks_thompson_bb", _HERE / "thompson.cpp", ["beta_argmax"], _FAST_FLAGS, ["-lmvec"],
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
    x, action = _bb_kernel().beta_argmax(a, b, prior_a, prior_b, counts, s1, s2)
    return x.view(*lead, a.shape[-1]), action.view(lead)


class _FusedCounts:
    """The one-step ``observe`` on CPU through ``observe_counts`` (with ``fused``); everything else, and the inputs
    the kernel does not take (``[*B, T]`` steps, other devices), go to the plain class."""

    index: UCBIndex | None = None  # FusedUCB1's table, kept by observe_counts

    @classmethod
    def fused_variant(cls) -> type:
        return cls

    def observe(self, action: Tensor, reward: Tensor, context: Tensor | None = None) -> None:
        if self.fused:
            check_arm_dtype(action)  # the kernel itself would convert a float arm
            b = self.batch_size
            if action.shape == b and reward.shape == b and observe_counts(
                    self._buffers["counts"], self._buffers["sums"], action, reward, self.reward_bounds, self.index,
                    self.bounds_hint):
                self.__dict__["plays"] += 1
                return
        super().observe(action, reward, context)


class FusedEpsilonGreedy(_FusedCounts, EpsilonGreedy):
    """``EpsilonGreedy`` with the one-step ``observe`` as a C++ kernel (``EpsilonGreedy(fused=True)``)."""

    def __init__(self, *args, fused: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        self.fused = bool(fused)
        if self.fused:
            load()  # build (or load) the C++ kernels now, so that a missing compiler is said at construction


class FusedUCB1(_FusedCounts, UCB1):
    """``UCB1`` with the one-step ``observe`` and (``ties="first"``) the choice as C++ kernels (``UCB1(fused=True)``);
    ``ties="random"`` keeps the tensor choice."""

    def __init__(self, *args, fused: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        self.fused = bool(fused)
        if self.fused:
            load()  # build (or load) the C++ kernels now, so that a missing compiler is said at construction
        if self.fused and self.ties == "first":
            self.index = UCBIndex(self.counts.dtype)

    def select(self, context: Tensor | None = None) -> Tensor:
        if self.index is not None:
            chosen = self.index.select(self._buffers["counts"], self._buffers["sums"], self.width())
            if chosen is not None:
                return chosen
        return super().select(context)


class FusedThompsonSampling(_FusedCounts, ThompsonSampling):
    """``ThompsonSampling`` with C++ kernels: ``sampler="fused"`` draws the posterior and takes the argmax in one call
    (``thompson_argmax``; CPU, ``prior="beta"``, needs ``alpha, beta >= 1``; elsewhere ``sample_beta``'s ``"cheng"``
    runs instead), and ``fused`` (default: ``sampler == "fused"``) runs the one-step ``observe`` as a kernel, which
    checks the [0, 1] bound of ``prior="beta"`` without a sync."""

    def __init__(self, *args, sampler: str = "cheng", fused: bool | None = None, alpha: float = 1.0,
                 beta: float = 1.0, prior: str = "beta", **kwargs):
        if sampler == "fused" and prior == "beta" and not (alpha >= 1 and beta >= 1):
            raise ValueError(f"sampler='fused' (Cheng's BB) needs alpha, beta >= 1; got alpha={alpha}, beta={beta}: "
                             "use sampler='cheng'")
        super().__init__(*args, sampler="cheng" if sampler == "fused" else sampler, alpha=alpha, beta=beta,
                         prior=prior, **kwargs)
        self.sampler = sampler
        self.fused = sampler == "fused" if fused is None else bool(fused)
        if self.fused:
            load()  # build (or load) the C++ kernels now, so that a missing compiler is said at construction

    def _draw_fused(self) -> tuple[Tensor, Tensor] | None:
        """``(theta [*B, K], argmax [*B])`` from the fused kernel (posterior formed inside it), or None where the
        kernel does not apply (another sampler or prior, a non-CPU device)."""
        if self.sampler != "fused" or self.prior != "beta":
            return None
        counts, sums = self._buffers["counts"], self._buffers["sums"]
        if counts.device.type != "cpu":
            return None
        return thompson_argmax(counts, sums, self.alpha, self.beta, self.generator)

    def select(self, context: Tensor | None = None) -> Tensor:
        drawn = self._draw_fused()
        return super().select(context) if drawn is None else drawn[1]

    def scores(self, context: Tensor | None = None) -> Tensor:
        drawn = self._draw_fused()
        if drawn is not None:
            return drawn[0].to(self._buffers["counts"].dtype)
        return self.draw("cheng" if self.sampler == "fused" else self.sampler)
