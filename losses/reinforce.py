"""REINFORCE (Williams 1992) with an optional learned state-value baseline, as a TorchRL loss."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from tensordict.nn import CompositeDistribution, TensorDictModule, dispatch
from torch import Tensor
from torchrl.objectives.utils import ValueEstimators, _clip_value_loss, _sum_td_features, distance_loss

from ._base import PolicyGradientLossBase, as_key_list
from ._shapes import as_column, sum_to_batch
from .functional import explained_variance, reward_to_go, standardize

__all__ = ["ReinforceLoss"]


class ReinforceLoss(PolicyGradientLossBase):
    """The Monte Carlo policy gradient, with a state-value baseline when a critic is given; a drop-in for
    :class:`torchrl.objectives.ReinforceLoss`.

    By the policy gradient theorem (Williams 1992; Sutton et al. 2000),
    ``grad J(theta) = E[sum_t grad log pi_theta(a_t|s_t) (G_t - b(s_t))]`` for any baseline ``b`` that does
    not depend on the action, with the reward-to-go ``G_t = sum_{k>=t} gamma^{k-t} r_k``
    (:func:`~rlblocks.losses.functional.reward_to_go`, restarting at ``("next", "done")``). The loss is

    * ``loss_actor = mean(-log pi_theta(a_t|s_t) * (G_t - b(s_t)))`` with ``b = V_phi`` detached (or 0);
    * ``loss_value = critic_coeff * mean(l(V_phi(s_t), G_t))``, the baseline regressed on the returns (with
      ``clip_value``, TorchRL's clipped value loss).

    The data must hold whole episodes in time order along the last batch dimension (a collector batch
    ``[T]`` or ``[B, T]``): an episode cut by the end of the batch is summed up to the cut. The gradient is then
    that of the undiscounted-in-time estimator (no ``gamma^t`` weight, as in practice); with ``gamma=1`` and
    geometric termination (continue with probability ``gamma``) it is unbiased for the discounted objective.

    If the data already holds an ``advantage`` (and ``value_target``) entry, they are used as ``G_t - b`` (and
    ``G_t``); after :meth:`make_value_estimator` (any of TorchRL's: e.g. ``ValueEstimators.TD1`` to bootstrap cut
    episodes from the critic, or GAE) that estimator computes them instead of the Monte Carlo return. Unlike
    TorchRL's class, whose default estimator is GAE, the default here is that Monte Carlo return (REINFORCE), and
    the critic is optional.

    Args:
        actor_network: a probabilistic actor (``ProbabilisticActor``; Categorical, Normal, TanhNormal, composite).
        critic_network: optional state-value module writing ``state_value``; None for plain REINFORCE.

    Keyword Args:
        gamma: the discount of the Monte Carlo reward-to-go, in [0, 1] (default 0.99).
        delay_value: keep target critic parameters (``target_critic_network_params``, updated by a TorchRL
            target updater such as ``SoftUpdate``) for the value estimator's bootstrap and the Monte Carlo baseline.
        critic_coeff: weight of ``loss_value`` (default 1.0); 0 or None: no ``loss_value`` (a fixed baseline).
        loss_critic_type: ``"smooth_l1"`` (default, TorchRL's), ``"l2"`` (least squares) or ``"l1"``.
        clip_value: clip the critic's change from the data's ``state_value`` to this radius (a float or scalar
            tensor; default None: no clipping).
        normalize_advantage: standardise ``G_t - b`` over the batch (default False).
        separate_losses: keep ``loss_value`` off parameters shared with the actor (default False).
        functional: hold the parameters as TorchRL functional parameters (default True).
        reduction: ``"mean"`` (default; None is the same), ``"sum"`` or ``"none"``.
        device: where the loss's buffers live (default: the parameters').

    Writes ``loss_actor``, ``loss_value`` (with a critic), ``value_clip_fraction`` (with ``clip_value``) and the
    detached ``return_mean``, ``entropy`` and ``explained_variance`` (with a critic).
    """

    default_value_estimator = None

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule | None = None,
        *,
        gamma: float = 0.99,
        delay_value: bool = False,
        critic_coeff: float | None = 1.0,
        loss_critic_type: str = "smooth_l1",
        clip_value: float | Tensor | None = None,
        normalize_advantage: bool = False,
        separate_losses: bool = False,
        functional: bool = True,
        reduction: str | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1] (the reward-to-go discount); got {gamma}")
        if clip_value is not None and (
            isinstance(clip_value, bool)
            or not isinstance(clip_value, (float, Tensor))
            or (isinstance(clip_value, Tensor) and clip_value.numel() != 1)
        ):
            raise ValueError(f"clip_value must be a float or a scalar tensor, got {clip_value}.")
        if delay_value and not functional:
            raise ValueError("delay_value=True needs functional=True: the target critic lives in functional parameters")
        if delay_value and critic_network is None:
            raise ValueError("delay_value=True needs a critic_network (it keeps target critic parameters)")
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
            clip_value=clip_value,
            entropy_bonus=False,
        )
        if delay_value:  # the critic again, now with target parameters
            shared = list(actor_network.parameters()) if separate_losses else None
            self.convert_to_functional(
                critic_network, "critic_network", create_target_params=True, compare_against=shared
            )
        self.delay_value = delay_value
        self.gamma = float(gamma)

    @property
    def out_keys(self):
        if self._out_keys is None:
            keys = ["loss_actor"]
            if self._has_critic:
                keys.append("loss_value")
                if self.clip_value is not None:
                    keys.append("value_clip_fraction")
            keys += ["return_mean", "entropy"]
            if self._has_critic:
                keys.append("explained_variance")
            self._out_keys = keys
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams):
        """``None`` (default) keeps the Monte Carlo reward-to-go; otherwise TorchRL's estimators, as its
        ``ReinforceLoss.make_value_estimator`` (``gamma`` defaults to this loss's)."""
        if value_type is None:
            self._value_estimator = None
            return self
        if self.critic_network is None:
            raise ValueError(
                f"{getattr(value_type, 'name', value_type)} needs a critic: pass critic_network to ReinforceLoss, "
                "or keep the Monte Carlo return (make_value_estimator(None))"
            )
        hyperparams.setdefault("gamma", self.gamma)
        super().make_value_estimator(value_type, **hyperparams)
        return self

    def _returns_and_advantage(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        k = self.tensor_keys
        adv = td.get(k.advantage, None)
        if adv is None and self._value_estimator is not None:
            adv = self._advantage(td)
        if adv is not None:
            target = td.get(k.value_target, None)
            return (adv if target is None else target), adv
        reward, done = td.get(("next", k.reward), None), td.get(("next", k.done), None)
        if reward is None or done is None:
            raise KeyError(
                f"the reward-to-go needs ('next', {k.reward!r}) and ('next', {k.done!r}) in the data "
                "(rename them with set_keys(reward=..., done=...)), or provide an advantage entry"
            )
        reward = as_column(reward, td.batch_size, "reward")
        done = as_column(done, td.batch_size, "done")
        g = reward_to_go(reward, done, self.gamma, time_dim=td.batch_dims - 1)
        td.set(k.value_target, g)
        if self.critic_network is None:
            return g, g
        with torch.no_grad():
            baseline = self._critic_value(td, self.target_critic_network_params if self.delay_value else None)
        return g, g - baseline

    def _log_prob(self, td: TensorDictBase) -> tuple[Tensor, object]:
        """``log pi_theta(a|s)`` (``[*B, 1]``, summed over heads and action dimensions) and the distribution."""
        self._require(td, "action", "the behaviour action must be stored with the data")
        dist = self._dist(td)
        if isinstance(dist, CompositeDistribution):
            action = td.select(*as_key_list(self.tensor_keys.action))
        else:
            action = td.get(self.tensor_keys.action)
        if action.requires_grad:
            raise RuntimeError(f"the stored action {self.tensor_keys.action!r} requires grad; detach it")
        lp = dist.log_prob(action)
        if is_tensor_collection(lp):
            lp = _sum_td_features(lp)
        return sum_to_batch(lp, td.batch_size, "log pi(a|s)").unsqueeze(-1), dist

    def loss_critic(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor | None]:
        """``(loss_value, value_clip_fraction)`` per sample, as TorchRL's ``ReinforceLoss.loss_critic``."""
        return self._value_loss(tensordict)[:2]

    def _value_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor | None, Tensor]:
        if self.separate_losses:
            tensordict = tensordict.detach()
        k = self.tensor_keys
        old_value = None
        if self.clip_value is not None:
            old_value = tensordict.get(k.value, None)
            if old_value is None:
                raise KeyError(
                    f"clip_value is set to {self.clip_value}, but the key {k.value} was not found in the input "
                    "tensordict. Make sure that the value_key passed to Reinforce exists in the input tensordict."
                )
        target = tensordict.get(k.value_target, None)
        if target is None:
            raise KeyError(
                f"the data has no value target {k.value_target!r}: the value estimators (GAE, TD(lambda)) write it, "
                "or rename the entry with set_keys(value_target=...)"
            )
        value = self._critic_value(tensordict.select(*self.critic_network.in_keys, strict=False))
        target = as_column(target, tensordict.batch_size, "value_target")
        loss = distance_loss(target, value, loss_function=self.loss_critic_type)
        clip_fraction = None
        if self.clip_value is not None:
            old_value = as_column(old_value, tensordict.batch_size, "state_value")
            loss, clip_fraction = _clip_value_loss(
                old_value, value, self.clip_value.to(value.device), target, loss, self.loss_critic_type
            )
        return self.critic_coeff * loss, clip_fraction, explained_variance(value, target).mean()

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = tensordict.clone(False)
        returns, adv = self._returns_and_advantage(td)
        adv = as_column(adv.detach(), td.batch_size, "advantage")
        if self.normalize_advantage and adv.numel() > 1:
            adv = standardize(adv)
        log_prob, dist = self._log_prob(td)
        out = TensorDict({"loss_actor": self._reduce(-log_prob * adv, td)})
        explained = None
        if self._has_critic:  # a critic with critic_coeff > 0 (critic_coeff=0: a fixed baseline)
            loss_value, clip_fraction, explained = self._value_loss(td)
            out.set("loss_value", self._reduce(loss_value, td))
            if clip_fraction is not None:
                out.set("value_clip_fraction", clip_fraction)
        out.set("return_mean", returns.detach().mean())
        out.set("entropy", self._entropy_terms(dist, td.batch_size)[0].detach().mean())
        if explained is not None:
            out.set("explained_variance", explained)
        self._clear_weakrefs(
            td, out, "actor_network_params", "critic_network_params",
            "target_actor_network_params", "target_critic_network_params",
        )  # fmt: skip
        return out
