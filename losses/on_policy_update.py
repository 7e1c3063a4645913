"""The on-policy update: what one collected batch does to a policy-gradient loss and its optimizer.

    advantages once per batch (the loss's value estimator, e.g. GAE; Schulman et al. 2016)
    trust-region losses (TRPO, NPG): one natural-gradient actor step on the whole batch (``loss.step``)
    then ``epochs`` passes of shuffled minibatches: sum of the ``loss_*`` outputs, backward,
    gradient-norm clip, optimizer step (PPO: Schulman et al. 2017, Algorithm 1; the critic of TRPO/NPG)

REINFORCE (``minibatch_size=None``) takes one step on the whole time-ordered batch, since its reward-to-go runs
along time. The same :class:`OnPolicyUpdate` serves every recipe (PPO, TRPO/NPG, REINFORCE, PPO with a bonus,
the IRL inner loop) and TorchRL's own losses (``ClipPPOLoss``, ``ReinforceLoss``): it only reads ``loss_*`` keys,
``value_estimator`` and, for a :class:`~rlblocks.losses.TrustRegionLoss`, ``step`` / ``critic_loss``.

Minibatches come from :func:`epoch_minibatches`: one shuffle and one gather per epoch of the few keys the loss
reads (:func:`loss_data_keys`), then contiguous slices (views), not a fancy-indexed many-key TensorDict per
minibatch (bench/RESULTS.md, policy-gradient ablation).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from .trust_region import TrustRegionLoss

__all__ = ["OnPolicyUpdate", "epoch_minibatches", "loss_data_keys"]


def loss_data_keys(loss, extra: Sequence[NestedKey] = ()) -> list[NestedKey]:
    """The root keys a policy-gradient loss reads from a batch whose advantage is already computed: its
    ``in_keys`` without the ``("next", ...)`` entries (only the value estimator reads those), plus the
    ``advantage``, ``value_target`` and ``value`` keys of ``loss.tensor_keys`` (ours and TorchRL's) and ``extra``.
    """
    keys = [k for k in loss.in_keys if not (isinstance(k, tuple) and k[0] == "next")]
    tensor_keys = getattr(loss, "tensor_keys", None)
    for name in ("advantage", "value_target", "value"):
        key = getattr(tensor_keys, name, None)
        if key is not None:
            keys.append(key)
    return list(dict.fromkeys([*keys, *extra]))


def epoch_minibatches(
    data: TensorDictBase,
    minibatch_size: int,
    *,
    epochs: int = 1,
    keys: Sequence[NestedKey] | None = None,
    generator: torch.Generator | None = None,
) -> Iterator[TensorDictBase]:
    """Yield ``epochs`` passes of shuffled minibatches of the flat batch ``data`` (batch shape ``[N]``).

    Per epoch: one random permutation, one gather of ``data`` (restricted to ``keys`` that it holds, when
    given), then ``N // minibatch_size`` contiguous slices of it (views). Every sample appears at most once per
    epoch; the last ``N % minibatch_size`` samples of the permutation are dropped, as in a for-loop over
    ``range(0, N - minibatch_size + 1, minibatch_size)``. Drawing the permutation with ``torch.randperm``
    (from ``generator`` when given) gives the same minibatches as that loop over ``data[perm[i:i + mb]]``.
    """
    if data.batch_dims != 1:
        raise ValueError(f"data must be flat (batch shape [N]); got {tuple(data.batch_size)}: use data.reshape(-1)")
    n = data.shape[0]
    if int(minibatch_size) != minibatch_size or not 1 <= minibatch_size <= n:
        raise ValueError(f"minibatch_size must be an integer in [1, {n}] (the batch size); got {minibatch_size}")
    if keys is not None:
        present = set(data.keys(include_nested=True))
        data = data.select(*[k for k in keys if k in present])
    mb = int(minibatch_size)
    for _ in range(int(epochs)):
        perm = torch.randperm(n, device=data.device, generator=generator)
        shuffled = data[perm]
        for start in range(0, n - mb + 1, mb):
            yield shuffled[start : start + mb]


class OnPolicyUpdate:
    """``update(batch) -> {name: float}``: one collected batch of learning for an on-policy loss.

    Args:
        loss: one of our policy-gradient losses or TorchRL's; its ``loss_*`` outputs are summed and descended.
            A loss with a value estimator (``make_value_estimator``) gets its advantages once per batch, under
            ``no_grad``. A :class:`~rlblocks.losses.TrustRegionLoss` first takes its natural-gradient actor step
            (``loss.step``), and its minibatches then train the critic alone (``loss.critic_loss``).
        optimizer: over the parameters the minibatch steps train (all of them; the critic's for TRPO/NPG).

    Keyword Args:
        epochs: passes over each batch (>= 1).
        minibatch_size: samples per gradient step, or ``None`` for one step on the whole batch in time order
            (REINFORCE: its reward-to-go runs along time, so the batch must not be shuffled or flattened).
        max_grad_norm: clip the gradient norm of each step to this (``None`` or ``<= 0``: no clipping).
        minibatch_loss: called on each minibatch instead of the default (``loss``, or ``loss.critic_loss``),
            e.g. ``torch.compile(loss)``.

    Returns (per call): the batch's trust-region step figures (``kl``, ``accepted``, ``surrogate``) if any, and
    the last step's finite scalar outputs (``loss_objective``, ``loss_critic``, ``clip_fraction``, ...).
    """

    def __init__(self, loss, optimizer: torch.optim.Optimizer, *, epochs: int = 10, minibatch_size: int | None = 64,
                 max_grad_norm: float | None = 0.5, minibatch_loss: Callable | None = None):
        if int(epochs) != epochs or epochs < 1:
            raise ValueError(f"epochs must be an integer >= 1; got {epochs}")
        if minibatch_size is not None and (int(minibatch_size) != minibatch_size or minibatch_size < 1):
            raise ValueError(f"minibatch_size must be an integer >= 1, or None for whole-batch steps; got "
                             f"{minibatch_size}")
        self.loss, self.optimizer = loss, optimizer
        self.epochs, self.minibatch_size = int(epochs), minibatch_size
        self.max_grad_norm = max_grad_norm if max_grad_norm and max_grad_norm > 0 else None
        self.trust_region = isinstance(loss, TrustRegionLoss)
        default = loss.critic_loss if self.trust_region else loss
        self.minibatch_loss = minibatch_loss if minibatch_loss is not None else default
        self.params = [p for group in optimizer.param_groups for p in group["params"]]
        self.keys = loss_data_keys(loss)
        self.loss_keys: list[NestedKey] | None = None

    def descend(self, out: TensorDictBase) -> None:
        """One optimizer step on the sum of the ``loss_*`` entries of ``out``."""
        if self.loss_keys is None:
            self.loss_keys = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]
        total = sum(out.get(k) for k in self.loss_keys)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        if self.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.params, self.max_grad_norm, foreach=True)
        self.optimizer.step()

    def __call__(self, batch: TensorDictBase) -> dict[str, float]:
        if self.minibatch_size is None:
            out = self.minibatch_loss(batch)
            self.descend(out)
            return scalars(out)
        if getattr(self.loss, "value_estimator", None) is not None:
            with torch.no_grad():
                self.loss.value_estimator(batch)
        flat = batch.reshape(-1).select(*self.keys, strict=False)
        if self.minibatch_size > flat.shape[0]:
            raise ValueError(f"minibatch_size {self.minibatch_size} is larger than the batch ({flat.shape[0]} "
                             "samples): collect more frames per batch or pass a smaller minibatch_size")
        metrics = {}
        if self.trust_region:
            info = self.loss.step(flat)
            metrics.update(kl=float(info["kl"]), accepted=float(info["accepted"]), surrogate=float(info["surrogate"]))
        out = None
        for minibatch in epoch_minibatches(flat, self.minibatch_size, epochs=self.epochs):
            out = self.minibatch_loss(minibatch)
            self.descend(out)
        return {**metrics, **scalars(out)}


def scalars(out: TensorDictBase) -> dict[str, float]:
    """The finite one-element entries of a loss's output, as floats."""
    values = {}
    for key, value in out.items():
        if isinstance(key, str) and value.numel() == 1:
            x = float(value.detach())
            if math.isfinite(x):
                values[key] = x
    return values
