"""Linear-quadratic regulators (LQR), finite-horizon time-varying and infinite-horizon, batched over systems.

The problem (Kalman 1960; Bertsekas 2017, *Dynamic Programming and Optimal Control*, vol. I, ch. 3;
Agarwal, Jiang, Kakade & Sun, *RL: Theory and Algorithms*, ch. "LQR"): with dynamics
``x_{t+1} = A_t x_t + B_t u_t + e_t + w_t``, ``w_t ~ N(0, Sigma_t)``, minimise

    E[ sum_{t<T} gamma^t l_t(x_t, u_t) + gamma^T (x_T^T C_f x_T + c_f^T x_T) ],
    l_t(x, u) = x^T C_t x + u^T D_t u + 2 x^T N_t u + c_t^T x + d_t^T u.

The value is quadratic, ``V_t(x) = x^T P_t x + p_t^T x + s_t + n_t``, and the backward Riccati recursion from
``P_T = C_f, p_T = c_f, s_T = n_T = 0`` reads (Q-function coefficients, then minimisation over u):

    Q_xx = C + gamma A^T P' A,   Q_uu = D + gamma B^T P' B,   Q_ux = N^T + gamma B^T P' A,
    q_x = c + gamma A^T (p' + 2 P' e),   q_u = d + gamma B^T (p' + 2 P' e),
    K = Q_uu^{-1} Q_ux,   k = -Q_uu^{-1} q_u / 2,          (the optimal control is u_t = -K_t x + k_t)
    P = Q_xx - Q_ux^T K,  p = q_x + 2 Q_ux^T k,  s = gamma (s' + e^T P' e + p'^T e) + q_u^T k / 2,
    n = gamma (n' + tr(P' Sigma)).

The noise only adds the constant ``n_t`` (``sum_{k>t} gamma^{k-t} tr(P_k Sigma_{k-1})``); the gains do not depend
on Sigma (certainty equivalence). Infinite horizon (constant matrices) solves the discrete algebraic Riccati
equation (DARE) ``P = C + gamma A^T P A - Q_ux^T Q_uu^{-1} Q_ux`` either by the plain Riccati iteration above
(``method="riccati"``: value iteration on P) or by its doubling form (``method="doubling"``, the default: the
structure-preserving doubling algorithm of Chu, Fan, Lin & Wang 2004, whose k-th iterate equals 2^k Riccati steps
from P = 0, so it converges quadratically; cross terms and discount enter through ``A - B D^{-1} N^T``,
``C - N D^{-1} N^T`` and ``sqrt(gamma) A, sqrt(gamma) B``). Both report iterations and the DARE residual; in the
doubling, each system of a batch stops on its own and leaves the batch (its result is that of a solve of it alone),
in the Riccati iteration converged systems keep iterating (at their fixed point) until the last one stops;
:func:`dare_residual` checks a solution, and the linear and constant value terms of the stationary solution follow
in closed form.
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict
from torch import Tensor

from .linalg import mT, mv, sym
from .lqr_doubling import BACKENDS, doubling, native_gains

__all__ = ["lqr", "dare_residual"]



def _q_terms(P, p, A, B, C, D, N, c, d, e, gamma):
    """Coefficients of Q(x, u) = x^T Qxx x + u^T Quu u + 2 u^T Qux x + qx^T x + qu^T u + q0 (without s', n')."""
    PA, PB = P @ A, P @ B
    Qxx = C + gamma[..., None, None] * (mT(A) @ PA)
    Quu = D + gamma[..., None, None] * (mT(B) @ PB)
    Qux = gamma[..., None, None] * (mT(B) @ PA)
    if N is not None:
        Qux = Qux + mT(N)
    pe = p if e is None else p + 2 * mv(P, e)
    qx = gamma[..., None] * mv(mT(A), pe)
    qu = gamma[..., None] * mv(mT(B), pe)
    qx = qx if c is None else qx + c
    qu = qu if d is None else qu + d
    q0 = torch.zeros_like(qx[..., 0]) if e is None else gamma * ((mv(P, e) * e).sum(-1) + (p * e).sum(-1))
    return Qxx, Quu, Qux, qx, qu, q0


def _q_quadratic(P, A, B, C, D, N, gamma):
    """The quadratic coefficients ``Qxx, Quu, Qux`` of :func:`_q_terms` from two products:
    ``[A | B]^T P [A | B] = [[A^T P A, A^T P B], [B^T P A, B^T P B]]``."""
    n = A.shape[-1]
    batch = torch.broadcast_shapes(A.shape[:-2], B.shape[:-2])
    M = torch.cat([A.expand(*batch, *A.shape[-2:]), B.expand(*batch, *B.shape[-2:])], -1)
    Q = mT(M) @ (P @ M)
    if not bool((gamma == 1).all()):
        Q = Q * gamma[..., None, None]
    Qux = Q[..., n:, :n] if N is None else Q[..., n:, :n] + mT(N)
    return C + Q[..., :n, :n], D + Q[..., n:, n:], Qux


def _prepare(args: dict, n: int, m: int, horizon: int | None, time_varying: bool):
    """Validate shapes, broadcast batch dims, cast to one dtype/device; time-varying inputs get a time dim."""
    tails = {"A": (n, n), "B": (n, m), "C": (n, n), "D": (m, m), "N": (n, m), "c": (n,), "d": (m,),
             "offset": (n,), "noise_cov": (n, n), "C_final": (n, n), "c_final": (n,)}
    present = {k: v for k, v in args.items() if v is not None}
    for k, v in present.items():
        if not isinstance(v, Tensor):
            raise TypeError(f"{k} must be a torch tensor; wrap numpy arrays with torch.as_tensor(...)")
    dtype = torch.promote_types(present["A"].dtype, present["B"].dtype)
    for v in present.values():
        dtype = torch.promote_types(dtype, v.dtype)
    if not dtype.is_floating_point:
        raise TypeError(f"the LQR matrices must be floating tensors; got {dtype}")
    flat = [v.detach().reshape(-1).to(present["A"].device, dtype) for v in present.values()]
    # a sum is finite when every entry is (NaN and inf propagate); an overflowing sum of finite entries is rechecked
    if not bool(torch.isfinite(torch.stack([v.sum() for v in flat])).all()) and not all(
            bool(torch.isfinite(v).all()) for v in flat):  # one sync; which input: only on failure
        names = [k for k, v in zip(present, flat, strict=True) if not bool(torch.isfinite(v).all())]
        raise ValueError(f"the LQR inputs must be finite: {', '.join(names)} has NaN or inf entries")
    device = present["A"].device
    prefixes = {}
    for k, v in present.items():
        tail = tails[k]
        has_t = time_varying and k not in ("C_final", "c_final")
        nd = len(tail) + int(has_t)
        if v.dim() < nd or tuple(v.shape[v.dim() - len(tail):]) != tail:
            t_txt = "T, " if has_t else ""
            raise ValueError(f"{k} must be shaped [*batch, {t_txt}{', '.join(map(str, tail))}] (n={n} states, m={m} "
                             f"controls, from B); got {tuple(v.shape)}")
        if has_t and v.shape[-nd] not in (1, horizon):
            raise ValueError(f"time-varying {k} must have horizon T={horizon} entries at dim {-nd}; "
                             f"got {tuple(v.shape)}. Pass constant matrices with time_varying=False")
        prefixes[k] = v.shape[: v.dim() - nd]
    try:
        batch = torch.broadcast_shapes(*prefixes.values())
    except RuntimeError as err:
        shapes = {k: tuple(p) for k, p in prefixes.items()}
        raise ValueError(f"the batch dims of the LQR inputs do not broadcast: {shapes}") from err
    out = {}
    for k, v in present.items():
        v = v.to(device=device, dtype=dtype)
        tail = tails[k]
        if horizon is not None and k not in ("C_final", "c_final"):
            if not time_varying:
                v = v.unsqueeze(v.dim() - len(tail))
            v = v.expand(*batch, horizon, *tail)
        else:
            v = v.expand(*batch, *tail)
        out[k] = sym(v) if k in ("C", "D", "noise_cov", "C_final") else v
    return out, batch


def _minimise(Qxx, Quu, Qux, qx, qu, where: str):
    L, info = torch.linalg.cholesky_ex(sym(Quu))
    if bool((info > 0).any() | ~torch.isfinite(L).all()):  # one sync
        if not bool(torch.isfinite(Quu).all()):
            raise ValueError(f"the cost-to-go P overflowed to inf/NaN {where} (an unstable system that the controls do "
                             f"not reach, over a long horizon): shorten the horizon, rescale the system or use float64")
        raise ValueError(f"D + gamma B^T P B is not positive definite {where}; make D positive definite")
    K = torch.cholesky_solve(Qux, L)
    k = -0.5 * torch.cholesky_solve(qu.unsqueeze(-1), L).squeeze(-1)
    P = sym(Qxx - mT(Qux) @ K)
    p = qx + 2 * mv(mT(Qux), k)
    return K, k, P, p, 0.5 * (qu * k).sum(-1)


def lqr(
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor,
    *,
    horizon: int | None = None,
    time_varying: bool = False,
    N: Tensor | None = None,
    c: Tensor | None = None,
    d: Tensor | None = None,
    offset: Tensor | None = None,
    noise_cov: Tensor | None = None,
    C_final: Tensor | None = None,
    c_final: Tensor | None = None,
    gamma: float | Tensor = 1.0,
    method: str = "doubling",
    tol: float | None = None,
    max_iters: int | None = None,
    backend: str = "auto",
) -> TensorDict:
    """Solve a batch of LQR problems (module docstring for the cost, the recursion and the references).

    Args:
        A, B, C, D: ``[*B, n, n]``, ``[*B, n, m]``, ``[*B, n, n]``, ``[*B, m, m]`` (the batch dims broadcast);
            with ``time_varying=True`` each carries a time dim of size T (or 1) before the matrix dims,
            e.g. ``A[*B, T, n, n]``. C and D are symmetrised; D (or D + B^T P B) must be positive definite.
        horizon: T for the finite-horizon problem; None for infinite horizon (constant matrices only).
            With ``time_varying=True`` it defaults to ``A.shape[-3]``.
        N, c, d, offset, noise_cov: optional cross term ``[*B, (T,) n, m]``, linear costs ``[*B, (T,) n]`` and
            ``[*B, (T,) m]``, dynamics offset e ``[*B, (T,) n]`` and process-noise covariance Sigma ``[*B, (T,) n, n]``.
        C_final, c_final: terminal cost (finite horizon); default ``C_final = C_{T-1}``, ``c_final = c_{T-1}``.
        gamma: discount (float or ``[*B]``); infinite-horizon costs with noise or linear terms need gamma < 1.
        method: infinite horizon only, ``"doubling"`` (default) or ``"riccati"``.
        tol, max_iters: infinite-horizon stopping rule ``max |P_{k+1} - P_k| <= tol max(1, max |P_{k+1}|)``
            (default tol 1e-13 in float64, 1e-6 in float32; max_iters 100 doubling / 100_000 Riccati steps). The
            doubling uses ``max(1, max_i |P_ii|)`` (the same for a PSD P) and stops a step sooner when its bound on
            ``max |P* - P_k|`` (from ``A_k``, see :func:`rlblocks.planning.lqr_doubling.doubling`) meets the same
            threshold.
        backend: the doubling's implementation: ``"auto"`` (default: the C++ kernel for float64 CPU inputs, where
            it builds; else torch), ``"torch"`` (batched torch calls, any device and dtype) or ``"native"`` (see
            :mod:`rlblocks.planning.lqr_doubling`). The results agree to rounding. The doubling is not
            differentiable; ``method="riccati"`` is.

    Returns:
        A TensorDict with batch size ``[*B]`` holding, for a finite horizon, ``K [*B, T, m, n]``, ``k [*B, T, m]``
        (the optimal control is ``u_t = -K_t x_t + k_t``), ``P [*B, T+1, n, n]``, ``p [*B, T+1, n]``, ``s [*B, T+1]``
        and ``noise_cost [*B, T+1]`` (so ``E[cost-to-go from x at t] = x^T P_t x + p_t^T x + s_t + noise_cost_t``);
        for an infinite horizon the same keys without the time dim, plus ``iterations [*B]`` and
        ``residual [*B]`` (the relative DARE residual, see :func:`dare_residual`).

    Infinite horizon: a ``ValueError`` when P diverges (``(A, B)`` not stabilisable: no finite cost); one
    RuntimeWarning that names the systems whose iteration stopped at ``max_iters`` (saying which are not
    stabilisable) and those whose closed loop is unstable (spectral radius >= 1, e.g. ``(A, C)`` not detectable:
    an unpenalised unstable mode that the optimal K leaves alone), with the cause; the result is still the optimum
    of the stated cost. The finite horizon has no stability requirement.
    """
    if not isinstance(B, Tensor) or B.dim() < 2:
        raise ValueError("B must be a tensor shaped [*batch, n, m]")
    n, m = B.shape[-2:]
    if time_varying:
        horizon = A.shape[-3] if horizon is None else horizon
    if horizon is not None and (int(horizon) != horizon or horizon < 1):
        raise ValueError(f"horizon must be a positive integer or None (infinite horizon); got {horizon}")
    args = dict(A=A, B=B, C=C, D=D, N=N, c=c, d=d, offset=offset, noise_cov=noise_cov, C_final=C_final,
                c_final=c_final)
    if horizon is None and (C_final is not None or c_final is not None):
        raise ValueError("C_final / c_final are terminal costs: pass a finite horizon=T to use them")
    x, batch = _prepare(args, n, m, horizon, time_varying)
    g = torch.as_tensor(gamma, dtype=x["A"].dtype, device=x["A"].device)
    if (g <= 0).any() or (g > 1).any():
        raise ValueError(f"gamma must lie in (0, 1]; got {gamma}")
    g = g.expand(batch).clone()
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}; got {backend!r}")
    if horizon is None:
        return _infinite(x, batch, g, method, tol, max_iters, backend)
    return _finite(x, batch, g, horizon)


def _finite(x: dict, batch, g: Tensor, T: int) -> TensorDict:
    def at(key: str, t: int):
        v = x.get(key)
        return None if v is None else v[..., t, :, :] if v.dim() - len(batch) == 3 else v[..., t, :]

    P = x["C_final"] if "C_final" in x else x["C"][..., -1, :, :]
    p = x["c_final"] if "c_final" in x else (x["c"][..., -1, :] if "c" in x else torch.zeros_like(P[..., 0]))
    s, noise = torch.zeros_like(g), torch.zeros_like(g)
    out = {key: [v] for key, v in dict(P=P, p=p, s=s, noise_cost=noise).items()} | {"K": [], "k": []}
    for t in reversed(range(T)):
        Qxx, Quu, Qux, qx, qu, q0 = _q_terms(P, p, at("A", t), at("B", t), at("C", t), at("D", t), at("N", t),
                                             at("c", t), at("d", t), at("offset", t), g)
        noise = g * (noise + ((P * at("noise_cov", t)).sum((-1, -2)) if "noise_cov" in x else 0))
        K, k, P, p, ds = _minimise(Qxx, Quu, Qux, qx, qu, where=f"at t={t}")
        s = q0 + g * s + ds
        for key, v in dict(K=K, k=k, P=P, p=p, s=s, noise_cost=noise).items():
            out[key].append(v)
    return TensorDict({key: torch.stack(v[::-1], dim=len(batch)) for key, v in out.items()}, batch_size=batch)


# ---------------------------------------------------------------- infinite horizon: the DARE


def dare_residual(P, A, B, C, D, N=None, gamma=1.0) -> Tensor:
    """``max |Ric(P) - P| / max(1, max |P|)`` per system, with ``Ric`` the (discounted) Riccati map."""
    g = torch.as_tensor(gamma, dtype=P.dtype, device=P.device).expand(P.shape[:-2])
    Qxx, Quu, Qux = _q_quadratic(P, A, B, C, D, N, g)
    return _relative_residual(Qxx - mT(Qux) @ torch.linalg.solve(Quu, Qux), P)


def _relative_residual(ric: Tensor, P: Tensor) -> Tensor:
    return (ric - P).abs().amax((-1, -2)) / P.abs().amax((-1, -2)).clamp_min(1.0)


def _infinite(x: dict, batch, g: Tensor, method: str, tol, max_iters, backend: str) -> TensorDict:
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
            DinvNT = torch.cholesky_solve(mT(N), L)
            Ak, Hk = A - B @ DinvNT, sym(C - N @ DinvNT)
        F = torch.linalg.solve_triangular(L, mT(B), upper=False)  # L^-1 B^T, so B D^-1 B^T = F^T F
        Gk = mT(F) @ F
        if not bool((g == 1).all()):
            Ak, Gk = gm.sqrt() * Ak, gm * Gk
        Gk = sym(Gk)
        flat = (-1, *A.shape[-2:])
        Hk, done, iters = doubling(mT(Ak).reshape(flat), Gk.reshape(flat), Hk.reshape(flat), tol, max_iters,
                                   backend=backend)
        P, done, iters = sym(Hk).reshape(A.shape), done.reshape(batch), iters.reshape(batch)
    elif method == "riccati":
        max_iters = 100_000 if max_iters is None else max_iters
        P = C
        for _ in range(max_iters):
            Qxx, Quu, Qux = _q_quadratic(P, A, B, C, D, N, g)
            P_new = sym(Qxx - mT(Qux) @ torch.linalg.solve(Quu, Qux))
            iters += (~done).long()
            ok, over = converged(P_new, P)
            done = done | ok
            P = P_new
            if (done | over).all():
                break
    else:
        raise ValueError(f"method must be 'doubling' or 'riccati'; got {method!r}")
    diverged = ~torch.isfinite(P.sum((-1, -2)))  # NaN and inf propagate into the sum
    if diverged.any():
        diverged = ~torch.isfinite(P).all(-1).all(-1)  # a sum of finite entries may overflow: the exact test
    if diverged.any():
        cause = _unreachable(x, g, diverged, batch) or (
            "(A, B) passes the PBH test (stabilisable), so this is numerical: check the scale of A, B, C and D, or use "
            "float64")
        raise ValueError(f"the {method} iteration diverged (P overflowed to inf/NaN) for {_which(diverged, batch)}; "
                         f"{cause}")
    out = _stationary(x, P, g, iters, batch, backend)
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
        DinvNT = torch.linalg.solve(x["D"], mT(N))
        A, C = A - B @ DinvNT, sym(C - N @ DinvNT)
    root = g.sqrt()
    A = root[..., None, None] * A
    flat = mask.reshape(-1).nonzero().view(-1).tolist()
    n = A.shape[-1]
    A, other = (mT(A), C) if observe else (A, B)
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
    ``rho(M)^8 <= ||M^8||_inf`` certifies most stable matrices with three products, ``||M^16||_inf`` with a fourth
    the next ones; eigenvalues (~4x the time) are computed only for the rest."""
    X = M
    for _ in range(3):
        X = X @ X
    bound = X.abs().sum(-1).amax(-1)  # >= rho(M)^8; inf / NaN where the powers overflow: not certified
    todo = ~(bound < 1)
    if todo.any():  # one more squaring, for those that ||M^8|| did not certify: rho(M)^16 <= ||M^16||
        X = X[todo] @ X[todo]
        bound[todo] = X.abs().sum(-1).amax(-1)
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


def _stationary(x: dict, P: Tensor, g: Tensor, iters: Tensor, batch, backend: str = "torch") -> TensorDict:
    """Gains, linear and constant value terms of the stationary solution for a converged P (the gains and residual
    from the native kernel where the doubling's backend is native or auto, it applies, and there are no linear
    terms)."""
    A, B, C, D, N, e = x["A"], x["B"], x["C"], x["D"], x.get("N"), x.get("offset")
    n = A.shape[-1]
    zero = torch.zeros_like(P[..., 0])
    linear = any(key in x for key in ("c", "d", "offset"))
    fast = None
    if backend != "torch" and not linear and not (torch.is_grad_enabled() and P.requires_grad):
        fast = native_gains(P, A, B, C, D, N, g)
    if fast is not None:
        K, residual = fast
    else:
        Qxx, Quu, Qux = _q_quadratic(P, A, B, C, D, N, g)
        L = torch.linalg.cholesky(Quu)
        K = torch.cholesky_solve(Qux, L)
        residual = _relative_residual(Qxx - mT(Qux) @ K, P)  # dare_residual(P, ...), reusing Q and K
    p, k, per_step = zero, torch.zeros_like(K[..., 0]), torch.zeros_like(g)
    if linear:
        # p solves p = q_x(p) + 2 Q_ux^T k(p): (I - gamma (A - B K)^T) p = c - K^T d + 2 gamma (A - BK)^T P e.
        Acl_T = mT(A - B @ K)
        rhs = zero.clone()
        if "c" in x:
            rhs = rhs + x["c"]
        if "d" in x:
            rhs = rhs - mv(mT(K), x["d"])
        if e is not None:
            rhs = rhs + 2 * g[..., None] * mv(Acl_T @ P, e)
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
