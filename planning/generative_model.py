"""Model-based RL with a generative model: sample N transitions per (s, a), fit P-hat and R-hat, plan on them.

The generative-model (simulator) setting of Kearns & Singh (1999, "Finite-sample convergence rates for Q-learning and
indirect algorithms") and Azar, Munos & Kappen (2013, "Minimax PAC bounds on the sample complexity of reinforcement
learning with a generative model", Machine Learning 91): the learner may query any ``(s, a)`` and observe
``s' ~ P(.|s, a)`` and ``r = r(s, a) + noise``. The certainty-equivalent ("indirect") learner draws N samples per pair,

    P-hat(s'|s, a) = #{i : s'_i = s'} / N,        R-hat(s, a) = (1/N) sum_i r_i,

and solves the empirical MDP, here with :func:`rlblocks.planning.value_iteration`, to get ``Q-hat = Q*_{P-hat}`` and
the greedy ``pi-hat(s) = argmax_a Q-hat(s, a)``. P-hat is unbiased (``E[P-hat] = P``, each row a multinomial / N,
variance ``P (1 - P) / N``) and its rows are distributions by construction.

Rates (``S`` states, ``A`` actions, discount gamma, probability ``1 - delta``):

* Azar et al. 2013, Theorem 1 (model-based Q-value iteration): ``||Q-hat - Q*||_inf <= eps`` (eps <= 1) once
  ``N >= c log(c S A / delta) / ((1 - gamma)^3 eps^2)``, i.e. the error falls like
  ``sqrt(log(S A / delta) / ((1 - gamma)^3 N))``, the ``N^{-1/2}`` rate; the ``S A N =
  O(S A log(S A / delta) / ((1 - gamma)^3 eps^2))`` samples in all match their lower bound (Theorem 3) up to
  constants. Kearns & Singh 1999 gave the first such bound for this indirect algorithm (``N^{-1/2}`` in the samples,
  a larger power of ``1 / (1 - gamma)``).
* Singh & Yee 1994 ("An upper bound on the loss from approximate optimal-value functions"): for any Q, the greedy
  policy satisfies ``V* - V^{pi_Q} <= 2 ||Q - Q*||_inf / (1 - gamma)`` elementwise, so the sub-optimality
  ``J* - J^{pi-hat} = mu^T (V* - V^{pi-hat})`` inherits the rate; with a gap between the best and second-best
  actions it is exactly 0 once ``||Q-hat - Q*||`` is below half the gap (a finite N suffices).

:func:`generative_model_curve` measures both quantities against N (independent draws per N, a batch of repeats).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict
from torch import Tensor

from .dynamic_programming import value_iteration
from .evaluation import policy_evaluation, q_values
from .tabular_mdp import TabularMDP

__all__ = [
    "sample_transitions",
    "empirical_mdp",
    "plan_with_generative_model",
    "generative_model_curve",
    "loglog_slope",
]


def _dense(mdp: TabularMDP) -> Tensor:
    return mdp.P.to_dense() if mdp.is_sparse else mdp.P


def _repeat(mdp: TabularMDP, repeats: int) -> TabularMDP:
    """``repeats`` copies of ``mdp`` stacked as a new leading batch dim (independent samples per copy)."""
    P = _dense(mdp)
    rep = (repeats, *mdp.batch_shape)
    return TabularMDP(
        P.expand(*rep, *P.shape[-3:]), mdp.R.expand(*rep, *mdp.R.shape[-2:]), mdp.gamma.expand(rep),
        mdp.initial.expand(*rep, mdp.num_states),
        terminal=None if mdp.terminal is None else mdp.terminal.expand(*rep, mdp.num_states), meta=mdp.meta,
    )


def sample_transitions(
    mdp: TabularMDP, num_samples: int, *, generator: torch.Generator | None = None, reward_noise: float = 0.0
) -> TensorDict:
    """Query the generative model ``num_samples`` times at every ``(s, a)`` of every MDP of the batch.

    Args:
        mdp: the true MDP(s) (a sparse P is densified).
        num_samples: N, the samples per state-action pair.
        generator: a ``torch.Generator`` on the MDP's device, for reproducible draws.
        reward_noise: standard deviation of the Gaussian noise added to ``r(s, a)`` (0: deterministic rewards).

    Returns:
        TensorDict with batch ``[*B, S, A]``: ``next_state [*B, S, A, N]`` (int64) and ``reward [*B, S, A, N]``.
    """
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1; got {num_samples}")
    if reward_noise < 0:
        raise ValueError(f"reward_noise is a standard deviation, >= 0; got {reward_noise}")
    P = _dense(mdp)
    S = mdp.num_states
    rows = P.reshape(-1, S).to(torch.float64 if P.dtype == torch.float64 else torch.float32)
    nxt = torch.multinomial(rows, num_samples, replacement=True, generator=generator).reshape(*mdp.shape, num_samples)
    reward = mdp.R.unsqueeze(-1).expand(*mdp.shape, num_samples)
    if reward_noise > 0:
        noise = torch.randn(reward.shape, generator=generator, dtype=mdp.dtype, device=mdp.device)
        reward = reward + reward_noise * noise
    return TensorDict({"next_state": nxt, "reward": reward.clone()}, batch_size=mdp.shape)


def empirical_mdp(
    samples: TensorDict,
    *,
    num_states: int,
    gamma: float | Tensor,
    initial: Tensor | None = None,
    terminal: Tensor | None = None,
) -> TabularMDP:
    """The certainty-equivalent model ``P-hat = counts / N``, ``R-hat = mean reward`` from :func:`sample_transitions`.

    ``samples`` has batch ``[*B, S, A]`` with ``next_state [*B, S, A, N]`` and ``reward [*B, S, A, N]``; gamma, the
    start distribution and the terminal mask are known in the generative-model setting and passed through.
    """
    nxt, reward = samples["next_state"], samples["reward"]
    if nxt.shape[-3] != num_states:
        raise ValueError(f"samples hold {nxt.shape[-3]} states at dim -3 of next_state; num_states={num_states}")
    if nxt.dtype.is_floating_point:
        raise TypeError(f"next_state must hold integer state indices; got {nxt.dtype}")
    N = nxt.shape[-1]
    dtype = reward.dtype if reward.dtype.is_floating_point else torch.float32
    counts = torch.zeros(*nxt.shape[:-1], num_states, dtype=dtype, device=nxt.device)
    counts.scatter_add_(-1, nxt, torch.ones_like(nxt, dtype=dtype))
    return TabularMDP(counts / N, reward.to(dtype).mean(-1), gamma, initial, terminal=terminal,
                      meta={"num_samples": N})


def plan_with_generative_model(
    mdp: TabularMDP,
    num_samples: int,
    *,
    generator: torch.Generator | None = None,
    reward_noise: float = 0.0,
    **vi_kwargs,
) -> tuple[TabularMDP, TensorDict]:
    """Sample N transitions per (s, a), fit the empirical MDP and solve it by value iteration.

    Returns ``(mdp_hat, solution)``: the estimated :class:`TabularMDP` (same gamma, start distribution and terminal
    mask as ``mdp``) and :func:`rlblocks.planning.value_iteration`'s TensorDict on it (``q`` = Q-hat, ``value``,
    ``policy`` / ``action``: the greedy pi-hat, ...). ``vi_kwargs`` go to value iteration (``tol``, ``max_iters``).
    """
    samples = sample_transitions(mdp, num_samples, generator=generator, reward_noise=reward_noise)
    mdp_hat = empirical_mdp(samples, num_states=mdp.num_states, gamma=mdp.gamma, initial=mdp.initial,
                            terminal=mdp.terminal)
    return mdp_hat, value_iteration(mdp_hat, **vi_kwargs)


def generative_model_curve(
    mdp: TabularMDP,
    num_samples: Sequence[int],
    *,
    repeats: int = 8,
    generator: torch.Generator | None = None,
    reward_noise: float = 0.0,
    tol: float = 1e-10,
) -> TensorDict:
    """The error of Q-hat and the sub-optimality of pi-hat against N, over ``repeats`` independent runs.

    For each N in ``num_samples`` (a fresh draw each), with ``Q*, V*, J* = mu^T V*`` from value iteration on the
    true MDP and ``pi-hat`` greedy in Q-hat (planned on the estimated model, evaluated exactly on the true one):

    * ``q_error = ||Q-hat - Q*||_inf``, expected ``O(sqrt(log(SA) / ((1 - gamma)^3 N)))`` (Azar et al. 2013);
    * ``suboptimality = J* - J^{pi-hat}`` (start distribution mu) and ``suboptimality_sup = ||V* - V^{pi-hat}||_inf``,
      which is at most ``bound = 2 q_error / (1 - gamma)`` (Singh & Yee 1994);
    * ``optimal``: whether pi-hat's value equals V* everywhere (to ``1e-6`` relative to ``max |V*|``).

    Returns:
        TensorDict with batch ``[K]`` (K = len(num_samples)): ``num_samples [K]`` and ``q_error``, ``suboptimality``,
        ``suboptimality_sup``, ``bound``, ``optimal``, each ``[K, repeats, *B]``. Fit the rate with
        :func:`loglog_slope` (about -1/2).
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1; got {repeats}")
    v_star = policy_evaluation(mdp, value_iteration(mdp, tol=tol)["action"])["value"]  # exact V* (no VI tolerance)
    big = _repeat(mdp, repeats)
    q_star = q_values(mdp, v_star).expand(big.shape)
    v_star = v_star.expand(*big.batch_shape, mdp.num_states)
    j_star = (big.initial * v_star).sum(-1)
    rows = {k: [] for k in ("q_error", "suboptimality", "suboptimality_sup", "bound", "optimal")}
    scale = v_star.abs().amax().clamp_min(1.0)
    for n in num_samples:
        _, sol = plan_with_generative_model(big, int(n), generator=generator, reward_noise=reward_noise, tol=tol)
        v_pi = policy_evaluation(big, sol["action"])["value"]
        q_err = (sol["q"] - q_star).abs().amax((-1, -2))
        gap = v_star - v_pi
        rows["q_error"].append(q_err)
        rows["suboptimality"].append(j_star - (big.initial * v_pi).sum(-1))
        rows["suboptimality_sup"].append(gap.abs().amax(-1))
        rows["bound"].append(2 * q_err / (1 - big.gamma))
        rows["optimal"].append(gap.abs().amax(-1) <= 1e-6 * scale)
    out = {k: torch.stack(v) for k, v in rows.items()}
    out["num_samples"] = torch.as_tensor(list(num_samples), dtype=torch.long, device=mdp.device)
    return TensorDict(out, batch_size=[len(num_samples)])


def loglog_slope(x: Sequence[float] | Tensor, y: Sequence[float] | Tensor) -> float:
    """Least-squares slope of ``log y`` on ``log x`` (the exponent of a power law ``y ~ x^slope``)."""
    lx = torch.log(torch.as_tensor(x, dtype=torch.float64))
    ly = torch.log(torch.as_tensor(y, dtype=torch.float64))
    if lx.numel() < 2 or lx.shape != ly.shape:
        raise ValueError(f"loglog_slope needs two equal-length sequences of >= 2 points; "
                         f"got {lx.numel()} and {ly.numel()}")
    lx, ly = lx - lx.mean(), ly - ly.mean()
    slope = float((lx * ly).sum() / (lx * lx).sum())
    return slope if math.isfinite(slope) else float("nan")
