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
        """(converged, overflowed) per system; an overflowed system (inf / NaN in P) never converges."""
        scale = new.abs().amax((-1, -2)).clamp_min_(1.0)
        return (new - old).abs_().amax((-1, -2)) <= tol * scale, ~torch.isfinite(scale)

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
            ok, over = converged(H_new, Hk)
            done |= ok
            Hk = H_new
            if (done | over).all():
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
            ok, over = converged(P_new, P)
            done = done | ok
            P = P_new
            if (done | over).all():
                break
    else:
        raise ValueError(f"method must be 'doubling' or 'riccati'; got {method!r}")
    diverged = ~torch.isfinite(P).all(-1).all(-1)
    if diverged.any():
        cause = _unreachable(x, g, diverged, batch) or (
            "(A, B) passes the PBH test (stabilisable), so this is numerical: check the scale of A, B, C and D, or use "
            "float64")
        raise ValueError(f"the {method} iteration diverged (P overflowed to inf/NaN) for {_which(diverged, batch)}; "
                         f"{cause}")
    out = _stationary(x, P, g, iters, batch)
    _check_closed_loop(x, g, out["K"], done, method, tol, max_iters, batch)
    return out


def _which(mask: Tensor, batch) -> str:
    """``"the system"`` (no batch) or ``"2 of 5 systems ([0, 4], flat indices into the batch (5,))"``."""
    idx = mask.reshape(-1).nonzero().view(-1).tolist()
    if not batch:
        return "the system"
    shown = ", ".join(map(str, idx[:8])) + (", ..." if len(idx) > 8 else "")
    return f"{len(idx)} of {mask.numel()} systems ([{shown}], flat indices into the batch {tuple(batch)})"


def _lost_modes(A: Tensor, B: Tensor) -> list[list[complex]]:
    """Per system (flat), the eigenvalues ``lambda`` of ``A`` with ``|lambda| >= 1`` where ``[A - lambda I, B]`` loses
    rank (the PBH test, in float64): the unstable modes that ``B`` cannot reach. ``(A^T, C^T)``: those ``C`` does
    not see."""
    n = A.shape[-1]
    A, B = A.detach().double().cpu().reshape(-1, n, n), B.detach().double().cpu().reshape(-1, n, B.shape[-1])
    lam = torch.linalg.eigvals(A)  # [N, n]
    Ac, Bc = A.to(lam.dtype)[:, None], B.to(lam.dtype)[:, None].expand(-1, n, -1, -1)
    M = torch.cat([Ac - lam[..., None, None] * torch.eye(n, dtype=lam.dtype), Bc], -1)  # [N, n modes, n, n + m]
    smallest = torch.linalg.svdvals(M)[..., -1]
    scale = torch.maximum(A.abs().amax((-1, -2)), B.abs().amax((-1, -2)))[:, None].clamp_min(1.0) + lam.abs()
    lost = (smallest <= 1e-6 * scale) & (lam.abs() >= 1 - 1e-9)
    return [[complex(z) for z in lam[i][lost[i]].tolist()] for i in range(lam.shape[0])]


def _pbh(x: dict, g: Tensor, mask: Tensor, observe: bool = False) -> list[tuple[int, list[complex]]]:
    """``(flat index, modes of A)`` of the systems in ``mask`` with unstable modes of ``sqrt(gamma) A`` that ``B``
    cannot reach (``observe``: that the state cost does not see), the cross term ``N`` folded in (``A - B D^-1 N^T``,
    ``C - N D^-1 N^T``): the pair whose stabilisability / detectability decide the (discounted) problem."""
    A, B, C, N = x["A"], x["B"], x["C"], x.get("N")
    if N is not None:
        DinvNT = torch.linalg.solve(x["D"], _mT(N))
        A, C = A - B @ DinvNT, _sym(C - N @ DinvNT)
    root = g.sqrt()
    A = root[..., None, None] * A
    flat = mask.reshape(-1).nonzero().view(-1).tolist()
    n = A.shape[-1]
    A, other = (_mT(A), C) if observe else (A, B)
    lost = _lost_modes(A.reshape(-1, n, n)[flat], other.reshape(-1, n, other.shape[-1])[flat])
    root = root.expand(mask.shape).reshape(-1).tolist()
    return [(i, [z / root[i] for z in m]) for i, m in zip(flat, lost, strict=True) if m]  # modes of A itself


def _modes(modes: list[complex]) -> str:
    return ", ".join(f"{z.real:.4g}" if z.imag == 0 else f"{z.real:.4g}{z.imag:+.4g}j" for z in modes)


def _shown(bad: list, batch) -> str:
    """``" for 2 of them (system 3 shown)"`` in a batch, nothing for a single system."""
    return f" for {len(bad)} of them (system {bad[0][0]} shown)" if batch else ""


def _unreachable(x: dict, g: Tensor, mask: Tensor, batch) -> str | None:
    """Words for the systems in ``mask`` that are not stabilisable (None: all pass the PBH test)."""
    bad = _pbh(x, g, mask)
    if not bad:
        return None
    top = max(abs(z) for z in bad[0][1])
    return (f"(A, B) is not stabilisable{_shown(bad, batch)}: the unstable mode(s) {_modes(bad[0][1])} of A cannot be "
            f"reached from B (PBH test), so P grows without bound: give B an input on that mode, or discount with "
            f"gamma < 1 / |lambda|^2 = {1 / top**2:.4g}")


def _spectral_radius_bound(M: Tensor) -> Tensor:
    """Per matrix of ``M [*B, n, n]``: a number < 1 when its spectral radius is < 1, else the spectral radius itself.
    ``rho(M)^16 <= ||M^16||_inf`` certifies most stable matrices with four products; eigenvalues (~4x the time) are
    computed only for the others."""
    X = M
    for _ in range(4):
        X = X @ X
    bound = X.abs().sum(-1).amax(-1)  # >= rho(M)^16; inf / NaN where the powers overflow: not certified
    rho = torch.zeros_like(bound)
    todo = ~(bound < 1)
    if todo.any():
        rho[todo] = torch.linalg.eigvals(M[todo]).abs().amax(-1).to(rho.dtype)
    return rho


def _check_closed_loop(x: dict, g: Tensor, K: Tensor, done: Tensor, method: str, tol, max_iters, batch) -> None:
    """One RuntimeWarning that names the systems whose iteration stopped at ``max_iters`` and the converged ones
    whose closed loop ``A - B K`` is unstable (spectral radius >= 1), with the cause."""
    rho = _spectral_radius_bound(x["A"] - x["B"] @ K)
    unstable = (rho >= 1) & done  # an unconverged K is reported as such
    if done.all() and not unstable.any():
        return
    parts = []
    if not done.all():
        cause = _unreachable(x, g, ~done, batch) or "(A, B) is stabilisable (PBH test): raise max_iters"
        parts.append(f"the {method} iteration stopped at max_iters={max_iters} before tol={tol} for "
                     f"{_which(~done, batch)} (an unconverged K need not stabilise); {cause}")
    if unstable.any():  # the closed loop is undiscounted: the PBH tests here are too
        one = torch.ones_like(g)
        unreached, unseen = _pbh(x, one, unstable), _pbh(x, one, unstable, observe=True)
        if unreached:
            seen = {i for i, _ in unseen}
            why = ("C does not penalise them either, so they cost nothing" if unreached[0][0] in seen else
                   "the discount keeps their cost finite")
            cause = (f"B cannot reach the unstable mode(s) {_modes(unreached[0][1])} of A{_shown(unreached, batch)} "
                     f"((A, B) is not stabilisable, PBH test), so no K stabilises them ({why}): give B an input on "
                     "them")
        elif unseen:
            cause = (f"C does not penalise the unstable mode(s) {_modes(unseen[0][1])} of A{_shown(unseen, batch)} "
                     f"((A, C) is not detectable, PBH test), so the optimal K leaves them alone at zero cost: penalise "
                     f"them in C (C positive definite is enough) to get a stabilising K")
        elif bool((g.sqrt() * rho < 1)[unstable].all()):
            cause = ("the discount makes letting the state grow cheaper than controlling it (sqrt(gamma) (A - B K) "
                     "is stable): raise gamma towards 1 or penalise the state more in C")
        else:
            cause = "check that (A, B) is stabilisable and (A, C) detectable"
        parts.append(f"the closed loop A - B K is unstable (spectral radius {rho[unstable].amax().item():.6g} >= 1) "
                     f"for {_which(unstable, batch)}: {cause}")
    warnings.warn("; and ".join(parts), RuntimeWarning, stacklevel=4)  # the caller of lqr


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
