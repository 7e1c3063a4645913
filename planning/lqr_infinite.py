"""Infinite-horizon LQR: the discrete algebraic Riccati equation by doubling or Riccati iteration, with its residual.

The stationary problem of :func:`rlblocks.planning.lqr` (constant matrices, ``horizon=None``) and the one-step
Q-function coefficients that its finite-horizon recursion shares (the equations are in :mod:`rlblocks.planning.lqr`).
The DARE ``P = C + gamma A^T P A - Q_ux^T Q_uu^{-1} Q_ux`` is solved either by the plain Riccati iteration
(``method="riccati"``: value iteration on P) or by the structure-preserving doubling algorithm (Chu, Fan, Lin & Wang
2004, ``method="doubling"``), whose k-th iterate equals 2^k Riccati steps from P = 0; :func:`dare_residual` checks a
solution. The linear and constant value terms of the stationary solution follow in closed form (:func:`_stationary`).
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict
from torch import Tensor

__all__ = ["dare_residual"]


def _sym(M: Tensor) -> Tensor:
    return 0.5 * (M + M.transpose(-1, -2))


def _mT(M: Tensor) -> Tensor:
    return M.transpose(-1, -2)


def _mv(M: Tensor, v: Tensor) -> Tensor:
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _q_terms(P, p, A, B, C, D, N, c, d, e, gamma):
    """Coefficients of Q(x, u) = x^T Qxx x + u^T Quu u + 2 u^T Qux x + qx^T x + qu^T u + q0 (without s', n')."""
    PA, PB = P @ A, P @ B
    Qxx = C + gamma[..., None, None] * (_mT(A) @ PA)
    Quu = D + gamma[..., None, None] * (_mT(B) @ PB)
    Qux = gamma[..., None, None] * (_mT(B) @ PA)
    if N is not None:
        Qux = Qux + _mT(N)
    pe = p if e is None else p + 2 * _mv(P, e)
    qx = gamma[..., None] * _mv(_mT(A), pe)
    qu = gamma[..., None] * _mv(_mT(B), pe)
    qx = qx if c is None else qx + c
    qu = qu if d is None else qu + d
    q0 = torch.zeros_like(qx[..., 0]) if e is None else gamma * ((_mv(P, e) * e).sum(-1) + (p * e).sum(-1))
    return Qxx, Quu, Qux, qx, qu, q0


def dare_residual(P, A, B, C, D, N=None, gamma=1.0) -> Tensor:
    """``max |Ric(P) - P| / max(1, max |P|)`` per system, with ``Ric`` the (discounted) Riccati map."""
    g = torch.as_tensor(gamma, dtype=P.dtype, device=P.device).expand(P.shape[:-2])
    Qxx, Quu, Qux, *_ = _q_terms(P, torch.zeros_like(P[..., 0]), A, B, C, D, N, None, None, None, g)
    return _relative_residual(Qxx - _mT(Qux) @ torch.linalg.solve(Quu, Qux), P)


def _relative_residual(ric: Tensor, P: Tensor) -> Tensor:
    return (ric - P).abs().amax((-1, -2)) / P.abs().amax((-1, -2)).clamp_min(1.0)


def _infinite(x: dict, batch, g: Tensor, method: str, tol, max_iters) -> TensorDict:
    A, B, C, D, N = x["A"], x["B"], x["C"], x["D"], x.get("N")
    tol = (1e-13 if A.dtype == torch.float64 else 1e-6) if tol is None else tol
    iters = torch.zeros(batch, dtype=torch.long, device=A.device)
    done = torch.zeros(batch, dtype=torch.bool, device=A.device)
    gm = g[..., None, None]

    def converged(new, old):
        return (new - old).abs_().amax((-1, -2)) <= tol * new.abs().amax((-1, -2)).clamp_min_(1.0)

    if method == "doubling":
        max_iters = 100 if max_iters is None else max_iters
        L, info = torch.linalg.cholesky_ex(D)
        if (info > 0).any():
            raise ValueError("method='doubling' needs D positive definite; use method='riccati' for a singular D")
        Ak, Hk = A, C
        if N is not None:
            Ak = A - B @ torch.cholesky_solve(_mT(N), L)
            Hk = _sym(C - N @ torch.cholesky_solve(_mT(N), L))
        Ak = gm.sqrt() * Ak
        Gk = _sym(gm * (B @ torch.cholesky_solve(_mT(B), L)))
        n = A.shape[-1]
        eye = torch.eye(n, dtype=A.dtype, device=A.device)
        # [A_k | G_k] lives transposed in one C-contiguous [N, 2n, n] buffer: the column-major right-hand side LAPACK
        # wants (no cat or copy per step), and the solution comes back column-major, i.e. its transpose contiguous
        AGT = torch.cat([_mT(Ak), _mT(Gk)], -2).reshape(-1, 2 * n, n)
        Hk, done, iters = Hk.reshape(-1, n, n), done.reshape(-1), iters.reshape(-1)
        for _ in range(max_iters):  # converged systems keep iterating at their fixed point (no masking)
            AkT, GkT = AGT[:, :n], AGT[:, n:]
            W = torch.bmm(_mT(GkT), Hk).add_(eye)  # I + G_k H_k
            XT = _mT(torch.linalg.solve(W, _mT(AGT)))  # (W^-1 [A_k | G_k])^T
            AWT = torch.bmm(XT, AkT)  # [A_k W^-1 A_k | A_k W^-1 G_k]^T
            H_new = torch.bmm(AkT, torch.bmm(Hk, _mT(XT[:, :n]))).add_(Hk)  # H_k + A_k^T H_k W^-1 A_k
            AWT[:, n:] = torch.bmm(_mT(AkT), AWT[:, n:]).add_(GkT)  # (G_k + A_k W^-1 G_k A_k^T)^T
            AGT = AWT
            iters += (~done).long()
            done |= converged(H_new, Hk)
            Hk = H_new
            if done.all():
                break
        P, done, iters = _sym(Hk).reshape(A.shape), done.reshape(batch), iters.reshape(batch)
    elif method == "riccati":
        max_iters = 100_000 if max_iters is None else max_iters
        P = C
        zero = torch.zeros_like(C[..., 0])
        for _ in range(max_iters):
            Qxx, Quu, Qux, *_ = _q_terms(P, zero, A, B, C, D, N, None, None, None, g)
            P_new = _sym(Qxx - _mT(Qux) @ torch.linalg.solve(Quu, Qux))
            iters += (~done).long()
            done = done | converged(P_new, P)
            P = P_new
            if done.all():
                break
    else:
        raise ValueError(f"method must be 'doubling' or 'riccati'; got {method!r}")
    if not done.all():
        warnings.warn(
            f"the {method} iteration stopped at max_iters={max_iters} before tol={tol} for {(~done).sum().item()} of "
            f"{done.numel()} systems; check that (A, B) is stabilisable and (A, C) detectable, or raise max_iters",
            RuntimeWarning, stacklevel=2)
    return _stationary(x, P, g, iters, batch)


def _stationary(x: dict, P: Tensor, g: Tensor, iters: Tensor, batch) -> TensorDict:
    """Gains, linear and constant value terms of the stationary solution for a converged P."""
    A, B, C, D, N, e = x["A"], x["B"], x["C"], x["D"], x.get("N"), x.get("offset")
    n = A.shape[-1]
    zero = torch.zeros_like(P[..., 0])
    Qxx, Quu, Qux, *_ = _q_terms(P, zero, A, B, C, D, N, None, None, None, g)
    L = torch.linalg.cholesky(Quu)
    K = torch.cholesky_solve(Qux, L)
    residual = _relative_residual(Qxx - _mT(Qux) @ K, P)  # dare_residual(P, ...), reusing Q and K
    p, k, per_step = zero, torch.zeros_like(K[..., 0]), torch.zeros_like(g)
    if any(key in x for key in ("c", "d", "offset")):
        # p solves p = q_x(p) + 2 Q_ux^T k(p): (I - gamma (A - B K)^T) p = c - K^T d + 2 gamma (A - BK)^T P e.
        Acl_T = _mT(A - B @ K)
        rhs = zero.clone()
        if "c" in x:
            rhs = rhs + x["c"]
        if "d" in x:
            rhs = rhs - _mv(_mT(K), x["d"])
        if e is not None:
            rhs = rhs + 2 * g[..., None] * _mv(Acl_T @ P, e)
        eye = torch.eye(n, dtype=P.dtype, device=P.device)
        p = torch.linalg.solve(eye - g[..., None, None] * Acl_T, rhs.unsqueeze(-1)).squeeze(-1)
        _, _, _, qx, qu, q0 = _q_terms(P, p, A, B, C, D, N, x.get("c"), x.get("d"), e, g)
        k = -0.5 * torch.cholesky_solve(qu.unsqueeze(-1), L).squeeze(-1)
        per_step = q0 + 0.5 * (qu * k).sum(-1)
    noise_step = g * (P * x["noise_cov"]).sum((-1, -2)) if "noise_cov" in x else torch.zeros_like(g)

    def geometric(a):  # a / (1 - gamma), with 0 where a == 0 (also for gamma == 1)
        return torch.where(a == 0, torch.zeros_like(a), a / (1 - g))

    return TensorDict(
        {"K": K, "k": k, "P": P, "p": p, "s": geometric(per_step), "noise_cost": geometric(noise_step),
         "iterations": iters, "residual": residual},
        batch_size=batch,
    )
