"""The shared plumbing of the policy-gradient losses: TorchRL's PPO contract under our validation and math.

:class:`PolicyGradientLossBase` subclasses TorchRL's :class:`torchrl.objectives.PPOLoss` (the base of its
``ClipPPOLoss``) for the contract a TorchRL user expects of a swapped-in loss: the keys and ``set_keys`` (lists of
keys for composite actions), ``device=``, ``separate_losses``, ``reduction=None``, functional parameters,
composite (multi-head) log-probabilities and entropies, every value estimator of ``make_value_estimator``, the
public ``loss_critic(td)`` and keyword-tensor calls (``dispatch``). :class:`ReinforceLoss`, :class:`PPOLoss`,
:class:`TRPOLoss` and :class:`NPGLoss` write their objectives over :mod:`rlblocks.losses.functional`.
"""

from __future__ import annotations

import contextlib
import math

import torch
from tensordict import TensorDictBase, is_tensor_collection
from tensordict.nn import CompositeDistribution, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torch import distributions as D
from torchrl.objectives import PPOLoss as TorchRLPPOLoss
from torchrl.objectives.utils import _sum_td_features
from torchrl.objectives.value import ValueEstimatorBase

from ._shapes import as_column, entropy_column

__all__ = ["PolicyGradientLossBase", "REDUCTIONS", "as_key_list"]

_CRITIC_LOSSES = ("l1", "l2", "smooth_l1")
REDUCTIONS = (None, "mean", "sum", "none")
_INLINED_HOOKS = (  # TorchRL methods that the lean paths of forward replicate inline
    "_log_weight", "_get_cur_log_prob", "_reduce_loss", "_standardize_advantage", "_weighted_loss_entropy",
)  # fmt: skip


def as_key_list(keys: NestedKey | list[NestedKey]) -> list[NestedKey]:
    """One nested key, or a list of them (composite actions), as a list."""
    return list(keys) if isinstance(keys, list) else [keys]


class PolicyGradientLossBase(TorchRLPPOLoss):
    """Actor (+ optional critic) loss base: TorchRL's PPO contract, with validation that names the fix.

    Not used directly; see :class:`ReinforceLoss`, :class:`PPOLoss`, :class:`TRPOLoss`, :class:`NPGLoss`. The keys
    (``loss.tensor_keys``, renamed through ``set_keys``) are TorchRL's: ``advantage``, ``value_target``, ``value``
    ("state_value"), ``sample_log_prob`` (the behaviour log-prob, or a list of per-head keys), ``action`` (or a
    list), and ``reward``, ``done``, ``terminated`` read under ``"next"``.
    """

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule | None,
        *,
        critic_coeff: float | None,
        loss_critic_type: str,
        normalize_advantage: bool,
        functional: bool,
        reduction: str | None,
        device: torch.device | str | None = None,
        separate_losses: bool = False,
        clip_value: float | Tensor | None = None,
        **torchrl_options,
    ) -> None:
        if not hasattr(actor_network, "get_dist"):
            raise TypeError(
                "actor_network must be a probabilistic module with get_dist (e.g. torchrl.modules.ProbabilisticActor);"
                f" got {type(actor_network).__name__}"
            )
        if loss_critic_type not in _CRITIC_LOSSES:
            raise ValueError(f"loss_critic_type must be one of {_CRITIC_LOSSES}; got {loss_critic_type!r}")
        if critic_coeff is not None and critic_coeff < 0:
            raise ValueError(f"critic_coeff must be >= 0 (or None for no critic loss); got {critic_coeff}")
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be 'mean' (or None, the same), 'sum' or 'none'; got {reduction!r}")
        super().__init__(
            actor_network,
            critic_network,
            critic_coeff=critic_coeff if critic_network is not None else None,
            loss_critic_type=loss_critic_type,
            normalize_advantage=normalize_advantage,
            functional=functional,
            reduction=reduction,
            device=None if device is None else torch.device(device),
            separate_losses=separate_losses,
            clip_value=clip_value,
            **torchrl_options,
        )
        # a subclass's override of one of them is called instead of the inline copy
        cls = type(self)
        self._overridden = frozenset(n for n in _INLINED_HOOKS if getattr(cls, n) is not getattr(TorchRLPPOLoss, n))

    def make_value_estimator(self, value_type=None, **hyperparams):
        """TorchRL's ``make_value_estimator`` (every estimator it offers: TD0, TD1, TDLambda, GAE, VTrace, MAGAE, or
        an estimator class / instance), checking first that there is a critic for it; returns the loss."""
        if self.critic_network is None and not isinstance(value_type, ValueEstimatorBase):
            name = getattr(value_type or self.default_value_estimator, "name", value_type)
            raise ValueError(
                f"{name} needs a critic: pass critic_network to "
                f"{type(self).__name__}, or write the advantage into the data yourself"
            )
        super().make_value_estimator(value_type, **hyperparams)
        return self

    # ------------------------------------------------------------------ keys and checks
    def _require(self, td: TensorDictBase, name: str, hint: str) -> None:
        """Raise a KeyError naming ``set_keys`` when an entry ``tensor_keys.<name>`` (or one of a list) is missing."""
        for key in as_key_list(getattr(self.tensor_keys, name)):
            if td.get(key, None) is None:
                raise KeyError(f"the data has no {name} entry {key!r}: {hint}, or rename it with set_keys({name}=...)")

    def _advantage(self, td: TensorDictBase) -> Tensor:
        """The advantage as the data holds it (``[*B, 1]``), else written there by the value estimator."""
        k = self.tensor_keys
        adv = td.get(k.advantage, None)
        if adv is None:
            if self.critic_network is None:
                raise KeyError(
                    f"the data has no {k.advantage!r} entry and {type(self).__name__} has no critic to "
                    "estimate it: pass critic_network, or compute the advantage first (e.g. with torchrl's GAE)"
                )
            reward = k.reward[0] if isinstance(k.reward, list) else k.reward
            if td.get(("next", reward), None) is None:
                raise KeyError(
                    f"the data has no {k.advantage!r} entry (rename it with set_keys(advantage=...)) and no "
                    f"('next', {reward!r}) for the value estimator to compute it from"
                )
            self.value_estimator(
                td,
                params=self._cached_critic_network_params_detached,
                target_params=self.target_critic_network_params,
            )
            adv = td.get(k.advantage)
        return adv

    def _check_finite(self, x: Tensor, key: NestedKey, fix: str, total: Tensor | None = None) -> None:
        """Raise a ValueError naming ``key`` and ``fix`` when ``x`` has a NaN or infinite entry. ``total``: its sum or
        mean if already computed. A finite sum means finite entries, so only a non-finite one (NaN / inf, or an
        overflow of finite entries) needs the entry-wise check."""
        if total is None:
            total = x.sum()
        if not math.isfinite(total.item()) and not bool(torch.isfinite(x).all()):
            raise ValueError(f"the data's {key!r} has NaN or infinite entries: {fix}")

    def _ratio_terms(self, td: TensorDictBase, adv_shape: torch.Size):
        """``(log_weight, dist, kl_approx, log_is_weight)`` of TorchRL's PPO (composite actions summed over heads),
        after checking that the action and the behaviour log-prob are in the data. ``kl_approx`` is None where it is
        ``-log_weight`` (one action, no ``delay_actor``, no ``max_importance_ratio``: TorchRL's computation inline)."""
        k = self.tensor_keys
        if isinstance(k.sample_log_prob, list) or isinstance(k.action, list) or self.delay_actor or (
            self.max_importance_ratio is not None or "_log_weight" in self._overridden
            or "_get_cur_log_prob" in self._overridden
        ):  # fmt: skip
            self._require(td, "sample_log_prob", "build the actor with return_log_prob=True")
            self._require(td, "action", "the behaviour action must be stored with the data")
            return self._log_weight(td, adv_shape=adv_shape)
        prev_log_prob = td.get(k.sample_log_prob, None, as_padded_tensor=True)
        if prev_log_prob is None:
            self._require(td, "sample_log_prob", "build the actor with return_log_prob=True")
        action = td.get(k.action, None, as_padded_tensor=True)
        if action is None:
            self._require(td, "action", "the behaviour action must be stored with the data")
        if prev_log_prob.requires_grad:
            raise RuntimeError(f"tensordict stored {k.sample_log_prob} requires grad.")
        dist = self._dist(td)
        if isinstance(dist, CompositeDistribution):  # several heads under one key: TorchRL's general path
            return self._log_weight(td, adv_shape=adv_shape)
        if action.requires_grad:
            raise RuntimeError(f"tensordict stored {k.action} requires grad.")
        log_weight = (dist.log_prob(action) - prev_log_prob).unsqueeze(-1)
        return log_weight, dist, None, None

    # ------------------------------------------------------------------ actor
    def _actor_params_context(self):
        if not self.functional:
            return contextlib.nullcontext()
        return self.actor_network_params.to_module(self.actor_network, preserve_module_state=False)

    def _actor_parameters(self) -> list[Tensor]:
        """The actor's trainable parameters (the tensors the natural-gradient steps write)."""
        if self.functional:
            params = self.actor_network_params.values(include_nested=True, leaves_only=True)
        else:
            params = self.actor_network.parameters()
        return [p for p in params if isinstance(p, torch.nn.Parameter) and p.requires_grad]

    def _dist(self, td: TensorDictBase) -> D.Distribution:
        with self._actor_params_context():
            return self.actor_network.get_dist(td)

    def _entropy_terms(
        self, dist: D.Distribution, adv_shape: torch.Size, column: bool = True
    ) -> tuple[Tensor, TensorDictBase | None]:
        """``(H, per_head)``: the entropy ``[*A, 1]`` (summed over heads; ``[*A]`` for a single distribution with
        ``column=False``) and, for a composite policy, TorchRL's per-head entropies. Closed form when the
        distribution has one, else ``-log pi(a~|s)`` on ``samples_mc_entropy`` samples (reparameterised when
        possible)."""
        if isinstance(dist, CompositeDistribution):
            per_head = self._get_entropy(dist, adv_shape=adv_shape)
            if is_tensor_collection(per_head):
                return _sum_td_features(per_head), per_head
            return per_head, None
        return entropy_column(dist, adv_shape, self.samples_mc_entropy, column), None

    # ------------------------------------------------------------------ critic
    def _critic_value(self, td: TensorDictBase, params=None) -> Tensor:
        """``V_phi(s)`` (``[*B, 1]``) under the loss's critic parameters, or ``params``; the data is not modified."""
        if params is None and self.functional:
            params = self.critic_network_params
        with params.to_module(self.critic_network, preserve_module_state=False) if params is not None else (
            contextlib.nullcontext()
        ):
            value = self.critic_network(td.clone(False)).get(self.tensor_keys.value, None)
        if value is None:
            raise KeyError(
                f"the critic did not write {self.tensor_keys.value!r}; match its out_keys or set_keys(value=...)"
            )
        return as_column(value, td.batch_size, "the critic's output")

    def _has_loss_mask(self, td: TensorDictBase) -> bool:
        """Whether the data holds one of the mask entries TorchRL's reduction reads (``loss_mask_key``)."""
        for key in self._loss_mask_keys():
            if td.get(key, None) is not None:
                return True
        return False

    def _reduce(self, loss: Tensor, td: TensorDictBase, masked: bool | None = None) -> Tensor:
        """TorchRL's reduction of a per-sample ``[*B, 1]`` loss: a scalar, or ``[*B]`` with ``reduction="none"``
        (a plain mean when the data holds no mask entry; ``masked``: :meth:`_has_loss_mask`, if already known)."""
        if self.reduction == "mean" and "_reduce_loss" not in self._overridden and not (
            self._has_loss_mask(td) if masked is None else masked
        ):
            return loss.mean()
        return self._reduce_loss(loss, td).squeeze(-1)
