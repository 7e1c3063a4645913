"""LinUCB with disjoint linear models (Li, Chu, Langford & Schapire 2010, "A contextual-bandit approach to
personalized news article recommendation", Algorithm 1), batched over instances, with rank-one inverse updates; the
agent conventions are ``agent.py``'s."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .agent import BanditAgent

__all__ = ["LinUCB", "linucb_products", "linucb_rank_one", "linucb_scores", "sherman_morrison"]


def sherman_morrison(a_inv: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """``(A + x x^T)^{-1} = A^{-1} - (A^{-1} x)(A^{-1} x)^T / (1 + x^T A^{-1} x)`` for symmetric ``A``, in O(d^2).

    ``a_inv [*N, d, d]`` (symmetric), ``x [*N, d]``; returns the new inverse ``[*N, d, d]`` and ``A^{-1} x [*N, d]``.
    The standalone textbook form; ``LinUCB`` applies the same step to its packed state with ``linucb_rank_one``.
    """
    if a_inv.shape[-2:] != (x.shape[-1], x.shape[-1]) or a_inv.shape[:-2] != x.shape[:-1]:
        raise ValueError(f"need a_inv [*N, d, d] and x [*N, d]; got {tuple(a_inv.shape)} and {tuple(x.shape)}")
    u = (a_inv @ x.unsqueeze(-1)).squeeze(-1)
    denom = 1.0 + (u * x).sum(-1)
    return a_inv - u.unsqueeze(-1) * (u / denom.unsqueeze(-1)).unsqueeze(-2), u


def linucb_products(stats: Tensor, x: Tensor) -> Tensor:
    """``y [n, K, d + 1] = x^T [A_a^{-1} | theta_a]`` for every arm: ``(A_a^{-1} x, x^T theta_a)`` (``A_a^{-1}``
    symmetric), from ``stats [n, d, K, d + 1]`` (LinUCB's layout) and ``x [n, d]``: a sum over the row index ``j``
    (written as a broadcast product: one fused loop under ``torch.compile``; eagerly ``LinUCB`` uses ``bmm``)."""
    return (stats * x[:, :, None, None]).sum(1)


def linucb_scores(y: Tensor, x: Tensor, alpha: float) -> Tensor:
    """``p_a = x^T theta_a + alpha sqrt(x^T A_a^{-1} x)`` ``[n, K]`` from the products ``y`` of ``linucb_products``."""
    quad = (y[..., :-1] * x[:, None, :]).sum(-1)
    return y[..., -1] + alpha * quad.clamp_min(0).sqrt()


def linucb_rank_one(stats: Tensor, b: Tensor, y: Tensor, a: Tensor, x: Tensor, r: Tensor) -> None:
    """In place: the Sherman-Morrison / recursive-least-squares step of the chosen arms ``a [n]``,
    ``[A_a^{-1} | theta_a] += u [-u / (1 + s) | (r - x^T theta_a) / (1 + s)]^T`` with ``u = A_a^{-1} x``,
    ``s = x^T u`` read from ``y`` (``linucb_products`` before the step), and ``b_a += r x``.
    ``stats [n, d, K, d + 1]``, ``b [n, K, d]``, ``x [n, d]``, ``r [n]``."""
    n, d, k = stats.shape[0], stats.shape[1], stats.shape[2]
    ya = y.gather(1, a.view(n, 1, 1).expand(n, 1, d + 1)).view(n, d + 1)  # [A_a^{-1} x | theta_a . x]
    u = ya[:, :d]
    scale = 1.0 / (1.0 + (u * x).sum(-1, keepdim=True))
    w = torch.cat([u * -scale, (r.unsqueeze(1) - ya[:, d:]) * scale], 1)  # [n, d + 1]
    base = torch.arange(n, device=a.device) * (d * k) + a
    rows = base.unsqueeze(1) + torch.arange(d, device=a.device) * k  # [n, d]: rows (i, j, a_i) of [n d K, d + 1]
    stats.view(n * d * k, d + 1).index_put_((rows.view(-1),), (u.unsqueeze(2) * w.unsqueeze(1)).view(n * d, d + 1),
                                            accumulate=True)
    b.view(n * k, d).index_put_((torch.arange(n, device=a.device) * k + a,), x * r.unsqueeze(1), accumulate=True)


class LinUCB(BanditAgent):
    """Disjoint LinUCB: one ridge regression per arm on the shared context ``x_t [*B, d]``.

    ``A_a = l2 I + sum_{t: a_t = a} x_t x_t^T``, ``b_a = sum_{t: a_t = a} r_t x_t``, ``theta_a = A_a^{-1} b_a``;
    ``a_t = argmax_a  x_t^T theta_a + alpha sqrt(x_t^T A_a^{-1} x_t)``. Li et al. take
    ``alpha = 1 + sqrt(ln(2/delta) / 2)``; the default ``alpha = 1`` is mabwiser's.

    State: the buffer ``stats [*B, d, K, d + 1]`` holds, for every arm, the columns ``[A_a^{-1} | theta_a]`` with the
    row index ``j`` first, exposed as the views ``a_inv [*B, K, d, d]`` and ``theta [*B, K, d]``; ``b [*B, K, d]`` is
    a buffer of its own. With that layout the scores of all arms come from one row-vector product per instance,
    ``y = x^T stats = [(A_a^{-1} x)^T | x^T theta_a]_a`` (``A_a^{-1}`` is symmetric), then
    ``x^T A_a^{-1} x = y_a[:d] . x`` (``linucb_products``, ``linucb_scores``). An update (the chosen arm of every
    instance) is the Sherman-Morrison step with ``u = A_a^{-1} x``, ``s = x^T u``: ``A_a^{-1} -= u u^T / (1 + s)``
    and, for ``theta_a = A_a^{-1} b_a``, its recursive least-squares form ``theta_a += u (r - x^T theta_a) / (1 + s)``,
    together one rank-one addition to the chosen arm's columns (``linucb_rank_one``): O(d^2) per instance and step,
    never a matrix inverse. ``u`` and ``x^T theta_a`` are the chosen arm's entries of ``y``: when ``observe`` gets the
    very context tensor that the last ``scores`` / ``select`` scored, and the state has not changed since, they are
    reused instead of recomputed.

    ``compile=True`` runs the scores (with the argmax, for ``ties="first"``) and the update as two
    ``torch.compile``d kernels: the first call compiles, for seconds, and a C++ compiler is needed on CPU, as for any
    ``torch.compile``; about 1.8x faster per step than eager on one CPU thread here (bench/bandits.py), with the
    eager path's results up to float rounding.

    Reads the context from ``"observation"``; ties go to the lowest index (``ties="first"``), so with no data arm 0
    is played.
    """

    uses_context = True

    def __init__(self, num_arms: int, dim: int, batch_size: Sequence[int] = (), *, alpha: float = 1.0,
                 l2: float = 1.0, compile: bool = False, **kwargs):
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim (the context size d) must be an int >= 1; got {dim!r}")
        if not (alpha >= 0 and l2 > 0):
            raise ValueError(f"need alpha >= 0 and l2 > 0 (the ridge lambda); got alpha={alpha}, l2={l2}")
        super().__init__(num_arms, batch_size, **kwargs)
        self.dim, self.alpha, self.l2, self.compiled = dim, float(alpha), float(l2), bool(compile)
        dev, dt = self.device, self.counts.dtype
        self.register_buffer("stats", torch.empty((*self.batch_size, dim, num_arms, dim + 1), device=dev, dtype=dt))
        self.register_buffer("b", torch.empty((*self.batch_size, num_arms, dim), device=dev, dtype=dt))
        self._scored = None  # (context, its version, stats' version, y [n, K, d + 1]) of the last scores call
        if compile:
            self._scores_fn = torch.compile(_products_and_scores, dynamic=False)
            self._select_fn = torch.compile(_products_and_argmax, dynamic=False)
            self._rank_one_fn = torch.compile(linucb_rank_one, dynamic=False)
        else:
            self._scores_fn, self._select_fn = _eager_products_and_scores, None
            self._rank_one_fn = linucb_rank_one
        self.reset()

    @classmethod
    def fused_variant(cls) -> type:
        raise ValueError("LinUCB has no fused C++ kernels (fused=True is for the count-based agents): use "
                         "compile=True for its torch.compile'd kernels")

    @property
    def a_inv(self) -> Tensor:
        """``A_a^{-1}``, ``[*B, K, d, d]`` (a view of ``stats``)."""
        return self.stats[..., : self.dim].transpose(-3, -2)

    @property
    def theta(self) -> Tensor:
        """``theta_a = A_a^{-1} b_a``, ``[*B, K, d]`` (a view of ``stats``)."""
        return self.stats[..., self.dim].transpose(-2, -1)

    def reset(self) -> None:
        super().reset()
        self.a_inv.copy_(torch.eye(self.dim, device=self.device, dtype=self.stats.dtype) / self.l2)
        self.theta.zero_()
        self.b.zero_()
        self._scored = None

    def _check_context(self, context: Tensor | None, lead: tuple[int, ...], finite: bool = True) -> Tensor:
        """``context`` shaped ``[*lead, d]`` in the state's dtype and device; ``finite``: refuse a NaN / inf entry
        (one sync; ``observe`` folds this check into its own)."""
        if context is None or tuple(context.shape) != (*lead, self.dim):
            got = None if context is None else tuple(context.shape)
            raise ValueError(f"LinUCB needs the context shaped {(*lead, self.dim)} ([*B, d], or [*B, T, d] in "
                             f"observe/update); got {got}")
        x = context.to(self.stats.device, self.stats.dtype)
        if finite and not bool(torch.isfinite(x).all()):
            raise self.context_error(x)
        return x

    def _flat(self) -> tuple[Tensor, Tensor]:
        n, k, d = self.counts[..., 0].numel(), self.num_arms, self.dim
        return self.stats.view(n, d, k, d + 1), self.b.view(n, k, d)

    def _score(self, fn, context: Tensor | None) -> Tensor:
        """``fn(stats, x, alpha) -> (out, y)`` on the flat state; remembers ``y`` for the next ``observe``."""
        x = self._check_context(context, tuple(self.batch_size))
        stats, _ = self._flat()
        out, y = fn(stats, x.reshape(stats.shape[0], self.dim), self.alpha)
        self._scored = (context, context._version, stats._version, y)
        return out

    def scores(self, context: Tensor | None = None) -> Tensor:
        """``p_a = x^T theta_a + alpha sqrt(x^T A_a^{-1} x)``, ``[*B, K]``."""
        return self._score(self._scores_fn, context).view(*self.batch_size, self.num_arms)

    def select(self, context: Tensor | None = None) -> Tensor:
        if self._select_fn is None or self.ties != "first":
            return super().select(context)
        return self._score(self._select_fn, context).view(self.batch_size)  # compiled: the argmax in the kernel

    def observe(self, action: Tensor, reward: Tensor, context: Tensor | None = None) -> None:
        """Rank-one updates of the chosen arms; ``[*B]`` actions with ``[*B, d]`` contexts, or ``[*B, T]`` with
        ``[*B, T, d]`` applied in time order. A bad arm, a non-finite reward or context raises ``ValueError`` and
        writes nothing (a context that ``select`` / ``scores`` just checked is not checked again)."""
        a, index, r = self.check_step(action, reward)
        x = self._check_context(context, tuple(a.shape), finite=False)
        scored = self._scored
        checked = scored is not None and scored[0] is context and scored[1] == context._version
        self.check_entries(a, r, None if checked else x)
        self.add_counts(index, r)
        if a.ndim > len(self.batch_size):
            for t in range(a.shape[-1]):
                self._rank_one(a[..., t], r[..., t], x[..., t, :], None)
        else:
            self._rank_one(a, r.squeeze(-1), x, context)

    def _rank_one(self, a: Tensor, r: Tensor, x: Tensor, context: Tensor | None) -> None:
        stats, b = self._flat()
        n = stats.shape[0]
        x, scored, self._scored = x.reshape(n, self.dim), self._scored, None
        if scored is not None and scored[0] is context and scored[1] == context._version \
                and scored[2] == stats._version:
            y = scored[3]
        else:
            y = self._scores_fn(stats, x, self.alpha)[1]
        self._rank_one_fn(stats, b, y, a.reshape(n), x, r.reshape(n))


def _products_and_scores(stats: Tensor, x: Tensor, alpha: float) -> tuple[Tensor, Tensor]:
    y = linucb_products(stats, x)
    return linucb_scores(y, x, alpha), y


def _products_and_argmax(stats: Tensor, x: Tensor, alpha: float) -> tuple[Tensor, Tensor]:
    p, y = _products_and_scores(stats, x, alpha)
    return p.max(-1).indices, y  # the first maximal index: ties="first"


def _eager_products_and_scores(stats: Tensor, x: Tensor, alpha: float) -> tuple[Tensor, Tensor]:
    """``_products_and_scores`` with the products as one ``bmm`` (eagerly much faster than the broadcast sum)."""
    n, d, k, _ = stats.shape
    y = torch.bmm(x.view(n, 1, d), stats.view(n, d, k * (d + 1))).view(n, k, d + 1)
    return linucb_scores(y, x, alpha), y
