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
``C - N D^{-1} N^T`` and ``sqrt(gamma) A, sqrt(gamma) B``). Both report iterations and the DARE residual; converged
systems of a batch keep iterating (at their fixed point) until the last one stops. The infinite-horizon solvers
live in :mod:`rlblocks.planning.lqr_infinite`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

from .lqr_infinite import _infinite, _mT, _mv, _q_terms, _sym, dare_residual

__all__ = ["lqr", "dare_residual"]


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
    if not bool(torch.isfinite(torch.cat(flat)).all()):  # one pass, one sync; which input: only on failure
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
        out[k] = _sym(v) if k in ("C", "D", "noise_cov", "C_final") else v
    return out, batch


def _minimise(Qxx, Quu, Qux, qx, qu, where: str):
    L, info = torch.linalg.cholesky_ex(_sym(Quu))
    if bool((info > 0).any() | ~torch.isfinite(L).all()):  # one sync
        if not bool(torch.isfinite(Quu).all()):
            raise ValueError(f"the cost-to-go P overflowed to inf/NaN {where} (an unstable system that the controls do "
                             f"not reach, over a long horizon): shorten the horizon, rescale the system or use float64")
        raise ValueError(f"D + gamma B^T P B is not positive definite {where}; make D positive definite")
    K = torch.cholesky_solve(Qux, L)
    k = -0.5 * torch.cholesky_solve(qu.unsqueeze(-1), L).squeeze(-1)
    P = _sym(Qxx - _mT(Qux) @ K)
    p = qx + 2 * _mv(_mT(Qux), k)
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
            (default tol 1e-13 in float64, 1e-6 in float32; max_iters 100 doubling / 100_000 Riccati steps).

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
    if horizon is None:
        return _infinite(x, batch, g, method, tol, max_iters)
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
