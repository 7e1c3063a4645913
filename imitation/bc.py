"""Behavioural cloning: supervised learning of the expert's actions, as a TorchRL loss and a short training loop.

BC (Pomerleau 1989, ALVINN; Bain & Sammut 1995) fits a policy to expert pairs ``(s, a*)`` by maximum likelihood,

    ``L(theta) = E_{(s, a*) ~ D} [ -log pi_theta(a* | s) ]``                     (stochastic actors)

or, for a deterministic actor ``mu_theta``, by regression ``L(theta) = E ||mu_theta(s) - a*||^2`` (the NLL of a
fixed-variance Gaussian up to constants). Its error compounds with the horizon (``O(eps T^2)``; Ross & Bagnell
2010), which is what DAgger (:mod:`rlblocks.imitation.dagger`) repairs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torch import distributions as D
from torchrl.data import ReplayBuffer
from torchrl.modules.distributions import TanhNormal
from torchrl.objectives import LossModule
from torchrl.objectives.utils import distance_loss
from tqdm.auto import tqdm

__all__ = ["BCLoss", "bc_actor", "bc_nll", "success_of", "train_bc"]

_LOSS_TYPES = ("auto", "nll", "mse", "l2", "l1", "smooth_l1")


def _tanh_bounds(dist: D.Distribution) -> tuple[Tensor, Tensor] | tuple[float, float] | None:
    """The support ``(low, high)`` of a tanh-squashed distribution, None for others."""
    if isinstance(dist, TanhNormal):
        return dist.low, dist.high
    if isinstance(dist, D.TransformedDistribution) and dist.transforms and isinstance(dist.transforms[-1],
                                                                                        D.TanhTransform):
        return -1.0, 1.0
    return None


def bc_nll(dist: D.Distribution, action: Tensor, batch_shape: torch.Size, *, eps: float = 1e-4) -> Tensor:
    """``-log pi(a* | s)`` per sample, shaped ``batch_shape``.

    * A tanh-squashed distribution (``TanhNormal`` on ``[low, high]``) has ``log pi = -inf`` on the bounds, where
      scripted experts often act (clipped commands): ``a*`` is first clamped into
      ``[low + eps (high - low) / 2, high - eps (high - low) / 2]``.
    * A ``Categorical`` takes the index; a stored ``[*B, 1]`` index (or a float one) is squeezed and cast.
    * A factorised ``Normal`` returns per-dimension log-probs: they are summed over the action dims.
    """
    if action.requires_grad:
        raise RuntimeError("the expert action requires grad; detach it (labels are constants)")
    bounds = _tanh_bounds(dist)
    if bounds is not None:
        low, high = (torch.as_tensor(b, dtype=action.dtype, device=action.device) for b in bounds)
        margin = eps * (high - low) / 2
        action = torch.maximum(torch.minimum(action, high - margin), low + margin)
    if isinstance(dist, D.Categorical) and not isinstance(dist, D.OneHotCategorical):
        if action.dim() == len(batch_shape) + 1 and action.shape[-1] == 1:
            action = action.squeeze(-1)
        action = action.long()
    lp = dist.log_prob(action)
    while lp.dim() > len(batch_shape):
        lp = lp.sum(-1)
    if lp.shape != batch_shape:
        raise ValueError(f"log pi(a|s) has shape {tuple(lp.shape)} but the data's batch shape is "
                         f"{tuple(batch_shape)}: check the action's shape against the distribution's")
    return -lp


class BCLoss(LossModule):
    """Behavioural-cloning loss: NLL for probabilistic actors, a regression loss for deterministic ones.

    Args:
        actor_network: a probabilistic actor (``ProbabilisticActor`` with ``Normal``, ``TanhNormal``,
            ``Categorical``, ``OneHotCategorical``, ...; anything with ``get_dist``) or a deterministic
            ``TensorDictModule`` writing its action at ``actor_action``. It reads its own ``in_keys``, so dict or
            nested observations (``("observation", "state")``, ...) need nothing more.

    Keyword Args:
        loss_type: ``"auto"`` (default: ``"nll"`` with ``get_dist``, else ``"l2"``), ``"nll"``, or a regression
            distance ``"l2"`` (= ``"mse"``), ``"l1"``, ``"smooth_l1"`` (a probabilistic actor then regresses its
            deterministic sample, e.g. the tanh of the mean).
        action_eps: the margin kept from a tanh-squashed distribution's bounds (see :func:`bc_nll`).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.

    Writes ``loss_bc`` and the detached diagnostics ``nll`` (NLL), ``mse`` (continuous: the squared error of
    the deterministic action, summed over action dims) or ``accuracy`` (categorical).
    """

    @dataclass
    class _AcceptedKeys:
        """``action``: the expert's label in the data; ``actor_action``: where a deterministic actor writes its
        own action (default both ``"action"``; the actor runs on a copy, so they do not clash)."""

        action: NestedKey = "action"
        actor_action: NestedKey = "action"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: TensorDictModule, *, loss_type: str = "auto", action_eps: float = 1e-4,
                 reduction: str = "mean") -> None:
        if loss_type not in _LOSS_TYPES:
            raise ValueError(f"loss_type must be one of {_LOSS_TYPES}; got {loss_type!r}")
        stochastic = hasattr(actor_network, "get_dist")
        if loss_type == "nll" and not stochastic:
            raise ValueError("loss_type='nll' needs a probabilistic actor (with get_dist, e.g. ProbabilisticActor);"
                             " use loss_type='l2' for a deterministic one")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none'; got {reduction!r}")
        if not 0 < action_eps < 1:
            raise ValueError(f"action_eps must lie in (0, 1); got {action_eps}")
        super().__init__()
        self.actor_network = actor_network
        self.stochastic = stochastic
        self.loss_type = ("nll" if stochastic else "l2") if loss_type == "auto" else loss_type
        if self.loss_type == "mse":
            self.loss_type = "l2"
        self.action_eps, self.reduction = float(action_eps), reduction

    @property
    def in_keys(self) -> list[NestedKey]:
        return list(dict.fromkeys([*self.actor_network.in_keys, self.tensor_keys.action]))

    @property
    def out_keys(self) -> list[str]:
        return ["loss_bc", "nll" if self.loss_type == "nll" else "mse"]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _label(self, td: TensorDictBase) -> Tensor:
        label = td.get(self.tensor_keys.action, None)
        if label is None:
            raise KeyError(f"the data has no expert action {self.tensor_keys.action!r}; rename it with "
                           "loss.set_keys(action=...)")
        return label

    def _deterministic_action(self, td: TensorDictBase, dist: D.Distribution | None) -> Tensor:
        if dist is not None:
            sample = getattr(dist, "deterministic_sample", None)
            return dist.mean if sample is None else sample
        missing = [k for k in self.actor_network.in_keys if k not in td.keys(include_nested=True)]
        if missing:
            raise KeyError(f"the data lacks the actor's in_keys {missing}")
        out = self.actor_network(td.select(*self.actor_network.in_keys))
        action = out.get(self.tensor_keys.actor_action, None)
        if action is None:
            raise KeyError(f"the actor did not write {self.tensor_keys.actor_action!r}; set_keys(actor_action=...)")
        return action

    def _reduce(self, x: Tensor) -> Tensor:
        return x.mean() if self.reduction == "mean" else x.sum() if self.reduction == "sum" else x

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        label, shape = self._label(tensordict), tensordict.batch_size
        dist = self.actor_network.get_dist(tensordict.copy()) if self.stochastic else None
        out = {}
        if isinstance(dist, (D.Categorical, D.OneHotCategorical)):
            if self.loss_type != "nll":
                raise ValueError("a categorical actor trains by NLL; use loss_type='nll' (or 'auto')")
            target = label.argmax(-1) if isinstance(dist, D.OneHotCategorical) else label.reshape(shape).long()
            out["accuracy"] = (dist.probs.argmax(-1) == target).float().mean()
        else:
            pred = self._deterministic_action(tensordict, dist)
            if pred.shape != label.shape:
                raise ValueError(f"the actor's action has shape {tuple(pred.shape)} but the label "
                                 f"{self.tensor_keys.action!r} has {tuple(label.shape)}")
            target = label.to(pred.dtype).detach()
            out["mse"] = (pred.detach() - target).pow(2).reshape(*shape, -1).sum(-1).mean()
            if self.loss_type != "nll":
                per_sample = distance_loss(pred, target, loss_function=self.loss_type).reshape(*shape, -1).sum(-1)
        if self.loss_type == "nll":
            per_sample = bc_nll(dist, label.detach(), shape, eps=self.action_eps)
            out["nll"] = per_sample.detach().mean()
        return TensorDict({"loss_bc": self._reduce(per_sample), **out}, batch_size=[])


def _device_of(module: torch.nn.Module) -> torch.device:
    p = next(iter(module.parameters()), None)
    return p.device if p is not None else torch.device("cpu")


def train_bc(policy: TensorDictModule, data: ReplayBuffer | TensorDictBase, *, steps: int | None = None,
             epochs: float | None = None, optimizer: torch.optim.Optimizer | None = None, lr: float = 1e-3,
             batch_size: int = 256, loss_module: LossModule | None = None, max_grad_norm: float | None = None,
             progress: bool = True, desc: str = "bc") -> TensorDict:
    """Minimise a BC loss by minibatch SGD on expert data; returns per-step metrics.

    Each step samples ``batch_size`` frames (``data.sample`` for a replay buffer, uniform indices for a
    TensorDict ``[N]``), moves them to the policy's device and takes one optimizer step on the sum of the loss's
    ``loss_*`` entries. ``epochs`` converts to ``steps = ceil(epochs * len(data) / batch_size)`` (sampling is
    i.i.d., so an "epoch" is a count of frames, not a pass without replacement).

    Args:
        policy: the actor (trained in place).
        data: a replay buffer (e.g. from :func:`~rlblocks.imitation.lerobot.load_lerobot`) or a TensorDict ``[N]``.
        steps, epochs: the budget; exactly one of them.
        optimizer: default ``Adam(policy.parameters(), lr)``.
        batch_size: frames per step.
        loss_module: default ``BCLoss(policy)``.
        max_grad_norm: clip the gradient norm (default None: no clipping).
        progress: show a tqdm bar.

    Returns:
        a TensorDict ``[steps]`` with ``loss`` (the optimised total), every entry the loss writes (``loss_bc``,
        ``nll`` / ``mse`` / ``accuracy``) and ``grad_norm``.
    """
    if (steps is None) == (epochs is None):
        raise ValueError("pass exactly one of steps=... or epochs=...")
    n = len(data) if isinstance(data, ReplayBuffer) else data.shape[0]
    if n == 0:
        raise ValueError("the data is empty: add expert frames before training")
    if steps is None:
        steps = math.ceil(epochs * n / batch_size)
    if steps <= 0 or batch_size <= 0:
        raise ValueError(f"steps and batch_size must be positive; got steps={steps}, batch_size={batch_size}")
    loss_module = BCLoss(policy) if loss_module is None else loss_module
    optimizer = torch.optim.Adam(policy.parameters(), lr=lr) if optimizer is None else optimizer
    device, was_training = _device_of(policy), policy.training
    params = [p for g in optimizer.param_groups for p in g["params"]]
    policy.train()
    rows = []
    bar = tqdm(range(steps), desc=desc, disable=not progress, leave=False)
    for _ in bar:
        if isinstance(data, ReplayBuffer):
            batch = data.sample(batch_size)
        else:
            batch = data[torch.randint(n, (batch_size,), device=data.device)]
        batch = batch.to(device)
        losses = loss_module(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        norm = torch.nn.utils.clip_grad_norm_(params, math.inf if max_grad_norm is None else max_grad_norm)
        optimizer.step()
        row = losses.detach().set("loss", total.detach()).set("grad_norm", norm.detach())
        rows.append(row)
        if progress and len(rows) % 50 == 1:
            bar.set_postfix(loss=f"{float(row['loss']):.4g}", refresh=False)
    policy.train(was_training)
    return torch.stack(rows).cpu()


def bc_actor(obs_dim: int, act_dim: int, hidden: int, device: str = "cpu") -> TensorDictModule:
    """A deterministic MLP actor ``observation -> action`` in ``[-1, 1]`` (two ReLU layers, tanh output)."""
    from torchrl.modules import MLP

    net = torch.nn.Sequential(MLP(in_features=obs_dim, out_features=act_dim, num_cells=[hidden, hidden],
                                  activation_class=torch.nn.ReLU), torch.nn.Tanh())
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"]).to(device)


def success_of(env, policy, episodes: int, max_steps: int) -> dict:
    """Success rate and mean return of ``policy`` over ``episodes`` episodes (deterministic actions)."""
    from .dagger import evaluate_policy  # dagger builds on this module

    ev = evaluate_policy(env, policy, episodes=episodes, max_steps=max_steps)
    success = ev["success"].float().mean().item() if "success" in ev.keys() else float("nan")
    return {"success_rate": success, "eval_return": ev["return"].float().mean().item()}
