"""Bellman operators, policy evaluation, occupancy and the performance difference lemma on a TabularMDP.

Notation (Puterman 1994; Kakade & Langford 2002): for a policy ``pi[*B, S, A]``,

* ``r^pi(s) = sum_a pi(a|s) r(s,a)`` and ``P^pi(s'|s) = sum_a pi(a|s) P(s'|s,a)``;
* ``V^pi = (I - gamma P^pi)^{-1} r^pi``; ``Q^pi(s,a) = r(s,a) + gamma sum_s' P(s'|s,a) V^pi(s')``;
* ``A^pi = Q^pi - V^pi``; the discounted occupancy ``d^pi(s,a) = (1-gamma) sum_t gamma^t Pr(s_t=s, a_t=a)``,
  i.e. ``d^pi_S = (1-gamma) (I - gamma P^pi^T)^{-1} mu`` and ``d^pi(s,a) = d^pi_S(s) pi(a|s)``, and over a finite
  horizon ``T`` the expected counts ``N^pi(s,a) = sum_{t<T} gamma^t Pr(s_t=s, a_t=a)`` (:func:`occupancy`: the one
  exact visitation of a policy; the empirical one of demonstrations is
  :func:`rlblocks.imitation.empirical_visitation`);
* the performance difference lemma: ``J(pi') - J(pi) = 1/(1-gamma) E_{(s,a) ~ d^{pi'}} [A^pi(s,a)]``
  with ``J(pi) = mu^T V^pi``.
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict
from torch import Tensor

from .linalg import bicgstab, dense_solve
from .tabular_mdp import TabularMDP

__all__ = [
    "as_policy",
    "q_values",
    "bellman_expectation",
    "bellman_optimality",
    "greedy",
    "policy_evaluation",
    "advantage",
    "occupancy",
    "performance_difference",
    "check_discounted",
    "krylov_accepts",
]


def check_discounted(mdp: TabularMDP) -> None:
    """Raise unless every gamma lies in [0, 1): the infinite-horizon solvers need a contraction."""
    if (mdp.gamma >= 1).any():
        raise ValueError(
            "the discounted solvers need gamma in [0, 1); got gamma = 1. Use a finite horizon "
            "or set gamma < 1 when building the TabularMDP"
        )


def as_policy(mdp: TabularMDP, policy: Tensor) -> Tensor:
    """Return ``policy`` as probabilities ``[*B, S, A]``; ``[*B, S]`` integer actions become one-hot.

    Raises ValueError on a wrong shape, out-of-range actions or rows that are not distributions.
    """
    S, A = mdp.num_states, mdp.num_actions
    if not policy.dtype.is_floating_point:
        if tuple(policy.shape) != (*mdp.batch_shape, S):
            raise ValueError(f"a deterministic policy must be [*B, S] = {(*mdp.batch_shape, S)} action indices; "
                             f"got {tuple(policy.shape)}")
        if (policy < 0).any() or (policy >= A).any():
            raise ValueError(f"action indices must lie in [0, {A}); got min {policy.min()} max {policy.max()}")
        return torch.nn.functional.one_hot(policy.to(mdp.device).long(), A).to(mdp.dtype)
    # a float32 policy sums to 1 only to float32 precision, also when the MDP is float64
    tol = 1e-8 if mdp.dtype == policy.dtype == torch.float64 else 1e-4
    policy = policy.to(device=mdp.device, dtype=mdp.dtype)
    if tuple(policy.shape) != mdp.shape:
        raise ValueError(f"a stochastic policy must be [*B, S, A] = {mdp.shape}; got {tuple(policy.shape)}")
    if (policy < 0).any() or ((policy.sum(-1) - 1).abs() > tol).any():
        raise ValueError("policy rows must be distributions over actions (non-negative, summing to 1)")
    return policy


def _gamma(mdp: TabularMDP, extra_dims: int) -> Tensor:
    return mdp.gamma.reshape(*mdp.batch_shape, *([1] * extra_dims))


def q_values(mdp: TabularMDP, v: Tensor) -> Tensor:
    """``Q(s,a) = r(s,a) + gamma sum_s' P(s'|s,a) v(s')``, shaped ``[*B, S, A]``."""
    return mdp.R + _gamma(mdp, 2) * mdp.expected_next(v)


def bellman_expectation(mdp: TabularMDP, policy: Tensor, v: Tensor) -> Tensor:
    """``(T^pi v)(s) = sum_a pi(a|s) [r(s,a) + gamma (P v)(s,a)]``."""
    return (as_policy(mdp, policy) * q_values(mdp, v)).sum(-1)


def bellman_optimality(mdp: TabularMDP, v: Tensor) -> Tensor:
    """``(T v)(s) = max_a [r(s,a) + gamma (P v)(s,a)]``: a gamma-contraction in the sup norm."""
    return q_values(mdp, v).amax(-1)


def greedy(q: Tensor) -> Tensor:
    """The deterministic greedy policy ``pi(a|s) = 1[a = argmax_a' q(s,a')]`` as ``[*B, S, A]``
    probabilities; ties go to the lowest action index."""
    return torch.nn.functional.one_hot(q.argmax(-1), q.shape[-1]).to(q.dtype)


def _warn_if_unsolved(rel: Tensor, what: str) -> None:
    rtol = 1e-10 if rel.dtype == torch.float64 else 1e-4
    if not bool((rel <= rtol).all()):  # NaN too
        warnings.warn(
            f"{what}: the sparse BiCGSTAB solve stopped at relative residual {rel.max().item():.3g} (> {rtol:g}); "
            "the result is not exact. Use float64, method='iterative', or a dense P",
            RuntimeWarning,
            stacklevel=3,
        )


def _reward_pi(mdp: TabularMDP, pi: Tensor) -> Tensor:
    return (pi * mdp.R).sum(-1)


def _apply_p_pi(mdp: TabularMDP, pi: Tensor, v: Tensor) -> Tensor:
    return (pi * mdp.expected_next(v)).sum(-1)


#: Sparse exact evaluation with S <= DENSE_FALLBACK_STATES: BiCGSTAB gets ``min(100, max(2, S // 128))`` steps to
#: reach relative residual 1e-13 (float64; 1e-6 in float32), then (a slow-mixing MDP such as a long maze, where it
#: stalls, or a small one, where the LU costs less than its steps) the dense LU of ``I - gamma P^pi`` takes over.
DENSE_FALLBACK_STATES = 4096


def _policy_kernel(mdp: TabularMDP, policy: Tensor, pi: Tensor) -> Tensor:
    """Dense ``P^pi [*B, S, S]``. For action indices, gather the chosen rows: equal to the einsum with the
    one-hot ``pi`` (1 * p + 0 * p' is exact) without reading the other A - 1 actions' rows of P. A sparse P is
    scattered entry by entry (``pi(a|s) P(s'|s,a)`` summed over a), never densified over the actions."""
    if mdp.is_sparse:
        nb = len(mdp.batch_shape)
        idx, val = mdp.P.indices(), mdp.P.values()
        out = torch.zeros(*mdp.batch_shape, mdp.num_states, mdp.num_states, dtype=mdp.dtype, device=mdp.device)
        w = pi[tuple(idx[: nb + 2])] * val  # pi(a|s) P(s'|s,a), exact for a one-hot pi
        return out.index_put_((*idx[: nb + 1], idx[nb + 2]), w, accumulate=True)
    if policy.dtype.is_floating_point:
        return mdp.policy_matrix(pi)
    idx = policy.to(mdp.device).long()
    S, A = mdp.num_states, mdp.num_actions
    if mdp.P.is_contiguous():  # whole rows of the [*B * S * A, S] view: ~3x faster than gather's per-entry indices
        rows = torch.arange(idx.numel(), device=idx.device) * A + idx.reshape(-1)
        return mdp.P.reshape(-1, S).index_select(0, rows).reshape(*idx.shape, S)
    return mdp.P.gather(-2, idx[..., None, None].expand(*idx.shape, 1, S)).squeeze(-2)


def krylov_accepts(x: Tensor, rel: Tensor, rtol: float) -> Tensor:
    """Where an iterative solution ``x [*B, S]`` with relative residual ``rel [*B]`` stands for the LU's: ``rel <=
    rtol`` (NaN never) and ``min_s |x_s| >= 1e-3 max_s |x_s|``. A 2-norm residual says nothing about entries far
    below the largest (a maze's far states, 1e-244), whose Q(s, .) the per-state tie rule of policy iteration
    compares: there the LU, as pymdptoolbox, decides."""
    mag = x.abs()
    return (rel <= rtol) & (mag.amin(-1) >= 1e-3 * mag.amax(-1))


#: Dense exact evaluation (float64): try BiCGSTAB first from this many states on (below, the O(S^3) LU costs less
#: than BiCGSTAB's per-step overhead: at S = 500 about 3 ms against 10 ms).
KRYLOV_MIN_STATES = 1000


def _solve_dense(m: Tensor, b: Tensor, krylov: bool = True) -> tuple[Tensor, Tensor]:
    """``x`` with ``m x = b`` (``m [*B, S, S]``) and the BiCGSTAB steps behind it per system (0 where the LU solved it).

    In float64 with S >= ``KRYLOV_MIN_STATES``: 3 BiCGSTAB steps from 0, then (if they cut the residual by 1e-5,
    i.e. fast mixing) up to ``max(6, S // 300)`` more, whose cost stays well under one LU. A result is kept where its
    relative residual is <= 1e-13 and ``min |V| >= 1e-3 max |V|`` (:func:`krylov_accepts`); the LU solves the rest.
    The all-ones direction, where ``I - gamma P^pi`` is worst conditioned (1 - gamma), shifts every Q(s, .) alike,
    so it cannot change a greedy policy."""
    S = m.shape[-1]
    steps = torch.zeros(b.shape[:-1], dtype=torch.long, device=b.device)
    if not krylov or m.dtype != torch.float64 or S < KRYLOV_MIN_STATES:
        return dense_solve(m, b), steps

    def matvec(x: Tensor) -> Tensor:
        return (m @ x.unsqueeze(-1)).squeeze(-1)

    rtol = 1e-13
    x, steps, rel = bicgstab(matvec, b, rtol=rtol, max_iters=3)  # from 0: the cut below is against |b|
    if bool((rel <= 1e-5).all()) and not bool((rel <= rtol).all()):
        x, more, rel = bicgstab(matvec, b, x0=x, rtol=rtol, max_iters=max(6, S // 300))
        steps = steps + more
    bad = ~krylov_accepts(x, rel, rtol)
    if bool(bad.any()):
        steps = steps.masked_fill(bad, 0)
        if not b.shape[:-1]:
            return dense_solve(m, b), steps
        x = x.clone()
        x[bad] = dense_solve(m[bad], b[bad])
    return x, steps


def policy_evaluation(
    mdp: TabularMDP,
    policy: Tensor,
    *,
    method: str = "exact",
    tol: float = 1e-8,
    max_iters: int = 100_000,
    v0: Tensor | None = None,
    krylov: bool = True,
) -> TensorDict:
    """``V^pi``, the unique fixed point of ``T^pi``.

    ``method="exact"`` solves ``(I - gamma P^pi) V = r^pi``. Dense P: a batched LU solve (:func:`dense_solve`); in
    float64 with S >= ``KRYLOV_MIN_STATES``, first a few BiCGSTAB steps on the dense matrix, kept when they
    reach relative residual 1e-13 (a fast-mixing MDP: ~5 steps, ~10 passes over the S x S matrix against an O(S^3)
    LU), else the LU. Sparse P: a matrix-free BiCGSTAB to relative residual 1e-12 (float64) / 1e-6 (float32), from
    ``v0``; with S <= ``DENSE_FALLBACK_STATES`` it gets a few steps to reach 1e-13 (float64), then the dense LU
    solves what it left unconverged (a slow-mixing MDP, where BiCGSTAB stalls).
    ``method="iterative"`` applies ``V_{k+1} = T^pi V_k`` from ``v0`` (zeros) until
    ``max_s |V_{k+1} - V_k| < tol``, each batch element stopping on its own, never past ``max_iters``
    (a warning says so when that limit stops it).

    ``krylov=False`` skips the dense BiCGSTAB attempt (policy iteration does after one failed on the MDP).

    Returns a TensorDict (batch ``[*B]``) with ``value [*B, S]``, ``iterations [*B]`` (sweeps; BiCGSTAB steps on a
    sparse MDP; on a dense one the BiCGSTAB steps behind the value, 0 where the LU gave it) and ``residual [*B]`` =
    ``max_s |T^pi V - V|``.
    """
    check_discounted(mdp)
    pi = as_policy(mdp, policy)
    r_pi = _reward_pi(mdp, pi)
    g = _gamma(mdp, 1)
    dense_lu = False
    if method == "exact":
        if mdp.is_sparse:
            S = mdp.num_states
            small = S <= DENSE_FALLBACK_STATES
            budget = {"max_iters": min(100, max(2, S // 128)),
                      "rtol": 1e-13 if mdp.dtype == torch.float64 else 1e-6} if small else {}
            v, iters, rel = bicgstab(lambda x: x - g * _apply_p_pi(mdp, pi, x), r_pi, x0=v0, **budget)
            dense_lu = small and not bool(krylov_accepts(v, rel, budget["rtol"]).all())
            if not small:
                _warn_if_unsolved(rel, "policy_evaluation(method='exact')")
        else:
            dense_lu = True
            iters = torch.zeros(mdp.batch_shape, dtype=torch.long, device=mdp.device)
        if dense_lu:
            m = _policy_kernel(mdp, policy, pi)  # a fresh tensor: I - gamma P^pi is built in place
            m.mul_(-g.unsqueeze(-1)).diagonal(dim1=-2, dim2=-1).add_(1.0)
            v, steps = _solve_dense(m, r_pi, krylov=krylov and not mdp.is_sparse)  # sparse: BiCGSTAB just stalled
            iters = iters + steps
    elif method == "iterative":
        v = torch.zeros_like(r_pi) if v0 is None else v0.to(r_pi).clone()
        iters = torch.zeros(mdp.batch_shape, dtype=torch.long, device=mdp.device)
        done = torch.zeros(mdp.batch_shape, dtype=torch.bool, device=mdp.device)
        for _ in range(max_iters):
            v_new = r_pi + g * _apply_p_pi(mdp, pi, v)
            delta = (v_new - v).abs().amax(-1)
            v = torch.where(done.unsqueeze(-1), v, v_new)
            iters += (~done).long()
            done = done | (delta < tol)
            if done.all():
                break
        else:
            warnings.warn(
                f"iterative policy evaluation stopped at max_iters={max_iters} before reaching tol={tol} "
                f"for {(~done).sum().item()} of {done.numel()} MDPs; raise max_iters or use method='exact'",
                RuntimeWarning,
                stacklevel=2,
            )
    else:
        raise ValueError(f"method must be 'exact' or 'iterative'; got {method!r}")
    if dense_lu:  # I - gamma P^pi is at hand: S x S, not another pass over all of P
        residual = (r_pi - (m @ v.unsqueeze(-1)).squeeze(-1)).abs().amax(-1)
    else:
        residual = (r_pi + g * _apply_p_pi(mdp, pi, v) - v).abs().amax(-1)
    return TensorDict({"value": v, "iterations": iters, "residual": residual}, batch_size=mdp.batch_shape)


def advantage(mdp: TabularMDP, policy: Tensor, value: Tensor | None = None) -> Tensor:
    """``A^pi(s,a) = Q^pi(s,a) - V^pi(s)``, from an exact evaluation unless ``value`` is given."""
    if value is None:
        value = policy_evaluation(mdp, policy)["value"]
    return q_values(mdp, value) - value.unsqueeze(-1)


def occupancy(
    mdp: TabularMDP, policy: Tensor, *, horizon: int | None = None, episodic: bool = False, per_step: bool = False
) -> Tensor:
    """The exact state-action visitation of ``policy`` from ``mdp.initial``: discounted or over a finite horizon.

    Args:
        policy: ``[*B, S, A]`` probabilities or ``[*B, S]`` actions (stationary), or ``[*B, T, S, A]``
            (time-indexed, as the finite-horizon :func:`~rlblocks.planning.soft_value_iteration` returns; implies
            ``horizon = T``).
        horizon: None with a stationary policy: the normalised discounted occupancy
            ``d(s,a) = (1-gamma) sum_t gamma^t Pr(s_t=s, a_t=a)`` (sums to one; gamma < 1), from
            ``(I - gamma P^pi^T) d_S = (1 - gamma) mu`` (dense LU, or BiCGSTAB on a sparse MDP) and
            ``d(s,a) = d_S(s) pi(a|s)``; it satisfies ``d_S = (1-gamma) mu + gamma P^pi^T d_S``. Otherwise the
            expected discounted counts ``N(s,a) = sum_{t<T} gamma^t Pr(s_t=s, a_t=a)`` of the forward pass
            (Ziebart et al. 2008, Algorithm 1, steps 4-6; summing to ``T`` when gamma = 1 and nothing terminates).
        episodic: ``mdp.terminal`` states end the episode and receive no visitation (the discounted occupancy then
            sums to ``1 - E[gamma^{T_end}]`` rather than 1, and the counts to the expected episode length); False:
            they are ordinary absorbing states.
        per_step: finite horizon only: return the undiscounted ``Pr(s_t=s, a_t=a)`` as ``[*B, T, S, A]``.

    Returns:
        ``[*B, S, A]`` (or ``[*B, T, S, A]`` with ``per_step``), in the MDP's dtype.
    """
    B, S, A = tuple(mdp.batch_shape), mdp.num_states, mdp.num_actions
    timed = policy.dim() == len(B) + 3
    live = (~mdp.terminal).to(mdp.dtype) if episodic and mdp.terminal is not None else None
    if horizon is None and not timed:
        if per_step:
            raise ValueError("per_step needs a finite horizon")
        check_discounted(mdp)
        pi = as_policy(mdp, policy)
        g = _gamma(mdp, 1)
        rhs = (1 - g) * mdp.initial
        if mdp.is_sparse:
            d_s, _, rel = bicgstab(lambda x: x - g * mdp.expected_prev(x.unsqueeze(-1) * pi), rhs)
            _warn_if_unsolved(rel, "occupancy")
        else:
            eye = torch.eye(mdp.num_states, dtype=mdp.dtype, device=mdp.device)
            m = eye - g.unsqueeze(-1) * mdp.policy_matrix(pi).transpose(-1, -2)
            d_s = dense_solve(m, rhs)
        d = d_s.unsqueeze(-1) * pi
        return d if live is None else d * live.unsqueeze(-1)
    policy = policy.to(device=mdp.device, dtype=mdp.dtype)
    if tuple(policy.shape[: len(B)]) != B or tuple(policy.shape[-2:]) != (S, A) or policy.dim() not in (
        len(B) + 2, len(B) + 3
    ):
        raise ValueError(f"policy must be [*B, S, A] = {mdp.shape} or [*B, T, S, A]; got {tuple(policy.shape)}")
    if timed and horizon is not None and policy.shape[-3] != horizon:
        raise ValueError(f"policy has {policy.shape[-3]} time steps but horizon={horizon}; pass one of them")
    T = policy.shape[-3] if timed else int(horizon)
    if T < 1:
        raise ValueError(f"horizon must be >= 1; got {T}")
    d = mdp.initial if live is None else mdp.initial * live
    steps = []
    for t in range(T):
        x = d.unsqueeze(-1) * (policy.select(len(B), t) if timed else policy)
        steps.append(x)
        if t + 1 < T:
            d = mdp.expected_prev(x) if live is None else mdp.expected_prev(x) * live
    per = torch.stack(steps, len(B))
    if per_step:
        return per
    disc = mdp.gamma.reshape(*B, 1).pow(torch.arange(T, dtype=mdp.dtype, device=mdp.device))
    return (per * disc.reshape(*B, T, 1, 1)).sum(len(B))


def performance_difference(mdp: TabularMDP, policy: Tensor, new_policy: Tensor) -> TensorDict:
    """Both sides of the performance difference lemma (Kakade & Langford 2002, Lemma 6.1).

    ``lhs = J(pi') - J(pi)`` from two exact evaluations; ``rhs = 1/(1-gamma) sum_{s,a} d^{pi'}(s,a) A^pi(s,a)``.
    Also returns ``return_old`` = J(pi) and ``return_new`` = J(pi'). All shaped ``[*B]``.
    """
    pi, pi_new = as_policy(mdp, policy), as_policy(mdp, new_policy)
    v_old = policy_evaluation(mdp, pi)["value"]
    v_new = policy_evaluation(mdp, pi_new)["value"]
    j_old, j_new = (mdp.initial * v_old).sum(-1), (mdp.initial * v_new).sum(-1)
    adv = advantage(mdp, pi, v_old)
    rhs = (occupancy(mdp, pi_new) * adv).sum((-1, -2)) / (1 - mdp.gamma)
    return TensorDict(
        {"lhs": j_new - j_old, "rhs": rhs, "return_old": j_old, "return_new": j_new},
        batch_size=mdp.batch_shape,
    )
