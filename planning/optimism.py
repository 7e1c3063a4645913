"""Exploration in tabular MDPs: UCRL2 (optimism), PSRL (posterior sampling) and an epsilon-greedy Q-learning baseline.

Every learner is episodic with a fixed horizon ``H`` and batched over ``B`` independent runs: before episode ``k``
:meth:`plan` returns the time-indexed policy ``pi_k [B, H, S, A]`` that it follows for the whole episode, and after
it :meth:`observe` takes the episode's transitions ``(s_h, a_h, r_h, s_{h+1})``, each ``[B, H]``. Because the
policy is fixed within an episode its expected regret ``V*_1(s_1) - V^{pi_k}_1(s_1)`` is exact
(:func:`rlblocks.planning.regret.run_episodic`).

* :class:`UCRL2` (Jaksch, Ortner & Auer 2010) in an episodic variant for the fixed-length episodes of Osband et al.'s
  tau-episodic setting: no doubling rule, the episodes are the ``H``-step episodes of the task, and before each one
  the learner plans by finite-horizon extended value iteration
  (:func:`~rlblocks.planning.extended_vi.backward_induction` with an L1 radius) on the confidence set at ``t`` =
  steps taken so far (at least 1); with ``bound="simplified"`` (the paper's eqs. 3-4, default)

      ||p - p_hat(s,a)||_1 <= sqrt(14 S log(2 A t / delta) / max(1, N(s,a))),
      r_tilde(s,a) = min(r_max, r_hat(s,a) + r_max sqrt(7 log(2 S A t / delta) / (2 max(1, N(s,a))))),

  and with ``bound="tight"`` the Weissman / Hoeffding radii of their Appendix C.1 that eqs. 3-4 upper-bound
  (:func:`~rlblocks.planning.extended_vi.ucrl2_confidence`); ``p_hat`` are the empirical transitions (uniform for
  unvisited pairs, whose ball is the whole simplex) and ``r_hat`` the empirical mean reward (0 when unvisited).
  The average-reward planner of the original algorithm is
  :func:`~rlblocks.planning.extended_vi.extended_value_iteration`.
* :class:`PSRL` (Osband, Russo & Van Roy 2013, "(More) efficient reinforcement learning via posterior sampling"):
  before each episode sample ``P_k(.|s,a) ~ Dirichlet(alpha_0 + N(s,a,.))`` and ``R_k(s,a) / r_max ~
  Beta(a_0 + sum r / r_max, b_0 + N(s,a) - sum r / r_max)``, then follow the optimal policy of ``(P_k, R_k)``
  (backward induction). The Beta update is conjugate for Bernoulli rewards and a pseudo-count posterior for rewards
  in ``[0, r_max]`` (its mean tends to the true mean); samples are exact (Marsaglia-Tsang gammas, seeded).
* :class:`EpsilonGreedyQLearning` (Watkins 1989): a stationary ``Q [B, S, A]``, the policy ``(1 - eps)`` greedy
  (ties to the lowest action) plus ``eps`` uniform; the updates ``Q(s,a) += lr (r + gamma max_a' Q(s',a') - Q(s,a))``
  are applied in time order at the end of each episode (the same updates as online, delayed by at most ``H`` steps,
  so the policy of an episode is well defined).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .extended_vi import backward_induction, ucrl2_confidence

__all__ = ["EpisodicLearner", "UCRL2", "PSRL", "EpsilonGreedyQLearning"]


class EpisodicLearner:
    """Shared state of the tabular learners: counts ``N [B, S, A]``, transition counts ``N [B, S, A, S]``,
    reward sums ``[B, S, A]`` and the steps taken per run ``[B]`` (all float, in ``dtype``)."""

    def __init__(
        self,
        num_states: int,
        num_actions: int,
        horizon: int,
        num_runs: int = 1,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        for name, value in (("num_states", num_states), ("num_actions", num_actions), ("horizon", horizon),
                            ("num_runs", num_runs)):
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer; got {value!r}")
        self.num_states, self.num_actions, self.horizon, self.num_runs = num_states, num_actions, horizon, num_runs
        self.dtype, self.device = dtype, torch.device(device) if device is not None else torch.device("cpu")
        kw = dict(dtype=dtype, device=self.device)
        B, S, A = num_runs, num_states, num_actions
        self.counts = torch.zeros(B, S, A, **kw)
        self.transition_counts = torch.zeros(B, S, A, S, **kw)
        self.reward_sums = torch.zeros(B, S, A, **kw)
        self.steps = torch.zeros(B, **kw)

    def _check_batch(self, *xs: Tensor) -> None:
        for x in xs:
            if x.dim() != 2 or x.shape[0] != self.num_runs:
                raise ValueError(f"observe() takes [num_runs={self.num_runs}, T] tensors; got {tuple(x.shape)}")

    def observe(self, state: Tensor, action: Tensor, reward: Tensor, next_state: Tensor) -> None:
        """Add an episode's transitions (each ``[B, T]``) to the counts."""
        self._check_batch(state, action, reward, next_state)
        s, a, s2 = (x.to(self.device).long() for x in (state, action, next_state))
        r = reward.to(self.device, self.dtype)
        b = torch.arange(self.num_runs, device=self.device).unsqueeze(-1).expand_as(s)
        ones = torch.ones_like(r)
        self.counts.index_put_((b, s, a), ones, accumulate=True)
        self.transition_counts.index_put_((b, s, a, s2), ones, accumulate=True)
        self.reward_sums.index_put_((b, s, a), r, accumulate=True)
        self.steps += s.shape[1]

    def empirical_transitions(self) -> Tensor:
        """``p_hat = N(s,a,.) / N(s,a)``, uniform where ``N(s,a) = 0``: ``[B, S, A, S]``."""
        n = self.counts.unsqueeze(-1)
        uniform = torch.full_like(self.transition_counts, 1.0 / self.num_states)
        return torch.where(n > 0, self.transition_counts / n.clamp_min(1), uniform)

    def plan(self) -> Tensor:
        """The policy ``[B, H, S, A]`` for the next episode."""
        raise NotImplementedError


class UCRL2(EpisodicLearner):
    """Episodic UCRL2: optimistic finite-horizon planning over Jaksch et al.'s confidence sets (module docstring).

    Keyword Args:
        delta: confidence level of the sets (the bound holds with probability >= 1 - delta).
        r_max: rewards lie in ``[0, r_max]``; optimistic rewards are capped there.
        bound: ``"simplified"`` (eqs. 3-4) or ``"tight"`` (Appendix C.1) radii, see
            :func:`~rlblocks.planning.extended_vi.ucrl2_confidence`.
    """

    def __init__(self, num_states, num_actions, horizon, num_runs=1, *, delta: float = 0.05, r_max: float = 1.0,
                 bound: str = "simplified", dtype=torch.float64, device=None) -> None:
        super().__init__(num_states, num_actions, horizon, num_runs, dtype=dtype, device=device)
        if not 0 < delta < 1:
            raise ValueError(f"delta must lie in (0, 1); got {delta}")
        if r_max <= 0:
            raise ValueError(f"r_max must be > 0; got {r_max}")
        if bound not in ("simplified", "tight"):
            raise ValueError(f"bound must be 'simplified' or 'tight'; got {bound!r}")
        self.delta, self.r_max, self.bound = delta, r_max, bound

    def optimistic_model(self) -> tuple[Tensor, Tensor, Tensor]:
        """``(p_hat [B, S, A, S], r_tilde [B, S, A], d [B, S, A])`` at the current counts."""
        d, c_r = ucrl2_confidence(self.counts, self.steps, self.delta, bound=self.bound)
        r_hat = self.reward_sums / self.counts.clamp_min(1)
        r_tilde = (r_hat + self.r_max * c_r).clamp_max(self.r_max)
        return self.empirical_transitions(), r_tilde, d

    def plan(self) -> Tensor:
        p_hat, r_tilde, d = self.optimistic_model()
        return backward_induction(p_hat, r_tilde, self.horizon, l1_radius=d)["policy"]


class PSRL(EpisodicLearner):
    """Posterior sampling for episodic RL (module docstring).

    Keyword Args:
        transition_prior: the Dirichlet concentration ``alpha_0`` of every next state (1: uniform prior).
        reward_prior: ``(a_0, b_0)`` of the Beta prior on ``R / r_max``.
        r_max: rewards lie in ``[0, r_max]``.
        seed: seed of the learner's ``torch.Generator`` (the posterior draws).
    """

    def __init__(self, num_states, num_actions, horizon, num_runs=1, *, transition_prior: float = 1.0,
                 reward_prior: tuple[float, float] = (1.0, 1.0), r_max: float = 1.0, seed: int = 0,
                 dtype=torch.float64, device=None) -> None:
        super().__init__(num_states, num_actions, horizon, num_runs, dtype=dtype, device=device)
        if transition_prior <= 0 or min(reward_prior) <= 0 or r_max <= 0:
            raise ValueError("transition_prior, both reward_prior entries and r_max must be > 0")
        self.transition_prior, self.reward_prior, self.r_max = transition_prior, tuple(reward_prior), r_max
        self.generator = torch.Generator(device=self.device).manual_seed(seed)

    def posterior(self) -> tuple[Tensor, Tensor, Tensor]:
        """``(alpha [B, S, A, S], a [B, S, A], b [B, S, A])``: the Dirichlet and Beta posterior parameters."""
        alpha = self.transition_prior + self.transition_counts
        scaled = self.reward_sums / self.r_max
        return alpha, self.reward_prior[0] + scaled, self.reward_prior[1] + self.counts - scaled

    def posterior_mean(self) -> tuple[Tensor, Tensor]:
        """``(E[P] [B, S, A, S], E[R] [B, S, A])`` under the posterior."""
        alpha, a, b = self.posterior()
        return alpha / alpha.sum(-1, keepdim=True), self.r_max * a / (a + b)

    def sample_mdp(self) -> tuple[Tensor, Tensor]:
        """One posterior draw per run: ``(P [B, S, A, S], R [B, S, A])``."""
        # imported here: rlblocks.modules imports rlblocks.envs, which imports this package (a cycle at import time)
        from ..modules.bandits.thompson import sample_beta, sample_gamma

        alpha, a, b = self.posterior()
        g = sample_gamma(alpha, self.generator)
        P = g / g.sum(-1, keepdim=True).clamp_min(torch.finfo(g.dtype).tiny)
        # all-zero rows (every gamma draw underflowed, possible only for tiny alpha) fall back to the mean
        P = torch.where(g.sum(-1, keepdim=True) > 0, P, alpha / alpha.sum(-1, keepdim=True))
        return P, self.r_max * sample_beta(a, b.clamp_min(torch.finfo(b.dtype).eps), self.generator)

    def plan(self) -> Tensor:
        P, R = self.sample_mdp()
        return backward_induction(P, R, self.horizon)["policy"]


class EpsilonGreedyQLearning(EpisodicLearner):
    """Epsilon-greedy tabular Q-learning (module docstring), the undirected-exploration baseline.

    Keyword Args:
        epsilon: probability of a uniformly random action.
        lr: step size of the TD update.
        gamma: discount of the stationary Q (episodes are cut at ``H``; the update bootstraps across the cut).
        q0: initial Q values (0: no optimism).
    """

    def __init__(self, num_states, num_actions, horizon, num_runs=1, *, epsilon: float = 0.1, lr: float = 0.1,
                 gamma: float = 0.99, q0: float = 0.0, dtype=torch.float64, device=None) -> None:
        super().__init__(num_states, num_actions, horizon, num_runs, dtype=dtype, device=device)
        if not 0 <= epsilon <= 1 or not 0 < lr <= 1 or not 0 <= gamma <= 1:
            raise ValueError(f"need epsilon in [0, 1], lr in (0, 1], gamma in [0, 1]; got {epsilon}, {lr}, {gamma}")
        self.epsilon, self.lr, self.gamma = epsilon, lr, gamma
        self.q = torch.full((num_runs, num_states, num_actions), float(q0), dtype=dtype, device=self.device)

    def plan(self) -> Tensor:
        A = self.num_actions
        greedy = torch.nn.functional.one_hot(self.q.argmax(-1), A).to(self.dtype)
        pi = (1 - self.epsilon) * greedy + self.epsilon / A
        return pi.unsqueeze(1).expand(-1, self.horizon, -1, -1)

    def observe(self, state: Tensor, action: Tensor, reward: Tensor, next_state: Tensor) -> None:
        super().observe(state, action, reward, next_state)
        s, a, s2 = (x.to(self.device).long() for x in (state, action, next_state))
        r = reward.to(self.device, self.dtype)
        b = torch.arange(self.num_runs, device=self.device)
        for h in range(s.shape[1]):
            target = r[:, h] + self.gamma * self.q[b, s2[:, h]].amax(-1)
            self.q[b, s[:, h], a[:, h]] += self.lr * (target - self.q[b, s[:, h], a[:, h]])
