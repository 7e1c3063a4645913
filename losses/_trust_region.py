"""The machinery TRPO and NPG share: one batch's surrogate / KL closures, validation, and the critic forward.

See :mod:`rlblocks.losses.trpo` (Schulman et al. 2015) and :mod:`rlblocks.losses.npg` (Kakade 2001).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import CompositeDistribution
from torch import distributions as D
from torchrl.objectives.ppo import _check_advantage_broadcast

from ._base import PolicyGradientLossBase
from ._shapes import sum_to_batch
from .functional import kl_divergence, standardize
from .natural_gradient import ParameterSnapshot, natural_gradient_direction


def _heads(dist) -> list[tuple[object, D.Distribution]]:
    """A composite (multi-head) policy's ``(name, distribution)`` pairs; a single distribution as one head."""
    return list(dist.dists.items()) if isinstance(dist, CompositeDistribution) else [(None, dist)]


class _NaturalGradientProblem:
    """One batch's closures: the surrogate ``L(theta)``, the mean ``KL(pi_old || pi_theta)`` (or, with the loss's
    ``kl_direction="new_old"``, ``KL(pi_theta || pi_old)``; with ``kl_action_reduction="mean"``, divided by the
    number of action dimensions) and the parameters. A composite policy's KL is the sum of its heads' KLs (the KL
    of the joint, factorised policy)."""

    def __init__(self, loss: PolicyGradientLossBase, td: TensorDictBase, kl_samples: int) -> None:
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
        new_old = getattr(self.loss, "kl_direction", "old_new") == "new_old"
        mean_over_dims = getattr(self.loss, "kl_action_reduction", "sum") == "mean"  # sb3-contrib's convention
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


def _validate(
    delta_name: str, delta: float, damping: float, cg_iters: int, cg_residual_tol: float, kl_samples: int
) -> None:
    """The hyper-parameters TRPO and NPG share, with errors that name the paper's defaults."""
    if not delta > 0:
        raise ValueError(f"{delta_name} must be > 0 (the paper uses 0.01); got {delta}")
    if damping < 0:
        raise ValueError(f"damping must be >= 0 (TRPO's code uses 0.1); got {damping}")
    if int(cg_iters) != cg_iters or cg_iters < 1:
        raise ValueError(f"cg_iters must be a positive integer (the paper uses 10); got {cg_iters}")
    if cg_residual_tol < 0:
        raise ValueError(f"cg_residual_tol must be >= 0; got {cg_residual_tol}")
    if kl_samples < 1:
        raise ValueError(f"kl_samples must be >= 1; got {kl_samples}")


def _forward(loss: PolicyGradientLossBase, tensordict: TensorDictBase, actor: bool = True) -> TensorDict:
    """The critic loss (with grad) and, with ``actor``, the detached surrogate / KL / entropy diagnostics."""
    td = tensordict.clone(False)
    out = TensorDict()
    if not actor and not loss._has_critic:
        raise ValueError(f"{type(loss).__name__} has no critic loss: pass critic_network (and critic_coeff > 0)")
    if actor:
        advantage = loss._advantage(td).detach()
        if loss.normalize_advantage and advantage.numel() > 1:
            advantage = standardize(advantage)
        with torch.no_grad():
            log_weight, dist, kl_approx, _ = loss._ratio_terms(td, advantage.shape[:-1])
            if log_weight.shape != advantage.shape:
                _check_advantage_broadcast(advantage, log_weight)
            out["surrogate"] = loss._reduce_loss(log_weight.exp() * advantage, td, reduction="mean")
            out["kl_approx"] = -log_weight.mean() if kl_approx is None else kl_approx.mean()
            out["entropy"] = loss._entropy_terms(dist, advantage.shape[:-1])[0].mean()
    if loss._has_critic:
        loss_critic, _, explained = loss.loss_critic(td)
        out["loss_critic"] = loss._reduce(loss_critic, td)
        if explained is not None:
            out["explained_variance"] = explained
    return out


_DOC_COMMON = """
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


def _out_keys(loss: PolicyGradientLossBase) -> list[str]:
    if loss._out_keys is None:
        keys = ["surrogate", "kl_approx", "entropy"]
        loss._out_keys = keys + (["loss_critic", "explained_variance"] if loss._has_critic else [])
    return loss._out_keys


def _critic_loss(loss: PolicyGradientLossBase, tensordict: TensorDictBase) -> TensorDict:
    """``loss_critic`` and ``explained_variance`` only, without the actor's forward pass that ``forward`` spends
    on its diagnostics: for the critic's minibatch steps (the value target must be in the data, e.g. from the
    value estimator run once on the batch)."""
    return _forward(loss, tensordict, actor=False)
