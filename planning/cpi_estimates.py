"""Monte Carlo advantage estimates for conservative policy iteration (:mod:`rlblocks.planning.cpi`).

Kakade & Langford (2002, "Approximately optimal approximate reinforcement learning", sec. 4) need, at each CPI step,
an estimate of the policy advantage ``AA = E_{s ~ d_pi} [ sum_a pi'(a|s) A^pi(s,a) ]`` from samples: states
``s_i ~ d_pi`` (the state after a geometric number of steps of ``pi`` from the restart distribution) and, at each,
an unbiased return per action over a geometric horizon. :func:`sample_advantage` draws them (a whole batch of
MDPs at once, common random numbers across the actions of a sample) and :func:`estimate_policy_advantage` averages
them into ``AA_hat`` with its standard error; ``AA_hat`` is unbiased for any ``pi'`` chosen independently of the
samples it averages.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torch import Tensor

from .evaluation import as_policy, check_discounted
from .tabular import TabularMDP

__all__ = ["sample_advantage", "estimate_policy_advantage"]


def _draw(cdf: Tensor, u: Tensor) -> Tensor:
    """Categorical draws by inversion: row ``i`` of ``cdf [M, K]`` with the uniform ``u[i]``."""
    return (cdf < u.unsqueeze(-1)).sum(-1).clamp_max(cdf.shape[-1] - 1)


def _uniform(n: int, gen: torch.Generator, like: Tensor) -> Tensor:
    return torch.rand(n, generator=gen, device=gen.device, dtype=like.dtype).to(like.device)


def _geometric(gamma: Tensor, gen: torch.Generator) -> Tensor:
    """``K`` with ``P(K >= k) = gamma^k`` (``floor(log U / log gamma)``, U in (0, 1]); 0 where gamma = 0."""
    u = 1 - _uniform(gamma.numel(), gen, gamma)
    return (u.log() / gamma.log()).floor().long()


def sample_advantage(
    mdp: TabularMDP, policy: Tensor, *, num_samples: int = 1000, restart: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """Monte Carlo advantages at ``num_samples`` states drawn from ``d_pi`` (from ``restart``, or mdp.initial).

    Per batch element: ``s_i ~ d_pi`` as the state after ``K ~ Geometric`` steps of ``pi``
    (``P(K = k) = (1 - gamma) gamma^k``); for every action a, ``G_i(a)`` = the undiscounted sum of the first
    ``T_i`` rewards of a rollout from ``(s_i, a)`` then ``pi``, ``P(T_i > t) = gamma^t``, so
    ``E[G_i(a) | s_i] = sum_t gamma^t E[r_t] = Q^pi(s_i, a)`` exactly, and ``A_i(a) = G_i(a) - sum_b pi(b|s_i)
    G_i(b)`` is unbiased for ``A^pi(s_i, a)``. The A rollouts of one sample share ``T_i`` and their uniforms
    (common random numbers: each is still exactly distributed, their differences vary far less). Walkers stop
    on entering a ``terminal`` state (absorbing with zero reward, checked). Dense P only. About
    ``(A + 1) / (1 - gamma)`` walker steps per sample.

    Returns a TensorDict (batch ``[*B]``): ``states [*B, n]``, ``advantage_samples [*B, n, A]``,
    ``advantage [*B, S, A]`` (per-state means; 0 at unvisited states) and ``visits [*B, S]``.
    """
    check_discounted(mdp)
    if mdp.is_sparse:
        raise ValueError("sample_advantage needs a dense P; build the MDP with sparse=False or use advantage='exact'")
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1; got {num_samples}")
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    pi = as_policy(mdp, policy)
    S, A, n = mdp.num_states, mdp.num_actions, num_samples
    nb = math.prod(mdp.batch_shape)
    start = mdp.initial if restart is None else restart.to(mdp.initial)
    if start.shape != mdp.initial.shape or (start < 0).any() or ((start.sum(-1) - 1).abs() > 1e-4).any():
        raise ValueError(f"restart must be a distribution over states shaped {tuple(mdp.initial.shape)}")
    P_cdf = mdp.P.reshape(nb * S * A, S).cumsum(-1)
    pi_cdf, R, gamma = pi.reshape(nb * S, A).cumsum(-1), mdp.R.reshape(-1), mdp.gamma.reshape(nb)
    term = torch.zeros(nb * S, dtype=torch.bool, device=mdp.device)
    if mdp.terminal is not None:
        term = mdp.terminal.reshape(nb * S)
        stays = mdp.P.reshape(nb, S, A, S).diagonal(dim1=1, dim2=3).transpose(1, 2).reshape(nb * S, A)[term]
        if (mdp.R.reshape(nb * S, A)[term] != 0).any() or ((stays - 1).abs() > 1e-6).any():
            raise ValueError("terminal states must be absorbing with zero reward for the rollouts to stop there")
    # 1. s_i ~ d_pi: the state after K ~ Geometric steps of pi; a terminal state would only repeat itself
    b = torch.arange(nb, device=mdp.device).repeat_interleave(n)
    K = _geometric(gamma[b], gen)
    states = _draw(start.reshape(nb, S).cumsum(-1)[b], _uniform(nb * n, gen, R))
    idx, t = torch.arange(nb * n, device=mdp.device), 0
    while True:
        idx = idx[(K[idx] > t) & ~term[b[idx] * S + states[idx]]]
        if not idx.numel():
            break
        a = _draw(pi_cdf[b[idx] * S + states[idx]], _uniform(idx.numel(), gen, R))
        states[idx] = _draw(P_cdf[(b[idx] * S + states[idx]) * A + a], _uniform(idx.numel(), gen, R))
        t += 1
    # 2. one return per (s_i, a); the A rollouts of sample i share its horizon and its uniforms
    own = torch.arange(nb * n, device=mdp.device).repeat_interleave(A)  # walker -> sample i
    wb, T = b[own], _geometric(gamma[b], gen)[own] + 1
    s, a = states[own], torch.arange(A, device=mdp.device).repeat(nb * n)
    G, idx, t = R.new_zeros(nb * n * A), torch.arange(nb * n * A, device=mdp.device), 0
    while idx.numel():
        row = (wb[idx] * S + s[idx]) * A + a[idx]
        G[idx] += R[row]
        s[idx] = _draw(P_cdf[row], _uniform(nb * n, gen, R)[own[idx]])
        t += 1
        idx = idx[(T[idx] > t) & ~term[wb[idx] * S + s[idx]]]
        a[idx] = _draw(pi_cdf[wb[idx] * S + s[idx]], _uniform(nb * n, gen, R)[own[idx]])
    G = G.reshape(nb, n, A)
    pi_at = pi.reshape(nb, S, A).gather(1, states.reshape(nb, n, 1).expand(nb, n, A))
    adv = G - (pi_at * G).sum(-1, keepdim=True)
    B = tuple(mdp.batch_shape)
    states, adv = states.reshape(*B, n), adv.reshape(*B, n, A)
    table, visits = _per_state(states, adv, S)
    return TensorDict(
        {"states": states, "advantage_samples": adv, "advantage": table, "visits": visits},
        batch_size=mdp.batch_shape,
    )


def _per_state(states: Tensor, adv: Tensor, num_states: int) -> tuple[Tensor, Tensor]:
    """Per-state means ``[*B, S, A]`` of the samples ``adv [*B, n, A]`` at ``states [*B, n]`` (0 if unvisited)."""
    onehot = torch.nn.functional.one_hot(states, num_states).to(adv)  # [*B, n, S]
    visits = onehot.sum(-2)
    return (onehot.transpose(-1, -2) @ adv) / visits.clamp_min(1).unsqueeze(-1), visits.long()


def _estimate(states: Tensor, adv: Tensor, new_policy: Tensor) -> tuple[Tensor, Tensor]:
    x = (new_policy.to(adv).gather(-2, states.unsqueeze(-1).expand(adv.shape)) * adv).sum(-1)
    n = x.shape[-1]
    se = x.std(-1) / math.sqrt(n) if n > 1 else torch.full_like(x[..., 0], float("inf"))
    return x.mean(-1), se


def estimate_policy_advantage(samples: TensorDict, new_policy: Tensor) -> tuple[Tensor, Tensor]:
    """``AA_hat = 1/n sum_i sum_a pi'(a|s_i) A_i(a)`` and its standard error, from :func:`sample_advantage`'s
    output; unbiased for the policy advantage of any ``pi'`` chosen independently of these samples."""
    if new_policy.shape != samples["advantage"].shape:
        raise ValueError(f"new_policy must be [*B, S, A] matching the samples; got {tuple(new_policy.shape)}")
    return _estimate(samples["states"], samples["advantage_samples"], new_policy)
