"""Pure tensor math of the policy-gradient losses: importance ratios, surrogates, returns and KL divergences.

Every function takes and returns tensors (or torch distributions), checks shapes and names the fix when they
disagree, and runs on the device of its inputs. The loss modules in :mod:`rlblocks.losses` read TensorDict keys
and call these; the natural-gradient machinery (Fisher-vector products, conjugate gradient, line search) lives
in :mod:`rlblocks.losses.natural_gradient`. Advantages come from TorchRL's value estimators
(:class:`torchrl.objectives.value.GAE`, :class:`~torchrl.objectives.value.TDLambdaEstimator`), not from here.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch import distributions as D

__all__ = [
    "likelihood_ratio",
    "clipped_surrogate",
    "reward_to_go",
    "kl_divergence",
    "standardize",
    "explained_variance",
]


def _same_shape(name_a: str, a: Tensor, name_b: str, b: Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(
            f"{name_a} and {name_b} must have the same shape; got {tuple(a.shape)} and {tuple(b.shape)}. "
            "Reshape one of them (e.g. unsqueeze(-1) a [*B] log-prob to match a [*B, 1] advantage)"
        )


def likelihood_ratio(log_prob: Tensor, old_log_prob: Tensor) -> Tensor:
    """The importance weight of the new policy against the data-collecting one.

    ``r_t(theta) = pi_theta(a_t | s_t) / pi_old(a_t | s_t) = exp(log pi_theta(a_t|s_t) - log pi_old(a_t|s_t))``
    (Kakade & Langford 2002; Schulman et al. 2015, eq. 14; Schulman et al. 2017, eq. 6). Computed in log space
    so that tiny probabilities do not underflow. ``r = 1`` (with gradient ``grad log pi``) at ``theta = theta_old``.

    Args:
        log_prob: ``log pi_theta(a|s)``, any shape, differentiable.
        old_log_prob: ``log pi_old(a|s)`` of the same shape; it must not require grad (it is data).
    """
    _same_shape("log_prob", log_prob, "old_log_prob", old_log_prob)
    if old_log_prob.requires_grad:
        raise ValueError("old_log_prob requires grad: it is the behaviour policy's data; pass old_log_prob.detach()")
    return (log_prob - old_log_prob).exp()


def clipped_surrogate(
    ratio: Tensor,
    advantage: Tensor,
    clip_epsilon: float | Tensor | tuple[float | Tensor, float | Tensor],
    *,
    negate: bool = False,
) -> tuple[Tensor, Tensor]:
    """PPO's clipped surrogate objective, per sample (Schulman et al. 2017, eq. 7).

    ``L^CLIP_t = min(r_t A_t, clip(r_t, 1 - eps, 1 + eps) A_t)``: a pessimistic (lower) bound on the
    unclipped surrogate ``r_t A_t`` that removes the incentive to move ``r_t`` outside ``[1 - eps, 1 + eps]``.
    Maximise its mean (the loss is its negative). A pair ``(eps_low, eps_high)`` clips to
    ``[1 - eps_low, 1 + eps_high]`` (DAPO's "clip-higher", Yu et al. 2025, eq. 10).

    Args:
        ratio: ``r_t`` from :func:`likelihood_ratio`, any shape.
        advantage: ``A_t``, the same shape as ``ratio`` (treated as data: detach it if it carries a graph).
        clip_epsilon: ``eps`` in (0, 1) (the paper's default is 0.2), or ``(eps_low, eps_high)`` with
            ``0 <= eps_low < 1`` and ``eps_high >= 0``. Tensors (a loss's schedulable buffers) are not validated.
        negate: return the loss ``-L^CLIP_t = max(r_t (-A_t), clip(r_t) (-A_t))`` instead (the same numbers as
            negating the objective, with the sign flip on the advantage: no extra step in the backward pass).

    Returns:
        ``(objective, clipped)``: the per-sample objective (shape of ``ratio``; its negative with ``negate``) and
        a boolean mask of the samples whose ratio lies outside the clip range (its mean is the usual
        ``clip_fraction``).
    """
    _same_shape("ratio", ratio, "advantage", advantage)
    if isinstance(clip_epsilon, (tuple, list)):
        if len(clip_epsilon) != 2:
            raise ValueError(f"clip_epsilon must be a float or a pair (eps_low, eps_high); got {clip_epsilon}")
        low, high = clip_epsilon
        if not isinstance(low, Tensor) and not 0.0 <= float(low) < 1.0:
            raise ValueError(f"eps_low must lie in [0, 1) (so that 1 - eps_low > 0); got {low}")
        if not isinstance(high, Tensor) and not float(high) >= 0.0:
            raise ValueError(f"eps_high must be >= 0; got {high}")
    else:
        if not isinstance(clip_epsilon, Tensor) and not 0.0 < float(clip_epsilon) < 1.0:
            raise ValueError(f"clip_epsilon must lie in (0, 1) (the paper uses 0.2); got {clip_epsilon}")
        low = high = clip_epsilon
    if isinstance(low, Tensor) or isinstance(high, Tensor):  # clamp takes two tensors or two numbers
        low, high = (torch.as_tensor(e, dtype=ratio.dtype, device=ratio.device) for e in (low, high))
    clipped_ratio = ratio.clamp(1.0 - low, 1.0 + high)
    if negate:  # -min(x, y) = max(-x, -y), and r (-A) = -(r A) exactly
        advantage = -advantage
        objective = torch.maximum(ratio * advantage, clipped_ratio * advantage)
    else:
        objective = torch.minimum(ratio * advantage, clipped_ratio * advantage)
    return objective, clipped_ratio != ratio  # a comparison: no graph


def reward_to_go(reward: Tensor, done: Tensor, gamma: float, *, time_dim: int = -2) -> Tensor:
    """The discounted reward-to-go of every step, restarting at episode boundaries.

    ``G_t = r_t + gamma (1 - d_t) G_{t+1}`` backwards from ``G_T = r_T``, where ``d_t`` flags that the episode
    ended at step ``t`` (TorchRL's ``("next", "done")``): the return of the policy gradient theorem
    ``grad J = E[sum_t grad log pi(a_t|s_t) G_t]`` (Williams 1992; Sutton et al. 2000). An episode that is cut
    by the end of the batch is summed up to the cut, without bootstrapping.

    Args:
        reward: rewards ``r_t`` (TorchRL's ``("next", "reward")``), e.g. ``[*B, T, 1]``.
        done: end-of-episode flags, the shape of ``reward`` (bool, or 0/1 floats).
        gamma: discount in [0, 1].
        time_dim: the time dimension of ``reward`` (-2 for TorchRL's ``[*B, T, 1]`` layout).

    Returns:
        ``G`` with the shape and dtype of ``reward``.
    """
    _same_shape("reward", reward, "done", done)
    if not 0.0 <= float(gamma) <= 1.0:
        raise ValueError(f"gamma must lie in [0, 1]; got {gamma}")
    if not -reward.dim() <= time_dim < reward.dim():
        raise ValueError(f"time_dim={time_dim} is out of range for a reward of shape {tuple(reward.shape)}")
    # G_t = a_t + b_t G_{t+k}, starting from k = 1 with a = r, b = gamma (1 - d); composing with the same relation
    # at t + k doubles k (a Hillis-Steele scan): log2(T) vectorised steps, and |b| <= 1 keeps it stable.
    a = reward.movedim(time_dim, 0).clone()
    b = gamma * (~done.bool()).movedim(time_dim, 0).to(reward.dtype)
    T, k = a.shape[0], 1
    while k < T:
        a_ahead, b_ahead = torch.zeros_like(a), torch.zeros_like(b)  # G beyond the end of the batch is 0
        a_ahead[: T - k], b_ahead[: T - k] = a[k:], b[k:]
        a, b, k = a + b * a_ahead, b * b_ahead, 2 * k
    return a.movedim(0, time_dim)


def kl_divergence(
    p: D.Distribution,
    q: D.Distribution,
    *,
    method: str = "auto",
    num_samples: int = 32,
    samples: Tensor | None = None,
) -> Tensor:
    """``KL(p || q) = E_{x ~ p}[log p(x) - log q(x)]``, per batch element.

    ``method="analytic"`` uses :func:`torch.distributions.kl_divergence` (closed forms for Categorical,
    Normal, Independent; for two TorchRL ``TanhNormal`` with the same bounds the KL of the base Normals, which
    is exact because KL is invariant under a shared bijection). ``method="sample"`` is the Monte Carlo estimate
    ``1/K sum_k [log p(x_k) - log q(x_k)]`` with ``x_k ~ p`` (``K = num_samples``, or the given ``samples``
    shaped ``[K, *batch, *event]``, which makes it a deterministic function of ``q``'s parameters). It is
    unbiased in value and its gradient is exact with respect to ``q``'s parameters, not ``p``'s: ``p`` is meant to
    be the fixed old policy, as in TRPO. ``"auto"`` tries the closed form and falls back to sampling.

    Returns a tensor shaped like ``p.log_prob(x)`` (the batch shape; per-dimension for a plain ``Normal``).
    """
    if method not in ("auto", "analytic", "sample"):
        raise ValueError(f"method must be 'auto', 'analytic' or 'sample'; got {method!r}")
    if method != "sample":
        try:
            return D.kl_divergence(p, q)
        except NotImplementedError:
            if method == "analytic":
                raise NotImplementedError(
                    f"no closed-form KL between {type(p).__name__} and {type(q).__name__}; use method='sample'"
                ) from None
    if samples is None:
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1; got {num_samples}")
        with torch.no_grad():
            samples = p.sample((num_samples,))
    return (p.log_prob(samples) - q.log_prob(samples)).mean(0)


def standardize(x: Tensor, *, eps: float = 1e-6) -> Tensor:
    """``(x - mean(x)) / max(std(x), eps)`` over all elements, with Bessel's correction (as TorchRL's
    ``normalize_advantage``): advantage normalisation, a variance-reduction heuristic that leaves the sign
    structure of the policy gradient intact."""
    if x.numel() < 2:
        raise ValueError(f"standardize needs at least two elements; got a tensor of shape {tuple(x.shape)}")
    return (x - x.mean()) / x.std().clamp_min(eps)


def explained_variance(prediction: Tensor, target: Tensor) -> Tensor:
    """``1 - Var[target - prediction] / Var[target]`` over dim 0 (1: perfect critic, 0: as good as a constant,
    < 0: worse), detached; the critic diagnostic of PPO implementations."""
    _same_shape("prediction", prediction, "target", target)
    with torch.no_grad():
        resid = torch.var(target - prediction, correction=0, dim=0)
        total = torch.var(target, correction=0, dim=0)
        return 1.0 - resid / (total + torch.finfo(target.dtype).eps)
