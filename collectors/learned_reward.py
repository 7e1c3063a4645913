"""A learned reward as a TorchRL env transform: ``("next", out_key) <- r_theta(s_t, a_t)`` at every step.

Inverse RL (e.g. :func:`rlblocks.imitation.maxent_irl_continuous`, after Ziebart et al. 2008 and Finn et al. 2016)
trains a policy on a reward it is still fitting. :class:`LearnedReward` puts that reward into the env, so any
Collector and loss read it at TorchRL's ``("next", "reward")`` (or beside the env's reward under a new key):

    ``next[out_key] = reward_fn(td[in_keys[0]], td[in_keys[1]], ...)``

where root keys are read at time ``t`` (``observation`` = ``s_t``, ``action`` = ``a_t``) and ``("next", key)``
keys at ``t + 1`` (``s_{t+1}``). The reward module is held by reference: updating its parameters in place changes
what the next step writes (in this process; a multi-process collector needs its weights sent).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

__all__ = ["LearnedReward"]


def _is_next(key: NestedKey) -> bool:
    return isinstance(key, tuple) and len(key) > 1 and key[0] == "next"


class LearnedReward(Transform):
    """Write ``reward_fn(*in_keys)`` at ``("next", out_key)`` on every env step (declared in the reward spec).

    Args:
        reward_fn: a module or callable on tensors, called without gradients as ``reward_fn(*values)`` in the
            order of ``in_keys``; returns ``[*B]`` or ``[*B, 1]`` for the env batch ``B``.
        in_keys: the entries read (default ``("observation", "action")``: ``r(s_t, a_t)``); ``("next", key)`` reads
            the entry after the step.
        out_key: the reward entry written under ``"next"`` (default ``"reward"``: replaces the env's reward). A new
            key adds a second reward entry (then ``env.reward_key`` is ambiguous; losses read their own keys).

    Keyword Args:
        original_key: when ``out_key`` replaces a reward, keep the env's value there first (e.g. ``"true_reward"``,
            for evaluation), declared in the reward spec too.
        dtype: the written dtype (default that of the replaced reward, else float32).
    """

    def __init__(self, reward_fn: Callable[..., Tensor], in_keys: Sequence[NestedKey] = ("observation", "action"),
                 out_key: NestedKey = "reward", *, original_key: NestedKey | None = None,
                 dtype: torch.dtype | None = None):
        if not callable(reward_fn):
            raise TypeError(f"reward_fn must be a module or callable on tensors; got {type(reward_fn).__name__}")
        in_keys = [in_keys] if isinstance(in_keys, str) else list(in_keys)
        if not in_keys:
            raise ValueError("in_keys must name at least one entry, e.g. ('observation', 'action')")
        if _is_next(out_key):
            raise ValueError(f"out_key {out_key!r} is already written under 'next': pass {out_key[1:]!r}")
        super().__init__(in_keys=list(in_keys), out_keys=[out_key])
        self.reward_fn = reward_fn  # an nn.Module is registered, so .to(device) moves it with the env
        self.out_key, self.original_key, self.dtype = out_key, original_key, dtype

    def _reward(self, root: TensorDictBase, nxt: TensorDictBase) -> Tensor:
        values = []
        for key in self.in_keys:
            src, k = (nxt, key[1:] if len(key) > 2 else key[1]) if _is_next(key) else (root, key)
            value = src.get(k, None)
            if value is None:
                raise KeyError(f"LearnedReward reads {key!r}, which the step's data lacks: set in_keys= to entries "
                               f"the env and policy write (present: {sorted(map(str, root.keys(True, True)))})")
            values.append(value)
        with torch.no_grad():
            r = self.reward_fn(*values)
        batch = nxt.batch_size
        if r.shape == batch:
            r = r.unsqueeze(-1)
        if r.shape != (*batch, 1):
            raise ValueError(f"reward_fn returned shape {tuple(r.shape)}; expected {tuple(batch)} or "
                             f"{(*batch, 1)} for the env batch {tuple(batch)}")
        old = nxt.get(self.out_key, None)
        dtype = self.dtype or (old.dtype if old is not None else torch.float32)
        return r.to(dtype)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        r = self._reward(tensordict, next_tensordict)
        if self.original_key is not None:
            old = next_tensordict.get(self.out_key, None)
            if old is None:
                raise KeyError(f"original_key={self.original_key!r} keeps the reward at {self.out_key!r}, which the "
                               "env does not write: drop original_key or set out_key to the env's reward key")
            next_tensordict.set(self.original_key, old)
        next_tensordict.set(self.out_key, r)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Relabel stored transitions ``[*B]`` (e.g. a replay buffer's): ``("next", out_key) <- reward_fn(...)``."""
        nxt = tensordict.get("next")
        self._step(tensordict, nxt)
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        old = reward_spec.get(self.out_key, None) if self.out_key in reward_spec.keys(True) else None
        dtype = self.dtype or (old.dtype if old is not None else torch.float32)
        shape = old.shape if old is not None else (*reward_spec.shape, 1)
        if self.original_key is not None:
            if old is None:
                raise KeyError(f"original_key={self.original_key!r}: the env has no reward at {self.out_key!r}")
            reward_spec.set(self.original_key, old.clone())
        reward_spec.set(self.out_key, Unbounded(shape=shape, dtype=dtype, device=reward_spec.device))
        return reward_spec

    def __repr__(self) -> str:
        name = type(self.reward_fn).__name__ if isinstance(self.reward_fn, nn.Module) else repr(self.reward_fn)
        return f"{type(self).__name__}({name}, in_keys={self.in_keys}, out_key={self.out_key!r})"
