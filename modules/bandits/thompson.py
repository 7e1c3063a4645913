"""Thompson sampling for Bernoulli (Beta prior) and Gaussian (Normal prior, known noise) bandits, batched, with exact
Gamma / Beta samplers that take a ``torch.Generator``; the agent conventions are ``agent.py``'s."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .agent import BanditAgent

__all__ = ["ThompsonSampling", "sample_gamma", "sample_beta"]


def sample_gamma(concentration: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Exact ``Gamma(alpha, 1)`` samples, one per entry of ``concentration`` (any shape, ``alpha > 0``).

    Marsaglia & Tsang (2000), "A simple method for generating gamma variables": for ``alpha >= 1`` with
    ``d = alpha - 1/3``, ``c = 1 / sqrt(9 d)``, ``z ~ N(0,1)``, ``u ~ U(0,1)``, ``v = (1 + c z)^3``, return ``d v`` when
    ``v > 0`` and ``log u < z^2/2 + d (1 - v + log v)``, else retry (acceptance > 95%); for ``alpha < 1`` use
    ``Gamma(alpha) = Gamma(alpha + 1) U^(1/alpha)``. Vectorised: only the rejected entries are redrawn. Unlike
    ``torch.distributions.Gamma`` it takes a ``torch.Generator`` (and it is faster than ``torch._standard_gamma``).
    """
    alpha = concentration
    small = bool((alpha < 1).any())
    d = (torch.where(alpha < 1, alpha + 1, alpha) if small else alpha) - 1.0 / 3.0
    c = d.mul(9.0).rsqrt_()

    def propose(d: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        z = torch.randn(torch.broadcast_shapes(d.shape, c.shape), generator=generator, device=d.device, dtype=d.dtype)
        u = torch.rand(z.shape, generator=generator, device=d.device, dtype=d.dtype)
        v = (c * z).add_(1.0).pow_(3)
        # log v is nan for v < 0 and -inf for v = 0: both comparisons are False, so those proposals are rejected.
        ok = u.log_() < torch.addcmul(d * (v.log() - v + 1.0), z, z, value=0.5)
        return v.mul_(d), ok

    out, ok = propose(d, c)
    if not bool(ok.all()):
        flat = out.view(-1)
        todo = (~ok).view(-1).nonzero().squeeze(-1)
        while todo.numel():  # 4 proposals per rejected entry: another round is needed with probability ~1e-5
            sample, ok = propose(d.reshape(-1)[todo].unsqueeze(-1), c.reshape(-1)[todo].unsqueeze(-1).expand(-1, 4))
            hit = ok.any(-1)
            first = ok.to(torch.uint8).argmax(-1, keepdim=True)
            flat[todo[hit]] = sample.gather(-1, first).squeeze(-1)[hit]
            todo = todo[~hit]
    if small:
        u = torch.rand(alpha.shape, generator=generator, device=d.device, dtype=d.dtype)
        out = torch.where(alpha < 1, out * u.pow(1.0 / alpha), out)
    return out


def sample_beta(a: Tensor, b: Tensor, generator: torch.Generator | None = None, *, method: str = "gamma") -> Tensor:
    """Exact ``Beta(a, b)`` samples (``a, b > 0``, broadcast together), by one of two exact methods:

    * ``"gamma"``: ``X / (X + Y)`` with ``X ~ Gamma(a)``, ``Y ~ Gamma(b)`` (``sample_gamma``; four random numbers per
      sample and proposal);
    * ``"cheng"``: Cheng (1978), "Generating beta variates with nonintegral shape parameters", algorithm BB, a
      rejection sampler from a log-logistic proposal, two uniforms per proposal (acceptance 0.89 for large ``a, b``,
      0.72-0.84 where ``min(a, b) = 1``), about half the random numbers of ``"gamma"`` (on CPU at 10^4 entries the
      time is within a few % of it: the count of small tensor ops dominates, not the generator). BB's envelope needs
      ``lambda = sqrt((a + b - 2) / (2ab - a - b)) <= min(a, b)``, which holds for ``min(a, b) >= 1`` (with equality at
      ``min(a, b) = 1``; ``lambda = 1`` at ``a = b = 1`` by continuity); entries with ``min(a, b) < 1`` take the
      ``"gamma"`` method.
    """
    if method == "gamma":
        xy = sample_gamma(torch.stack(torch.broadcast_tensors(a, b)), generator)
        return xy[0] / (xy[0] + xy[1]).clamp_min(torch.finfo(xy.dtype).tiny)
    if method != "cheng":
        raise ValueError(f"method must be 'gamma' or 'cheng'; got {method!r}")
    a, b = torch.broadcast_tensors(a, b)
    shape, a, b = a.shape, a.reshape(-1), b.reshape(-1)
    params = torch.empty((6, a.numel()), dtype=a.dtype, device=a.device)  # lo, hi, alpha, beta, gamma, swap
    torch.minimum(a, b, out=params[0]), torch.maximum(a, b, out=params[1])
    torch.gt(a, b, out=params[5])  # 1.0 where a > b: return hi / (hi + W) ~ Beta(hi, lo)
    if params[0].numel() and float(params[0].amin()) < 1:  # the Gamma ratio where min(a, b) < 1
        x, small = torch.empty_like(a), params[0] < 1
        on, off = (~small).nonzero().view(-1), small.nonzero().view(-1)
        x[off] = sample_beta(a[off], b[off], generator)
        if on.numel():
            x[on] = _cheng(params.index_select(1, on), generator)
        return x.view(shape)
    return _cheng(params, generator).view(shape)


_LOG4 = 1.3862943611198906


def _bb_propose(p: Tensor, generator: torch.Generator | None) -> tuple[Tensor, Tensor]:
    """One proposal of algorithm BB per column of ``p = [lo, hi, alpha, beta, gamma, swap]`` (any trailing shape):
    the candidate, ``W / (hi + W) ~ Beta(lo, hi)`` (``hi / (hi + W) ~ Beta(hi, lo)`` where ``swap`` is 1), and ``1.0``
    where it is accepted (float masks: bool outputs are slow on CPU). ``V = beta logit(U1)``, ``W = lo e^V``; accept
    iff ``gamma V - log 4 + alpha log(alpha / (hi + W)) >= log(U1^2 U2)`` (Cheng's step 4; the squeezes of his steps
    2-3 only skip logarithms, which a vectorised test computes anyway), evaluated as
    ``alpha log1p((W - lo) / alpha) - gamma V + 2 log U1 + log U2 < -log 4`` with ``W - lo = lo expm1(V)``, accurate
    in float32 for large ``alpha``. ``U1 = 0`` makes the left side nan: rejected."""
    lo, hi, alpha, beta, gamma, swap = p.unbind(0)
    u = torch.rand((2, *lo.shape), generator=generator, device=p.device, dtype=p.dtype)
    v = torch.logit(u[0]).mul_(beta)
    e = torch.expm1(v).mul_(lo)  # W - lo
    test = torch.addcmul(torch.div(e, alpha).log1p_().mul_(alpha), gamma, v, value=-1.0)
    log_u = u.log_()
    accepted = torch.lt(test.add_(log_u[1]).add_(log_u[0], alpha=2.0), -_LOG4, out=test)
    return torch.lerp(e + lo, hi, swap).div_(e.add_(alpha)), accepted  # lerp by 0 or 1 returns an end exactly


def _cheng(params: Tensor, generator: torch.Generator | None, extra: int = 4) -> Tensor:
    """Algorithm BB for ``params [6, N]`` with rows ``lo >= 1``, ``hi >= lo`` and ``swap`` set (fills the others).
    Rejected entries get ``extra`` more proposals each (the first accepted is kept), in rounds until all are
    accepted; with acceptance >= 0.72, all four fail with probability <= 6e-3 per entry."""
    lo, hi, alpha, beta, gamma, _ = params.unbind(0)
    torch.add(lo, hi, out=alpha)
    torch.div(torch.rsub(alpha, 2.0), torch.addcmul(alpha, lo, hi, value=-2.0), out=beta).sqrt_().nan_to_num_(1.0)
    torch.add(lo, beta.reciprocal(), out=gamma)
    x, accepted = _bb_propose(params, generator)
    todo = torch.rsub(accepted, 1.0).nonzero().view(-1)
    while todo.numel():
        cand, accepted = _bb_propose(params.index_select(1, todo.repeat_interleave(extra)), generator)
        cand, accepted = cand.view(-1, extra), accepted.view(-1, extra)  # (contiguous: broadcast views are slow)
        hit, first = accepted.max(-1)  # the first accepted proposal of each entry (hit = 0: none)
        x.index_copy_(0, todo, cand.gather(-1, first.unsqueeze(-1)).view(-1))
        if float(hit.amin()) == 1.0:
            break
        todo = todo[hit == 0]
    return x


class ThompsonSampling(BanditAgent):
    """Thompson sampling (Thompson 1933; Agrawal & Goyal 2012, 2013): ``a_t = argmax_a theta_a``, ``theta_a`` drawn
    from each arm's posterior.

    * ``prior="beta"`` (Bernoulli rewards): ``theta_a ~ Beta(alpha + S_a, beta + n_a - S_a)``; rewards must lie in
      [0, 1] (fractional rewards count fractionally).
    * ``prior="gaussian"`` (known noise ``sigma = noise_std``, prior ``N(prior_mean, prior_std^2)``):
      ``theta_a ~ N(m_a, 1 / tau_a)`` with ``tau_a = 1/prior_std^2 + n_a/sigma^2`` and
      ``m_a = (prior_mean/prior_std^2 + S_a/sigma^2) / tau_a``; the defaults give Agrawal & Goyal's
      ``N(S_a/(n_a+1), 1/(n_a+1))``.

    Samples are continuous, so ties have probability zero (``ties="first"``). Beta draws use ``sample_beta`` with
    ``method=sampler``: ``"cheng"`` (default, about 2.2 uniforms per arm and instance) or ``"gamma"`` (about 4.1).
    ``sampler="fused"`` or ``fused=True`` build ``fused.FusedThompsonSampling`` instead: Cheng's BB and the argmax
    in one C++ kernel (``sampler="fused"``; CPU, float32, needs ``alpha, beta >= 1``; about 5x faster per step on
    one thread), and (``fused``, default: ``sampler == "fused"``) the one-step ``observe`` as a C++ kernel. All
    samplers are exact, with different random streams.
    """

    def __new__(cls, *args, sampler: str = "cheng", fused: bool | None = None, **kwargs):
        return super().__new__(cls, *args, fused=bool(fused) or sampler == "fused", **kwargs)

    @classmethod
    def fused_variant(cls) -> type:
        if cls is not ThompsonSampling:  # a subclass would lose its own code in FusedThompsonSampling
            return super().fused_variant()
        from .fused import FusedThompsonSampling

        return FusedThompsonSampling

    def __init__(self, num_arms: int, batch_size: Sequence[int] = (), *, prior: str = "beta", alpha: float = 1.0,
                 beta: float = 1.0, prior_mean: float = 0.0, prior_std: float = 1.0, noise_std: float = 1.0,
                 sampler: str = "cheng", **kwargs):
        if prior not in ("beta", "gaussian"):
            raise ValueError(f"prior must be 'beta' (Bernoulli rewards) or 'gaussian'; got {prior!r}")
        if sampler not in ("cheng", "gamma"):
            raise ValueError(f"sampler must be 'cheng', 'gamma' (see sample_beta) or 'fused'; got {sampler!r}")
        if not (alpha > 0 and beta > 0 and prior_std > 0 and noise_std > 0):
            raise ValueError("alpha, beta, prior_std and noise_std must be > 0")
        super().__init__(num_arms, batch_size, **kwargs)
        self.prior, self.alpha, self.beta, self.sampler = prior, float(alpha), float(beta), sampler
        self.reward_bounds = (0.0, 1.0) if prior == "beta" else None
        self.prior_mean, self.prior_std, self.noise_std = float(prior_mean), float(prior_std), float(noise_std)

    bounds_hint = " (prior='beta'): use prior='gaussian' for unbounded rewards"

    def posterior(self) -> tuple[Tensor, Tensor]:
        """``(alpha_a, beta_a)`` for ``prior="beta"``, ``(m_a, 1/sqrt(tau_a))`` for ``"gaussian"``, each ``[*B, K]``."""
        if self.prior == "beta":
            return self.sums + self.alpha, torch.sub(self.counts, self.sums).add_(self.beta)
        tau = 1.0 / self.prior_std**2 + self.counts / self.noise_std**2
        mean = (self.prior_mean / self.prior_std**2 + self.sums / self.noise_std**2) / tau
        return mean, tau.rsqrt()

    def draw(self, method: str = "cheng") -> Tensor:
        """``theta [*B, K]`` drawn from the posterior (Beta draws by ``sample_beta(method=method)``)."""
        p, q = self.posterior()
        if self.prior == "beta":
            return sample_beta(p, q, self.generator, method=method)
        return p + q * torch.randn(p.shape, generator=self.generator, device=p.device, dtype=p.dtype)

    def scores(self, context: Tensor | None = None) -> Tensor:
        return self.draw(self.sampler)
