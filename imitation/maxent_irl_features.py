"""Pure tensor math of sample-based (continuous) MaxEnt IRL: discounted episode sums, feature maps, the loss.

MaxEnt IRL (Ziebart et al. 2008, "Maximum Entropy Inverse Reinforcement Learning", AAAI) models trajectories as
``p_theta(tau) ∝ p_dyn(tau) exp(R_theta(tau))`` with ``R_theta(tau) = sum_t gamma^t r_theta(s_t, a_t)``. The
demonstrations' log-likelihood ``L(theta) = E_E[R_theta(tau)] - log Z_theta`` has the gradient

    dL/dtheta = E_E[dR_theta(tau)/dtheta] - E_{p_theta}[dR_theta(tau)/dtheta]
              = mu_E - mu_theta                        for a linear reward r_theta = theta^T phi(s, a),

with the discounted feature expectations ``mu = E_tau[sum_t gamma^t phi(s_t, a_t)]``. In continuous spaces
``Z_theta`` has no closed form; guided cost learning (Finn, Levine & Abbeel 2016, "Guided Cost Learning: Deep
Inverse Optimal Control via Policy Optimization", ICML, eq. 3 with ``c = -r``) estimates it by importance sampling
from a policy ``q`` that is trained on the current reward:

    L(theta) ≈ (1/N) sum_{i in demos} R_theta(tau_i) - log (1/M) sum_{j in samples} exp(R_theta(tau_j)) / q(tau_j).

The self-normalised weights ``w_j ∝ exp(R_theta(tau_j)) / q(tau_j)`` become uniform when ``q`` is the MaxEnt
policy of ``R_theta`` itself, and the gradient is then the plain difference of sample means, ``mu_E - mu_q``.

Episodes inside a batch: ``x [R, T, K]`` holds ``R`` time-ordered rows; each row starts an episode, and an
episode ends after a step whose ``done`` is set, or at the row's end (then cut short: the bias is ``gamma^len``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

__all__ = ["ConcatFeatures", "LinearReward", "QuadraticFeatures", "RBFFeatures", "StateActionFeatures",
           "discounted_episode_sums", "episode_index", "feature_gap_noise_floor", "maxent_irl_loss",
           "projected_ascent_step"]


def episode_index(done: Tensor) -> tuple[Tensor, Tensor, int]:
    """Episode id and time within the episode of every step of ``done [R, T]`` (bool).

    Returns ``(episode [R, T], t [R, T], n)``: ids ``0..n-1`` numbered row by row, ``t`` counted from each episode's
    first step (a row's first step or the step after a ``done``).
    """
    if done.dim() != 2:
        raise ValueError(f"done must be [rows, time]; got {tuple(done.shape)} (reshape a flat batch with [None])")
    done = done.bool()
    start = torch.zeros_like(done)
    start[:, 0] = True
    start[:, 1:] = done[:, :-1]
    idx = torch.arange(done.shape[1], device=done.device).expand_as(done)
    t = idx - torch.cummax(torch.where(start, idx, torch.zeros_like(idx)), dim=1).values
    episode = torch.cumsum(start.reshape(-1).long(), 0).reshape(done.shape) - 1
    return episode, t, int(start.sum())


def discounted_episode_sums(x: Tensor, done: Tensor, gamma: float) -> Tensor:
    """``S_e = sum_{t in episode e} gamma^t x_t`` for each episode in ``x [R, T, K]`` (``done [R, T]``): ``[n, K]``.

    The mean over episodes of ``x = phi(s, a)`` is the discounted feature expectation ``mu``; with
    ``x = r_theta(s, a)`` (``K = 1``) the sums are the trajectories' discounted learned returns ``R_theta(tau)``.
    """
    if x.dim() != 3 or x.shape[:2] != done.shape:
        raise ValueError(f"x must be [rows, time, K] led by done's shape {tuple(done.shape)}; got {tuple(x.shape)}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must lie in [0, 1]; got {gamma}")
    episode, t, n = episode_index(done)
    w = torch.as_tensor(gamma, dtype=x.dtype, device=x.device) ** t.to(x.dtype)
    out = torch.zeros(n, x.shape[-1], dtype=x.dtype, device=x.device)
    return out.index_add(0, episode.reshape(-1), (w.unsqueeze(-1) * x).reshape(-1, x.shape[-1]))


def maxent_irl_loss(expert_returns: Tensor, policy_returns: Tensor, policy_log_q: Tensor | None = None) -> Tensor:
    """``-L(theta)``: minus the sample-based MaxEnt log-likelihood of the module docstring (Finn et al. 2016, eq. 3).

    Args:
        expert_returns: ``R_theta(tau_i) [N]`` of the demonstrations (differentiable in theta).
        policy_returns: ``R_theta(tau_j) [M]`` of the policy's samples.
        policy_log_q: ``log q(tau_j) [M]`` (the sampler's log-probability up to the dynamics, e.g. the sum of
            ``log pi(a_t|s_t)``): importance weights ``exp(R - log q)`` as in guided cost learning. None (default):
            uniform weights, i.e. ``q`` is taken to be the MaxEnt policy of the current reward, and the gradient is
            ``mean(dR_E/dtheta) - mean(dR_q/dtheta)`` (``= mu_E - mu_q`` for a linear reward).
    """
    if expert_returns.dim() != 1 or policy_returns.dim() != 1 or not len(expert_returns) or not len(policy_returns):
        raise ValueError(f"returns must be non-empty 1-D tensors; got {tuple(expert_returns.shape)} and "
                         f"{tuple(policy_returns.shape)}")
    if policy_log_q is None:
        return policy_returns.mean() - expert_returns.mean()
    if policy_log_q.shape != policy_returns.shape:
        raise ValueError(f"policy_log_q {tuple(policy_log_q.shape)} must match policy_returns "
                         f"{tuple(policy_returns.shape)}")
    log_z = torch.logsumexp(policy_returns - policy_log_q.detach(), 0) - math.log(len(policy_returns))
    return log_z - expert_returns.mean()


def feature_gap_noise_floor(expert_sums: Tensor, policy_episodes: int) -> float:
    """The feature gap a policy equal to the expert would still show: ``sqrt(tr Sigma (1/N + 1/M))``.

    ``expert_sums [N, F]`` are the demonstrations' per-episode discounted feature sums (``Sigma`` their
    covariance); ``M = policy_episodes`` the episodes behind each ``mu_pi``. For independent means of ``N`` and
    ``M`` episodes of one distribution, ``E ||mu_N - mu_M||^2 = tr(Sigma) (1/N + 1/M)``: gaps below this are noise.
    """
    if expert_sums.dim() != 2 or expert_sums.shape[0] < 2:
        raise ValueError(f"expert_sums must be [N >= 2 episodes, F]; got {tuple(expert_sums.shape)}")
    if policy_episodes < 1:
        raise ValueError(f"policy_episodes must be >= 1; got {policy_episodes}")
    n = expert_sums.shape[0]
    trace = float(expert_sums.var(0, unbiased=True).sum())
    return math.sqrt(trace * (1.0 / n + 1.0 / policy_episodes))


def projected_ascent_step(theta: Tensor, grad: Tensor, *, lr: float, weight_decay: float = 0.0,
                          max_norm: float | None = None) -> Tensor:
    """One step of projected gradient ascent on the L2-regularised MaxEnt log-likelihood (returns the new theta):

        theta' = Proj_{||theta|| <= B} (theta + lr (g - lambda theta)),    Proj(v) = v min(1, B / ||v||),

    with ``g = dL/dtheta`` (``= mu_E - mu_pi`` for a linear reward), ``lambda = weight_decay`` and ``B = max_norm``
    (None: no projection). The penalty ``-lambda/2 ||theta||^2`` and the ball ``||theta|| <= B`` are the two forms of
    the norm-regularised MaxEnt dual (Dudik, Phillips & Schapire 2007, "Maximum Entropy Density Estimation with
    Generalized Regularization"; for IRL, the relaxed feature matching ``||mu_E - mu_pi|| <= eps``). Unlike Adam,
    whose per-coordinate normalisation moves every weight by about ``lr`` per step even where the gap is sampling
    noise, the plain step is proportional to the gap, so it slows down as the feature expectations match.
    """
    if theta.shape != grad.shape:
        raise ValueError(f"theta {tuple(theta.shape)} and grad {tuple(grad.shape)} must have one shape")
    if lr <= 0 or weight_decay < 0 or (max_norm is not None and max_norm <= 0):
        raise ValueError(f"need lr > 0, weight_decay >= 0, max_norm > 0 or None; got {lr}, {weight_decay}, {max_norm}")
    new = theta + lr * (grad - weight_decay * theta)
    if max_norm is not None:
        new = new * torch.clamp(max_norm / new.norm().clamp_min(1e-12), max=1.0)
    return new


class RBFFeatures(nn.Module):
    """Gaussian radial basis functions ``phi_k(s) = exp(-||s[dims] - c_k||^2 / (2 sigma^2))`` on some dims.

    With ``normalize=True`` the features are divided by their sum (a normalised RBF network, a softmax over
    ``-d_k^2 / (2 sigma^2)``): they form a partition of unity, so ``theta^T phi`` interpolates the weights and far
    outside the centres takes the nearest centre's weight instead of decaying to 0 (a linear reward then cannot
    make "escape the demonstrated region" free).

    Args:
        centers: ``[K, d]`` centres in the space of ``s[..., dims]``.
        sigma: the common width.
        dims: the observation entries read (default the first ``d``).
        normalize: divide by the sum over the centres (default False).
        relative_to: entries subtracted from ``s[..., dims]`` first (e.g. the goal's, for features of the
            displacement ``position - goal``); default None.
    """

    def __init__(self, centers: Tensor, sigma: float, *, dims: Sequence[int] | None = None, normalize: bool = False,
                 relative_to: Sequence[int] | None = None):
        super().__init__()
        centers = torch.as_tensor(centers, dtype=torch.float32)
        if centers.dim() != 2 or sigma <= 0:
            raise ValueError(f"centers must be [K, d] and sigma > 0; got {tuple(centers.shape)}, {sigma}")
        dims = list(range(centers.shape[1])) if dims is None else list(dims)
        if len(dims) != centers.shape[1]:
            raise ValueError(f"dims {dims} must name one observation entry per centre coordinate ({centers.shape[1]})")
        self.register_buffer("centers", centers)
        if relative_to is not None and len(relative_to) != len(dims):
            raise ValueError(f"relative_to {list(relative_to)} must name one entry per dim in {dims}")
        self.register_buffer("dims", torch.as_tensor(dims, dtype=torch.long))
        self.register_buffer("relative_to", None if relative_to is None else torch.as_tensor(relative_to).long())
        self.sigma, self.normalize = float(sigma), bool(normalize)

    @classmethod
    def grid(cls, low: Sequence[float], high: Sequence[float], num: Sequence[int], *, sigma: float | None = None,
             dims: Sequence[int] | None = None, normalize: bool = False,
             relative_to: Sequence[int] | None = None) -> RBFFeatures:
        """Centres on a regular grid over the box ``[low, high]`` with ``num[i]`` points along axis ``i``; the
        default width is the grid spacing along the first axis."""
        axes = [torch.linspace(lo, hi, n) for lo, hi, n in zip(low, high, num, strict=True)]
        centers = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))
        if sigma is None:
            sigma = (high[0] - low[0]) / max(num[0] - 1, 1)
        return cls(centers, sigma, dims=dims, normalize=normalize, relative_to=relative_to)

    @property
    def num_features(self) -> int:
        return self.centers.shape[0]

    def forward(self, observation: Tensor) -> Tensor:
        x = observation[..., self.dims].to(self.centers.dtype)
        if self.relative_to is not None:
            x = x - observation[..., self.relative_to].to(self.centers.dtype)
        d2 = ((x.unsqueeze(-2) - self.centers) ** 2).sum(-1)
        logits = -d2 / (2 * self.sigma**2)
        return torch.softmax(logits, -1) if self.normalize else torch.exp(logits)


class ConcatFeatures(nn.Module):
    """``phi(s) = concat(phi_1(s), phi_2(s), ...)``: several feature maps of the observation side by side."""

    def __init__(self, *maps: nn.Module):
        super().__init__()
        if not maps or any(getattr(m, "num_features", None) is None for m in maps):
            raise ValueError("ConcatFeatures needs one or more feature maps, each with a num_features")
        self.maps = nn.ModuleList(maps)
        self.num_features = sum(int(m.num_features) for m in maps)

    def forward(self, observation: Tensor) -> Tensor:
        return torch.cat([m(observation) for m in self.maps], -1)


class QuadraticFeatures(nn.Module):
    """``phi(x) = x^2`` entrywise (e.g. the control effort ``a_i^2``), ``[..., d] -> [..., d]``.

    On unbounded actions a positive weight on ``a^2`` makes ``exp(r)`` non-normalisable (the policy then learns to
    blow its actions up); use it with bounded actions, or leave actions out of the features."""

    def __init__(self, dim: int):
        super().__init__()
        self.num_features = int(dim)

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-1] != self.num_features:
            raise ValueError(f"QuadraticFeatures({self.num_features}) got input [..., {x.shape[-1]}]")
        return x.float() ** 2


class StateActionFeatures(nn.Module):
    """``phi(s, a) = concat(phi_s(s), phi_a(a))`` (``phi_a`` optional): the feature map of a linear reward."""

    def __init__(self, state_features: nn.Module | Callable, action_features: nn.Module | Callable | None = None,
                 *, num_features: int | None = None):
        super().__init__()
        self.state_features, self.action_features = state_features, action_features
        if num_features is None:
            num_features = getattr(state_features, "num_features", None)
            if num_features is not None and action_features is not None:
                extra = getattr(action_features, "num_features", None)
                num_features = None if extra is None else num_features + extra
        if num_features is None:
            raise ValueError("cannot tell the number of features: give the feature modules a num_features or pass "
                             "num_features=")
        self.num_features = int(num_features)

    def forward(self, observation: Tensor, action: Tensor | None = None) -> Tensor:
        phi = self.state_features(observation)
        if self.action_features is None:
            return phi
        if action is None:
            raise ValueError("these features read the action: call them with (observation, action)")
        return torch.cat([phi, self.action_features(action).to(phi.dtype)], -1)


class LinearReward(nn.Module):
    """``r_theta(s, a) = theta^T phi(s, a)`` (``theta`` starts at zero); ``forward(obs, action) -> [...]``.

    Args:
        features: the feature map ``phi(obs, action) -> [..., F]`` (e.g. :class:`StateActionFeatures`).
        num_features: ``F`` (default ``features.num_features``).
    """

    def __init__(self, features: nn.Module, num_features: int | None = None):
        super().__init__()
        num_features = getattr(features, "num_features", None) if num_features is None else num_features
        if num_features is None:
            raise ValueError("pass num_features= (the feature map does not declare num_features)")
        self.features = features
        self.theta = nn.Parameter(torch.zeros(int(num_features)))

    def forward(self, observation: Tensor, action: Tensor | None = None) -> Tensor:
        return self.features(observation, action).to(self.theta.dtype) @ self.theta
