"""Conservative policy iteration (Kakade & Langford 2002, "Approximately optimal approximate reinforcement
learning", ICML) on a (batch of) TabularMDP(s), with exact, noisy or Monte Carlo advantage estimates.

Notation (unnormalised values, as in :mod:`rlblocks.planning.evaluation`): ``J_nu(pi) = nu^T V^pi`` for the
restart distribution ``nu`` (``mdp.initial`` unless given), ``d_pi`` the normalised discounted state occupancy
from ``nu``, and for a candidate ``pi'`` the *policy advantage* and its sup-norm

    AA = E_{s ~ d_pi} [ sum_a pi'(a|s) A^pi(s,a) ],        eps = max_s | sum_a pi'(a|s) A^pi(s,a) |.

CPI moves to the mixture ``pi_new = (1 - alpha) pi + alpha pi'`` (the paper's eq. 4.1). Theorem 4.1 there
(stated with values normalised by ``1 - gamma``; every term scales by the same factor, so it holds verbatim
in unnormalised units) guarantees, for every ``alpha`` in [0, 1],

    J(pi_new) - J(pi) >= alpha / (1 - gamma) * ( AA - 2 alpha gamma eps / (1 - gamma (1 - alpha)) ).   (LB)

Proof sketch: ``E_{a~pi_new} A^pi(s,.) = alpha sum_a pi'(a|s) A^pi(s,a)``; until the first time the mixture
picked ``pi'`` (probability ``1 - (1 - alpha)^t`` by time t) the state follows ``pi``, so each term of the
performance difference lemma loses at most ``2 eps (1 - (1-alpha)^t)``; summing the geometric series gives (LB).

Step sizes (``step_size=``), with ``R`` the reward span ``max r - min r`` (rewards shifted to [0, R], the
paper's assumption; shifting changes no advantage), so that ``|A^pi| <= R / (1 - gamma)``:

* ``"corollary"`` -- Corollary 4.2 in unnormalised units: ``alpha = (1 - gamma)^2 AA / (4 R)``, which with
  ``eps <= R / (1 - gamma)`` guarantees ``J(pi_new) - J(pi) >= (1 - gamma) AA^2 / (8 R)``.
* ``"theorem"`` (default) -- the maximiser of (LB) itself. Setting d(LB)/d(alpha) = 0 with
  ``u = 1 - gamma + gamma alpha`` gives ``u^2 (1 - AA / (2 eps)) = (1 - gamma)^2``, i.e.
  ``alpha* = (1 - gamma) / gamma * (1 / sqrt(1 - x) - 1)``, ``x = AA / (2 eps)`` (<= 1/2 since AA <= eps),
  clipped to [0, 1] (``alpha* = 1`` when gamma = 0). For small x it is the corollary's step / gamma with the
  a-priori ``eps = R/(1-gamma)``, and it gives ``(LB) > 0`` whenever ``AA > 0``.
* ``"greedy"`` -- ``alpha = 1``: (approximate) policy iteration, for comparison; a float: a fixed alpha.

Advantage estimates (``advantage=``); ``pi'`` is always greedy w.r.t. the estimate ``A_hat``:

* ``"exact"``: ``A_hat = A^pi``; CPI stops when ``AA <= tol``.
* ``"noisy"``: ``A_hat = A^pi + noise * xi``, ``xi ~ N(0, 1)`` i.i.d. per (s, a) -- an approximate greedy policy
  chooser; the policy advantage and eps of the chosen ``pi'`` are then computed exactly (the paper's setting:
  an approximate chooser, accurate estimates of AA). The theorem/corollary steps then never lower J; alpha = 1 can.
* ``"sampled"``: Monte Carlo (:func:`sample_advantage` and :func:`estimate_policy_advantage`) from the
  restart distribution: states ``s_i ~ d_pi`` and, at each, one rollout per action summing rewards over a
  geometric horizon (unbiased for ``Q^pi(s_i, a)``).
  Each step draws ``2 num_samples`` states: ``pi'`` is greedy on the states of the first half (``pi`` elsewhere),
  the independent second half estimates its AA without bias. As in the paper's CPI algorithm (sec. 4) it
  stops when ``AA_hat <= 2 tol / 3`` and steps with ``AA_hat - tol / 3`` in place of AA: valid while
  ``|AA_hat - AA| <= tol / 3``, which ``num_samples`` must afford (``advantage_stderr`` shows whether it does).
  In "theorem" mode eps is the plug-in ``max_s |sum_a pi'(a|s) A_hat(s,a)|``, a heuristic; "corollary" needs none.

Every iteration records the *exact* AA, eps and (LB) of the step taken, and the exact improvement, so (LB) can
be checked for any estimator. When the greedy ``pi'`` has ``AA <= tol``, the performance difference lemma gives
``J_nu* - J_nu <= ||d_{pi*} / d_pi||_inf tol / (1 - gamma) <= S tol / (1 - gamma)^2`` for a uniform ``nu``.
"""

from __future__ import annotations

import math
import warnings

import torch
from tensordict import NonTensorData, TensorDict
from torch import Tensor

from .evaluation import advantage as advantage_of
from .evaluation import as_policy, check_discounted, greedy, occupancy, policy_evaluation
from .tabular_mdp import TabularMDP

__all__ = [
    "cpi_lower_bound",
    "cpi_step_size",
    "mixture",
    "sample_advantage",
    "estimate_policy_advantage",
    "conservative_policy_iteration",
    "compare_with_greedy",
]


def cpi_lower_bound(alpha: Tensor, policy_advantage: Tensor, eps: Tensor, gamma: Tensor) -> Tensor:
    """Theorem 4.1's ``alpha / (1-gamma) * (AA - 2 alpha gamma eps / (1 - gamma (1-alpha)))`` (shapes broadcast)."""
    return alpha / (1 - gamma) * (policy_advantage - 2 * alpha * gamma * eps / (1 - gamma * (1 - alpha)))


def _check_rule(rule: str | float) -> None:
    if not (rule in ("theorem", "corollary", "greedy") or (isinstance(rule, float) and 0 < rule <= 1)):
        raise ValueError(f"step_size must be 'theorem', 'corollary', 'greedy' or a float in (0, 1]; got {rule!r}")


def cpi_step_size(
    policy_advantage: Tensor, gamma: Tensor, *, eps: Tensor | None = None, reward_span: Tensor | None = None,
    rule: str | float = "theorem",
) -> Tensor:
    """The mixing coefficient alpha in [0, 1] (see the module docstring); 0 where ``policy_advantage <= 0``.

    ``rule="theorem"`` needs ``eps``, ``"corollary"`` needs ``reward_span``; ``"greedy"`` is 1; a float is fixed.
    """
    _check_rule(rule)
    aa = policy_advantage.clamp_min(0)
    if rule == "theorem":
        if eps is None:
            raise ValueError("rule='theorem' needs eps = max_s |E_{a~pi'} A^pi(s,a)|")
        x = torch.where(eps > 0, aa / (2 * eps.clamp_min(torch.finfo(aa.dtype).tiny)), 0.0).clamp(0, 0.5)
        root = (1 - x).sqrt()
        alpha = (1 - gamma) * x / (gamma.clamp_min(torch.finfo(aa.dtype).tiny) * root * (1 + root))
        alpha = torch.where(gamma > 0, alpha, torch.where(aa > 0, 1.0, 0.0))
    elif rule == "corollary":
        if reward_span is None:
            raise ValueError("rule='corollary' needs reward_span = max r - min r")
        alpha = (1 - gamma) ** 2 * aa / (4 * reward_span.clamp_min(torch.finfo(aa.dtype).tiny))
    elif rule == "greedy":
        alpha = torch.where(aa > 0, 1.0, 0.0).to(aa)
    else:
        alpha = torch.where(aa > 0, rule, 0.0).to(aa)
    return alpha.clamp(0, 1)


def mixture(policy: Tensor, new_policy: Tensor, alpha: Tensor) -> Tensor:
    """``(1 - alpha) pi + alpha pi'`` per batch element (``alpha [*B]`` in [0, 1]), the paper's eq. 4.1."""
    if policy.shape != new_policy.shape:
        raise ValueError(f"policies must share a shape; got {tuple(policy.shape)} and {tuple(new_policy.shape)}")
    if alpha.shape != policy.shape[:-2]:
        raise ValueError(f"alpha must be shaped [*B] = {tuple(policy.shape[:-2])}; got {tuple(alpha.shape)}")
    if ((alpha < 0) | (alpha > 1) | ~torch.isfinite(alpha)).any():
        raise ValueError("alpha must lie in [0, 1]")
    a = alpha[..., None, None].to(policy)
    return (1 - a) * policy + a * new_policy


# ---------------------------------------------------------------- Monte Carlo advantage estimates (sec. 4)
# States s_i ~ d_pi (after a geometric number of steps of pi from the restart distribution) and, at each, an
# unbiased return per action over a geometric horizon; AA_hat averages them, unbiased for any pi' chosen
# independently of the samples it averages.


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


# ---------------------------------------------------------------- the CPI loop


def conservative_policy_iteration(
    mdp: TabularMDP,
    *,
    policy0: Tensor | None = None,
    advantage: str = "exact",
    step_size: str | float = "theorem",
    tol: float = 1e-4,
    max_iters: int = 1000,
    num_samples: int = 1000,
    noise: float = 0.1,
    restart: Tensor | None = None,
    generator: torch.Generator | None = None,
    warn: bool = True,
) -> TensorDict:
    """CPI (see the module docstring) from ``policy0`` (uniform by default), each batch element stopping when
    its estimated policy advantage falls to the threshold (``tol``, or ``2 tol / 3`` when sampled).

    Args:
        advantage: ``"exact"``, ``"noisy"`` (std ``noise``) or ``"sampled"`` (``2 num_samples`` sampled states
            per step, half to choose ``pi'``, half to estimate AA); ``generator`` (default: seeded 0) drives both.
        step_size: ``"theorem"``, ``"corollary"``, ``"greedy"`` or a float in (0, 1].
        restart: the restart distribution ``nu`` CPI optimises (default ``mdp.initial``).
        max_iters: limit on improvement steps (never overridden; warns when it stops the run, unless ``warn``
            is False).

    Returns:
        TensorDict (batch ``[*B]``): ``policy [*B, S, A]``, ``value [*B, S]``, ``J [*B, K+1]`` (``mdp.initial``
        ^T V of every iterate) and ``objective [*B, K+1]`` (the same under ``nu``); per step ``[*B, K]``:
        ``alpha``, ``advantage_estimate`` (AA_hat used) and ``advantage_stderr`` (its standard error when
        sampled, else 0), ``policy_advantage`` and ``eps`` (exact, of the chosen pi'), ``lower_bound`` ((LB) at
        them) and ``improvement`` (exact change of the objective);
        ``iterations``, ``converged`` and ``stopped_by``. Entries after an element stopped have alpha = 0.
    """
    check_discounted(mdp)
    if advantage not in ("exact", "noisy", "sampled"):
        raise ValueError(f"advantage must be 'exact', 'noisy' or 'sampled'; got {advantage!r}")
    _check_rule(step_size)
    if not tol > 0 or max_iters < 1 or noise < 0:
        raise ValueError(f"need tol > 0, max_iters >= 1 and noise >= 0; got {tol}, {max_iters}, {noise}")
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    work = mdp
    if restart is not None:
        if restart.shape != mdp.initial.shape:
            raise ValueError(f"restart must be shaped {tuple(mdp.initial.shape)}; got {tuple(restart.shape)}")
        work = TabularMDP(mdp.P, mdp.R, mdp.gamma, restart.to(mdp.initial), terminal=mdp.terminal, meta=mdp.meta)
    if policy0 is None:
        pi = torch.full(mdp.shape, 1.0 / mdp.num_actions, dtype=mdp.dtype, device=mdp.device)
    else:
        pi = as_policy(mdp, policy0)
    gamma = mdp.gamma
    span = (mdp.R.flatten(-2).amax(-1) - mdp.R.flatten(-2).amin(-1)).clamp_min(1e-12)
    sampled = advantage == "sampled"
    threshold = 2 * tol / 3 if sampled else tol
    done = torch.zeros(mdp.batch_shape, dtype=torch.bool, device=mdp.device)
    iters = torch.zeros(mdp.batch_shape, dtype=torch.long, device=mdp.device)
    keys = ("alpha", "advantage_estimate", "advantage_stderr", "policy_advantage", "eps", "lower_bound")
    rec: dict[str, list[Tensor]] = {k: [] for k in ("J", "objective", *keys)}
    for _ in range(max_iters):
        v = policy_evaluation(work, pi)["value"]
        rec["J"].append((mdp.initial * v).sum(-1))
        rec["objective"].append((work.initial * v).sum(-1))
        adv = advantage_of(work, pi, v)
        if advantage == "exact":
            table = adv
        elif advantage == "noisy":
            table = adv + noise * torch.randn(adv.shape, generator=gen, device=gen.device, dtype=adv.dtype).to(adv)
        else:
            # one call, two independent halves: the first picks pi', the second estimates its AA (unbiased)
            est = sample_advantage(work, pi, num_samples=2 * num_samples, generator=gen)
            st, sa = est["states"].split(num_samples, -1), est["advantage_samples"].split(num_samples, -2)
            table, visits = _per_state(st[0], sa[0], mdp.num_states)
        new = greedy(table)
        if sampled:
            new = torch.where(visits.unsqueeze(-1) > 0, new, pi)
        gain = (new * adv).sum(-1)  # exact sum_a pi'(a|s) A^pi(s,a)
        aa = (occupancy(work, pi).sum(-1) * gain).sum(-1)
        eps = gain.abs().amax(-1)
        if sampled:
            aa_hat, se = _estimate(st[1], sa[1], new)
            aa_lo, eps_hat = aa_hat - tol / 3, (new * table).sum(-1).abs().amax(-1)
        else:
            aa_hat, aa_lo, eps_hat, se = aa, aa, eps, torch.zeros_like(aa)
        done = done | (aa_hat <= threshold)
        alpha = cpi_step_size(aa_lo, gamma, eps=eps_hat, reward_span=span, rule=step_size)
        alpha = torch.where(done, 0.0, alpha)
        iters += (~done).long()
        for key, val in zip(keys, (alpha, aa_hat, se, aa, eps, cpi_lower_bound(alpha, aa, eps, gamma)), strict=True):
            rec[key].append(val)
        if bool(done.all()):
            break
        pi = mixture(pi, new, alpha)
    if not bool(done.all()):
        if warn:
            warnings.warn(f"conservative_policy_iteration stopped at max_iters={max_iters} for "
                          f"{int((~done).sum())} of {done.numel()} MDPs; raise max_iters or tol",
                          RuntimeWarning, stacklevel=2)
        v = policy_evaluation(work, pi)["value"]
    rec["J"].append(rec["J"][-1] if bool(done.all()) else (mdp.initial * v).sum(-1))
    rec["objective"].append(rec["objective"][-1] if bool(done.all()) else (work.initial * v).sum(-1))
    out = {k: torch.stack(vals, dim=-1) for k, vals in rec.items()}
    out["improvement"] = out["objective"].diff(dim=-1)
    out.update(policy=pi, value=v, iterations=iters, converged=done,
               stopped_by=NonTensorData("advantage below tol" if bool(done.all()) else "max_iters"))
    return TensorDict(out, batch_size=mdp.batch_shape)


def compare_with_greedy(mdp: TabularMDP, *, seed: int = 0, **kwargs) -> TensorDict:
    """CPI and approximate greedy PI (``step_size="greedy"``) with the same estimator and the same seed.

    The setting where CPI's monotone improvement matters: with ``advantage="noisy"`` (or ``"sampled"``) the
    greedy step jumps to ``pi'`` everywhere, and since ``J(pi') - J(pi) = E_{d_pi'}[A^pi] / (1 - gamma)``
    weighs the errors by the *new* occupancy, J can drop even when the estimated AA > 0; CPI's small mixture
    keeps ``d_pi_new`` close to ``d_pi``: with the theorem/corollary step (LB) > 0, so J never drops (noisy:
    surely; sampled: while ``|AA_hat - AA| <= tol / 3``).

    Returns a TensorDict with ``cpi`` and ``greedy`` (the two runs) and ``cpi_worst_step`` /
    ``greedy_worst_step`` (the most negative per-step improvement of each, ``[*B]``).
    """
    cpi = conservative_policy_iteration(mdp, generator=torch.Generator().manual_seed(seed), **kwargs)
    kwargs = {**kwargs, "step_size": "greedy", "warn": False}
    grd = conservative_policy_iteration(mdp, generator=torch.Generator().manual_seed(seed), **kwargs)
    return TensorDict(
        {"cpi": cpi, "greedy": grd, "cpi_worst_step": cpi["improvement"].amin(-1),
         "greedy_worst_step": grd["improvement"].amin(-1)},
        batch_size=mdp.batch_shape,
    )
