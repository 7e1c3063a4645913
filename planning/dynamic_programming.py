"""Value iteration and policy iteration on a (batch of) TabularMDP(s).

Value iteration (Bellman 1957): ``V_{k+1} = T V_k``, ``(T V)(s) = max_a r(s,a) + gamma sum_s' P(s'|s,a) V(s')``.
T is a gamma-contraction in the sup norm, so ``||V_{k+1} - V*|| <= gamma ||V_k - V*||`` and
``||V_{k+1} - V_k|| < tol`` implies ``||V_{k+1} - V*|| < gamma tol / (1 - gamma)``.
The span rule (Puterman 1994, sec. 6.6.3) stops on ``max(V_{k+1} - V_k) - min(V_{k+1} - V_k) < tol``;
it fires earlier and guarantees a near-optimal greedy policy, not a near-optimal value.

Policy iteration (Howard 1960): evaluate ``pi_k`` exactly (or iteratively), improve greedily, repeat until
the policy is stable. The policy improvement theorem gives ``V^{pi_{k+1}} >= V^{pi_k}`` elementwise and
termination after finitely many steps (at most ``A^S`` policies).
"""

from __future__ import annotations

import math
import warnings

import torch
from tensordict import NonTensorData, TensorDict
from torch import Tensor

from .evaluation import as_policy, bellman_optimality, check_discounted, greedy, policy_evaluation, q_values
from .tabular_mdp import TabularMDP

__all__ = ["value_iteration", "policy_iteration"]


def _warn_unconverged(what: str, done: Tensor, max_iters: int, hint: str) -> None:
    warnings.warn(
        f"{what} stopped at max_iters={max_iters} for {(~done).sum().item()} of {done.numel()} MDPs before "
        f"its stopping rule fired; {hint}",
        RuntimeWarning,
        stacklevel=3,
    )


def _mdp_name(mdp: TabularMDP, flat: int) -> str:
    return f"MDP {flat} (flat index into the batch {tuple(mdp.batch_shape)})" if mdp.batch_shape else "the MDP"


def _check_value_bound(mdp: TabularMDP, v: Tensor) -> None:
    """Raise before iterating when the values could overflow the dtype (or start non-finite): T is a
    gamma-contraction, so ``|V_k| <= max |v0| + max |R| / (1 - gamma)``, and ``V_{k+1} - V_k`` is at most twice that."""
    r_max, v_max = mdp.R.abs().amax((-1, -2)), v.abs().amax(-1)  # [*B]
    bound = v_max + r_max / (1 - mdp.gamma)
    r_hi, v_hi, b_hi = torch.stack((r_max.amax(), v_max.amax(), bound.amax())).tolist()
    if not math.isfinite(v_hi):
        raise ValueError("v0 has NaN or inf entries: value iteration must start from finite values")
    if not math.isfinite(r_hi):
        raise ValueError("mdp.R has NaN or inf entries (changed after the TabularMDP was built?): the rewards must be "
                         "finite")
    top = torch.finfo(mdp.dtype).max
    if not 2 * b_hi <= top:
        i = int(bound.reshape(-1).argmax())
        g, r = float(mdp.gamma.reshape(-1)[i]), float(r_max.reshape(-1)[i])
        raise ValueError(
            f"value iteration would overflow {mdp.dtype} for {_mdp_name(mdp, i)}: its rewards |R| <= {r:.4g} and "
            f"gamma = {g} let the values reach max |v0| + max |R| / (1 - gamma) = {b_hi:.4g}, beyond half the largest "
            f"{mdp.dtype} ({top:.4g}): rescale the rewards (the greedy policy does not change), lower gamma, or use "
            "float64")


def _divergence(mdp: TabularMDP, bad: Tensor, sweep: int) -> ValueError:
    """The error for values that became inf / NaN though the a-priori bound held (P or gamma changed after the
    TabularMDP was built): names the MDPs, their gamma and reward bound."""
    i = int(bad.reshape(-1).nonzero()[0, 0])
    g, r = float(mdp.gamma.reshape(-1)[i]), float(mdp.R.abs().amax((-1, -2)).reshape(-1)[i])
    n = int(bad.sum())
    return ValueError(
        f"value iteration diverged: the values of {n} of {bad.numel()} MDPs became inf/NaN by sweep {sweep} "
        f"(first: {_mdp_name(mdp, i)}, gamma = {g:.6g}, max |R| = {r:.4g}). With gamma < 1 and finite rewards this "
        "cannot happen unless mdp.P, mdp.R or mdp.gamma changed after the TabularMDP was built (rows of P summing to "
        "more than 1?): rebuild the TabularMDP, which checks them")


def value_iteration(
    mdp: TabularMDP,
    *,
    tol: float = 1e-8,
    max_iters: int = 100_000,
    stop: str = "sup",
    v0: Tensor | None = None,
) -> TensorDict:
    """Value iteration until the stopping statistic drops below ``tol`` (each batch element on its own).

    Args:
        mdp: the MDP(s); gamma must be < 1.
        tol: threshold on the stopping statistic. To match pymdptoolbox's ``epsilon``, pass
            ``tol = epsilon * (1 - gamma) / gamma`` with ``stop="span"``.
        max_iters: hard limit on sweeps; never overridden (a RuntimeWarning says when it stopped the run).
            Values that would overflow the dtype (``max |v0| + max |R| / (1 - gamma)``), or a non-finite ``v0``,
            raise a ValueError before the first sweep, naming the cause (gamma, the reward bound).
        stop: ``"sup"`` (``max_s |V_{k+1} - V_k|``) or ``"span"`` (``sp(V_{k+1} - V_k)``).
        v0: starting values ``[*B, S]`` (zeros by default).

    Returns:
        TensorDict with batch ``[*B]``: ``value [*B, S]`` (the last iterate), ``q [*B, S, A]`` = Q(value),
        ``policy [*B, S, A]`` (greedy one-hot), ``action [*B, S]``, ``iterations [*B]`` (sweeps),
        ``residual [*B]`` (the last stopping statistic), ``converged [*B]``, and ``stopped_by`` (non-tensor:
        the rule that fired, or ``"max_iters"``).
    """
    check_discounted(mdp)
    if stop not in ("sup", "span"):
        raise ValueError(f"stop must be 'sup' or 'span'; got {stop!r}")
    if max_iters < 1:
        raise ValueError(f"max_iters must be >= 1; got {max_iters}")
    v = torch.zeros(*mdp.batch_shape, mdp.num_states, dtype=mdp.dtype, device=mdp.device)
    if v0 is not None:
        v = v0.to(v).clone()
    _check_value_bound(mdp, v)
    iters = torch.zeros(mdp.batch_shape, dtype=torch.long, device=mdp.device)
    done = torch.zeros(mdp.batch_shape, dtype=torch.bool, device=mdp.device)
    residual = torch.full(mdp.batch_shape, float("inf"), dtype=mdp.dtype, device=mdp.device)
    all_live = True  # until some batch element stops, the masking below is the identity: skip it
    for sweep in range(max_iters):
        # from v0 = 0 the first sweep is T 0 = max_a r exactly (P 0 = 0): no pass over P
        diff = (mdp.R.amax(-1) if sweep == 0 and v0 is None else bellman_optimality(mdp, v)) - v
        if stop == "sup":
            stat = diff.abs().amax(-1)
        else:
            lo, hi = torch.aminmax(diff, dim=-1)
            stat = hi - lo
        if all_live:
            v, residual = v + diff, stat
            iters += 1
        else:
            live = ~done
            v = torch.where(live.unsqueeze(-1), v + diff, v)
            residual = torch.where(live, stat, residual)
            iters += live.long()
        done = done | (stat < tol)
        n_done = int(done.sum())
        if n_done == done.numel():
            break
        if sweep % 64 == 63 and not bool(torch.isfinite(stat).all()):  # an overflowed value never converges
            raise _divergence(mdp, ~torch.isfinite(stat), int(iters.amax()))
        all_live = n_done == 0
    if not torch.isfinite(residual).all():
        raise _divergence(mdp, ~torch.isfinite(residual), int(iters.amax()))
    if not done.all():
        _warn_unconverged("value_iteration", done, max_iters, "raise max_iters or tol")
    q = q_values(mdp, v)
    return TensorDict(
        {
            "value": v,
            "q": q,
            "policy": greedy(q),
            "action": q.argmax(-1),
            "iterations": iters,
            "residual": residual,
            "converged": done,
            "stopped_by": NonTensorData(stop if bool(done.all()) else "max_iters"),
        },
        batch_size=mdp.batch_shape,
    )


def _improve(q: Tensor, action: Tensor) -> Tensor:
    """Greedy improvement that keeps the current action when it is tied for best (prevents cycling
    between equally good policies, which would break finite termination in floating point).

    "Tied" is relative to each state's own scale, ``Q(s, a) >= max_a' Q(s, a') - eps max_a' |Q(s, a')|``
    (eps 1e-10 in float64, 1e-5 in float32): far above rounding noise, yet it lets states whose values are
    tiny (1e-50 deep in a slow-mixing maze) improve too. An MDP-wide absolute tolerance froze those states
    and took 98 improvement steps on a 1619-state maze where pymdptoolbox takes 2."""
    eps = (1e-10 if q.dtype == torch.float64 else 1e-5) * q.abs().amax(-1)
    best = q.amax(-1)
    current = q.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    return torch.where(current >= best - eps, action, q.argmax(-1))


def policy_iteration(
    mdp: TabularMDP,
    *,
    evaluation: str = "exact",
    policy0: Tensor | None = None,
    max_iters: int = 1_000,
    tol: float = 1e-10,
) -> TensorDict:
    """Howard's policy iteration, each batch element stopping when its greedy policy is stable.

    Args:
        evaluation: ``"exact"`` (linear solve) or ``"iterative"`` (Bellman updates to ``tol``, warm-started
            from the previous policy's values).
        policy0: the starting deterministic policy ``[*B, S]`` (or ``[*B, S, A]``, taken by argmax);
            by default greedy with respect to the immediate reward.
        max_iters: limit on improvement steps (never overridden; warns when it stops the run).

    Returns:
        TensorDict with batch ``[*B]``: ``value``, ``q``, ``policy`` (one-hot), ``action``, ``iterations``
        (improvement steps), ``residual`` (``max_s |T V - V|``), ``converged``, ``stopped_by`` and
        ``history [*B, K, S]``: the value of every evaluated policy (entries after an element stopped
        repeat its final value), which the policy improvement theorem makes non-decreasing in K.
    """
    check_discounted(mdp)
    if evaluation not in ("exact", "iterative"):
        raise ValueError(f"evaluation must be 'exact' or 'iterative'; got {evaluation!r}")
    if policy0 is None:
        action = mdp.R.argmax(-1)
    else:
        action = as_policy(mdp, policy0).argmax(-1)
    iters = torch.zeros(mdp.batch_shape, dtype=torch.long, device=mdp.device)
    done = torch.zeros(mdp.batch_shape, dtype=torch.bool, device=mdp.device)
    history, v, krylov = [], None, True
    for _ in range(max_iters):
        ev = policy_evaluation(mdp, action, method=evaluation, tol=tol, v0=v, krylov=krylov)
        v = ev["value"]
        # dense exact: 0 steps means the LU gave the value (BiCGSTAB failed or was not tried): no more attempts
        krylov = krylov and (mdp.is_sparse or evaluation != "exact" or bool((ev["iterations"] > 0).all()))
        history.append(v)
        q = q_values(mdp, v)
        new_action = _improve(q, action)
        stable = (new_action == action).all(-1)
        action = torch.where(done.unsqueeze(-1), action, new_action)
        iters += (~done & ~stable).long()
        done = done | stable
        if done.all():
            break
    if not done.all():
        _warn_unconverged("policy_iteration", done, max_iters, "raise max_iters")
        v = policy_evaluation(mdp, action, method=evaluation, tol=tol, v0=v, krylov=krylov)["value"]
        q = q_values(mdp, v)
    # otherwise q = Q(v) from the last improvement step (one pass over P fewer)
    return TensorDict(
        {
            "value": v,
            "q": q,
            "policy": torch.nn.functional.one_hot(action, mdp.num_actions).to(mdp.dtype),
            "action": action,
            "iterations": iters,
            "residual": (q.amax(-1) - v).abs().amax(-1),
            "converged": done,
            "stopped_by": NonTensorData("stable policy" if bool(done.all()) else "max_iters"),
            "history": torch.stack(history, dim=len(mdp.batch_shape)),
        },
        batch_size=mdp.batch_shape,
    )
