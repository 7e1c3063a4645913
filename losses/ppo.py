"""Proximal policy optimization with the clipped surrogate (Schulman et al. 2017), as a TorchRL loss."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from torch import Tensor
from torchrl.modules.value_norm import ValueNorm
from torchrl.objectives.ppo import _broadcast_advantage_to_log_weight, _check_advantage_broadcast
from torchrl.objectives.utils import _validate_clip_epsilon

from ._base import PolicyGradientLossBase
from .functional import clipped_surrogate

__all__ = ["PPOLoss"]

_CLIP_BUFFERS = ("clip_epsilon", "clip_epsilon_low", "clip_epsilon_high")


class PPOLoss(PolicyGradientLossBase):
    """PPO-Clip: clipped surrogate + entropy bonus + (optionally clipped) critic loss; a drop-in ``ClipPPOLoss``.

    With ``r_t = pi_theta(a_t|s_t) / pi_old(a_t|s_t)`` and advantage ``A_t`` (Schulman et al. 2017, eq. 7, 9):

    * ``loss_objective = -mean(min(r_t A_t, clip(r_t, 1 - eps, 1 + eps) A_t))``
      (:func:`~rlblocks.losses.functional.clipped_surrogate`);
    * ``loss_entropy = -entropy_coeff * mean(H[pi_theta(.|s_t)])``;
    * ``loss_critic = critic_coeff * mean(l(V_phi(s_t), V^targ_t))``, or with ``clip_value=c`` the pessimistic
      ``max(l(V), l(V_old + clip(V - V_old, -c, c)))`` of the OpenAI baselines implementation.

    Train on the sum of the ``loss_*`` entries. ``A_t`` and ``V^targ_t`` are read from the data, or computed by the
    value estimator (GAE by default; any of TorchRL's through :meth:`make_value_estimator`) when absent. The
    constructor, keys, outputs and numbers are those of :class:`torchrl.objectives.ClipPPOLoss`: with the same
    options both give the same losses on the same batch and swap in the same loop (composite multi-head actions,
    ``set_keys`` with lists of keys, keyword-tensor calls, ``select_out_keys`` included).

    Args:
        actor_network: a probabilistic actor (Categorical, Normal, TanhNormal, ``CompositeDistribution``, ...).
        critic_network: a state-value module (optional if the data carries advantage and value target).

    Keyword Args:
        clip_epsilon: ``eps`` in (0, 1) (paper: 0.2), or ``(eps_low, eps_high)`` for the asymmetric range
            ``[1 - eps_low, 1 + eps_high]`` (buffers ``clip_epsilon_low`` / ``clip_epsilon_high``, else
            ``clip_epsilon``; schedulable).
        entropy_coeff: ``c_2`` (paper, Atari: 0.01; TorchRL's default too), or a mapping from each head's log-prob
            key to its coefficient (composite actions).
        critic_coeff: ``c_1`` (paper, Atari: 1.0; TorchRL's default too); None: no critic loss.
        loss_critic_type: ``"smooth_l1"`` (TorchRL's default), ``"l2"`` or ``"l1"``.
        clip_value: the value-clipping radius (float or scalar tensor); ``True``: ``clip_epsilon`` (as TorchRL);
            ``False`` / None (default): no value clipping.
        normalize_advantage: standardise ``A_t`` over the batch (default False, as TorchRL);
            normalize_advantage_exclude_dims: dimensions kept apart in that standardisation; advantage_norm: a
            :class:`torchrl.modules.ValueNorm` to scale ``A_t`` by instead.
        entropy_bonus: add the entropy term (default True); samples_mc_entropy: samples for the Monte Carlo
            entropy of distributions without a closed form.
        log_explained_variance: write ``explained_variance`` (default True).
        separate_losses: keep the critic loss off parameters shared with the actor (default False).
        delay_actor: clip against a proximal (target) actor instead of the behaviour policy (TorchRL's option);
            max_importance_ratio: cap ``pi_theta / pi_behav`` (as TorchRL).
        check_finite: raise on a NaN or infinite advantage (default True), instead of training on it.
        functional: hold the parameters as TorchRL functional parameters (default True).
        reduction: ``"mean"`` (default; None is the same, TorchRL's default), ``"sum"`` or ``"none"``.
        device: where the loss's buffers live (default: the parameters').

    Writes the ``loss_*`` entries and the detached diagnostics ``clip_fraction`` (share of ratios outside the
    clip range), ``kl_approx`` (``mean(log pi_old - log pi_theta)``), ``ESS`` (the effective sample size of the
    ratios over the batch, divided by the batch size), ``max_ratio``, ``mean_ratio``, ``entropy`` (with
    ``entropy_bonus``; ``composite_entropy`` per head for a composite policy), ``explained_variance`` (with a
    critic, over dim 0 as TorchRL) and ``value_clip_fraction`` (with ``clip_value``).
    """

    _schedulable_buffers = frozenset(_CLIP_BUFFERS)  # loss.clip_epsilon = 0.1 copies into the buffer

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule | None = None,
        *,
        clip_epsilon: float | tuple[float, float] = 0.2,
        entropy_coeff: float | Mapping = 0.01,
        critic_coeff: float | None = 1.0,
        loss_critic_type: str = "smooth_l1",
        clip_value: bool | float | Tensor | None = None,
        normalize_advantage: bool = False,
        normalize_advantage_exclude_dims: tuple[int, ...] = (),
        advantage_norm: ValueNorm | None = None,
        entropy_bonus: bool = True,
        samples_mc_entropy: int = 1,
        log_explained_variance: bool = True,
        separate_losses: bool = False,
        delay_actor: bool = False,
        max_importance_ratio: float | None = None,
        check_finite: bool = True,
        functional: bool = True,
        reduction: str | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        asymmetric = isinstance(clip_epsilon, (tuple, list))
        if asymmetric:
            eps_low, eps_high = _validate_clip_epsilon(clip_epsilon)
        elif not 0.0 < float(clip_epsilon) < 1.0:
            raise ValueError(f"clip_epsilon must lie in (0, 1) (the paper uses 0.2); got {clip_epsilon}")
        if isinstance(clip_value, bool):
            if clip_value and asymmetric:
                raise ValueError(
                    "clip_value=True takes the value-clip radius from clip_epsilon, which is an asymmetric pair "
                    f"{tuple(clip_epsilon)}: pass a float radius instead, e.g. clip_value=0.2"
                )
            clip_value = float(clip_epsilon) if clip_value else None
        if isinstance(clip_value, Tensor) and clip_value.numel() != 1:
            raise ValueError(f"clip_value must be a float or a scalar tensor; got a tensor of shape {clip_value.shape}")
        if clip_value is not None and not float(clip_value) > 0:
            raise ValueError(f"clip_value must be > 0, or None to disable value clipping; got {clip_value}")
        if not isinstance(entropy_coeff, Mapping) and entropy_coeff < 0:
            raise ValueError(
                f"entropy_coeff must be >= 0 (set entropy_bonus=False to drop the term); got {entropy_coeff}"
            )
        if samples_mc_entropy < 1:
            raise ValueError(f"samples_mc_entropy must be >= 1; got {samples_mc_entropy}")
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
            entropy_coeff=entropy_coeff,
            entropy_bonus=entropy_bonus,
            samples_mc_entropy=samples_mc_entropy,
            log_explained_variance=log_explained_variance,
            normalize_advantage_exclude_dims=normalize_advantage_exclude_dims,
            advantage_norm=advantage_norm,
            delay_actor=delay_actor,
            max_importance_ratio=max_importance_ratio,
        )
        buffer_device = self.critic_coeff.device if self.critic_coeff is not None else self.entropy_coeff.device
        self._asymmetric_clip = asymmetric
        if asymmetric:
            self.register_buffer("clip_epsilon_low", torch.tensor(eps_low, device=buffer_device))
            self.register_buffer("clip_epsilon_high", torch.tensor(eps_high, device=buffer_device))
        else:
            self.register_buffer("clip_epsilon", torch.tensor(float(clip_epsilon), device=buffer_device))
        self.check_finite = bool(check_finite)
        self._coefficient_views = None  # see _coefficients

    def __setattr__(self, name: str, value) -> None:
        # scheduling the other flavour of clip threshold would add an attribute that the clipping never reads
        buffers = self.__dict__.get("_buffers")
        if name in _CLIP_BUFFERS and buffers is not None and name not in buffers:
            if any(n in buffers for n in _CLIP_BUFFERS):
                have = "an asymmetric clip_epsilon pair: schedule 'clip_epsilon_low' / 'clip_epsilon_high'" if (
                    self._asymmetric_clip) else "a symmetric float clip_epsilon: schedule 'clip_epsilon'"
                raise AttributeError(f"cannot schedule {name!r}: this {type(self).__name__} was built with {have}")
        super().__setattr__(name, value)

    @property
    def _clip_epsilons(self) -> tuple[Tensor, Tensor]:
        if self._asymmetric_clip:
            return self.clip_epsilon_low, self.clip_epsilon_high
        return self.clip_epsilon, self.clip_epsilon

    @property
    def _clip_bounds(self) -> tuple[Tensor, Tensor]:
        """The clip range on the log-ratio, ``(log(1 - eps_low), log(1 + eps_high))`` (TorchRL's attribute)."""
        low, high = self._clip_epsilons
        return (-low).log1p(), high.log1p()

    @property
    def out_keys(self):
        if self._out_keys is None:
            keys = ["loss_objective", "clip_fraction"]
            if self.entropy_bonus:
                keys += ["entropy", "loss_entropy"]
            if self._has_critic:
                keys.append("loss_critic")
                if self.clip_value is not None:
                    keys.append("value_clip_fraction")
                if self.log_explained_variance:
                    keys.append("explained_variance")
            self._out_keys = keys + ["ESS", "kl_approx", "max_ratio", "mean_ratio"]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def __getstate__(self):
        state = super().__getstate__()
        state["_coefficient_views"] = None  # views of this loss's buffers: a copy (deepcopy, pickle) makes its own
        return state

    def _coefficients(self) -> tuple[float, float, float] | tuple[Tensor, Tensor, Tensor]:
        """``(eps_low, eps_high, entropy_coeff)``: for CPU buffers, python floats read through NumPy views of their
        memory (always current: scheduling, ``load_state_dict`` and in-place writes land there; a replaced tensor
        gets a new view), so that the clipping spends no tensor arithmetic on them; else (CUDA, ``torch.compile``,
        dtypes NumPy lacks) the buffers themselves, read without a device sync."""
        b = self._buffers
        if self._asymmetric_clip:
            buffers = (b["clip_epsilon_low"], b["clip_epsilon_high"], b["entropy_coeff"])
        else:
            buffers = (b["clip_epsilon"], b["clip_epsilon"], b["entropy_coeff"])
        if torch.compiler.is_compiling():
            return buffers
        low, high, coeff = buffers
        key = (id(low), low.data_ptr(), id(high), high.data_ptr(), id(coeff), coeff.data_ptr())
        cached = self._coefficient_views  # (key, the buffers, kept alive so that their ids stay theirs, views)
        if cached is None or cached[0] != key:
            views = None
            if all(t.device.type == "cpu" for t in buffers):
                try:
                    views = tuple(t.detach().numpy() for t in buffers)
                except TypeError:  # a dtype NumPy lacks (bfloat16)
                    pass
            cached = self._coefficient_views = (key, buffers, views)
        views = cached[2]
        return buffers if views is None else (float(views[0]), float(views[1]), float(views[2]))

    def _prepared_advantage(self, advantage: Tensor, td: TensorDictBase, update_norm: bool) -> Tensor:
        """The advantage after ``check_finite`` and TorchRL's normalisation. Plain batch standardisation (no
        ``advantage_norm``, exclude dims or ``"shifted_valid"`` mask) runs inline: its mean is the finiteness check."""
        plain = (
            self.normalize_advantage and self.advantage_norm is None and not self.normalize_advantage_exclude_dims
            and 1 < advantage.numel() == td.batch_size.numel() and td.get("shifted_valid", None) is None
            and "_standardize_advantage" not in self._overridden
        )  # fmt: skip
        mean = advantage.mean() if plain else None
        if self.check_finite:
            self._check_finite(
                advantage, self.tensor_keys.advantage,
                "check the value estimator, the critic's outputs and the rewards (e.g. a NaN reward or observation)",
                total=mean,
            )  # fmt: skip
        if not plain:
            return self._maybe_normalize_advantage(advantage, td, update_norm=update_norm)
        eps = torch.finfo(torch.float).resolution if advantage.dtype.is_floating_point else 1e-6  # TorchRL's
        return (advantage - mean).div_(advantage.std().clamp_min_(eps))  # in place on temporaries: data, no graph

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = tensordict.clone(False)
        advantage = td.get(self.tensor_keys.advantage, None)
        from_estimator = advantage is None
        if from_estimator:
            advantage = self._advantage(td)
        if advantage.requires_grad:
            advantage = advantage.detach()
        advantage = self._prepared_advantage(advantage, td, from_estimator)
        log_weight, dist, kl_approx, log_is_weight = self._ratio_terms(td, advantage.shape[:-1])
        if advantage.shape != log_weight.shape:  # per-token log-weights, or a flat [B] advantage (TorchRL's error)
            advantage = _broadcast_advantage_to_log_weight(advantage, log_weight)
            _check_advantage_broadcast(advantage, log_weight)
        eps_low, eps_high, entropy_coeff = self._coefficients()
        masked = self._has_loss_mask(td)
        # the clip acts on log_weight (against the proximal policy); the surrogate is weighted by the behaviour
        # ratio exp(log_weight + log_is_weight): a positive factor, which commutes with the min of the clip
        ratio = log_weight.exp()
        loss_objective, clipped = clipped_surrogate(ratio, advantage, (eps_low, eps_high), negate=True)
        if log_is_weight is not None:
            loss_objective = loss_objective * log_is_weight.exp()
            ratio = (log_weight + log_is_weight).exp()
        # the None placeholders keep TorchRL's key order; the no_grad block below fills them
        out = {"loss_objective": self._reduce(loss_objective, td, masked), "clip_fraction": None}
        if self.entropy_bonus:
            # only means of the entropy are taken (reduction "mean", no mask): it can stay [*B]
            entropy, per_head = self._entropy_terms(dist, advantage.shape[:-1], masked or self.reduction != "mean")
            if per_head is not None:
                out["composite_entropy"] = per_head.detach()
            out["entropy"] = None
            inline = per_head is None and self._entropy_coeff_map is None
            if inline and "_weighted_loss_entropy" not in self._overridden:
                loss_entropy = entropy * -entropy_coeff  # TorchRL's -entropy_coeff * entropy
            else:
                loss_entropy = self._weighted_loss_entropy(entropy if per_head is None else per_head)
            out["loss_entropy"] = self._reduce(loss_entropy, td, masked)
        if self._has_critic:
            loss_critic, value_clip_fraction, explained_variance = self.loss_critic(td)
            out["loss_critic"] = self._reduce(loss_critic, td, masked)
            if value_clip_fraction is not None:
                out["value_clip_fraction"] = value_clip_fraction
            if explained_variance is not None:
                out["explained_variance"] = explained_variance
        with torch.no_grad():  # the detached diagnostics, in one pass over the ratios
            out["clip_fraction"] = torch.mean(clipped, dtype=log_weight.dtype)
            if self.entropy_bonus:
                out["entropy"] = entropy.mean()
            # ESS = (sum r)^2 / (B sum r^2) over the batch = 1 / (1 + Var[r / mean r]) (the ratios over dim 0)
            mean_ratio = ratio.mean()
            if ratio.dim() == 2:  # [B, 1]: the batch mean is the mean ratio
                var = torch.var(ratio / mean_ratio, (0, 1), correction=0)
            else:
                var = torch.var(ratio / ratio.mean(0, keepdim=True), 0, correction=0).squeeze(-1)
            out["ESS"] = var.add_(1).reciprocal_()
            out["kl_approx"] = log_weight.mean().neg_() if kl_approx is None else kl_approx.mean()
            out["max_ratio"], out["mean_ratio"] = ratio.max(), mean_ratio
        out = TensorDict(out, batch_size=[])
        self._clear_weakrefs(
            td, out, "actor_network_params", "critic_network_params",
            "target_actor_network_params", "target_critic_network_params",
        )  # fmt: skip
        return out
