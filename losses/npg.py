"""The natural policy gradient (Kakade 2001) with a fixed normalised step.

The direction is TRPO's, ``s = (F + damping I)^{-1} g`` (:mod:`rlblocks.losses.natural_gradient`); the step is
``sqrt(step_size / g^T s) s``, with no line search. The actor is updated by :meth:`NPGLoss.step`, in place.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch

from ._base import PolicyGradientLossBase
from ._trust_region import _DOC_COMMON, _critic_loss, _forward, _NaturalGradientProblem, _out_keys, _validate

__all__ = ["NPGLoss"]


class NPGLoss(PolicyGradientLossBase):
    """The natural policy gradient (Kakade 2001) with the normalised step of Rajeswaran et al. (2017, Alg. 1).

    :meth:`step` computes ``s = CG(F + damping I, g)`` as :class:`~rlblocks.losses.TRPOLoss` does and moves the actor by
    ``Delta theta = sqrt(step_size / (g^T s)) s``, so that ``Delta theta^T (F + damping I) Delta theta`` equals
    ``step_size`` when CG has converged; no line search. On a NaN anywhere the parameters are restored bit
    for bit. Returns ``kl`` and ``improvement`` measured after the step, ``accepted``, ``step_norm``,
    ``cg_residual``, ``cg_iterations`` and ``surrogate``. :meth:`forward` is :class:`~rlblocks.losses.TRPOLoss`'s.

    Keyword Args (besides those below):
        step_size: the normalised step ``delta`` (0.01, the default of the authors' mjrl code).
    """

    __doc__ += _DOC_COMMON

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule | None = None,
        *,
        step_size: float = 0.01,
        damping: float = 0.1,
        cg_iters: int = 10,
        cg_residual_tol: float = 1e-10,
        critic_coeff: float = 1.0,
        loss_critic_type: str = "l2",
        normalize_advantage: bool = False,
        kl_samples: int = 16,
        functional: bool = True,
        reduction: str | None = None,
        device: torch.device | str | None = None,
        separate_losses: bool = False,
    ) -> None:
        _validate("step_size", step_size, damping, cg_iters, cg_residual_tol, kl_samples)
        super().__init__(
            actor_network,
            critic_network,
            critic_coeff=critic_coeff,
            loss_critic_type=loss_critic_type,
            normalize_advantage=normalize_advantage,
            functional=functional,
            reduction=reduction,
            device=device,
            separate_losses=separate_losses,
        )
        self.step_size, self.damping = float(step_size), float(damping)
        self.cg_iters, self.cg_residual_tol = int(cg_iters), float(cg_residual_tol)
        self.kl_samples = int(kl_samples)

    @property
    def out_keys(self):
        return _out_keys(self)

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    critic_loss = _critic_loss

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        return _forward(self, tensordict)

    def step(self, tensordict: TensorDictBase) -> TensorDict:
        """One normalised natural-gradient update of the actor's parameters, in place; returns the diagnostics."""
        prob = _NaturalGradientProblem(self, tensordict.clone(False), self.kl_samples)
        surrogate0, g, s, _, cg = prob.direction()
        gs = g.dot(s)
        nan = torch.full((), float("nan"), dtype=g.dtype, device=g.device)
        kl, improvement, step_norm, accepted = nan, nan, nan, False
        if bool(torch.isfinite(s).all()) and bool(torch.isfinite(gs)) and bool(gs > 0):
            step = (self.step_size / gs).sqrt() * s
            surrogate, kl = prob.evaluate(step)
            improvement, step_norm = surrogate - surrogate0, step.norm()
            accepted = bool(torch.isfinite(surrogate)) and bool(torch.isfinite(kl))
        if not accepted:
            prob.snapshot.restore()
        return TensorDict(
            {
                "kl": kl,
                "improvement": improvement,
                "accepted": torch.tensor(accepted, device=g.device),
                "step_norm": step_norm,
                "cg_residual": nan if cg is None else cg.residual.detach(),
                "cg_iterations": torch.tensor(0 if cg is None else cg.iterations, device=g.device),
                "surrogate": surrogate0,
            },
            batch_size=[],
        )
