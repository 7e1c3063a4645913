"""Batched linear algebra for the planners: matrix shorthands and a matrix-free BiCGSTAB.

Every function acts on the last one or two dims and broadcasts (or batches) over the rest.

* :func:`mT`, :func:`mv`, :func:`sym`: transpose, matrix-vector product and symmetric part, the shorthands of the
  Riccati recursions in :mod:`~rlblocks.planning.lqr` and :mod:`~rlblocks.planning.ilqr`.
* :func:`dense_solve` solves ``M x = b`` for dense square ``M``: on a CPU (float32 / float64, no autograd) with
  S >= ``NUMPY_LU_MIN_STATES`` through numpy's LAPACK (``gesv``, OpenBLAS), elsewhere ``torch.linalg.solve`` (MKL on
  a CPU). One thread on this project's machine, float64: torch 2.4 / 15 / 35 ms at S = 500 / 1000 / 1300, numpy
  3.5 / 22 / 42 ms; then torch 90 / 199 ms at S = 1619 / 2000, numpy 73 / 141 ms.
* :func:`bicgstab` solves ``M x = b`` for every batch element at once, where ``M`` is only available as a function
  ``x -> M x`` on ``[*B, S]`` tensors (van der Vorst 1992, "Bi-CGSTAB: a fast and smoothly converging variant
  of Bi-CG for the solution of nonsymmetric linear systems", SIAM J. Sci. Stat. Comput. 13(2)): the policy
  evaluation and occupancy systems ``I - gamma P^pi`` of sparse MDPs, whose spectrum lies in the disc of radius
  gamma around 1, so it converges fast.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

__all__ = ["NUMPY_LU_MIN_STATES", "bicgstab", "dense_solve", "mT", "mv", "sym"]

#: From this many states on, :func:`dense_solve` takes numpy's LU on a CPU (measured crossover, module docstring).
NUMPY_LU_MIN_STATES = 1500


def mT(M: Tensor) -> Tensor:
    """The transpose of the matrices ``M [..., n, m] -> [..., m, n]``."""
    return M.transpose(-1, -2)


def mv(M: Tensor, v: Tensor) -> Tensor:
    """The matrix-vector products ``M [..., n, m] @ v [..., m] -> [..., n]``."""
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def sym(M: Tensor) -> Tensor:
    """The symmetric part ``(M + M^T) / 2`` of square matrices ``M [..., n, n]``."""
    return (M + M.transpose(-1, -2)).mul_(0.5)  # in place on the sum: the same numbers as 0.5 * (...), one tensor less


def dense_solve(M: Tensor, b: Tensor) -> Tensor:
    """Solve ``M x = b`` for ``M [*B, S, S]`` and ``b [*B, S]`` (batched, no broadcasting); returns ``x [*B, S]``."""
    if M.shape[:-1] != b.shape or M.shape[-1] != M.shape[-2]:
        raise ValueError(f"dense_solve needs M [*B, S, S] and b [*B, S]; got {tuple(M.shape)} and {tuple(b.shape)}")
    if (M.shape[-1] >= NUMPY_LU_MIN_STATES and M.device.type == "cpu" and b.device == M.device and M.dtype == b.dtype
            and M.dtype in (torch.float32, torch.float64) and not (M.requires_grad or b.requires_grad)):
        # numpy solves [..., S, S] @ [..., S, 1]; its gesv copies M (any layout) into its own Fortran-ordered buffer
        try:
            x = np.linalg.solve(M.detach().numpy(), b.detach().numpy()[..., None])[..., 0]
        except np.linalg.LinAlgError as err:
            raise torch.linalg.LinAlgError(f"dense_solve: M is singular ({err}); no unique solution") from err
        return torch.from_numpy(x)
    return torch.linalg.solve(M, b)


def _dot(x: Tensor, y: Tensor) -> Tensor:
    return (x * y).sum(-1, keepdim=True)


def _safe(x: Tensor, tiny: float) -> Tensor:
    return torch.where(x.abs() > tiny, x, tiny)


def bicgstab(
    matvec: Callable[[Tensor], Tensor],
    b: Tensor,
    *,
    x0: Tensor | None = None,
    rtol: float | None = None,
    max_iters: int = 1000,
) -> tuple[Tensor, Tensor, Tensor]:
    """Solve ``M x = b`` (batched over all but the last dim) to ``||b - M x|| <= rtol ||b||``.

    Returns ``(x, iterations, relative_residual)``, the last two shaped like ``b.shape[:-1]``.
    Converged batch elements are frozen, so each element's answer equals a solve of that element alone.
    """
    if rtol is None:
        rtol = 1e-12 if b.dtype == torch.float64 else 1e-6
    x = torch.zeros_like(b) if x0 is None else x0.clone()
    r = b.clone() if x0 is None else b - matvec(x)  # M 0 = 0: no product for the zero start
    # The shadow residual must not be a left eigenvector of M, or (r_hat, r_k) = 0 after one step and the
    # method breaks down (0/0). r_hat = r_0 fails exactly so for the occupancy system with a uniform start,
    # since 1^T (I - gamma P^pi^T) = (1 - gamma) 1^T; a fixed pseudo-random reweighting keeps (r_hat, r_0) > 0.
    gen = torch.Generator(device=b.device).manual_seed(0)
    r_hat = r * (0.5 + torch.rand(r.shape[-1], generator=gen, device=b.device, dtype=b.dtype))  # same for all [*B]
    rho = alpha = omega = torch.ones_like(b[..., :1])
    v = p = torch.zeros_like(b)
    b_norm = b.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(b.dtype).tiny)
    iters = torch.zeros(b.shape[:-1], dtype=torch.long, device=b.device)
    tiny = torch.finfo(b.dtype).tiny
    for _ in range(max_iters):
        rel = r.norm(dim=-1, keepdim=True) / b_norm
        active = rel > rtol
        if not active.any():
            break
        rho_new = _dot(r_hat, r)
        beta = (rho_new / _safe(rho, tiny)) * (alpha / _safe(omega, tiny))
        p = r + beta * (p - omega * v)
        v = matvec(p)
        denom = _dot(r_hat, v)
        alpha = rho_new / _safe(denom, tiny)
        s = r - alpha * v
        t = matvec(s)
        tt = _dot(t, t)
        omega = _dot(t, s) / torch.where(tt > tiny, tt, tiny)
        x_new = x + alpha * p + omega * s
        r_new = s - omega * t
        x = torch.where(active, x_new, x)
        r = torch.where(active, r_new, r)
        rho = rho_new
        iters += active.squeeze(-1).long()
    rel = (b - matvec(x)).norm(dim=-1) / b_norm.squeeze(-1)
    return x, iters, rel
