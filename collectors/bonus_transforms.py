"""Exploration bonuses in TorchRL pipelines: an env transform for collectors and a replay-buffer transform.

Either wraps a bonus of :mod:`rlblocks.modules.bonuses` (``bonus(obs[, action])``, ``update(obs[, action])``) and
writes ``("next", out_key)``, shaped like the reward. What is scored follows TorchRL's time convention:

* a state bonus (``action_key=None``) scores the state reached, ``("next", observation_key)``;
* a state-action bonus scores the pair taken, ``(observation_key, action_key)`` at the root.

:class:`IntrinsicBonus` (env transform, e.g. ``TransformedEnv(env, IntrinsicBonus(CountBonus(S)))``) records each
visit, then scores it with the counts that include it (``b = beta / sqrt(N)`` with ``N >= 1``); it declares its key in
the reward spec and can add ``reward_coeff * b`` to the extrinsic reward. It counts whenever ``update_bonus=True``,
*independently of train/eval mode*: ``TransformedEnv``/``append_transform`` put transforms in eval mode (a
``training``-gated counter would silently stop); set ``update_bonus=False`` on an evaluation env instead. For counts
shared across ``MultiSyncCollector`` workers call ``bonus.share_memory()`` before building the env factory.
Adding the key to the reward spec makes ``env.reward_keys`` hold two keys (``env.reward_key`` then raises): give
``RewardSum`` and losses their reward key explicitly.

:class:`BonusRelabel` (``ReplayBuffer(..., transform=BonusRelabel(bonus))``) recomputes the bonus of every sampled
transition from the counts as they are at sampling time (optionally recording visits at ``extend``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import Unbounded
from torchrl.envs import Transform

__all__ = ["BonusRelabel", "IntrinsicBonus"]


class _BonusTransform(Transform):
    """Key handling shared by the env and replay-buffer transforms."""

    def __init__(self, bonus: nn.Module, *, observation_key: NestedKey, action_key: NestedKey | None,
                 out_key: NestedKey, reward_coeff: float | None, reward_key: NestedKey) -> None:
        if not (callable(getattr(bonus, "bonus", None)) and callable(getattr(bonus, "update", None))):
            raise TypeError(f"bonus must have bonus(obs[, action]) and update(obs[, action]) methods (e.g. a "
                            f"rlblocks.modules.CountBonus); got {type(bonus).__name__}")
        in_keys = [observation_key] if action_key is None else [observation_key, action_key]
        super().__init__(in_keys=in_keys, out_keys=[out_key])
        self.bonus = bonus
        self.observation_key, self.action_key, self.out_key = observation_key, action_key, out_key
        self.reward_coeff, self.reward_key = reward_coeff, reward_key

    def _inputs(self, root: TensorDictBase, nxt: TensorDictBase) -> tuple[Tensor, ...]:
        if self.action_key is None:
            return (self._get(nxt, self.observation_key, '("next", observation_key)'),)
        return (self._get(root, self.observation_key, "observation_key"),
                self._get(root, self.action_key, "action_key"))

    @staticmethod
    def _get(td: TensorDictBase, key: NestedKey, what: str) -> Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"{what} {key!r} is not in the data (keys: {list(td.keys(True, True))}); "
                           "pass the right key to the bonus transform")
        return value

    def _write(self, nxt: TensorDictBase, b: Tensor) -> None:
        reward = nxt.get(self.reward_key, None)
        if reward is not None:
            b = b.to(reward.dtype).reshape(reward.shape)
        else:
            b = b.to(torch.get_default_dtype()).unsqueeze(-1)
        nxt.set(self.out_key, b)
        if self.reward_coeff is not None:
            if reward is None:
                raise KeyError(f"reward_coeff is set but there is no reward at {self.reward_key!r}")
            nxt.set(self.reward_key, reward + self.reward_coeff * b)


class IntrinsicBonus(_BonusTransform):
    """Env transform: count each step's state (or state-action pair) and write its bonus at ``("next", out_key)``.

    Args:
        bonus: a :class:`~rlblocks.modules.CountBonus`, :class:`~rlblocks.modules.HashCountBonus`,
            :class:`~rlblocks.modules.RNDBonus` or anything with ``bonus``/``update``.

    Keyword Args:
        observation_key: the observation scored (default ``"observation"``).
        action_key: None for a state bonus on the next state; e.g. ``"action"`` for a state-action bonus.
        out_key: where the bonus goes, under ``"next"`` (declared in the reward spec).
        reward_coeff: if set, ``("next", reward_key) += reward_coeff * bonus``.
        reward_key: the extrinsic reward (default ``"reward"``).
        update_bonus: record visits at every step (default True; regardless of ``training``, see the module doc).
    """

    def __init__(self, bonus: nn.Module, *, observation_key: NestedKey = "observation",
                 action_key: NestedKey | None = None, out_key: NestedKey = "intrinsic_reward",
                 reward_coeff: float | None = None, reward_key: NestedKey = "reward",
                 update_bonus: bool = True) -> None:
        super().__init__(bonus, observation_key=observation_key, action_key=action_key, out_key=out_key,
                         reward_coeff=reward_coeff, reward_key=reward_key)
        self.update_bonus = update_bonus

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        inputs = self._inputs(tensordict, next_tensordict)
        if self.update_bonus:
            self.bonus.update(*inputs)
        self._write(next_tensordict, self.bonus.bonus(*inputs))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use on a ``[..]`` batch of transitions: score them with the current counts (no update)."""
        self._write(tensordict.get("next"), self.bonus.bonus(*self._inputs(tensordict, tensordict.get("next"))))
        return tensordict

    def transform_reward_spec(self, reward_spec):
        reference = None
        if self.parent is not None and self.reward_key in reward_spec.keys(True, True):
            reference = reward_spec[self.reward_key]
        shape = reference.shape if reference is not None else (*reward_spec.shape, 1)
        dtype = reference.dtype if reference is not None else torch.get_default_dtype()
        reward_spec[self.out_key] = Unbounded(shape=shape, dtype=dtype, device=reward_spec.device)
        return reward_spec


class BonusRelabel(_BonusTransform):
    """Replay-buffer transform: at ``sample`` time, write each transition's bonus from the *current* counts.

    Same keys as :class:`IntrinsicBonus` (the stored transitions carry ``"next"``). With ``update_on_extend`` the
    visits are recorded when the buffer is extended (use it when no env transform counts them already). With
    ``reward_coeff``, the sampled ``("next", reward_key)`` gets ``reward_coeff * bonus`` added (the stored data is
    left as it was), so pair it with an env that did not add a bonus already.
    """

    def __init__(self, bonus: nn.Module, *, observation_key: NestedKey = "observation",
                 action_key: NestedKey | None = None, out_key: NestedKey = "intrinsic_reward",
                 reward_coeff: float | None = None, reward_key: NestedKey = "reward",
                 update_on_extend: bool = False) -> None:
        super().__init__(bonus, observation_key=observation_key, action_key=action_key, out_key=out_key,
                         reward_coeff=reward_coeff, reward_key=reward_key)
        self.update_on_extend = update_on_extend

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        nxt = self._get(tensordict, "next", "the nested")
        self._write(nxt, self.bonus.bonus(*self._inputs(tensordict, nxt)))
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.update_on_extend:
            self.bonus.update(*self._inputs(tensordict, self._get(tensordict, "next", "the nested")))
        return tensordict
