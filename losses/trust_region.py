"""The trust-region losses' base: :class:`TrustRegionLoss`, what TRPO and NPG share, and the one-batch
:class:`NaturalGradientProblem` (surrogate / KL closures) that their ``step`` solves.

See :mod:`rlblocks.losses.trpo` (Schulman et al. 2015) and :mod:`rlblocks.losses.npg` (Kakade 2001).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import CompositeDistribution, TensorDictModule, dispatch
from torch import distributions as D
from torchrl.objectives.ppo import _check_advantage_broadcast

from ._base import PolicyGradientLossBase
from ._shapes import sum_to_batch
from .functional import kl_divergence, standardize
from .natural_gradient import ParameterSnapshot, natural_gradient_direction

__all__ = ["NaturalGradientProblem", "TrustRegionLoss"]


def _heads(dist) -> list[tuple[object, D.Distribution]]:
    """A composite (multi-head) policy's ``(name, distribution)`` pairs; a single distribution as one head."""
    return list(dist.dists.items()) if isinstance(dist, CompositeDistribution) else [(None, dist)]


_ARGS_DOC = """
    Args:
        actor_network: a probabilistic actor (Categorical, Normal, TanhNormal, composite multi-head, ...),
            ideally not sharing parameters with the critic.
        critic_network: a state-value module (optional if the data carries advantage and value target).

    Keyword Args:
        damping: Tikhonov damping of the Fisher matrix in CG (TRPO's code: 0.1).
        cg_iters: conjugate-gradient iterations (paper: 10); cg_residual_tol: stop when ``r^T r`` is below it.
        critic_coeff (0 or None: no critic loss), loss_critic_type ("l2": least squares, as the paper's value
            fit), normalize_advantage (default False), functional (default True), reduction ("mean"; None is the
            same), device (of the loss's buffers), separate_losses (keep the critic loss off parameters shared with
            the actor).
        kl_samples: samples per state for the Monte Carlo KL when the policy has no closed form.
"""


class TrustRegionLoss(PolicyGradientLossBase):
    """The base of :class:`~rlblocks.losses.TRPOLoss` and :class:`~rlblocks.losses.NPGLoss`.

    It validates the shared hyper-parameters, and gives ``forward`` (``loss_critic`` with grad and the detached
    ``surrogate``, ``kl_approx``, ``entropy``, ``explained_variance``), :meth:`critic_loss`, ``out_keys`` and
    :meth:`step`: the natural-gradient direction of one batch, the subclass's :meth:`take_step`, the restore of
    the actor's parameters when it is not accepted, and the CG / surrogate diagnostics.
    """

    kl_direction = "old_new"  # the KL the problem measures; TRPOLoss makes both configurable
    kl_action_reduction = "sum"

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if cls.__dict__.get("__doc__") and _ARGS_DOC not in cls.__doc__:  # the shared Args, once, after the class's
            cls.__doc__ += _ARGS_DOC

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule | None = None,
        *,
        damping: float,
        cg_iters: int,
        cg_residual_tol: float,
        kl_samples: int,
        **loss_kwargs,
    ) -> None:
        if damping < 0:
            raise ValueError(f"damping must be >= 0 (TRPO's code uses 0.1); got {damping}")
        if int(cg_iters) != cg_iters or cg_iters < 1:
            raise ValueError(f"cg_iters must be a positive integer (the paper uses 10); got {cg_iters}")
        if cg_residual_tol < 0:
            raise ValueError(f"cg_residual_tol must be >= 0; got {cg_residual_tol}")
        if kl_samples < 1:
            raise ValueError(f"kl_samples must be >= 1; got {kl_samples}")
        super().__init__(actor_network, critic_network, **loss_kwargs)
        self.damping = float(damping)
        self.cg_iters, self.cg_residual_tol = int(cg_iters), float(cg_residual_tol)
        self.kl_samples = int(kl_samples)

    @staticmethod
    def check_radius(name: str, value: float) -> None:
        """The trust region's size (``delta`` / ``step_size``) must be positive."""
        if not value > 0:
            raise ValueError(f"{name} must be > 0 (the paper uses 0.01); got {value}")

    @property
    def out_keys(self):
        if self._out_keys is None:
            keys = ["surrogate", "kl_approx", "entropy"]
            self._out_keys = keys + (["loss_critic", "explained_variance"] if self._has_critic else [])
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        return self._losses(tensordict)

    def critic_loss(self, tensordict: TensorDictBase) -> TensorDict:
        """``loss_critic`` and ``explained_variance`` only, without the actor's forward pass that ``forward`` spends
        on its diagnostics: for the critic's minibatch steps (the value target must be in the data, e.g. from the
        value estimator run once on the batch)."""
        return self._losses(tensordict, actor=False)

    def _losses(self, tensordict: TensorDictBase, actor: bool = True) -> TensorDict:
        """The critic loss (with grad) and, with ``actor``, the detached surrogate / KL / entropy diagnostics."""
        td = tensordict.clone(False)
        out = TensorDict()
        if not actor and not self._has_critic:
            raise ValueError(f"{type(self).__name__} has no critic loss: pass critic_network (and critic_coeff > 0)")
        if actor:
            advantage = self._advantage(td).detach()
            if self.normalize_advantage and advantage.numel() > 1:
                advantage = standardize(advantage)
            with torch.no_grad():
                log_weight, dist, kl_approx, _ = self._ratio_terms(td, advantage.shape[:-1])
                if log_weight.shape != advantage.shape:
                    _check_advantage_broadcast(advantage, log_weight)
                out["surrogate"] = self._reduce_loss(log_weight.exp() * advantage, td, reduction="mean")
                out["kl_approx"] = -log_weight.mean() if kl_approx is None else kl_approx.mean()
                out["entropy"] = self._entropy_terms(dist, advantage.shape[:-1])[0].mean()
        if self._has_critic:
            loss_critic, _, explained = self.loss_critic(td)
            out["loss_critic"] = self._reduce(loss_critic, td)
            if explained is not None:
                out["explained_variance"] = explained
        return out

    def step(self, tensordict: TensorDictBase) -> TensorDict:
        """One update of the actor's parameters, in place; returns the diagnostics."""
        prob = NaturalGradientProblem(self, tensordict.clone(False), self.kl_samples)
        surrogate0, g, s, shs, cg = prob.direction()
        nan = torch.full((), float("nan"), dtype=g.dtype, device=g.device)
        metrics, accepted = self.take_step(prob, surrogate0, g, s, shs)
        if not accepted:
            prob.snapshot.restore()
        metrics["cg_residual"] = nan if cg is None else cg.residual.detach()
        metrics["cg_iterations"] = torch.tensor(0 if cg is None else cg.iterations, device=g.device)
        metrics["surrogate"] = surrogate0
        return TensorDict(metrics, batch_size=[])

    def take_step(
        self, problem: NaturalGradientProblem, surrogate0: torch.Tensor, g: torch.Tensor, s: torch.Tensor,
        shs: torch.Tensor,
    ) -> tuple[dict[str, torch.Tensor], bool]:  # fmt: skip
        """Move the actor along the direction ``s`` (``g = grad L``, ``shs = s^T F s``, ``surrogate0 = L(theta_0)``);
        return the step's diagnostics and whether it is accepted (the parameters are restored when not)."""
        raise NotImplementedError(f"{type(self).__name__} must implement take_step")


class NaturalGradientProblem:
    """One batch's closures: the surrogate ``L(theta)``, the mean ``KL(pi_old || pi_theta)`` (or, with the loss's
    ``kl_direction="new_old"``, ``KL(pi_theta || pi_old)``; with ``kl_action_reduction="mean"``, divided by the
    number of action dimensions) and the parameters. A composite policy's KL is the sum of its heads' KLs (the KL
    of the joint, factorised policy)."""

    def __init__(self, loss: TrustRegionLoss, td: TensorDictBase, kl_samples: int) -> None:
        self.loss, self.td, self.kl_samples = loss, td, kl_samples
        with torch.no_grad():
            advantage = loss._advantage(td)
            if loss.normalize_advantage and advantage.numel() > 1:
                advantage = standardize(advantage)
        self.advantage = advantage.detach()
        self.adv_shape = advantage.shape[:-1]
        loss._require(td, "sample_log_prob", "build the actor with return_log_prob=True")
        loss._require(td, "action", "the behaviour action must be stored with the data")
        params = loss._actor_parameters()
        if not params:
            raise ValueError("the actor has no trainable parameters to update")
        self.snapshot = ParameterSnapshot(params)
        source = loss.actor_network_params if loss.functional else TensorDict.from_module(loss.actor_network)
        old_params = source.detach().clone()  # a copy: the old policy must not move with the in-place steps
        with torch.no_grad(), old_params.to_module(loss.actor_network, preserve_module_state=False):
            self.old_dist = loss.actor_network.get_dist(td)
        self._samples = {}

    def surrogate(self) -> torch.Tensor:
        log_weight = self.loss._log_weight(self.td, adv_shape=self.adv_shape)[0]
        if log_weight.shape != self.advantage.shape:
            _check_advantage_broadcast(self.advantage, log_weight)  # a flat [B] advantage: TorchRL's error
        return self.loss._reduce_loss(log_weight.exp() * self.advantage, self.td, reduction="mean")

    def mean_kl(self) -> torch.Tensor:
        new = self.loss._dist(self.td)
        new_old = self.loss.kl_direction == "new_old"
        mean_over_dims = self.loss.kl_action_reduction == "mean"  # sb3-contrib's convention
        if mean_over_dims and isinstance(new, CompositeDistribution):
            raise ValueError("kl_action_reduction='mean' averages one action's dimensions; a composite policy has "
                             "several heads: use kl_action_reduction='sum'")
        kl = 0.0
        for (name, old_head), (_, new_head) in zip(_heads(self.old_dist), _heads(new), strict=True):
            if new_old:  # KL(pi_theta || pi_old): closed form only
                try:
                    head_kl = kl_divergence(new_head, old_head, method="analytic")
                except NotImplementedError as err:
                    raise ValueError("kl_direction='new_old' needs a closed-form KL for this policy's distribution; "
                                     "use kl_direction='old_new'") from err
            else:
                head_kl = self._old_new_kl(name, old_head, new_head)
            dims = math.prod(new_head.event_shape) * head_kl.numel() // max(math.prod(self.adv_shape), 1)
            kl = kl + sum_to_batch(head_kl, self.adv_shape, "KL").unsqueeze(-1)
        if mean_over_dims:  # the per-dimension average: dims action dimensions per sample
            kl = kl / dims
        return self.loss._reduce_loss(kl, self.td, reduction="mean")

    def _old_new_kl(self, name, old, new) -> torch.Tensor:
        """``KL(pi_old || new)``: closed form when there is one, else a Monte Carlo estimate on samples drawn once."""
        if name not in self._samples:
            try:
                return kl_divergence(old, new, method="analytic")
            except NotImplementedError:  # sample once, so that the KL is a deterministic function of theta
                with torch.no_grad():
                    self._samples[name] = old.sample((self.kl_samples,))
        return kl_divergence(old, new, method="sample", samples=self._samples[name])

    def direction(self):
        loss = self.loss
        return natural_gradient_direction(
            self.surrogate, self.mean_kl, self.snapshot.params,
            damping=loss.damping, cg_iters=loss.cg_iters, cg_residual_tol=loss.cg_residual_tol,
        )  # fmt: skip

    @torch.no_grad()
    def evaluate(self, step: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Move to ``theta_0 + step`` and return ``(L(theta), mean KL)`` there."""
        self.snapshot.move(step)
        return self.surrogate(), self.mean_kl()
