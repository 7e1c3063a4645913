"""Exploration bonuses: visit counts (tabular and SimHash) and random network distillation, one interface.

Every bonus is an ``nn.Module`` with ``bonus(obs[, action]) -> Tensor`` (shape ``obs``'s batch shape; no state
change) and ``update(obs[, action])`` (record the visits / train the predictor). ``collectors.bonus_transforms``
plugs them into a TorchRL env (``IntrinsicBonus``) or a replay buffer (``BonusRelabel``).

* :class:`CountBonus` (tabular, MBIE-EB style, Strehl & Littman 2008): ``b(s, a) = beta / sqrt(N(s, a))``,
  or ``beta / sqrt(N(s))`` without actions.
* :class:`HashCountBonus` (Tang et al. 2017, "#Exploration"): ``phi(s) = sgn(A g(s)) in {-1, 1}^k`` with a fixed
  ``A in R^{k x D}``, ``A_ij ~ N(0, 1)``; ``b(s) = beta / sqrt(n(phi(s)))``, ``n`` counted in a hash table.
* :class:`RNDBonus` (Burda et al. 2018): ``b(s) = ||f_hat(s) - f(s)||^2 / d`` with a fixed random target ``f``
  and a predictor ``f_hat`` trained on visited states by TorchRL's own :class:`~torchrl.objectives.RNDLoss`.

Counts live in a :class:`~rlblocks.modules.count_table.CountTable`, shareable across processes.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .count_table import CountTable

__all__ = ["CountBonus", "HashCountBonus", "RNDBonus", "count_bonus", "simhash_bits", "simhash_code"]


def count_bonus(counts: Tensor, beta: float) -> Tensor:
    """``beta / sqrt(max(N, 1))`` elementwise, as float32 (an unvisited entry gets ``beta``)."""
    return beta * counts.clamp_min(1).to(torch.float32).rsqrt()


def simhash_bits(x: Tensor, projection: Tensor) -> Tensor:
    """SimHash signs ``sgn(A x)`` (Charikar 2002; Tang et al. 2017) as a ``[..., k]`` tensor of +-1.

    ``x`` is ``[..., D]``, ``projection`` (``A``) is ``[k, D]``; a zero projection counts as +1.
    """
    if x.shape[-1] != projection.shape[-1]:
        raise ValueError(f"observations have {x.shape[-1]} features but the projection expects "
                         f"{projection.shape[-1]}; build the bonus with obs_dim={x.shape[-1]}")
    proj = x.to(projection.dtype) @ projection.T
    return torch.where(proj >= 0, 1.0, -1.0).to(projection.dtype)


def simhash_code(bits: Tensor, weights: Tensor, table_size: int) -> Tensor:
    """The bucket of each code: ``sum_i [bit_i = +1] w_i  mod table_size`` (``w_i = 2^i``: the binary code)."""
    return ((bits > 0).long() * weights).sum(-1) % table_size


def _as_index(x: Tensor, n: int, what: str) -> Tensor:
    """Integer indices ``[*B]`` from indices or one-hot vectors ``[*B, n]``; checks the range."""
    if x.dtype.is_floating_point or x.dtype == torch.bool:
        if x.shape[-1:] != (n,):
            raise ValueError(f"a floating/bool {what} must be one-hot with last dim {n}; got shape {tuple(x.shape)}")
        x = x.argmax(-1)
    x = x.long()
    if x.numel() and bool(((x < 0) | (x >= n)).any()):
        raise ValueError(f"{what} indices must lie in [0, {n}); got min {int(x.min())}, max {int(x.max())}")
    return x


class CountBonus(CountTable):
    """Tabular count bonus ``b(s, a) = beta / sqrt(max(N(s, a), 1))`` (``N(s)`` with ``num_actions=None``).

    The MBIE-EB bonus of Strehl & Littman (2008), ``beta / sqrt(n(s, a))``. States (and actions) are integer
    indices ``[*B]`` or one-hot vectors ``[*B, S]`` (``[*B, A]``), as :class:`~rlblocks.envs.TabularMDPEnv`
    emits them.

    Args:
        num_states: ``S``.
        num_actions: ``A``, or None to count states only.

    Keyword Args:
        beta: the bonus scale (> 0).
    """

    def __init__(self, num_states: int, num_actions: int | None = None, *, beta: float = 1.0) -> None:
        if num_states < 1 or (num_actions is not None and num_actions < 1):
            raise ValueError(f"num_states and num_actions must be >= 1; got {num_states}, {num_actions}")
        if beta <= 0:
            raise ValueError(f"beta must be > 0; got {beta}")
        super().__init__((num_states,) if num_actions is None else (num_states, num_actions))
        self.num_states, self.num_actions, self.beta = num_states, num_actions, float(beta)

    def index(self, obs: Tensor, action: Tensor | None = None) -> Tensor:
        """The flat index into ``counts`` of each ``s`` (or ``(s, a)``: ``s * A + a``)."""
        s = _as_index(obs, self.num_states, "observation")
        if self.num_actions is None:
            if action is not None:
                raise ValueError("this CountBonus counts states only (num_actions=None); pass no action")
            return s
        if action is None:
            raise ValueError(f"this CountBonus counts (state, action) pairs (num_actions={self.num_actions}); "
                             "pass the action too")
        a = _as_index(action, self.num_actions, "action")
        if a.shape != s.shape:
            raise ValueError(f"action batch shape {tuple(a.shape)} differs from the observations' {tuple(s.shape)}")
        return s * self.num_actions + a

    def visits(self, obs: Tensor, action: Tensor | None = None) -> Tensor:
        """``N(s)`` or ``N(s, a)`` for each entry (long, on ``obs``' device)."""
        return self.counts.view(-1)[self.index(obs, action).to(self.counts.device)].to(obs.device)

    def bonus(self, obs: Tensor, action: Tensor | None = None) -> Tensor:
        return count_bonus(self.visits(obs, action), self.beta)

    def update(self, obs: Tensor, action: Tensor | None = None) -> None:
        self.increment(self.index(obs, action).reshape(-1))


class HashCountBonus(CountTable):
    """SimHash count bonus for continuous observations (Tang et al. 2017): ``b(s) = beta / sqrt(n(phi(s)))``.

    ``phi(s) = sgn(A g(s))``, ``A`` a fixed ``[k, D]`` Gaussian matrix (a buffer, drawn from ``seed``), ``g`` an
    optional preprocessor (identity by default; the paper uses e.g. a BASS or learned-autoencoder code). The
    ``k`` signs index a table of ``2^k`` counts (default, ``k <= 24``); with ``table_size`` the codes are hashed
    into that many buckets instead (``sum_i [bit_i = +1] w_i mod table_size``, random ``w_i``), so that
    ``k`` can be large at the price of rare collisions. Nearby states share codes with high probability: each
    bit differs with probability ``angle(s, s') / pi``.

    Args:
        obs_dim: ``D``, the features of ``g(s)``.

    Keyword Args:
        k: number of bits (the paper uses tens to hundreds; more bits, finer cells).
        beta: bonus scale (the paper tunes it per domain, around 0.01).
        preprocessor: a callable ``g`` applied to the observation before hashing.
        table_size: number of buckets (default ``2^k``).
        seed: seed of ``A`` (and of the bucket weights).
    """

    def __init__(self, obs_dim: int, *, k: int = 16, beta: float = 0.01, preprocessor=None,
                 table_size: int | None = None, seed: int = 0) -> None:
        if obs_dim < 1 or k < 1:
            raise ValueError(f"obs_dim and k must be >= 1; got obs_dim={obs_dim}, k={k}")
        if beta <= 0:
            raise ValueError(f"beta must be > 0; got {beta}")
        if table_size is None and k > 24:
            raise ValueError(f"a dense table of 2^{k} counts is too large; use k <= 24 or pass table_size "
                             "(e.g. 2**20 buckets)")
        if table_size is not None and table_size < 1:
            raise ValueError(f"table_size must be >= 1; got {table_size}")
        gen = torch.Generator().manual_seed(seed)
        size = 2**k if table_size is None else int(table_size)
        super().__init__((size,))
        self.register_buffer("projection", torch.randn(k, obs_dim, generator=gen))
        if table_size is None:
            weights = 2 ** torch.arange(k, dtype=torch.long)
        else:
            weights = torch.randint(0, 2**31, (k,), generator=gen, dtype=torch.long)
        self.register_buffer("weights", weights)
        self.obs_dim, self.k, self.beta, self.table_size = obs_dim, k, float(beta), size
        self.preprocessor = preprocessor

    def bits(self, obs: Tensor) -> Tensor:
        """``sgn(A g(s))``, ``[..., k]`` of +-1."""
        x = obs if self.preprocessor is None else self.preprocessor(obs)
        return simhash_bits(x.to(self.projection.device), self.projection)

    def code(self, obs: Tensor) -> Tensor:
        """The bucket index of each observation, ``[...]`` long."""
        return simhash_code(self.bits(obs), self.weights, self.table_size)

    def visits(self, obs: Tensor) -> Tensor:
        return self.counts[self.code(obs)].to(obs.device)

    def bonus(self, obs: Tensor, action: Tensor | None = None) -> Tensor:
        return count_bonus(self.visits(obs), self.beta)

    def update(self, obs: Tensor, action: Tensor | None = None) -> None:
        self.increment(self.code(obs).reshape(-1))


class RNDBonus(nn.Module):
    """Random network distillation (Burda et al. 2018) behind the bonus interface, on TorchRL's own parts.

    ``b(s) = ||f_hat(s) - f(s)||^2 / d`` (the per-sample term of :class:`~torchrl.objectives.RNDLoss` and the
    reward of :class:`~torchrl.envs.transforms.RNDTransform`); ``update(obs)`` takes ``steps`` Adam steps of
    ``RNDLoss`` on ``obs``, so the bonus falls on states seen often. With ``normalize_obs`` the inputs are
    whitened and clipped to ``[-5, 5]`` by TorchRL's ``RunningMeanStd``, updated in :meth:`update` (the paper's
    observation normalisation).

    Args:
        target_network: the fixed random ``f`` (frozen here).
        predictor_network: the trained ``f_hat``, same output size.

    Keyword Args:
        lr: Adam learning rate of the predictor (paper: 1e-4).
        steps: gradient steps per :meth:`update` call.
        update_fraction: share of each batch in the predictor loss (paper and TorchRL: 0.25).
        normalize_obs: whiten observations with running statistics.
    """

    def __init__(self, target_network: nn.Module, predictor_network: nn.Module, *, lr: float = 1e-4,
                 steps: int = 1, update_fraction: float = 0.25, normalize_obs: bool = False) -> None:
        from torchrl.objectives import RNDLoss

        super().__init__()
        if lr <= 0 or steps < 1:
            raise ValueError(f"lr must be > 0 and steps >= 1; got lr={lr}, steps={steps}")
        self.target_network, self.predictor_network = target_network, predictor_network
        self.obs_rms = None
        self.loss = RNDLoss(predictor_network, target_network, update_fraction=update_fraction)
        self.loss.set_keys(observation="observation")
        self.steps, self.normalize_obs = steps, normalize_obs
        self.optimizer = torch.optim.Adam(predictor_network.parameters(), lr=lr)

    def _inputs(self, obs: Tensor) -> Tensor:
        obs = obs.float()
        if self.obs_rms is None:
            return obs
        return self.obs_rms.normalize(obs).clamp(-self.loss.obs_clip, self.loss.obs_clip)

    @torch.no_grad()
    def bonus(self, obs: Tensor, action: Tensor | None = None) -> Tensor:
        x = self._inputs(obs)
        return (self.predictor_network(x) - self.target_network(x)).pow(2).mean(-1)

    def update(self, obs: Tensor, action: Tensor | None = None) -> float:
        """Train the predictor on ``obs``; returns the last loss."""
        from tensordict import TensorDict
        from torchrl.envs.transforms.rnd import RunningMeanStd

        obs = obs.float().reshape(-1, obs.shape[-1])
        if self.normalize_obs:
            if self.obs_rms is None:
                self.obs_rms = RunningMeanStd(shape=obs.shape[-1:]).to(obs.device)
                self.loss.obs_rms = self.obs_rms
            self.obs_rms.update(obs)
        data = TensorDict({"observation": obs}, batch_size=obs.shape[:1])
        for _ in range(self.steps):
            loss = self.loss(data)["loss_predictor"]
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
        return float(loss.detach())

