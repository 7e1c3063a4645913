"""Soft (maximum-entropy) value iteration on a TabularMDP: the backward pass of MaxEnt IRL.

With temperature ``tau > 0`` the soft Bellman optimality operator is (Ziebart 2010, eqs. 9.1-9.3; Haarnoja et
al. 2017; Geist, Scherrer & Pietquin 2019, "A theory of regularized MDPs")

    Q(s,a) = r(s,a) + gamma sum_s' P(s'|s,a) V(s'),    V(s) = tau log sum_a exp(Q(s,a) / tau),
    pi(a|s) = exp((Q(s,a) - V(s)) / tau)  (a softmax).

It is a gamma-contraction in the sup norm, and its fixed point is the optimal value of the entropy-regularised
objective ``E sum_t gamma^t [r(s_t,a_t) + tau H(pi(.|s_t))]``, attained by ``pi``; as ``tau -> 0``,
``V* <= V_tau <= V* + tau log(A) / (1 - gamma)``. Ziebart's "causal" backup above takes the expectation of
``V(s')``; the 2008 MaxEnt paper's Algorithm 1 instead backs up ``log E exp V(s')`` (the same on deterministic
dynamics, risk-seeking on stochastic ones). Only the causal form is implemented.

* Discounted (``horizon=None``, gamma < 1): ``method="value"`` iterates the operator until
  ``max_s |V_{k+1} - V_k| < tol``; ``method="policy"`` is soft policy iteration (evaluate ``pi_k`` exactly on
  ``r + tau H(pi_k)``, then ``pi_{k+1} = softmax(Q / tau)``), Newton's method on the soft Bellman equation:
  a handful of linear solves instead of ``log(tol) / log(gamma)`` sweeps.
* Finite horizon ``T`` (gamma may be 1): backward induction from ``V_T = 0`` gives time-indexed ``pi_t``.

Episodes: when ``episodic`` and the MDP marks ``terminal`` states, reaching one ends the episode: ``V = 0``
there (no entropy accrues after the end), rewards at terminal states are ignored, and terminal states get no
visitation. With ``episodic=False`` they are ordinary absorbing states.

The visitation of the soft policy (the forward pass of Ziebart et al. 2008, Algorithm 1: ``D_0 = mu``,
``D_{t+1}(s') = sum_{s,a} D_t(s) pi_t(a|s) P(s'|s,a)``, counts ``N(s,a) = sum_{t<T} gamma^t D_t(s) pi_t(a|s)``; or
the discounted ``d(s,a) = (1-gamma) sum_t gamma^t Pr(s_t=s, a_t=a)``) is :func:`rlblocks.planning.occupancy`, with
the same ``episodic`` flag.
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict
from torch import Tensor

from .evaluation import check_discounted
from .linalg import bicgstab
from .tabular_mdp import TabularMDP

__all__ = ["soft_bellman_optimality", "soft_value_iteration"]


def _temperature(mdp: TabularMDP, temperature: float | Tensor) -> Tensor:
    tau = torch.as_tensor(temperature, dtype=mdp.dtype, device=mdp.device)
    if tau.dim() == 0:
        tau = tau.expand(mdp.batch_shape)
    if tau.shape != mdp.batch_shape:
        raise ValueError(
            f"temperature must be a float or shaped [*B] = {tuple(mdp.batch_shape)}; got {tuple(tau.shape)}"
        )
    if not bool((tau > 0).all()):
        raise ValueError("temperature must be > 0; for tau -> 0 use rlblocks.planning.value_iteration (hard max)")
    return tau


def _reward(mdp: TabularMDP, reward: Tensor | None) -> Tensor:
    if reward is None:
        return mdp.R
    try:
        return reward.to(device=mdp.device, dtype=mdp.dtype).expand(mdp.shape)
    except RuntimeError:
        raise ValueError(f"reward must broadcast to [*B, S, A] = {mdp.shape}; got {tuple(reward.shape)}") from None


def _live(mdp: TabularMDP, episodic: bool) -> Tensor | None:
    """``[*B, S]`` float mask of the states where the episode goes on (None: all of them)."""
    if not episodic or mdp.terminal is None:
        return None
    return (~mdp.terminal).to(mdp.dtype)


def _mask(x: Tensor, live: Tensor | None, extra: int) -> Tensor:
    return x if live is None else x * live.reshape(*live.shape, *([1] * extra))


def _bshape(x: Tensor, mdp: TabularMDP, extra: int) -> Tensor:
    return x.reshape(*mdp.batch_shape, *([1] * extra))


def _backup(mdp, r, v, tau, gamma, live):
    """``(Q, V_new, log pi)`` for one soft Bellman backup of ``v`` (``tau``, ``gamma`` shaped ``[*B, 1, 1]``)."""
    q = _mask(r + gamma * mdp.expected_next(v), live, 1)
    lse = tau.squeeze(-1) * torch.logsumexp(q / tau, dim=-1)
    return q, _mask(lse, live, 0), torch.log_softmax(q / tau, dim=-1)


def soft_bellman_optimality(
    mdp: TabularMDP, v: Tensor, *, temperature: float | Tensor = 1.0, reward: Tensor | None = None,
    episodic: bool = True,
) -> Tensor:
    """``(T_tau v)(s) = tau log sum_a exp([r(s,a) + gamma (P v)(s,a)] / tau)`` (0 at terminal states when
    ``episodic``), shaped ``[*B, S]``; ``reward`` (broadcast to ``[*B, S, A]``) replaces ``mdp.R``."""
    tau = _bshape(_temperature(mdp, temperature), mdp, 2)
    return _backup(mdp, _reward(mdp, reward), v, tau, _bshape(mdp.gamma, mdp, 2), _live(mdp, episodic))[1]


def _soft_evaluate(mdp, r, logp, tau, gamma, live, v0):
    """Solve ``V = M [r_pi + tau H(pi) + gamma P^pi V]`` for the softmax policy ``exp(logp)``."""
    pi = logp.exp()
    rhs = _mask((pi * (r - tau * logp)).sum(-1), live, 0)
    g = gamma.squeeze(-1)
    if mdp.is_sparse:
        return bicgstab(lambda x: x - g * _mask((pi * mdp.expected_next(x)).sum(-1), live, 0), rhs, x0=v0)[0]
    eye = torch.eye(mdp.num_states, dtype=mdp.dtype, device=mdp.device)
    return torch.linalg.solve(eye - g.unsqueeze(-1) * _mask(mdp.policy_matrix(pi), live, 1), rhs)


def soft_value_iteration(
    mdp: TabularMDP,
    *,
    temperature: float | Tensor = 1.0,
    horizon: int | None = None,
    reward: Tensor | None = None,
    episodic: bool = True,
    method: str = "value",
    tol: float = 1e-8,
    max_iters: int = 100_000,
    v0: Tensor | None = None,
) -> TensorDict:
    """Soft-optimal values and the softmax policy, discounted (``horizon=None``) or over ``horizon`` steps.

    Args:
        mdp: the MDP(s), batched ``[*B]``, dense or sparse P.
        temperature: ``tau > 0``, a float or ``[*B]``.
        horizon: None for the discounted problem (gamma < 1), else the number of decisions ``T >= 1``.
        reward: ``r(s,a)`` replacing ``mdp.R`` (anything broadcasting to ``[*B, S, A]``, e.g. ``[*B, S, 1]`` for a
            state reward); differentiable: autograd flows through every backup (and linear solve).
        episodic: treat ``mdp.terminal`` states as the end of the episode (see the module docstring).
        method: discounted only: ``"value"`` (sweeps to ``tol``) or ``"policy"`` (soft policy iteration to ``tol``).
        tol: stop when ``max_s |T_tau V - V| < tol`` (each batch element on its own); ``max_iters`` caps the
            sweeps / evaluations with a RuntimeWarning.
        v0: discounted: starting values ``[*B, S]`` (zeros; warm starts speed up IRL's inner loop);
            finite horizon: the terminal value ``V_T`` (zeros).

    Returns:
        TensorDict (batch ``[*B]``). Discounted: ``value [*B, S]``, ``q [*B, S, A]``, ``policy [*B, S, A]``,
        ``log_policy``, ``iterations [*B]``, ``residual [*B]`` and ``converged [*B]``. Finite horizon: ``value
        [*B, T, S]`` (``V_0 .. V_{T-1}``), ``q``, ``policy`` and ``log_policy`` ``[*B, T, S, A]`` indexed by
        time, ``iterations`` (= T).
    """
    tau = _bshape(_temperature(mdp, temperature), mdp, 2)
    gamma, r, live = _bshape(mdp.gamma, mdp, 2), _reward(mdp, reward), _live(mdp, episodic)
    zeros = torch.zeros(*mdp.batch_shape, mdp.num_states, dtype=mdp.dtype, device=mdp.device)
    v = zeros if v0 is None else v0.to(zeros)
    if horizon is not None:
        if int(horizon) < 1:
            raise ValueError(f"horizon must be a positive number of steps (or None for discounted); got {horizon}")
        qs, vs, lps = [], [], []
        for _ in range(int(horizon)):
            q, v, logp = _backup(mdp, r, v, tau, gamma, live)
            qs.append(q), vs.append(v), lps.append(logp)
        d = len(mdp.batch_shape)
        q, logp = torch.stack(qs[::-1], d), torch.stack(lps[::-1], d)
        return TensorDict(
            {"value": torch.stack(vs[::-1], d), "q": q, "policy": logp.exp(), "log_policy": logp,
             "iterations": torch.full(mdp.batch_shape, int(horizon), device=mdp.device)},
            batch_size=mdp.batch_shape,
        )
    check_discounted(mdp)
    if method not in ("value", "policy"):
        raise ValueError(f"method must be 'value' or 'policy'; got {method!r}")
    iters = torch.zeros(mdp.batch_shape, dtype=torch.long, device=mdp.device)
    done = torch.zeros(mdp.batch_shape, dtype=torch.bool, device=mdp.device)
    residual = torch.full(mdp.batch_shape, float("inf"), dtype=mdp.dtype, device=mdp.device)
    q, v_new, logp = _backup(mdp, r, v, tau, gamma, live)
    for _ in range(max_iters):
        if method == "policy":
            v_new = _soft_evaluate(mdp, r, logp, tau, gamma, live, v)
        stat = (v_new - v).abs().amax(-1)
        live_b = ~done
        v = torch.where(live_b.unsqueeze(-1), v_new, v)
        residual = torch.where(live_b, stat, residual)
        iters = iters + live_b.long()
        done = done | (stat < tol)
        q, v_new, logp = _backup(mdp, r, v, tau, gamma, live)
        if bool(done.all()):
            break
    else:
        warnings.warn(
            f"soft_value_iteration stopped at max_iters={max_iters} for {(~done).sum().item()} of {done.numel()} "
            f"MDPs before max |T V - V| < tol={tol}; raise max_iters or tol, or use method='policy'",
            RuntimeWarning,
            stacklevel=2,
        )
    return TensorDict(
        {"value": v, "q": q, "policy": logp.exp(), "log_policy": logp, "iterations": iters,
         "residual": (v_new - v).abs().amax(-1), "converged": done},
        batch_size=mdp.batch_shape,
    )
