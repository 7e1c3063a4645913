"""The natural policy gradient (Kakade 2001) with a fixed normalised step.

The direction is TRPO's, ``s = (F + damping I)^{-1} g`` (:mod:`rlblocks.losses.natural_gradient`); the step is
``sqrt(step_size / g^T s) s``, with no line search. The actor is updated by :meth:`NPGLoss.step`, in place.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule

from .trust_region import NaturalGradientProblem, TrustRegionLoss

__all__ = ["NPGLoss"]


class NPGLoss(TrustRegionLoss):
    """The natural policy gradient (Kakade 2001) with the normalised step of Rajeswaran et al. (2017, Alg. 1).

    :meth:`step` computes ``s = CG(F + damping I, g)`` as :class:`~rlblocks.losses.TRPOLoss` does and moves the actor by
    ``Delta theta = sqrt(step_size / (g^T s)) s``, so that ``Delta theta^T (F + damping I) Delta theta`` equals
    ``step_size`` when CG has converged; no line search. On a NaN anywhere the parameters are restored bit
    for bit. Returns ``kl`` and ``improvement`` measured after the step, ``accepted``, ``step_norm``,
    ``cg_residual``, ``cg_iterations`` and ``surrogate``. :meth:`forward` is the base's, as TRPO's.

    Keyword Args (besides those below):
        step_size: the normalised step ``delta`` (0.01, the default of the authors' mjrl code).
    """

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
        self.check_radius("step_size", step_size)
        super().__init__(
            actor_network,
            critic_network,
            damping=damping,
            cg_iters=cg_iters,
            cg_residual_tol=cg_residual_tol,
            kl_samples=kl_samples,
            critic_coeff=critic_coeff,
            loss_critic_type=loss_critic_type,
            normalize_advantage=normalize_advantage,
            functional=functional,
            reduction=reduction,
            device=device,
            separate_losses=separate_losses,
        )
        self.step_size = float(step_size)

    def take_step(
        self, problem: NaturalGradientProblem, surrogate0: torch.Tensor, g: torch.Tensor, s: torch.Tensor,
        shs: torch.Tensor,
    ) -> tuple[dict[str, torch.Tensor], bool]:  # fmt: skip
        """The normalised step ``sqrt(step_size / g^T s) s``, accepted when the surrogate and KL after it are finite."""
        gs = g.dot(s)
        nan = torch.full((), float("nan"), dtype=g.dtype, device=g.device)
        kl, improvement, step_norm, accepted = nan, nan, nan, False
        if bool(torch.isfinite(s).all()) and bool(torch.isfinite(gs)) and bool(gs > 0):
            step = (self.step_size / gs).sqrt() * s
            surrogate, kl = problem.evaluate(step)
            improvement, step_norm = surrogate - surrogate0, step.norm()
            accepted = bool(torch.isfinite(surrogate)) and bool(torch.isfinite(kl))
        metrics = {
            "kl": kl,
            "improvement": improvement,
            "accepted": torch.tensor(accepted, device=g.device),
            "step_norm": step_norm,
        }
        return metrics, accepted
