"""Q-learning with function approximation (fitted Q / DQN) with a target network, as a TorchRL ``LossModule``.

With a replay batch ``(s, a, r, s', terminated)`` and an action-value network ``Q_theta(s, .)`` (one output per
action), the regression target and the loss of the course notes are

    y = r + gamma (1 - terminated) max_a' Q_theta^-(s', a'),         L(theta) = E[ l(Q_theta(s, a), y) ],

where ``theta^-`` are target-network weights, held fixed in the gradient (a semi-gradient step, Sutton & Barto 2018,
sec. 9.3 and 11.1) and copied from ``theta`` every K steps (``torchrl.objectives.HardUpdate``; Mnih et al. 2015,
"Human-level control through deep reinforcement learning") or tracked as ``theta^- <- tau theta + (1 - tau) theta^-``
(``SoftUpdate``; Lillicrap et al. 2016). Repeatedly solving the regression to a fixed target is fitted Q iteration
(Ernst, Geurts & Wehenkel 2005; Riedmiller 2005, "Neural fitted Q iteration"): approximate value iteration, whose
error is controlled by the per-step regression errors (Munos & Szepesvari 2008). Only ``terminated`` stops the
bootstrap; a time-limit truncation still bootstraps (Pardo et al. 2018). ``double_dqn=True`` uses the target
``r + gamma (1 - terminated) Q_theta^-(s', argmax_a' Q_theta(s', a'))`` (van Hasselt, Guez & Silver 2016). On n-step
data (TorchRL's ``MultiStep``: ``r`` the discounted n-step reward, ``steps_to_next_obs`` = n) the discount is
``gamma^n`` (Sutton & Barto 2018, sec. 7.1).

``l`` is ``"l2"`` (squared error), ``"l1"`` or ``"smooth_l1"`` (Huber, as Mnih et al. clip the TD error). The
constructor, keys, value estimators (TD0 by default, TD1, TDLambda through ``make_value_estimator``) and output key
``loss`` are TorchRL ``DQNLoss``'s, so the two losses are equal on the same batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import TensorSpec
from torchrl.data.utils import ACTION_SPACE_MAP
from torchrl.modules import QValueActor
from torchrl.modules.tensordict_module.common import ensure_tensordict_compatible
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator, distance_loss
from torchrl.objectives.value import ValueEstimatorBase

__all__ = ["q_learning_target", "double_q_learning_target", "double_q_next_value", "select_action_value",
           "FittedQLoss"]

_LOSSES = ("l1", "l2", "smooth_l1")
_MASK_SPACES = ("one_hot", "mult_one_hot")  # Q(s, a) = sum_i Q(s, .)_i a_i


def _column(x: Tensor, what: str, like: Tensor) -> Tensor:
    if x.shape == like.shape[:-1]:
        x = x.unsqueeze(-1)
    if x.shape != (*like.shape[:-1], 1):
        raise ValueError(f"{what} must be shaped [*B] or [*B, 1] with [*B] = {tuple(like.shape[:-1])}; "
                         f"got {tuple(x.shape)}")
    return x


def _discount(gamma: float | Tensor, like: Tensor) -> float | Tensor:
    if isinstance(gamma, Tensor) and gamma.dim() > 0:
        return _column(gamma, "gamma", like)
    return gamma


def q_learning_target(reward: Tensor, next_action_value: Tensor, terminated: Tensor, gamma: float | Tensor) -> Tensor:
    """``y = r + gamma (1 - terminated) max_a' Q(s', a')`` (Watkins 1989), shaped ``[*B, 1]``.

    Args:
        reward, terminated: ``[*B]`` or ``[*B, 1]``; next_action_value: ``Q(s', .)`` shaped ``[*B, A]``;
        gamma: a scalar, or per sample (``[*B]`` / ``[*B, 1]``; ``gamma ** steps_to_next_obs`` on n-step data).
    """
    reward = _column(reward, "reward", next_action_value)
    live = 1 - _column(terminated, "terminated", next_action_value).to(reward.dtype)
    return reward + _discount(gamma, next_action_value) * live * next_action_value.amax(-1, keepdim=True)


def double_q_next_value(next_action_value_target: Tensor, next_action_value_online: Tensor) -> Tensor:
    """``Q^-(s', argmax_a' Q(s', a'))`` shaped ``[*B, 1]``: the online network picks, the target one evaluates."""
    if next_action_value_online.shape != next_action_value_target.shape:
        raise ValueError(f"online and target Q(s', .) must have the same shape; got "
                         f"{tuple(next_action_value_online.shape)} and {tuple(next_action_value_target.shape)}")
    return next_action_value_target.gather(-1, next_action_value_online.argmax(-1, keepdim=True))


def double_q_learning_target(reward: Tensor, next_action_value_target: Tensor, next_action_value_online: Tensor,
                             terminated: Tensor, gamma: float | Tensor) -> Tensor:
    """``y = r + gamma (1 - terminated) Q^-(s', argmax_a' Q(s', a'))`` (van Hasselt et al. 2016), ``[*B, 1]``."""
    next_value = double_q_next_value(next_action_value_target, next_action_value_online)
    reward = _column(reward, "reward", next_action_value_target)
    live = 1 - _column(terminated, "terminated", next_action_value_target).to(reward.dtype)
    return reward + _discount(gamma, next_action_value_target) * live * next_value


def select_action_value(action_value: Tensor, action: Tensor, action_space: str) -> Tensor:
    """``Q(s, a)`` shaped ``[*B]`` from ``Q(s, .) [*B, A]`` and a ``"categorical"`` action (``[*B]`` / ``[*B, 1]``
    indices) or a ``"one_hot"`` / ``"mult_one_hot"`` one (``[*B, A]``, summed over its ones: one per head)."""
    if action_space == "categorical":
        idx = action.long()
        if idx.dim() == action_value.dim() - 1:
            idx = idx.unsqueeze(-1)
        if idx.shape != (*action_value.shape[:-1], 1):
            raise ValueError(f"a categorical action must be shaped [*B] or [*B, 1] with [*B] = "
                             f"{tuple(action_value.shape[:-1])}; got {tuple(action.shape)}")
        return action_value.gather(-1, idx).squeeze(-1)
    if action_space not in _MASK_SPACES:
        raise ValueError(f"action_space must be 'categorical' or one of {_MASK_SPACES}; got {action_space!r}")
    if action.shape != action_value.shape:
        raise ValueError(f"a {action_space} action must be shaped like the action values "
                         f"{tuple(action_value.shape)}; got {tuple(action.shape)} "
                         "(pass action_space='categorical' for action indices)")
    return (action_value * action.to(action_value.dtype)).sum(-1)


def _space_name(space) -> tuple[str, list[int] | None] | None:
    """TorchRL's name of an action space given as a string or a spec (the ``"action"`` entry of a Composite), and
    the head sizes of a ``MultiOneHot`` spec."""
    if space is None:
        return None
    if isinstance(space, TensorSpec) and hasattr(space, "keys"):
        space = space.get("action", None) if "action" in space.keys() else None
        if space is None:
            return None
    key = type(space) if isinstance(space, TensorSpec) else space
    name = ACTION_SPACE_MAP.get(key) if isinstance(key, (str, type)) else None
    if name is None:
        raise ValueError(f"action_space must be 'one_hot', 'categorical' or a MultiOneHot spec (or the TorchRL spec "
                         f"of the first two); got {space!r}")
    if name == "multi_categorical":
        raise ValueError("FittedQLoss refuses multi_categorical actions: TorchRL's DQNLoss accepts them but reads "
                         "the integer indices as a 0/1 mask, so Q(s, a) is meaningless; use a MultiOneHot spec")
    if name == "binary":
        raise ValueError("FittedQLoss refuses binary actions, as TorchRL's QValueModule does (it has no greedy "
                         "binary action); encode them as a MultiOneHot spec of two-way heads")
    nvec = None
    if name == "mult_one_hot":
        if not isinstance(space, TensorSpec):
            raise ValueError("a mult_one_hot action space needs its head sizes: pass the spec, e.g. "
                             "action_space=MultiOneHot([2, 3]), not the string")
        nvec = [int(n) for n in space.nvec]
    return name, nvec


class FittedQLoss(LossModule):
    """The fitted-Q / DQN regression loss of the module docstring, a drop-in for TorchRL's ``DQNLoss``.

    Args:
        value_network: a TensorDict module writing the action values ``action_value [*B, A]`` from the observation,
            typically ``torchrl.modules.QValueActor``; a plain ``nn.Module`` is wrapped in a ``QValueActor``
            reading ``"observation"`` (then ``action_space`` is needed).

    Keyword Args:
        loss_function: ``"l2"`` (default), ``"l1"`` or ``"smooth_l1"``.
        delay_value: keep separate target weights ``theta^-`` (default True; update them with
            ``torchrl.objectives.HardUpdate(loss, value_network_update_interval=K)`` or ``SoftUpdate(loss, tau=...)``
            after each optimiser step; reading the target weights with no updater attached raises TorchRL's
            "no target network updater" UserWarning). False bootstraps from the current weights, detached.
        double_dqn: the double Q-learning target (needs ``delay_value=True``).
        gamma: the discount of the default value estimator (an addition to ``DQNLoss``, which takes it only through
            ``make_value_estimator(gamma=...)``; TorchRL's default 0.99 when None). Giving a different gamma to
            ``make_value_estimator`` too raises.
        action_space: ``"one_hot"``, ``"categorical"``, their TorchRL specs or a ``MultiOneHot`` spec (several heads,
            one action each; the spec gives the head sizes); by default the network's ``spec["action"]``, else its
            ``action_space``. None found raises (``DQNLoss`` warns and assumes one-hot); ``binary`` and
            ``multi_categorical`` raise.
        priority_key: deprecated, as in ``DQNLoss``: raises; use ``set_keys(priority=...)``.
        reduction: ``"mean"`` (default; also for None), ``"sum"`` or ``"none"``.
        use_prioritized_weights: ``"auto"`` (default) or True weights the reduction by ``priority_weight`` when the
            batch has it (prioritized replay); False ignores it.

    Returns (forward): a TensorDict with ``loss`` and detached diagnostics ``q_value`` (mean ``Q(s, a)``),
    ``target_value`` (mean ``y``) and ``td_error`` (mean ``|Q(s, a) - y|``); as ``DQNLoss`` does, the squared TD
    error is written into the input under the ``priority`` key (``"td_error"``) for prioritized replay. Called with
    keyword tensors (``loss(observation=..., next_observation=..., action=..., next_reward=..., next_done=...,
    next_terminated=...)``, TorchRL's ``dispatch``) it returns the loss tensor (``out_keys``).
    """

    @dataclass
    class _AcceptedKeys:
        """TensorDict keys (TorchRL ``DQNLoss``'s defaults), renamed through ``loss.set_keys(name=key)``.

        ``action_value`` (the network's ``Q(s, .)``), ``action`` (the stored action), ``priority`` ("td_error",
        written), ``priority_weight`` (importance weights, read when present); ``reward``, ``done``, ``terminated``
        under ``"next"``; forwarded to the value estimator: ``advantage``, ``value_target``, ``value``
        ("chosen_action_value") and ``steps_to_next_obs`` (written by ``MultiStep``; an addition to DQNLoss's keys).
        """

        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = "chosen_action_value"
        action_value: NestedKey = "action_value"
        action: NestedKey = "action"
        priority: NestedKey = "td_error"
        priority_weight: NestedKey = "priority_weight"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        steps_to_next_obs: NestedKey = "steps_to_next_obs"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda)
    out_keys = ["loss"]
    value_network: nn.Module
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, value_network: nn.Module, *, loss_function: str = "l2", delay_value: bool = True,
                 double_dqn: bool = False, gamma: float | None = None, action_space: str | TensorSpec | None = None,
                 priority_key: str | None = None, reduction: str | None = None,
                 use_prioritized_weights: str | bool = "auto") -> None:
        super().__init__()
        reduction = "mean" if reduction is None else reduction
        if gamma is not None and not 0 <= gamma <= 1:
            raise ValueError(f"gamma must lie in [0, 1]; got {gamma}")
        if loss_function not in _LOSSES:
            raise ValueError(f"loss_function must be one of {_LOSSES}; got {loss_function!r}")
        if double_dqn and not delay_value:
            raise ValueError("double_dqn=True needs target weights: pass delay_value=True")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum', 'none' or None; got {reduction!r}")
        if use_prioritized_weights not in ("auto", True, False):
            raise ValueError(f"use_prioritized_weights must be 'auto', True or False; got {use_prioritized_weights!r}")
        self._set_deprecated_ctor_keys(priority=priority_key)
        space = _space_name(action_space)
        if not hasattr(value_network, "in_keys"):
            if space is None or space[0] not in ("one_hot", "categorical"):
                raise TypeError("a plain nn.Module value_network needs action_space='one_hot' or 'categorical' (it is "
                                "then wrapped in a QValueActor reading 'observation'); or pass a TensorDict module "
                                "such as torchrl.modules.QValueActor")
            value_network = ensure_tensordict_compatible(module=value_network, wrapper_type=QValueActor,
                                                         action_space=space[0])
        if space is None:
            space = _space_name(getattr(value_network, "spec", None)) or _space_name(
                getattr(value_network, "action_space", None))
        if space is None:
            raise ValueError("FittedQLoss could not find the action space on the value network: pass "
                             "action_space='one_hot' or 'categorical' (TorchRL's DQNLoss warns and assumes one-hot)")
        self.action_space, self._heads = space
        self.delay_value, self.double_dqn = delay_value, double_dqn
        self.loss_function, self.reduction = loss_function, reduction
        self.use_prioritized_weights = use_prioritized_weights
        self._init_gamma = None if gamma is None else float(gamma)
        self._in_keys = None
        self.convert_to_functional(value_network, "value_network", create_target_params=delay_value)
        self.value_network_in_keys = value_network.in_keys

    # ------------------------------------------------------------------ keys and the value estimator
    def _estimator_keys(self) -> dict:
        k = self.tensor_keys
        return {"advantage": k.advantage, "value_target": k.value_target, "value": k.value, "reward": k.reward,
                "done": k.done, "terminated": k.terminated, "steps_to_next_obs": k.steps_to_next_obs}

    def _set_in_keys(self) -> None:
        k, net_keys = self.tensor_keys, list(self.value_network.in_keys)
        keys = [k.action, ("next", k.reward), ("next", k.done), ("next", k.terminated), *net_keys,
                *[("next", *((key,) if isinstance(key, str) else key)) for key in net_keys]]
        self._in_keys = list(dict.fromkeys(keys))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(**self._estimator_keys())
        self._set_in_keys()

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    def make_value_estimator(self, value_type: ValueEstimators | ValueEstimatorBase | type | None = None,
                             **hyperparams):
        """TorchRL's estimators for the target: ``TD0`` (default), ``TD1``, ``TDLambda`` (the batch's last dim is
        time for the last two), or a ``ValueEstimatorBase`` instance / subclass; others raise NotImplementedError."""
        if value_type is None:
            value_type = self.default_value_estimator
        if self._init_gamma is not None:
            ready = value_type.gamma if isinstance(value_type, ValueEstimatorBase) else None
            given = hyperparams.get("gamma", ready)
            if given is not None and not torch.isclose(torch.as_tensor(given, dtype=torch.float64).cpu(),
                                                       torch.tensor(self._init_gamma, dtype=torch.float64)):
                raise ValueError(f"gamma was given to the constructor ({self._init_gamma}) and to the value estimator "
                                 f"({float(given)}): give it in one place")
            if not isinstance(value_type, ValueEstimatorBase):
                hyperparams.setdefault("gamma", self._init_gamma)
        if isinstance(value_type, ValueEstimatorBase) or (isinstance(value_type, type)
                                                          and issubclass(value_type, ValueEstimatorBase)):
            LossModule.make_value_estimator(self, value_type, **hyperparams)
        else:
            dispatch_value_estimator(self, value_type, supported=self.SUPPORTED_VALUE_ESTIMATORS,
                                     tensor_keys=self._estimator_keys(), **hyperparams)
        return self

    # ------------------------------------------------------------------ the loss
    def _action_values(self, td: TensorDictBase, params) -> Tensor:
        out = td.clone(False)
        with params.to_module(self.value_network, preserve_module_state=False):
            self.value_network(out)
        q = out.get(self.tensor_keys.action_value, None)
        if q is None:
            raise KeyError(f"the value network wrote no {self.tensor_keys.action_value!r}; match its out_keys or "
                           "rename with set_keys(action_value=...)")
        return q

    def _greedy_value(self, q_eval: Tensor, q_select: Tensor) -> Tensor:
        """``sum over heads of q_eval(argmax q_select)``, ``[*B, 1]`` (one head unless the actions are multi-one-hot);
        with ``q_select = q_eval`` this is ``max_a' Q(s', a')``."""
        if self._heads is None:
            return double_q_next_value(q_eval, q_select)
        if q_eval.shape[-1] != sum(self._heads):
            raise ValueError(f"the action values have {q_eval.shape[-1]} entries but the MultiOneHot heads "
                             f"{self._heads} sum to {sum(self._heads)}")
        heads = zip(q_eval.split(self._heads, -1), q_select.split(self._heads, -1), strict=True)
        return sum(double_q_next_value(e, s) for e, s in heads)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        action = tensordict.get(k.action, None)
        if action is None:
            raise KeyError(f"the data has no action {k.action!r}; rename it with set_keys(action=...)")
        q = self._action_values(tensordict, self.value_network_params)
        q_sa = select_action_value(q, action, self.action_space)
        with torch.no_grad():
            nxt = tensordict.get("next")
            q_next = self._action_values(nxt, self.target_value_network_params)
            q_online = self._action_values(nxt, self.value_network_params.data) if self.double_dqn else q_next
            next_value = self._greedy_value(q_next, q_online)
            # TorchRL's estimator: r + gamma^steps_to_next_obs (1 - terminated) next_value for TD0 (TD1, TDLambda)
            y = self.value_estimator.value_estimate(tensordict.clone(False), next_value=next_value)
            y = y.squeeze(-1).to(q_sa.dtype)
            priority = (q_sa.detach() - y).pow(2).unsqueeze(-1)
            if tensordict.device is not None:
                priority = priority.to(tensordict.device)
            tensordict.set(k.priority, priority, inplace=True)
        loss = distance_loss(q_sa, y, self.loss_function)
        loss = self._reduce_loss(loss, tensordict, weights=self._maybe_get_priority_weight(tensordict))
        td_err = (q_sa.detach() - y).abs()
        out = TensorDict({"loss": loss, "q_value": q_sa.detach().mean(), "target_value": y.mean(),
                          "td_error": td_err.mean()}, batch_size=[])
        self._clear_weakrefs(tensordict, out, "value_network_params", "target_value_network_params")
        return out
