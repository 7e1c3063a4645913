"""The bandit environments: stochastic multi-armed and linear contextual bandits as batched, continuing TorchRL
environments. ``env.py`` holds them in plain torch; ``fused.py`` (with ``pulls.cpp``) their C++ variants, which
``fused=True`` builds.

A batch ``[*B]`` of independent instances with ``K`` arms each. Pulling arm ``a_t`` pays

* ``BanditEnv``: ``r_t ~ Bernoulli(mu_a)`` or ``r_t ~ N(mu_a, sigma^2)`` (Lattimore & Szepesvari 2020, ch. 4);
* ``ContextualBanditEnv``: ``r_t = x_t^T theta_a + eps_t``, ``eps_t ~ N(0, sigma^2)``, with a fresh context ``x_t``
  every step (the disjoint linear model of Li et al. 2010, "A contextual-bandit approach to personalized news").

Regret. With ``mu*_t = max_a mu_{a,t}``, the expected (pseudo-)regret is ``R_T = sum_t (mu*_t - mu_{a_t,t})`` and the
realized regret ``sum_t (mu*_t - r_t)``. Every step writes ``("next", "optimal_mean") = mu*_t`` and
``("next", "chosen_mean") = mu_{a_t,t}`` (shape ``[*B, 1]`` like the reward) for the decision just made, so a collected
rollout gives ``R_T = (td["next", "optimal_mean"] - td["next", "chosen_mean"]).sum(time_dim)``.

Episodes are continuing: ``done`` and ``terminated`` are always False, so a Collector never resets; ``reset()`` only
(re)samples the context and writes zeros for the two means (no decision made yet). TorchRL's time convention: the
context an action was chosen for is ``"observation"`` at the root, its consequences under ``"next"``.

Randomness comes from one ``torch.Generator`` on the env's device, seeded by ``seed`` or ``set_seed`` (``seed=None``
draws the seed from torch's global RNG, so ``torch.manual_seed`` makes runs reproducible). With
``common_random_numbers=True`` a ``BanditEnv`` draws noise for every arm each step and pays the chosen arm's, so two
agents run from the same seed face the same reward table ``[T, *B, K]`` (a paired comparison); otherwise only the
chosen arm's noise is drawn (``[*B]`` numbers a step, faster).
"""

from .env import BanditEnv, ContextualBanditEnv

__all__ = ["BanditEnv", "ContextualBanditEnv"]
