"""A lean collection-time twin of a diagonal-Gaussian ``ProbabilisticActor``: same parameters, same samples' law.

A TorchRL ``ProbabilisticActor`` builds a ``torch.distributions`` object on every call (parameter validation,
``Independent`` wrapping, the sample and its log-prob through the generic machinery). In a CPU collector loop
over a small network that bookkeeping costs as much as the network (``bench/policy_gradient_ablation.py``). For the
common diagonal Gaussian ``a ~ N(mu(s), diag(sigma(s)^2))`` the sample and its log-density are two lines:

    a = mu + sigma * eps,   eps ~ N(0, I)
    log pi(a|s) = sum_i [ -eps_i^2 / 2 - log sigma_i - log(2 pi) / 2 ]

:class:`GaussianSampler` computes exactly that from the actor's own parameter module (no copy: a weight update of
the actor is seen at once), writes TorchRL's keys (``loc``, ``scale``, the action, its log-prob) and follows
TorchRL's exploration type (``DETERMINISTIC`` / ``MODE`` / ``MEAN``: the mean). When the parameter module is an MLP with
``AddStateIndependentNormalScale`` (the recipes' actor), it runs on plain tensors (:class:`MLPLayers`: ``F.linear``
and the activation, no module or TensorDict calls per layer), with the same numbers. Use it as the collector's policy
and the ``ProbabilisticActor`` in the loss, whose ``get_dist`` gives the same log-prob for the same action.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModuleBase
from torch import Tensor, nn
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import IndependentNormal

__all__ = ["GaussianSampler", "MLPLayers", "collection_policy", "mlp_leaves"]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_MEAN_TYPES = (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN)


_ACTIVATIONS = {nn.Tanh: "tanh", nn.ReLU: "relu"}


def mlp_leaves(module: nn.Module) -> list[nn.Module]:
    """The leaf modules of nested ``nn.Sequential``s, in order (a non-Sequential module is its own leaf)."""
    if isinstance(module, nn.Sequential):
        return [leaf for child in module for leaf in mlp_leaves(child)]
    return [module]


class MLPLayers:
    """The ``Linear`` layers of an MLP (``nn.Sequential``s of ``Linear`` and one kind of activation between them,
    nested or not; ``tail``: a last module of these types is kept apart as ``self.tail``) with a forward on plain
    tensors and a hand-written backward, over the layers' own parameters (the collection path of
    :class:`GaussianSampler` and :class:`rlblocks.losses.fused_ppo_update.FusedPPOUpdate`).

    Raises TypeError naming the layers when they are not such an MLP."""

    def __init__(self, module: nn.Module, what: str, tail: tuple[type, ...] = ()):
        leaves = mlp_leaves(module)
        self.tail = leaves[-1] if tail and leaves and isinstance(leaves[-1], tail) else None
        if self.tail is not None:
            leaves = leaves[:-1]
        linears, acts = leaves[0::2], leaves[1::2]
        if not leaves or not all(type(m) is nn.Linear for m in linears) or not all(
            type(m) in _ACTIVATIONS for m in acts
        ) or len(linears) != len(acts) + 1 or len({type(m) for m in acts}) > 1:
            names = [type(m).__name__ for m in leaves]
            raise TypeError(f"the {what} must be an MLP (Linear layers with Tanh or ReLU between them); it is {names}")
        if any(m.bias is None for m in linears):
            raise TypeError(f"the {what} must have a bias in every Linear layer")
        self.linears = linears
        self.activation = _ACTIVATIONS[type(acts[0])] if acts else None

    def parameters(self) -> list[Tensor]:
        return [p for m in self.linears for p in (m.weight, m.bias)]

    def forward(self, x: Tensor) -> tuple[Tensor, list[Tensor]]:
        """The output and the input of every layer (what :meth:`backward` needs)."""
        inputs = [x]
        act = torch.tanh if self.activation == "tanh" else torch.relu
        last = len(self.linears) - 1
        for i, m in enumerate(self.linears):
            x = F.linear(x, m.weight, m.bias)
            if i < last:
                x = act(x)
                inputs.append(x)
        return x, inputs

    def backward(self, grad: Tensor, inputs: list[Tensor], grads: list[Tensor]) -> None:
        """Write ``d loss / d (weight, bias)`` of every layer into ``grads`` (the layout of :meth:`parameters`),
        given ``grad = d loss / d output`` and the ``inputs`` of :meth:`forward`."""
        for i in range(len(self.linears) - 1, -1, -1):
            torch.mm(grad.t(), inputs[i], out=grads[2 * i])
            torch.sum(grad, 0, out=grads[2 * i + 1])
            if i:
                grad = torch.mm(grad, self.linears[i].weight)
                if self.activation == "tanh":
                    grad = torch.ops.aten.tanh_backward(grad, inputs[i])
                else:
                    grad = torch.ops.aten.threshold_backward(grad, inputs[i], 0)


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
        self.mlp = None  # an MLP + state-independent log-std: computed on plain tensors (no module or TensorDict calls)
        try:
            mlp = MLPLayers(params_module.module, "actor", tail=(AddStateIndependentNormalScale,))
        except TypeError:
            mlp = None
        if mlp is not None and mlp.tail is not None and mlp.tail.scale_mapping == "exp" and len(self.in_keys) == 1:
            self.mlp = mlp
        self.out_keys = [self.loc_key, self.scale_key, self.action_key]
        if self.log_prob_key is not None:
            self.out_keys.append(self.log_prob_key)

    def sample(self, obs: Tensor, mean: bool = False) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(loc, scale, action, log_prob)`` for the observations ``obs`` on plain tensors (``mean``: the action is
        ``loc``), drawing ``eps`` as :meth:`forward` does. Only where ``self.mlp`` is set (the plain-tensor path);
        else a TypeError."""
        if self.mlp is None:
            raise TypeError("GaussianSampler.sample needs an MLP actor with AddStateIndependentNormalScale (exp): "
                            "call the sampler on a TensorDict instead")
        loc = self.mlp.forward(obs)[0]
        tail = self.mlp.tail  # AddStateIndependentNormalScale's exp(log_std).clamp_min(scale_lb), broadcast to loc
        scale = tail.state_independent_scale.exp().clamp_min(tail.scale_lb).expand_as(loc).clone()
        return (loc, scale, *self._draw(loc, scale, mean))

    @staticmethod
    def _draw(loc: Tensor, scale: Tensor, mean: bool) -> tuple[Tensor, Tensor]:
        if mean:
            eps, action = torch.zeros_like(loc), loc
        else:
            eps = torch.randn_like(loc)
            action = loc + scale * eps
        log_prob = (-0.5 * eps.square() - scale.log()).sum(-1) - _HALF_LOG_2PI * loc.shape[-1]
        return action, log_prob

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mean = exploration_type() in _MEAN_TYPES
        if self.mlp is None:
            self.params_module(tensordict)
            loc, scale = tensordict.get(self.loc_key), tensordict.get(self.scale_key)
            action, log_prob = self._draw(loc, scale, mean)
        else:
            loc, scale, action, log_prob = self.sample(tensordict.get(self.in_keys[0]), mean)
            tensordict.set(self.loc_key, loc)
            tensordict.set(self.scale_key, scale)
        tensordict.set(self.action_key, action)
        if self.log_prob_key is not None:
            tensordict.set(self.log_prob_key, log_prob)
        return tensordict


def collection_policy(actor):
    """The collector's policy for ``actor``: a :class:`GaussianSampler` over its own parameters when it is a diagonal
    Gaussian (the same law of samples at about half the per-step cost), else ``actor`` itself."""
    try:
        return GaussianSampler(actor)
    except TypeError:
        return actor
