"""Trust region policy optimization (Schulman et al. 2015).

TRPO takes the natural-gradient direction ``s = (F + damping I)^{-1} g`` of the importance-sampled surrogate
``L(theta) = mean(pi_theta(a|s) / pi_old(a|s) * A)``, with ``g = grad L`` and ``F`` the Fisher information of the
policy (:mod:`rlblocks.losses.natural_gradient`), scales it to the trust region and backtracks until the exact
mean KL holds. The actor is updated by :meth:`TRPOLoss.step`, in place; ``forward`` gives the critic loss (train it
with any optimizer) and the surrogate for logging. :class:`~rlblocks.losses.NPGLoss` takes a fixed step instead.
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule

from .natural_gradient import backtracking_line_search
from .trust_region import NaturalGradientProblem, TrustRegionLoss

__all__ = ["TRPOLoss"]


class TRPOLoss(TrustRegionLoss):
    """TRPO: ``max_theta L(theta)`` subject to ``mean_s KL(pi_old(.|s) || pi_theta(.|s)) <= delta``.

    :meth:`step` does one constrained update (Schulman et al. 2015, sec. 6 and appendix C): ``g = grad L``,
    ``s = CG(F + damping I, g)``, the full step ``sqrt(2 delta / s^T F s) s`` (where the quadratic model of the KL
    equals ``delta``), then backtracking by ``backtrack_ratio`` until the exact mean KL is ``<= delta`` and the
    surrogate improves. Otherwise, or on a NaN anywhere (advantage, gradient, CG, candidate), the actor's
    parameters are restored bit for bit. It returns a TensorDict of ``kl``, ``improvement`` (of the accepted
    step, else of the last candidate tried), ``expected_improvement`` (``g^T step`` of the full step),
    ``backtracks``, ``accepted``, ``step_fraction``, ``cg_residual``, ``cg_iterations`` and ``surrogate``.

    :meth:`forward` returns ``loss_critic`` (the only ``loss_*`` entry, so summing the losses trains the critic
    alone) and the detached ``surrogate``, ``kl_approx``, ``entropy``, ``explained_variance``.

    Keyword Args (besides those below):
        delta: the trust-region radius (paper: 0.01).
        backtrack_ratio: the shrink factor of the line search (0.8); max_backtracks: shrinks tried (10).
        damped_step_size: size the full step with the damped curvature, ``sqrt(2 delta / s^T (F + damping I) s)``,
            as Schulman's reference code and sb3-contrib do (a shorter step wherever the damping is not negligible
            against ``F``); default False: the paper's ``s^T F s``.
        kl_direction: the KL of the trust region: ``"old_new"``, ``KL(pi_old || pi_theta)`` (the paper's, and OpenAI
            baselines'), or ``"new_old"``, ``KL(pi_theta || pi_old)`` (sb3-contrib's; closed-form KLs only). Both have
            the Fisher as their Hessian at ``theta_old``, so the direction is the same; the line search's check and
            the reported ``kl`` differ (for a Gaussian whose std shrinks, ``KL(old || new)`` is the larger).
        kl_action_reduction: ``"sum"`` (default): the KL of the joint action distribution, the paper's (a
            factorised policy's per-dimension KLs add up); ``"mean"``: their average over the action dimensions, what
            sb3-contrib's TRPO constrains (its Gaussian is a per-dimension ``Normal``), so that its trust region is
            ``d`` times wider in the joint KL for ``d`` action dimensions and its damping acts on ``F / d``. With
            ``"mean"``, ``kl_direction="new_old"`` and ``damped_step_size=True`` the step is sb3-contrib's.
    """

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule | None = None,
        *,
        delta: float = 0.01,
        damping: float = 0.1,
        cg_iters: int = 10,
        cg_residual_tol: float = 1e-10,
        backtrack_ratio: float = 0.8,
        max_backtracks: int = 10,
        critic_coeff: float = 1.0,
        loss_critic_type: str = "l2",
        normalize_advantage: bool = False,
        kl_samples: int = 16,
        damped_step_size: bool = False,
        kl_direction: str = "old_new",
        kl_action_reduction: str = "sum",
        functional: bool = True,
        reduction: str | None = None,
        device: torch.device | str | None = None,
        separate_losses: bool = False,
    ) -> None:
        self.check_radius("delta", delta)
        if not 0.0 < backtrack_ratio < 1.0:
            raise ValueError(f"backtrack_ratio must lie in (0, 1) (default 0.8); got {backtrack_ratio}")
        if kl_direction not in ("old_new", "new_old"):
            raise ValueError(f"kl_direction must be 'old_new' (KL(pi_old || pi_theta), the paper's) or 'new_old'; got "
                             f"{kl_direction!r}")
        if kl_action_reduction not in ("sum", "mean"):
            raise ValueError(f"kl_action_reduction must be 'sum' (the joint policy's KL, the paper's) or 'mean' (the "
                             f"average over action dimensions, sb3-contrib's); got {kl_action_reduction!r}")
        if int(max_backtracks) != max_backtracks or max_backtracks < 0:
            raise ValueError(f"max_backtracks must be an integer >= 0 (default 10); got {max_backtracks}")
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
        self.delta = float(delta)
        self.backtrack_ratio, self.max_backtracks = float(backtrack_ratio), int(max_backtracks)
        self.damped_step_size = bool(damped_step_size)
        self.kl_direction, self.kl_action_reduction = kl_direction, kl_action_reduction

    def take_step(
        self, problem: NaturalGradientProblem, surrogate0: torch.Tensor, g: torch.Tensor, s: torch.Tensor,
        shs: torch.Tensor,
    ) -> tuple[dict[str, torch.Tensor], bool]:  # fmt: skip
        """The full step to the quadratic model's trust-region boundary, backtracked until the exact KL holds."""
        nan = torch.full((), float("nan"), dtype=g.dtype, device=g.device)
        kl, improvement, expected, backtracks, fraction, accepted = nan, nan, nan, 0, 0.0, False
        if self.damped_step_size:
            shs = shs + self.damping * s.dot(s)
        if bool(torch.isfinite(s).all()) and bool(torch.isfinite(shs)) and bool(shs > 0):
            full_step = math.sqrt(2.0 * self.delta) / shs.sqrt() * s
            expected = g.dot(full_step)

            def gain_and_kl(step: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                surrogate, kl = problem.evaluate(step)
                return surrogate - surrogate0, kl

            result = backtracking_line_search(
                gain_and_kl,
                full_step,
                max_kl=self.delta,
                ratio=self.backtrack_ratio,
                max_backtracks=self.max_backtracks,
            )
            kl, improvement, backtracks = result.kl, result.improvement, result.backtracks
            fraction, accepted = result.fraction, result.accepted
            if accepted:
                problem.snapshot.move(result.step)
        metrics = {
            "kl": kl,
            "improvement": improvement,
            "expected_improvement": expected.detach(),
            "backtracks": torch.tensor(backtracks, device=g.device),
            "accepted": torch.tensor(accepted, device=g.device),
            "step_fraction": torch.tensor(fraction, dtype=g.dtype, device=g.device),
        }
        return metrics, accepted
