"""The doubling iteration of the discrete algebraic Riccati equation (Chu, Fan, Lin & Wang 2004, the
structure-preserving doubling algorithm), on flat batches of systems: the core of :func:`rlblocks.planning.lqr`'s
``method="doubling"``.

From ``A_0 = A``, ``G_0 = B D^-1 B^T``, ``H_0 = C`` (after the cross-term and discount substitutions of ``lqr``):

    W = I + G_k H_k,   A_{k+1} = A_k W^-1 A_k,   G_{k+1} = G_k + A_k W^-1 G_k A_k^T,
    H_{k+1} = H_k + A_k^T H_k W^-1 A_k,

and ``H_k`` equals ``2^k`` Riccati steps from ``P = 0``: it converges quadratically to the DARE's ``P``. Two
implementations give the same iterates and stopping steps (their results agree to rounding, ~1e-13 relative):

- ``"torch"``: the whole batch in batched torch calls (LU factor and solve, 10 x 10 products), every device and
  dtype. On a CPU each call costs ~2 us per matrix of framework and LAPACK dispatch, which for
  10 x 10 systems is most of the time.
- ``"native"``: a C++ kernel (``lqr_doubling.cpp``, a plain shared library compiled on first use by
  :class:`rlblocks._native.SharedLibrary`, ~4 s once, then cached) that runs each system's whole iteration with its
  matrices in L1, loops compiled for the common sizes n (1-6, 8, 10, 12, 16), systems split over torch's thread
  count; float64 on the CPU only. Measured on 1024 systems (n = 10, m = 4), one thread: the doubling 2.3x
  faster than the torch path, ``lqr`` 1.8x (bench/RESULTS.md, issue 18).
- ``"auto"`` (``lqr``'s default): native where it applies (CPU, float64, and the kernel can be built here: Linux and
  a C++ compiler), else torch (after one RuntimeWarning if the build failed).

Neither is differentiable (the torch path factors in place): inputs that require grad get a ValueError naming
``lqr(..., method="riccati")``, whose iteration autograd follows.
"""

from __future__ import annotations

import ctypes
import functools
import warnings
from pathlib import Path

import torch
from torch import Tensor

from .._native import SharedLibrary, compiler

__all__ = ["BACKENDS", "doubling", "native_applies", "native_gains"]

BACKENDS = ("auto", "torch", "native")
_P, _I64, _INT, _F64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int, ctypes.c_double
# No -ffast-math: the stopping rules compare against inf / NaN (overflowed systems)
_kernel = SharedLibrary("rlblocks_lqr_doubling", Path(__file__).with_name("lqr_doubling.cpp"),
                        ["-O3", "-march=native", "-fno-math-errno", "-fopenmp"], what="lqr's native doubling kernel",
                        fallback="pass backend='torch' to lqr",
                        signatures={"lqr_doubling": ([_P] * 6 + [_I64, _I64, _F64, _I64, _INT], None),
                                    "lqr_gains": ([_P] * 10 + [_I64, _I64, _I64, _INT], None)})
_build_failed: list[str] = []  # the first build error, so that "auto" warns once and stops trying
_CPU_CHUNK = 512  # systems per batched torch call on a CPU: each step's working set (~10 KB a system) near L2


@functools.cache
def _have_compiler() -> bool:  # looked up once (shutil.which stats every PATH entry)
    return compiler() is not None


def native_applies(*tensors: Tensor) -> bool:
    """Whether the native kernel can take these inputs: float64 CPU tensors, on Linux with a C++ compiler."""
    return all(t.dtype == torch.float64 and t.device.type == "cpu" for t in tensors) and _have_compiler()


def _native_doubling(AT: Tensor, G: Tensor, H: Tensor, tol: float, max_iters: int) -> tuple[Tensor, Tensor, Tensor]:
    AT, G, H = (t.contiguous() for t in (AT, G, H))
    N, n = H.shape[:2]
    out, done = torch.empty_like(H), torch.zeros(N, dtype=torch.bool)
    iters = torch.zeros(N, dtype=torch.int64)
    if N:
        _kernel().lqr_doubling(AT.data_ptr(), G.data_ptr(), H.data_ptr(), out.data_ptr(), done.data_ptr(),
                               iters.data_ptr(), N, n, float(tol), int(max_iters), torch.get_num_threads())
    return out, done, iters


def native_gains(P: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor, N: Tensor | None, gamma: Tensor
                 ) -> tuple[Tensor, Tensor] | None:
    """``(K, residual)`` of the stationary solution from the kernel's ``lqr_gains``, for ``[*B, ...]`` float64 CPU
    inputs (batch dims broadcast): ``K = Quu^-1 Qux`` and the relative DARE residual, as ``lqr``'s torch code computes
    them (to rounding). None where the kernel does not apply or some ``Quu`` is not positive definite (the torch path
    then raises its error). No autograd."""
    tensors = [P, A, B, C, D, gamma] + ([] if N is None else [N])
    if not native_applies(*tensors) or _build_failed:
        return None
    n, m = B.shape[-2:]
    batch = P.shape[:-2]
    flat = [t.expand(*batch, *t.shape[-2:]).reshape(-1, *t.shape[-2:]).contiguous() for t in (P, A, B, C, D)]
    nt = None if N is None else N.expand(*batch, n, m).mT.reshape(-1, m, n).contiguous()
    g = gamma.expand(batch).reshape(-1).contiguous()
    count = g.shape[0]
    K, residual = torch.empty(count, m, n, dtype=P.dtype), torch.empty(count, dtype=P.dtype)
    ok = torch.zeros(count, dtype=torch.bool)
    _kernel().lqr_gains(*(t.data_ptr() for t in flat), None if nt is None else nt.data_ptr(), g.data_ptr(),
                        K.data_ptr(), residual.data_ptr(), ok.data_ptr(), count, n, m, torch.get_num_threads())
    if not bool(ok.all()):
        return None
    return K.reshape(*batch, m, n), residual.reshape(batch)


def doubling(AT: Tensor, G: Tensor, H: Tensor, tol: float, max_iters: int, *, backend: str = "auto"
             ) -> tuple[Tensor, Tensor, Tensor]:
    """The doubling iteration on flat ``[N, n, n]`` inputs ``A^T, G, H``; returns ``(H, done, iterations)``.

    A system stops when ``max |H_{k+1} - H_k| <= tol s`` or, a step sooner, when a bound on ``max |H* - H_k|``
    is (``s = max(1, max_i |H_ii|)``, which is ``max(1, max |H|)`` for a PSD ``H``); stopped (and overflowed)
    systems leave the batch, so each system's result is that of a solve of it alone. ``backend``: ``"torch"``,
    ``"native"`` (raises a ValueError naming the fix where it does not apply) or ``"auto"`` (module docstring).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}; got {backend!r}")
    if torch.is_grad_enabled() and any(t.requires_grad for t in (AT, G, H)):
        raise ValueError("lqr's doubling is not differentiable: pass method='riccati' to lqr for gradients through "
                         "P and K (or call it under torch.no_grad())")
    if backend == "native":
        if not all(t.dtype == torch.float64 and t.device.type == "cpu" for t in (AT, G, H)):
            raise ValueError("backend='native' takes float64 CPU tensors: convert them, or pass backend='torch'")
        return _native_doubling(AT, G, H, tol, max_iters)
    if backend == "auto" and not _build_failed and native_applies(AT, G, H):
        try:
            return _native_doubling(AT, G, H, tol, max_iters)
        except (RuntimeError, OSError) as err:  # a failed build: say so once, then the torch path
            _build_failed.append(str(err))
            warnings.warn(f"lqr's native doubling kernel did not build ({str(err).splitlines()[0][:200]}); using "
                          "the torch path (pass backend='torch' to skip the attempt)", RuntimeWarning, stacklevel=3)
    if AT.device.type != "cpu" or AT.shape[0] <= _CPU_CHUNK:
        return _torch_doubling(AT, G, H, tol, max_iters)
    parts = [_torch_doubling(*xs, tol, max_iters) for xs in zip(*(v.split(_CPU_CHUNK) for v in (AT, G, H)),
                                                                 strict=True)]
    return tuple(torch.cat(v) for v in zip(*parts, strict=True))


def _torch_doubling(AT: Tensor, G: Tensor, H: Tensor, tol: float, max_iters: int) -> tuple[Tensor, Tensor, Tensor]:
    """The batched torch iteration (every device and dtype, differentiable): see :func:`doubling`.

    ``A_{k+1} = A_k W^-1 A_k``, ``G_{k+1} = G_k + A_k W^-1 G_k A_k^T``, ``H_{k+1} = H_k + A_k^T H_k W^-1 A_k`` with
    ``W = I + G_k H_k``. A system stops when ``max |H_{k+1} - H_k| <= tol s`` or, a step sooner, when a bound on
    ``max |H* - H_k|`` is (``s = max(1, max_i |H_ii|)``, which is ``max(1, max |H|)`` for a PSD ``H``); stopped (and
    overflowed) systems leave the batch, so each system's result is that of a solve of it alone, and the last
    steps, which few systems need, cost little.
    """
    N, n = H.shape[:2]
    H_out, done = H.clone(), torch.zeros(N, dtype=torch.bool, device=H.device)
    iters = torch.zeros(N, dtype=torch.long, device=H.device)
    if N == 0:
        return H_out, done, iters
    idx = torch.arange(N, device=H.device)  # the systems still iterating
    # [A_k^T; G_k] in one C-contiguous [N, 2n, n] tensor: its transpose [A_k | G_k] is the column-major right-hand
    # side LAPACK wants
    AG, Hk = torch.cat([AT, G], -2), H
    eye = torch.eye(n, dtype=H.dtype, device=H.device)

    def leave(stop: Tensor, H_now: Tensor, steps: int, converged: Tensor | None = None) -> Tensor | None:
        """Store the stopping systems' H and step count; returns the mask of those that go on (None: none does)."""
        nonlocal idx
        iters[idx[stop]] = steps
        H_out[idx[stop]] = H_now[stop]
        done[idx[stop]] = stop[stop] if converged is None else converged[stop]
        keep = ~stop
        idx = idx[keep]
        return keep if idx.numel() else None

    for step in range(max_iters + 1):
        AkT = AG[:, :n]
        ATH = torch.bmm(AkT, Hk)
        # H* - H_k <= A_k^T H* A_k (PSD order), so max |H* - H_k| <= max_i (A_k^T H* A_k)_ii
        # <= max_i (A_k^T H_k A_k)_ii + a^2 ||H_k||_F / (1 - a), a = ||A_k||_F^2 (H* <= H_k / (1 - a) in that term);
        # the first term is <= a ||H_k||_F <= a n s for a PSD H_k, so it is computed only once that could meet tol
        a = torch.linalg.vector_norm(AkT, dim=(-1, -2)).square_()
        if bool((a <= 1e4 * tol / n).any()):
            scale = Hk.diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp_min_(1.0)
            tail = a * a * torch.linalg.matrix_norm(Hk) / (1 - a).clamp_min_(0.0)
            bound = (ATH * AkT).sum(-1).amax(-1).add_(tail)
            stop = (bound <= tol * scale) & (a < 1)  # (1 - a) <= 0 gives inf or NaN: never stops here
            if bool(stop.any()):
                keep = leave(stop, Hk, step)
                if keep is None:
                    break
                AG, Hk, ATH = AG[keep], Hk[keep], ATH[keep]
                AkT = AG[:, :n]
        if step == max_iters:
            leave(torch.ones_like(idx, dtype=torch.bool), Hk, step, torch.zeros_like(idx, dtype=torch.bool))
            break
        # W = I + G_k H_k, column-major as LAPACK factors it (in place): the transpose of a row-major I + H_k G_k.
        # W is singular only after an overflow (NaN follows)
        LU = torch.baddbmm(eye, Hk, AG[:, n:]).mT
        piv = torch.empty(LU.shape[:-1], dtype=torch.int32, device=LU.device)
        torch.linalg.lu_factor_ex(LU, out=(LU, piv, torch.empty(LU.shape[0], dtype=torch.int32, device=LU.device)))
        XT = torch.linalg.lu_solve(LU, piv, AG.mT).mT  # (W^-1 [A_k | G_k])^T = [X_A^T; X_G^T], contiguous
        AG_new = torch.bmm(XT, AkT)  # [A_{k+1}^T; (A_k X_G)^T]
        AG_new[:, n:] = torch.baddbmm(AG[:, n:], AkT.mT, AG_new[:, n:])  # G_{k+1} = G_k + A_k X_G A_k^T
        dH = torch.bmm(ATH, XT[:, :n].mT)  # H_{k+1} - H_k = A_k^T H_k X_A
        H_new = dH + Hk
        scale = H_new.diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp_min_(1.0)
        ok = dH.abs_().amax((-1, -2)) <= tol * scale
        stop = ok | ~torch.isfinite(scale)  # an overflowed system (inf / NaN) never converges: it leaves unconverged
        AG, Hk = AG_new, H_new
        if bool(stop.any()):
            keep = leave(stop, Hk, step + 1, ok)
            if keep is None:
                break
            AG, Hk = AG[keep], Hk[keep]
    return H_out, done, iters
