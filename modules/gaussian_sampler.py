"""A lean collection-time twin of a diagonal-Gaussian ``ProbabilisticActor``: same parameters, same samples' law.

A TorchRL ``ProbabilisticActor`` builds a ``torch.distributions`` object on every call (parameter validation,
``Independent`` wrapping, the sample and its log-prob through the generic machinery). In a CPU collector loop
over a small network that bookkeeping costs as much as the network (``bench/policy_gradient_ablation.py``). For the
common diagonal Gaussian ``a ~ N(mu(s), diag(sigma(s)^2))`` the sample and its log-density are two lines:

    a = mu + sigma * eps,   eps ~ N(0, I)
    log pi(a|s) = sum_i [ -eps_i^2 / 2 - log sigma_i - log(2 pi) / 2 ]

:class:`GaussianSampler` computes exactly that from the actor's own parameter module (no copy: a weight update of
the actor is seen at once), writes TorchRL's keys (``loc``, ``scale``, the action, its log-prob) and follows
TorchRL's exploration type (``DETERMINISTIC`` / ``MODE`` / ``MEAN``: the mean). Use it as the collector's policy
and the ``ProbabilisticActor`` in the loss, whose ``get_dist`` gives the same log-prob for the same action.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import IndependentNormal

__all__ = ["GaussianSampler", "collection_policy"]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_MEAN_TYPES = (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN)


class GaussianSampler(TensorDictModuleBase):
    """Sample ``action ~ N(loc, diag(scale^2))`` and its log-prob with the parameter module of ``actor``.

    Args:
        actor: a ``torchrl.modules.ProbabilisticActor`` (or tensordict ``ProbabilisticTensorDictSequential``) whose
            distribution is ``torchrl.modules.IndependentNormal`` with ``tanh_loc=False`` over the ``loc`` and
            ``scale`` its first module writes, e.g. ``TensorDictModule(nn.Sequential(mlp,
            AddStateIndependentNormalScale(d)), in_keys=["observation"], out_keys=["loc", "scale"])``.
            Other distributions (TanhNormal, Categorical, ...): use the actor itself as the policy.
    """

    def __init__(self, actor) -> None:
        super().__init__()
        prob = getattr(actor, "module", None)
        if prob is None or len(prob) != 2 or not hasattr(prob[-1], "distribution_class"):
            raise TypeError(
                "actor must be a ProbabilisticActor(TensorDictModule(net -> loc, scale), in_keys=[loc, scale], "
                f"distribution_class=IndependentNormal); got {type(actor).__name__}"
            )
        params_module, dist_module = prob[0], prob[-1]
        if dist_module.distribution_class is not IndependentNormal:
            raise TypeError(
                f"GaussianSampler needs distribution_class=IndependentNormal; the actor uses "
                f"{getattr(dist_module.distribution_class, '__name__', dist_module.distribution_class)}: "
                "use the ProbabilisticActor itself as the policy"
            )
        if dist_module.distribution_kwargs.get("tanh_loc", False):
            raise TypeError("GaussianSampler samples around the raw loc: build the actor with tanh_loc=False")
        if list(params_module.out_keys) != list(dist_module.in_keys):
            raise TypeError(
                f"the actor's parameter module writes {params_module.out_keys} but its distribution reads "
                f"{dist_module.in_keys}: GaussianSampler needs one module writing (loc, scale)"
            )
        self.params_module = params_module
        self.loc_key, self.scale_key = params_module.out_keys
        (self.action_key,) = dist_module.dist_sample_keys
        self.log_prob_key = dist_module.log_prob_key if dist_module.return_log_prob else None
        self.in_keys = list(params_module.in_keys)
        self.out_keys = [self.loc_key, self.scale_key, self.action_key]
        if self.log_prob_key is not None:
            self.out_keys.append(self.log_prob_key)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.params_module(tensordict)
        loc, scale = tensordict.get(self.loc_key), tensordict.get(self.scale_key)
        if exploration_type() in _MEAN_TYPES:
            eps, action = torch.zeros_like(loc), loc
        else:
            eps = torch.randn_like(loc)
            action = loc + scale * eps
        tensordict.set(self.action_key, action)
        if self.log_prob_key is not None:
            log_prob = (-0.5 * eps.square() - scale.log()).sum(-1) - _HALF_LOG_2PI * loc.shape[-1]
            tensordict.set(self.log_prob_key, log_prob)
        return tensordict


def collection_policy(actor):
    """The collector's policy for ``actor``: a :class:`GaussianSampler` over its own parameters when it is a diagonal
    Gaussian (the same law of samples at about half the per-step cost), else ``actor`` itself."""
    try:
        return GaussianSampler(actor)
    except TypeError:
        return actor
