"""Iterative LQR (iLQR) with Levenberg-Marquardt regularisation, a line search and control limits, batched.

For ``x_{t+1} = f(x_t, u_t)`` and the cost ``J = sum_{t<T} l(x_t, u_t) + l_f(x_T)``, each iteration
(Li & Todorov 2004; Tassa, Erez & Todorov 2012, "Synthesis and stabilization of complex behaviors through online
trajectory optimization", eqs. 5-11) linearises f and quadratises l around the nominal ``(xbar, ubar)``
(:mod:`rlblocks.planning.linearize`), then runs

* a backward pass: ``V_x = l_fx, V_xx = l_fxx`` at T and, for t = T-1 .. 0,
  ``Q_x = l_x + f_x^T V_x``, ``Q_u = l_u + f_u^T V_x``, ``Q_xx = l_xx + f_x^T V_xx f_x``,
  ``Q_uu = l_uu + f_u^T V_xx f_u``, ``Q_ux = l_ux + f_u^T V_xx f_x``, ``k = -(Q_uu + mu I)^{-1} Q_u``,
  ``G = -(Q_uu + mu I)^{-1} Q_ux`` (Levenberg-Marquardt in control space, the default of Tassa et al.'s code) and
  the value update of their eq. 11;
  a non positive-definite ``Q_uu`` raises that element's ``mu`` and reruns its pass;
* a forward pass ``u_t = clip(ubar_t + alpha k_t + G_t (x_t - xbar_t))`` for all step sizes alpha in ``alphas``
  at once, keeping the largest alpha whose decrease is at least ``z_min`` times the expected
  ``-(alpha sum k^T Q_u + alpha^2/2 sum k^T Q_uu k)``; ``mu`` shrinks after a success and grows after a failure.

Control limits ``u_min <= u <= u_max`` are handled as in control-limited DDP (Tassa, Mansard & Todorov 2014):
``k`` solves the box QP ``min 1/2 k^T Q_uu k + Q_u^T k, u_min - ubar <= k <= u_max - ubar`` (projected Newton,
:func:`rlblocks.planning.box_qp.box_qp`), the feedback rows of clamped controls are zeroed, and the forward pass clips.

An element stops when the model predicts a decrease below ``tol |J|``, when an accepted step decreases the cost by
less than ``tol |J|`` (converged), or when ``mu`` exceeds ``mu_max`` (not converged). Every element of the batch has its
own ``mu`` and line search; each iteration works only on the elements still running.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torch import Tensor
from torch.func import vmap

from .box_qp import box_qp
from .linalg import mT, mv
from .linearize import batched, linearize, quadratize, quadratize_final

__all__ = ["ilqr"]


def _total_cost(cost, final_cost, x: Tensor, u: Tensor, vectorized: bool) -> Tensor:
    call = (lambda fn, *a: fn(*a)) if vectorized else batched
    J = call(cost, x[..., :-1, :], u).sum(-1)
    return J if final_cost is None else J + call(final_cost, x[..., -1, :])


def _where(flat: int, batch) -> str:
    return f"batch element {flat} (flat index into the batch {tuple(batch)})" if batch else "the trajectory"


def _trajectory_error(cost, final_cost, x: Tensor, u: Tensor, vectorized: bool, rows: Tensor, when: str, batch,
                      alpha: Tensor | None = None) -> ValueError:
    """The error for the first trajectory (of ``x [R, T+1, n]``, ``u [R, T, m]``; row r is batch element
    ``rows[r]``) with a NaN / inf state, control or cost: which function made it, at which time step."""
    call = (lambda fn, *a: fn(*a)) if vectorized else batched
    T = u.shape[-2]
    step_cost = call(cost, x[..., :-1, :], u)  # [R, T]
    final = torch.zeros_like(step_cost[:, 0]) if final_cost is None else call(final_cost, x[..., -1, :])
    bad = torch.cat([~torch.isfinite(x).all(-1), ~torch.isfinite(u).all(-1), ~torch.isfinite(step_cost),
                     ~torch.isfinite(final)[:, None]], -1)  # [R, (T+1) + T + T + 1]
    r = int(bad.any(-1).nonzero()[0, 0])
    where = f"{_where(int(rows[r]), batch)}, {when}" + ("" if alpha is None else f" (step size alpha={alpha[r]:.3g})")

    def first(mask: Tensor) -> float:
        return float(mask.nonzero()[0, 0]) if bool(mask.any()) else math.inf

    t_x, t_u = first(~torch.isfinite(x[r]).all(-1)), first(~torch.isfinite(u[r]).all(-1))
    t_c = first(~torch.isfinite(step_cost[r]))
    if math.isfinite(t_u) and t_u < t_x and t_u <= t_c:  # u_t is made from x_t: a bad x_t comes first
        t = int(t_u)
        return ValueError(f"the control u_{t} = {u[r, t].tolist()} is not finite at time step {t} for {where} "
                          "(from NaN / inf gains)")
    if math.isfinite(t_x) and t_x <= t_c:  # x_{t+1} comes before the cost of step t + 1
        if t_x == 0:
            return ValueError(f"x0 = {x[r, 0].tolist()} is not finite for {where}: the initial states must be finite")
        t = int(t_x) - 1
        return ValueError(f"dynamics returned {x[r, t + 1].tolist()} at time step {t}: f(x_{t}, u_{t}) is not finite "
                          f"for finite x_{t} = {x[r, t].tolist()}, u_{t} = {u[r, t].tolist()}; {where}. Check the "
                          "dynamics for a NaN there (a division by zero, a log or sqrt of a negative number)")
    if math.isfinite(t_c):
        t = int(t_c)
        return ValueError(f"cost returned {float(step_cost[r, t])} at time step {t} for finite x_{t} = "
                          f"{x[r, t].tolist()}, u_{t} = {u[r, t].tolist()}; {where}. The cost must be finite")
    return ValueError(f"final_cost returned {float(final[r])} for the finite x_{T} = {x[r, T].tolist()}; {where}. "
                      "The cost must be finite")


def _rollout(f, x0, ubar, lo, hi, xbar=None, G=None, k=None, alpha=None):
    """States ``[M, T+1, n]`` and controls ``[M, T, m]`` of ``u_t = clip(ubar_t + alpha k_t + G_t (x_t - xbar_t))``."""
    xs, us, x = [x0], [], x0
    if G is not None:  # u_t = c_t + G_t x_t
        c = (ubar + alpha[:, None, None] * k - mv(G, xbar[:, :-1])).unsqueeze(-1)
        cs, Gs = c.unbind(1), G.unbind(1)  # per-step views made once (cheaper than indexing every step)
    ubars, los, his = ubar.unbind(1), lo.unbind(1), hi.unbind(1)
    for t in range(ubar.shape[-2]):
        u = ubars[t] if G is None else torch.baddbmm(cs[t], Gs[t], x.unsqueeze(-1)).squeeze(-1)
        u = torch.clamp(u, los[t], his[t])
        x = f(x, u)
        xs.append(x)
        us.append(u)
    return torch.stack(xs, 1), torch.stack(us, 1)


def _derivatives(dynamics, cost, final_cost, x: Tensor, u: Tensor, vectorized: bool) -> dict[str, Tensor]:
    fx, fu = linearize(dynamics, x[:, :-1], u, vectorized=vectorized)
    lx, lu, lxx, lux, luu = quadratize(cost, x[:, :-1], u, vectorized=vectorized)
    if final_cost is None:
        lfx, lfxx = torch.zeros_like(x[:, -1]), torch.zeros_like(fx[:, -1])
    else:
        lfx, lfxx = quadratize_final(final_cost, x[:, -1], vectorized=vectorized)
    return dict(fx=fx, fu=fu, lx=lx, lu=lu, lxx=lxx, lux=lux, luu=luu, lfx=lfx, lfxx=lfxx)


_DERIVATIVES = {"fx": "df/dx of dynamics", "fu": "df/du of dynamics", "lx": "dl/dx of cost", "lu": "dl/du of cost",
                "lxx": "d2l/dx2 of cost", "lux": "d2l/dudx of cost", "luu": "d2l/du2 of cost",
                "lfx": "dl_f/dx of final_cost", "lfxx": "d2l_f/dx2 of final_cost"}


def _check_derivatives(d: dict[str, Tensor], rows: Tensor, when: str, batch) -> None:
    """Raise on a NaN / inf derivative about a finite trajectory (one sync): regularisation cannot repair it."""
    finite = torch.stack([torch.isfinite(v).all() for v in d.values()]).tolist()
    if all(finite):
        return
    key = next(k for k, ok in zip(d, finite, strict=True) if not ok)
    v = d[key]
    bad = ~torch.isfinite(v.reshape(*v.shape[: 1 if key in ("lfx", "lfxx") else 2], -1)).all(-1)
    r, *t = bad.nonzero()[0].tolist()
    at = f"at time step {t[0]}" if t else "at the final state"
    raise ValueError(f"the derivative {_DERIVATIVES[key]} is NaN or inf {at} for {_where(int(rows[r]), batch)}, "
                     f"{when}, about a finite trajectory: the function is not differentiable there (e.g. sqrt, norm "
                     "or abs at 0); smooth it (sqrt(x^2 + eps)) or keep the trajectory away from that point")


def _backward(d: dict[str, Tensor], ubar, lo, hi, mu, k_warm, bounded: bool):
    """One regularised backward pass; returns feedback G, feedforward k, expected-decrease terms, failures.

    With ``z = (x, u)`` and ``F = [f_x f_u]``, one product per step gives ``[q_z | Q_zz] = [l_z | l_zz] +
    F^T [V_x | V_xx] diag(1, F)``; the gains use ``Q_uu + mu I``, the value update (Tassa et al. eq. 11) the
    unregularised blocks. Nothing in the loop waits on the host, so it runs asynchronously on a GPU.
    """
    fx, fu = d["fx"], d["fu"]
    M, T, n, m = *fu.shape[:2], *fu.shape[-2:]
    F = torch.cat([fx, fu], -1)  # [M, T, n, n+m]
    FT = mT(F).contiguous()
    Faug = torch.zeros(M, T, 1 + n, 1 + n + m, dtype=F.dtype, device=F.device)
    Faug[..., 0, 0], Faug[..., 1:, 1:] = 1, F
    lzz = torch.cat([torch.cat([d["lxx"], mT(d["lux"])], -1), torch.cat([d["lux"], d["luu"]], -1)], -2)
    laug = torch.cat([torch.cat([d["lx"], d["lu"]], -1).unsqueeze(-1), lzz], -1)  # [M, T, n+m, 1+n+m]
    V = torch.cat([d["lfx"].unsqueeze(-1), d["lfxx"]], -1)  # [V_x | V_xx]
    eye_m = torch.eye(m, dtype=F.dtype, device=F.device)
    mu_eye = mu[:, None, None] * eye_m
    dlo, dhi = lo - ubar, hi - ubar
    one = torch.ones((), dtype=F.dtype, device=F.device)
    Ws, Qs, bads = [None] * T, [None] * T, [None] * T
    # per-step views made once, and bmm / narrow / tensor constants: the loop is bound by per-op overhead
    steps = list(zip(laug.unbind(1), FT.unbind(1), Faug.unbind(1), dlo.unbind(1), dhi.unbind(1), k_warm.unbind(1),
                     strict=True))
    for t in reversed(range(T)):
        laug_t, FT_t, Faug_t, dlo_t, dhi_t, k_warm_t = steps[t]
        Q = torch.baddbmm(laug_t, torch.bmm(FT_t, V), Faug_t)
        Qu = Q.narrow(1, n, m)  # [Q_u | Q_ux | Q_uu]
        Qu_aug, Quu = Qu.narrow(2, 0, 1 + n), Qu.narrow(2, 1 + n, m)  # [Q_u | Q_ux], Q_uu
        H = Quu + mu_eye
        if m == 1:  # scalar Q_uu: no LAPACK call (which dominates for small batches)
            bad = ~(H > 0)
            W = Qu_aug / -torch.where(bad, one, H)
            L = None
        else:
            L, info = torch.linalg.cholesky_ex(H)
            bad = info > 0
            L = torch.where(bad[:, None, None], eye_m, L)  # finite numbers; these elements are rerun with a larger mu
            W = torch.cholesky_solve(-Qu_aug, L)  # [k | G], unconstrained
        if bounded:
            W = _clip_gains(W, L, Qu_aug, dlo_t, dhi_t, k_warm_t)
        Z = torch.baddbmm(Qu_aug, Quu, W)  # [Q_uu k + Q_u | Q_uu G + Q_ux]
        V = torch.baddbmm(torch.baddbmm(Q.narrow(1, 0, n).narrow(2, 0, 1 + n), mT(W[..., 1:]), Z),
                          mT(Qu_aug[..., 1:]), W)
        Vxx = V[..., 1:]
        V = torch.cat([V[..., :1], (Vxx + mT(Vxx)).mul_(0.5)], -1)
        Ws[t], Qs[t], bads[t] = W, Qu, bad.reshape(M, -1)
    W, Qu = torch.stack(Ws, 1), torch.stack(Qs, 1)
    k, G = W[..., 0], W[..., 1:]
    dV1 = (k * Qu[..., 0]).sum((-1, -2))
    dV2 = 0.5 * (k * mv(Qu[..., 1 + n :], k)).sum((-1, -2))
    return G, k, dV1, dV2, torch.cat(bads, -1).any(-1) | ~torch.isfinite(dV1 + dV2)


def _clip_gains(W: Tensor, L: Tensor | None, Qu_aug: Tensor, lo: Tensor, hi: Tensor, k_warm: Tensor) -> Tensor:
    """Control limits: k from the box QP, feedback rows of the clamped controls zeroed (Tassa et al. 2014)."""
    if L is None:  # one control: the clipped minimiser is exact
        k0 = W[..., :1]
        k = torch.clamp(k0, lo.unsqueeze(-1), hi.unsqueeze(-1))
        return torch.cat([k, W[..., 1:] * (k == k0)], -1)
    k, free, Lf = box_qp(L @ mT(L), Qu_aug[..., 0], lo, hi, k_warm, unconstrained=W[..., 0])
    return torch.cat([k.unsqueeze(-1), -torch.cholesky_solve(Qu_aug[..., 1:] * free.unsqueeze(-1), Lf)], -1)


def ilqr(
    dynamics: Callable[[Tensor, Tensor], Tensor],
    cost: Callable[[Tensor, Tensor], Tensor],
    x0: Tensor,
    u_init: Tensor,
    *,
    horizon: int | None = None,
    final_cost: Callable[[Tensor], Tensor] | None = None,
    u_min: float | Tensor | None = None,
    u_max: float | Tensor | None = None,
    max_iters: int = 100,
    tol: float = 1e-7,
    mu_init: float = 1.0,
    mu_min: float = 1e-6,
    mu_max: float = 1e10,
    mu_factor: float = 1.6,
    alphas: Tensor | None = None,
    z_min: float = 0.0,
    vectorized: bool = False,
    gains: bool = True,
) -> TensorDict:
    """Optimise open-loop controls and local feedback for a batch of initial states (module docstring).

    Args:
        dynamics: ``f(x[n], u[m]) -> x'[n]`` for one sample, ``torch.func``-traceable (it is vmapped).
        cost: stage cost ``l(x[n], u[m]) -> []``; final_cost: optional terminal cost ``l_f(x[n]) -> []``.
        x0: initial states ``[*B, n]``.
        u_init: initial controls ``[*B, T, m]`` or ``[T, m]`` (broadcast), or ``[m]`` repeated over ``horizon``.
        u_min, u_max: control limits broadcastable to ``[*B, T, m]`` (None: unbounded); see the module docstring.
        max_iters: iterations (backward + forward pass) at most; tol: relative cost decrease to stop.
        mu_init, mu_min, mu_max, mu_factor: the Levenberg-Marquardt schedule of Tassa et al. (mu below mu_min
            becomes 0); ``mu_init=0`` starts with plain Newton steps (iLQR then solves an LQ problem in one step).
        alphas: line-search step sizes, largest first (default ``10 ** linspace(0, -3, 11)``);
            z_min: the smallest accepted ratio of actual to expected decrease.
        vectorized: set True when dynamics and costs already broadcast over leading dims (as those of
            :mod:`rlblocks.envs.control` do): rollouts call them directly and derivatives come from plain autograd
            passes (:mod:`rlblocks.planning.linearize`), the same numbers with about 3x less overhead than vmap.
        gains: False skips the final backward pass that makes ``K`` and ``k`` (MPC only needs the controls).

    Returns:
        TensorDict with batch size ``[*B]``: ``x [*B, T+1, n]``, ``u [*B, T, m]``, the local policy
        ``u_t = -K_t x_t + k_t`` about the returned trajectory as ``K [*B, T, m, n]`` and ``k [*B, T, m]`` (for
        :class:`rlblocks.modules.LinearFeedbackPolicy`; clip it to the limits; absent with ``gains=False``),
        ``cost [*B]``, ``costs [*B, I+1]`` (the cost after each of the I iterations run, first the initial cost),
        ``iterations [*B]`` (accepted steps), ``converged [*B]`` (bool) and the final ``mu [*B]``.

    Raises:
        ValueError: naming the batch element, the time step and the iteration, on a non-finite ``x0`` or ``u_init``
            (after clipping), a NaN / inf state or cost along the initial rollout, a NaN one in a line-search rollout
            (an inf there is a rejected step), or a NaN / inf derivative about the current trajectory.
    """
    if x0.dim() < 1 or not x0.dtype.is_floating_point:
        raise ValueError(f"x0 must be a floating tensor [*B, n]; got {x0.dtype} {tuple(x0.shape)}")
    if u_init.dim() == 1:
        if horizon is None:
            raise ValueError("u_init of shape [m] needs horizon=T; or pass u_init shaped [T, m] / [*B, T, m]")
        u_init = u_init.expand(horizon, u_init.shape[0])
    if horizon is not None and u_init.shape[-2] != horizon:
        raise ValueError(f"u_init has {u_init.shape[-2]} steps at dim -2 but horizon={horizon}")
    T, m, n = u_init.shape[-2], u_init.shape[-1], x0.shape[-1]
    batch = torch.broadcast_shapes(x0.shape[:-1], u_init.shape[:-2])
    dd = dict(dtype=x0.dtype, device=x0.device)
    Nb = batch.numel()
    x0f = x0.expand(*batch, n).reshape(Nb, n)
    inf = torch.tensor(float("inf"), **dd)
    bounded = u_min is not None or u_max is not None
    lo = (-inf if u_min is None else torch.as_tensor(u_min, **dd)).expand(*batch, T, m).reshape(Nb, T, m)
    hi = (inf if u_max is None else torch.as_tensor(u_max, **dd)).expand(*batch, T, m).reshape(Nb, T, m)
    if (lo > hi).any():
        raise ValueError("u_min must not exceed u_max")
    u = torch.maximum(torch.minimum(u_init.to(**dd).expand(*batch, T, m).reshape(Nb, T, m), hi), lo)
    if not bool(torch.isfinite(x0f).all() & torch.isfinite(u).all()):
        bad_x, bad_u = ~torch.isfinite(x0f).all(-1), ~torch.isfinite(u).all(-1).all(-1)
        if bad_x.any():
            r = int(bad_x.nonzero()[0, 0])
            raise ValueError(f"x0 = {x0f[r].tolist()} has a NaN or inf entry for {_where(r, batch)}: the initial "
                             "states must be finite")
        r = int(bad_u.nonzero()[0, 0])
        t = int((~torch.isfinite(u[r]).all(-1)).nonzero()[0, 0])
        raise ValueError(f"u_init has the NaN or inf control {u[r, t].tolist()} at time step {t} for {_where(r, batch)}"
                         ": the initial controls must be finite (an infinite one only within finite u_min / u_max)")
    alphas = 10 ** torch.linspace(0, -3, 11, **dd) if alphas is None else torch.as_tensor(alphas, **dd)
    A = alphas.numel()
    f = dynamics if vectorized else vmap(dynamics)
    x, u = _rollout(f, x0f, u, lo, hi)
    J = _total_cost(cost, final_cost, x, u, vectorized)
    if not bool(torch.isfinite(J).all() & torch.isfinite(x).all()):
        raise _trajectory_error(cost, final_cost, x, u, vectorized, torch.arange(Nb), "in the rollout of u_init",
                                batch)
    mu, dmu = torch.full((Nb,), float(mu_init), **dd), torch.ones(Nb, **dd)
    G, k = torch.zeros(Nb, T, m, n, **dd), torch.zeros(Nb, T, m, **dd)
    done, converged = torch.zeros(Nb, dtype=torch.bool, device=x0.device), torch.zeros_like(J, dtype=torch.bool)
    stale = torch.ones_like(done)
    iters = torch.zeros(Nb, dtype=torch.long, device=x0.device)
    history = [J.clone()]

    def grow(i: Tensor) -> None:
        dmu[i] = torch.clamp(dmu[i] * mu_factor, min=mu_factor)
        mu[i] = torch.clamp(mu[i] * dmu[i], min=mu_min)

    def backward(idx: Tensor, when: str):
        """Backward pass on elements idx, raising mu where it fails; returns (ok mask, dV1, dV2) over idx."""
        d = _derivatives(dynamics, cost, final_cost, x[idx], u[idx], vectorized)
        _check_derivatives(d, idx, when, batch)
        dV1, dV2 = J.new_zeros(idx.numel()), J.new_zeros(idx.numel())
        ok = torch.zeros(idx.numel(), dtype=torch.bool, device=J.device)
        sub = torch.arange(idx.numel(), device=J.device)
        while sub.numel():
            g = idx[sub]
            ds = d if sub.numel() == idx.numel() else {key: v[sub] for key, v in d.items()}
            Gs, ks, a1, a2, failed = _backward(ds, u[g], lo[g], hi[g], mu[g], k[g], bounded)
            good = sub[~failed]
            G[idx[good]], k[idx[good]] = Gs[~failed], ks[~failed]
            dV1[good], dV2[good], ok[good] = a1[~failed], a2[~failed], True
            grow(idx[sub[failed]])
            sub = sub[failed][mu[idx[sub[failed]]] <= mu_max]
        stale[idx[ok]] = False
        return ok, dV1, dV2

    for it in range(max_iters):
        idx = (~done).nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        ok, dV1, dV2 = backward(idx, f"in the backward pass of iteration {it + 1}")
        done[idx[~ok]] = True  # mu went past mu_max
        small = ok & (-(dV1 + dV2) <= tol * J[idx].abs())
        done[idx[small]], converged[idx[small]] = True, True
        run = ok & ~small
        g, dV1, dV2 = idx[run], dV1[run], dV2[run]
        if g.numel():
            M = g.numel()
            rep = [t[g].repeat(A, *[1] * (t.dim() - 1)) for t in (x0f, u, lo, hi, x, G, k)]  # [A*M, ...]
            xn, un = _rollout(f, *rep, alphas.repeat_interleave(M))
            Jn = _total_cost(cost, final_cost, xn, un, vectorized).view(A, M)
            if bool(torch.isnan(Jn).any() | torch.isnan(xn).any()):  # NaN is a bug; inf, a step that is too long
                rows = g.repeat(A)
                nan = torch.isnan(Jn.view(-1)) | torch.isnan(xn).flatten(1).any(-1)
                raise _trajectory_error(cost, final_cost, xn[nan], un[nan], vectorized, rows[nan],
                                        f"in the line search of iteration {it + 1}", batch,
                                        alphas.repeat_interleave(M)[nan])
            expected = alphas[:, None] * dV1 + alphas[:, None] ** 2 * dV2
            accept = (Jn < J[g]) & ((Jn - J[g]) / expected.clamp(max=-1e-300) > z_min)
            found = accept.any(0)
            best = accept.float().argmax(0) * M + torch.arange(M, device=J.device)
            acc = g[found]
            rel = (J[acc] - Jn.view(-1)[best[found]]) / J[acc].abs().clamp_min(1e-300)
            x[acc], u[acc], J[acc] = xn[best[found]], un[best[found]], Jn.view(-1)[best[found]]
            iters[acc] += 1
            stale[acc] = True
            dmu[acc] = torch.clamp(dmu[acc] / mu_factor, max=1 / mu_factor)
            mu[acc] = torch.where(mu[acc] * dmu[acc] > mu_min, mu[acc] * dmu[acc], torch.zeros_like(mu[acc]))
            done[acc[rel < tol]], converged[acc[rel < tol]] = True, True
            rej = g[~found]
            grow(rej)
            done[rej[mu[rej] > mu_max]] = True
        history.append(J.clone())
    out = dict(x=x, u=u, cost=J, costs=torch.stack(history, -1), iterations=iters, converged=converged, mu=mu)
    if gains:
        idx = stale.nonzero().squeeze(-1)
        if idx.numel():  # gains about the final trajectory
            backward(idx, "in the backward pass for the final gains")
        out.update(K=-G, k=u - mv(G, x[:, :-1]))
    return TensorDict({key: v.reshape(batch + v.shape[1:]) for key, v in out.items()}, batch_size=batch)
