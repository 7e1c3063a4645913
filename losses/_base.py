"""The shared plumbing of the policy-gradient losses: keys, functional parameters, value estimators, critic.

A thin layer over :class:`torchrl.objectives.LossModule` so that :class:`ReinforceLoss`, :class:`PPOLoss`,
:class:`TRPOLoss` and :class:`NPGLoss` read the same TensorDict keys as TorchRL's ``ClipPPOLoss`` (a TorchRL
loss and ours swap in the same loop) and keep their math in :mod:`rlblocks.losses.functional`.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, composite_lp_aggregate
from tensordict.utils import NestedKey
from torch import Tensor
from torch import distributions as D
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, default_value_kwargs, distance_loss
from torchrl.objectives.value import GAE, TD0Estimator, TD1Estimator, TDLambdaEstimator, ValueEstimatorBase

from ._shapes import as_column, entropy_column, sum_to_batch
from .functional import explained_variance

__all__ = ["PolicyGradientLossBase"]

_ESTIMATORS = {
    ValueEstimators.TD0: TD0Estimator,
    ValueEstimators.TD1: TD1Estimator,
    ValueEstimators.TDLambda: TDLambdaEstimator,
    ValueEstimators.GAE: GAE,
}
_CRITIC_LOSSES = ("l1", "l2", "smooth_l1")


class PolicyGradientLossBase(LossModule):
    """Actor (+ optional critic) loss base: TorchRL's keys, ``set_keys``, ``make_value_estimator``, critic loss.

    Not used directly; see :class:`ReinforceLoss`, :class:`PPOLoss`, :class:`TRPOLoss`, :class:`NPGLoss`.
    """

    @dataclass
    class _AcceptedKeys:
        """TensorDict keys, renamed through ``loss.set_keys(name=key)``; the defaults are TorchRL's.

        ``advantage``, ``value_target``, ``value`` ("state_value"), ``sample_log_prob`` (the behaviour
        policy's log-prob: "action_log_prob", or "sample_log_prob" under ``composite_lp_aggregate()``),
        ``action``; ``reward``, ``done`` and ``terminated`` are read under ``"next"``.
        """

        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = "state_value"
        sample_log_prob: NestedKey | None = None
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

        def __post_init__(self):
            if self.sample_log_prob is None:
                self.sample_log_prob = "sample_log_prob" if composite_lp_aggregate(nowarn=True) else "action_log_prob"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.GAE
    SUPPORTED_VALUE_ESTIMATORS = tuple(_ESTIMATORS)

    actor_network: TensorDictModule
    critic_network: TensorDictModule | None
    actor_network_params: TensorDictParams
    critic_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_critic_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule | None,
        *,
        critic_coeff: float,
        loss_critic_type: str,
        normalize_advantage: bool,
        functional: bool,
        reduction: str,
    ) -> None:
        if not hasattr(actor_network, "get_dist"):
            raise TypeError(
                "actor_network must be a probabilistic module with get_dist (e.g. torchrl.modules.ProbabilisticActor);"
                f" got {type(actor_network).__name__}"
            )
        if loss_critic_type not in _CRITIC_LOSSES:
            raise ValueError(f"loss_critic_type must be one of {_CRITIC_LOSSES}; got {loss_critic_type!r}")
        if critic_coeff < 0:
            raise ValueError(f"critic_coeff must be >= 0; got {critic_coeff}")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none'; got {reduction!r}")
        super().__init__()
        self._functional = functional
        if functional:
            self.convert_to_functional(actor_network, "actor_network")
            if critic_network is not None:
                self.convert_to_functional(critic_network, "critic_network")
            else:
                self.critic_network = None
                self.critic_network_params = None
        else:
            self.actor_network, self.actor_network_params = actor_network, None
            self.critic_network, self.critic_network_params = critic_network, None
        self.loss_critic_type = loss_critic_type
        self.normalize_advantage = normalize_advantage
        self.reduction = reduction
        self._in_keys = None
        device = next(iter(self.parameters()), torch.empty(())).device
        self.register_buffer("critic_coeff", torch.tensor(float(critic_coeff), device=device))
        try:  # follow the actor's own key names, as TorchRL's losses do
            log_prob_keys, action_keys = actor_network.log_prob_keys, actor_network.dist_sample_keys
            if len(log_prob_keys) == 1 and len(action_keys) == 1:
                self.set_keys(sample_log_prob=log_prob_keys[0], action=action_keys[0])
        except AttributeError:
            pass

    @property
    def functional(self) -> bool:
        return self._functional

    # ------------------------------------------------------------------ keys
    def _set_in_keys(self) -> None:
        keys = list(self.actor_network.in_keys)
        if self.critic_network is not None:
            keys += list(self.critic_network.in_keys)
            keys += [("next", k) for k in self.critic_network.in_keys]
        k = self.tensor_keys
        keys += [k.action, k.sample_log_prob, ("next", k.reward), ("next", k.done), ("next", k.terminated)]
        self._in_keys = list(dict.fromkeys(keys))

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if getattr(self, "_value_estimator", None) is not None:
            k = self.tensor_keys
            self._value_estimator.set_keys(
                advantage=k.advantage, value_target=k.value_target, value=k.value,
                reward=k.reward, done=k.done, terminated=k.terminated,
            )  # fmt: skip
        self._set_in_keys()

    # ------------------------------------------------------------------ value estimation
    def make_value_estimator(self, value_type: ValueEstimators | ValueEstimatorBase | None = None, **hyperparams):
        """Choose the advantage estimator: ``ValueEstimators.GAE`` (default; Schulman et al. 2016),
        ``TDLambda``, ``TD1`` or ``TD0`` from :mod:`torchrl.objectives.value`, built on the critic with TorchRL's
        defaults (``gamma=0.99``, ``lmbda=0.95``) overridden by ``hyperparams``; or a ready estimator instance."""
        if value_type is None:
            value_type = self.default_value_estimator
        if isinstance(value_type, ValueEstimatorBase) or (
            isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase)
        ):
            LossModule.make_value_estimator(self, value_type, **hyperparams)
            self._forward_value_estimator_keys()
            return self
        if value_type not in _ESTIMATORS:
            names = [v.name for v in _ESTIMATORS]
            raise NotImplementedError(f"{type(self).__name__} supports the value estimators {names}; got {value_type}")
        if self.critic_network is None:
            raise ValueError(
                f"{value_type.name} needs a critic: pass critic_network to {type(self).__name__}, "
                "or write the advantage into the data yourself"
            )
        hp = dict(default_value_kwargs(value_type))
        hp.update(hyperparams)
        hp.setdefault("device", self._default_device)
        self._value_estimator = _ESTIMATORS[value_type](value_network=self.critic_network, **hp)
        self.value_type = value_type
        self._forward_value_estimator_keys()
        return self

    def _run_value_estimator(self, td: TensorDictBase) -> None:
        k = self.tensor_keys
        if self.critic_network is None:
            raise KeyError(
                f"the data has no {k.advantage!r} entry and {type(self).__name__} has no critic to "
                "estimate it: pass critic_network, or compute the advantage first (e.g. with torchrl's GAE)"
            )
        if ("next", k.reward) not in td.keys(include_nested=True):
            raise KeyError(
                f"the data has no {k.advantage!r} entry (rename it with set_keys(advantage=...)) and no "
                f"('next', {k.reward!r}) for the value estimator to compute it from"
            )
        if self._functional:
            self.value_estimator(td, params=self.critic_network_params.detach(),
                                 target_params=self.critic_network_params.detach())  # fmt: skip
        else:
            self.value_estimator(td)

    def _advantage(self, td: TensorDictBase) -> Tensor:
        """The ``[*B, 1]`` advantage: read from the data, else written there by the value estimator."""
        adv = td.get(self.tensor_keys.advantage, None)
        if adv is None:
            self._run_value_estimator(td)
            adv = td.get(self.tensor_keys.advantage)
        return self._as_column(adv, td, "advantage")

    _as_column = staticmethod(as_column)

    # ------------------------------------------------------------------ actor
    def _actor_params_context(self):
        if not self._functional:
            return contextlib.nullcontext()
        return self.actor_network_params.to_module(self.actor_network, preserve_module_state=False)

    def _actor_parameters(self) -> list[Tensor]:
        """The actor's trainable parameters (the tensors the natural-gradient steps write)."""
        if self._functional:
            params = self.actor_network_params.values(include_nested=True, leaves_only=True)
        else:
            params = self.actor_network.parameters()
        return [p for p in params if isinstance(p, torch.nn.Parameter) and p.requires_grad]

    def _dist(self, td: TensorDictBase) -> D.Distribution:
        with self._actor_params_context():
            return self.actor_network.get_dist(td)

    def _log_prob(self, dist: D.Distribution, td: TensorDictBase) -> Tensor:
        """``log pi(a|s)`` of the stored action, shaped ``[*B, 1]``."""
        action = td.get(self.tensor_keys.action, None)
        if action is None:
            raise KeyError(
                f"the data has no action entry {self.tensor_keys.action!r}; rename it with set_keys(action=...)"
            )
        if action.requires_grad:
            raise RuntimeError(f"the stored action {self.tensor_keys.action!r} requires grad; detach it")
        return sum_to_batch(dist.log_prob(action), td.batch_size, "log pi(a|s)").unsqueeze(-1)

    def _old_log_prob(self, td: TensorDictBase) -> Tensor:
        """The behaviour policy's stored ``log pi_old(a|s)``, shaped ``[*B, 1]``."""
        key = self.tensor_keys.sample_log_prob
        lp = td.get(key, None)
        if lp is None:
            raise KeyError(
                f"the data has no behaviour log-prob {key!r}: build the actor with return_log_prob=True, "
                "or rename the entry with set_keys(sample_log_prob=...)"
            )
        if lp.requires_grad:
            raise RuntimeError(f"the stored log-prob {key!r} requires grad; collect data under torch.no_grad()")
        return sum_to_batch(lp, td.batch_size, f"{key!r}").unsqueeze(-1)

    _entropy = staticmethod(entropy_column)

    # ------------------------------------------------------------------ critic
    def _critic_value(self, td: TensorDictBase) -> Tensor:
        """``V_phi(s)`` under the loss's critic parameters, shaped ``[*B, 1]`` (the data is not modified)."""
        with (
            self.critic_network_params.to_module(self.critic_network, preserve_module_state=False)
            if self._functional
            else contextlib.nullcontext()
        ):
            value = self.critic_network(td.clone(False)).get(self.tensor_keys.value, None)
        if value is None:
            raise KeyError(
                f"the critic did not write {self.tensor_keys.value!r}; match its out_keys or set_keys(value=...)"
            )
        return self._as_column(value, td, "the critic's output")

    def _critic_loss(self, td: TensorDictBase, clip_value: float | None = None) -> tuple[Tensor, dict]:
        """``critic_coeff * l(V(s), value_target)`` per sample (``[*B, 1]``) and detached diagnostics."""
        k = self.tensor_keys
        target = td.get(k.value_target, None)
        if target is None:
            raise KeyError(
                f"the data has no value target {k.value_target!r}: the value estimators (GAE, TD(lambda)) write it, "
                "or rename the entry with set_keys(value_target=...)"
            )
        old_value = td.get(k.value, None) if clip_value is not None else None
        if clip_value is not None and old_value is None:
            raise KeyError(f"clip_value needs the data's old state value {k.value!r}")
        value = self._critic_value(td)
        target = self._as_column(target, td, "value_target")
        loss = distance_loss(target, value, loss_function=self.loss_critic_type)
        info = {"explained_variance": explained_variance(value, target).mean()}
        if clip_value is not None:
            old_value = self._as_column(old_value, td, "state_value")
            delta = value - old_value
            delta_clipped = delta.clamp(-clip_value, clip_value)
            loss_clipped = distance_loss(target, old_value + delta_clipped, loss_function=self.loss_critic_type)
            loss = torch.maximum(loss, loss_clipped)
            info["value_clip_fraction"] = (delta != delta_clipped).to(value.dtype).mean().detach()
        return self.critic_coeff * loss, info

    def _reduce(self, loss: Tensor, td: TensorDictBase) -> Tensor:
        out = self._reduce_loss(loss, td)
        return out.squeeze(-1) if self.reduction == "none" else out
