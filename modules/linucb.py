"""LinUCB with disjoint linear models (Li, Chu, Langford & Schapire 2010, "A contextual-bandit approach to
personalized news article recommendation", Algorithm 1), batched over instances, with rank-one inverse updates."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from .bandits import BanditAgent

__all__ = ["LinUCB", "sherman_morrison"]


def sherman_morrison(a_inv: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """``(A + x x^T)^{-1} = A^{-1} - (A^{-1} x)(A^{-1} x)^T / (1 + x^T A^{-1} x)`` for symmetric ``A``, in O(d^2).

    ``a_inv [*N, d, d]`` (symmetric), ``x [*N, d]``; returns the new inverse ``[*N, d, d]`` and ``A^{-1} x [*N, d]``.
    """
    if a_inv.shape[-2:] != (x.shape[-1], x.shape[-1]) or a_inv.shape[:-2] != x.shape[:-1]:
        raise ValueError(f"need a_inv [*N, d, d] and x [*N, d]; got {tuple(a_inv.shape)} and {tuple(x.shape)}")
    u = (a_inv @ x.unsqueeze(-1)).squeeze(-1)
    denom = 1.0 + (u * x).sum(-1)
    return a_inv - u.unsqueeze(-1) * (u / denom.unsqueeze(-1)).unsqueeze(-2), u


class LinUCB(BanditAgent):
    """Disjoint LinUCB: one ridge regression per arm on the shared context ``x_t [*B, d]``.

    ``A_a = l2 I + sum_{t: a_t = a} x_t x_t^T``, ``b_a = sum_{t: a_t = a} r_t x_t``, ``theta_a = A_a^{-1} b_a``;
    ``a_t = argmax_a  x_t^T theta_a + alpha sqrt(x_t^T A_a^{-1} x_t)``. Li et al. take
    ``alpha = 1 + sqrt(ln(2/delta) / 2)``; the default ``alpha = 1`` is mabwiser's.

    State: the buffer ``stats [*B, K, d^2 + d]`` holds ``[vec(A_a^{-1}) | theta_a]`` per arm, exposed as the views
    ``a_inv [*B, K, d, d]`` and ``theta [*B, K, d]``; ``b [*B, K, d]`` is a buffer of its own. An update (the chosen
    arm of every instance) is the Sherman-Morrison step with ``u = A_a^{-1} x``, ``s = x^T u``:
    ``A_a^{-1} -= u u^T / (1 + s)`` and, for ``theta_a = A_a^{-1} b_a``, its recursive least-squares form
    ``theta_a += u (r - x^T theta_a) / (1 + s)``: O(d^2) per instance and step, never a matrix inverse, one gather
    and one scatter of the chosen rows. Scores of all arms are one batched product ``[vec(x x^T), 0; 0, x] @ stats_a^T``
    that gives ``x^T A_a^{-1} x`` and ``x^T theta_a`` together.

    Reads the context from ``"observation"``; ties go to the lowest index (``ties="first"``), so with no data arm 0
    is played.
    """

    uses_context = True

    def __init__(self, num_arms: int, dim: int, batch_size: Sequence[int] = (), *, alpha: float = 1.0,
                 l2: float = 1.0, **kwargs):
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim (the context size d) must be an int >= 1; got {dim!r}")
        if not (alpha >= 0 and l2 > 0):
            raise ValueError(f"need alpha >= 0 and l2 > 0 (the ridge lambda); got alpha={alpha}, l2={l2}")
        super().__init__(num_arms, batch_size, **kwargs)
        self.dim, self.alpha, self.l2 = dim, float(alpha), float(l2)
        shape, n, dev, dt = (*self.batch_size, num_arms), math.prod(self.batch_size), self.device, self.counts.dtype
        self.register_buffer("stats", torch.empty((*shape, dim * dim + dim), device=dev, dtype=dt))
        self.register_buffer("b", torch.empty((*shape, dim), device=dev, dtype=dt))
        # Ride along with .to() but stay out of state_dict: row offsets of the instances in the [n K, ...] views and
        # the features [vec(x x^T), 0; 0, x] of scores (scratch; the zero blocks are never written).
        self.register_buffer("_rows", torch.arange(n, device=dev) * num_arms, persistent=False)
        self.register_buffer("_feat", torch.zeros((n, 2, dim * dim + dim), device=dev, dtype=dt), persistent=False)
        self.reset()

    @property
    def a_inv(self) -> Tensor:
        """``A_a^{-1}``, ``[*B, K, d, d]`` (a view of ``stats``)."""
        return self.stats[..., : self.dim**2].unflatten(-1, (self.dim, self.dim))

    @property
    def theta(self) -> Tensor:
        """``theta_a = A_a^{-1} b_a``, ``[*B, K, d]`` (a view of ``stats``)."""
        return self.stats[..., self.dim**2:]

    def reset(self) -> None:
        super().reset()
        self.a_inv.copy_(torch.eye(self.dim, device=self.device, dtype=self.stats.dtype) / self.l2)
        self.theta.zero_()
        self.b.zero_()

    def _check_context(self, context: Tensor | None, lead: tuple[int, ...]) -> Tensor:
        if context is None or tuple(context.shape) != (*lead, self.dim):
            got = None if context is None else tuple(context.shape)
            raise ValueError(f"LinUCB needs the context shaped {(*lead, self.dim)} ([*B, d], or [*B, T, d] in "
                             f"observe/update); got {got}")
        stats = self._buffers["stats"]
        return context.to(stats.device, stats.dtype)

    def scores(self, context: Tensor | None = None) -> Tensor:
        """``p_a = x^T theta_a + alpha sqrt(x^T A_a^{-1} x)``, ``[*B, K]``, from one batched product."""
        x = self._check_context(context, tuple(self.batch_size))
        buf = self._buffers
        n, k, d = buf["_rows"].numel(), self.num_arms, self.dim
        x, feat = x.reshape(n, d), buf["_feat"]
        torch.mul(x.unsqueeze(2), x.unsqueeze(1), out=feat[:, 0, : d * d].view(n, d, d))
        feat[:, 1, d * d:].copy_(x)
        quad, mean = torch.bmm(feat, buf["stats"].view(n, k, -1).transpose(1, 2)).unbind(1)  # [n, K] each
        return mean.add_(quad.clamp_min_(0).sqrt_(), alpha=self.alpha).view(*self.batch_size, k)

    def observe(self, action: Tensor, reward: Tensor, context: Tensor | None = None) -> None:
        """Rank-one updates of the chosen arms; ``[*B]`` actions with ``[*B, d]`` contexts, or ``[*B, T]`` with
        ``[*B, T, d]`` applied in time order."""
        a, index, r = self._check_step(action, reward)
        x = self._check_context(context, tuple(a.shape))
        self._count(index, r)
        if a.ndim > len(self.batch_size):
            for t in range(a.shape[-1]):
                self._rank_one(a[..., t], r[..., t], x[..., t, :])
        else:
            self._rank_one(a, r.squeeze(-1), x)

    def _rank_one(self, a: Tensor, r: Tensor, x: Tensor) -> None:
        buf = self._buffers
        n, k, d = buf["_rows"].numel(), self.num_arms, self.dim
        rows = a.reshape(n) + buf["_rows"]  # (instance, arm) -> row of the [n K, ...] views
        x, r = x.reshape(n, d), r.reshape(n)
        stats = buf["stats"].view(n * k, d * d + d)
        cur = stats.index_select(0, rows)  # [n, d^2 + d]: the chosen arms' A^{-1} and theta
        ut = torch.bmm(cur.view(n, d + 1, d), x.unsqueeze(2)).view(n, d + 1)  # [A^{-1} x | theta . x]
        u = ut[:, :d]
        scale = torch.rsub(torch.bmm(u.unsqueeze(1), x.unsqueeze(2)).view(n), -1.0).reciprocal_()  # -1 / (1 + s)
        err = (ut[:, d] - r).mul_(scale)  # (r - theta . x) / (1 + s)
        cur[:, : d * d].view(n, d, d).addcmul_(u.unsqueeze(2), (u * scale.unsqueeze(1)).unsqueeze(1))  # no d x d temp
        cur[:, d * d:].addcmul_(u, err.unsqueeze(1))
        stats.index_copy_(0, rows, cur)
        buf["b"].view(n * k, d).index_add_(0, rows, x * r.unsqueeze(1))
