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
* ``"sampled"``: Monte Carlo (:func:`sample_advantage`, in :mod:`rlblocks.planning.cpi_estimates`) from the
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

import warnings

import torch
from tensordict import NonTensorData, TensorDict
from torch import Tensor

from .cpi_estimates import _estimate, _per_state, estimate_policy_advantage, sample_advantage
from .evaluation import advantage as advantage_of
from .evaluation import as_policy, check_discounted, greedy, occupancy, policy_evaluation
from .tabular import TabularMDP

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
