"""The base of the batched bandit agents (``epsilon_greedy.py``, ``ucb1.py``, ``thompson.py``, ``linucb.py``), as
TensorDict modules in plain torch; ``fused=True`` builds an agent's C++ variant (``fused.py``). The conventions (state,
the tensor and TensorDict layers, ties, seeding) are in the package docstring, ``rlblocks.modules.bandits``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor

from ..._native import arm_index_error

__all__ = ["BanditAgent", "check_arm_dtype"]


def check_arm_dtype(action: Tensor) -> None:
    """Raise unless ``action`` holds integer arm indices (a float or bool arm would be truncated to one)."""
    dtype = action.dtype
    if dtype.is_floating_point or dtype.is_complex or dtype == torch.bool:
        raise ValueError(f"actions must be integer arm indices (int64, as select returns); got dtype {dtype}: cast "
                         "whole-number arms with .long(), nothing is rounded here")


@dataclass
class _AcceptedKeys:
    """Keys read and written: ``action`` (written by ``forward``), ``reward`` and ``observation`` (the context)."""

    action: NestedKey = "action"
    reward: NestedKey = ("next", "reward")
    observation: NestedKey = "observation"


class BanditAgent(TensorDictModuleBase):
    """Base of the batched bandit agents: buffers ``counts``/``sums``, seeding, ties, the TensorDict plumbing.

    Subclasses implement ``scores(context) -> [*B, K]`` (the arm indices that ``select`` maximises) and extend
    ``reset``/``observe`` for extra state. ``uses_context`` agents read the context key in ``forward``/``update``.

    ``observe`` refuses, before writing anything, a float arm, an arm outside ``[0, K)``, a non-finite reward and one
    outside ``reward_bounds`` (two ``aminmax`` and one host read per update), with the words of the fused kernels.

    ``fused=True`` is the backend switch: it builds the class's C++ variant instead (``fused_variant``: ``fused.py``'s
    ``FusedEpsilonGreedy``, ``FusedUCB1``, ``FusedThompsonSampling``), which runs the one-step ``observe`` on CPU (and
    UCB1's choice, Thompson's draws) as C++ kernels built on first use (~30 s once per machine, with Linux, a C++
    compiler and ninja); multi-step ``[*B, T]`` updates and other devices take this class's tensor path.
    """

    uses_context = False
    default_ties = "first"
    reward_bounds: tuple[float, float] | None = None  # rewards outside raise in observe (None: any finite reward)
    bounds_hint = ""  # appended to the error on a reward outside reward_bounds
    fused = False  # whether observe runs the C++ kernel (the fused variants set it)

    def __new__(cls, *args, fused: bool = False, **kwargs):
        target = cls.fused_variant() if fused else cls
        return super(BanditAgent, target).__new__(target, *args, **kwargs)

    @classmethod
    def fused_variant(cls) -> type:
        """The class that ``fused=True`` builds (a subclass of an agent with kernels has none of its own unless it
        defines this, e.g. returning a class derived from both it and the fused variant)."""
        raise ValueError(f"{cls.__name__} has no fused C++ kernels: build it with fused=False, or define "
                         f"{cls.__name__}.fused_variant")

    def __init__(self, num_arms: int, batch_size: Sequence[int] = (), *, ties: str | None = None,
                 seed: int | None = None, device=None, dtype: torch.dtype | None = None, fused: bool = False):
        super().__init__()
        if not isinstance(num_arms, int) or num_arms < 2:
            raise ValueError(f"num_arms must be an int >= 2; got {num_arms!r}")
        self.ties = self.default_ties if ties is None else ties
        if self.ties not in ("first", "random"):
            raise ValueError(f"ties must be 'first' (lowest index) or 'random'; got {ties!r}")
        self.num_arms, self.batch_size = num_arms, torch.Size(batch_size)
        dtype = dtype or torch.get_default_dtype()
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating dtype; got {dtype}")
        shape = (*self.batch_size, num_arms)
        self.register_buffer("counts", torch.zeros(shape, device=device, dtype=dtype))
        self.register_buffer("sums", torch.zeros(shape, device=device, dtype=dtype))
        self.plays = 0  # rounds observed, t = sum_a n_a: the same in every instance (observe updates them all)
        self._ones = torch.ones(0)
        self._keys = _AcceptedKeys()
        self._sync_keys()
        self.set_seed(seed)

    # --- keys, seeding, ties ----------------------------------------------------------------------------------
    def set_keys(self, **kwargs: NestedKey) -> BanditAgent:
        """Rename ``action``, ``reward`` or ``observation``; unknown names raise."""
        for name, key in kwargs.items():
            if not hasattr(self._keys, name):
                raise ValueError(f"unknown key {name!r}; choose among action, reward, observation")
            setattr(self._keys, name, key)
        self._sync_keys()
        return self

    def _sync_keys(self) -> None:
        self.in_keys = [self._keys.observation] if self.uses_context else []
        self.out_keys = [self._keys.action]

    @property
    def device(self) -> torch.device:
        return self.counts.device

    def set_seed(self, seed: int | None) -> None:
        """Reseed the agent's generator (``None``: a seed drawn from torch's global RNG)."""
        seed = int(torch.empty((), dtype=torch.int64).random_().item()) if seed is None else int(seed)
        self._generator = torch.Generator(device=self.device).manual_seed(seed)

    @property
    def generator(self) -> torch.Generator:
        if self._generator.device != self.device:  # moved with .to(): continue the stream on the new device
            self.set_seed(int(torch.empty((), dtype=torch.int64).random_(generator=self._generator).item()))
        return self._generator

    def argmax(self, scores: Tensor) -> Tensor:
        """``argmax_a scores[..., a]`` with this agent's tie rule (``ties``)."""
        if self.ties == "first":  # torch.max(dim) returns the first maximal index, and is faster than argmax on CPU
            return scores.max(-1).indices
        noise = torch.rand(scores.shape, generator=self.generator, device=scores.device, dtype=scores.dtype)
        best = scores == scores.amax(-1, keepdim=True)
        return torch.where(best, noise, -1.0).max(-1).indices

    # --- tensor layer -----------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything learned (buffers back to their initial values); the generator is left as is."""
        self.counts.zero_()
        self.sums.zero_()
        self.plays = 0

    @property
    def means(self) -> Tensor:
        """Empirical means ``S_a / n_a`` (0 for arms never pulled), ``[*B, K]``."""
        return self.sums / self.counts.clamp_min(1)

    def scores(self, context: Tensor | None = None) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def select(self, context: Tensor | None = None) -> Tensor:
        """The arms ``[*B]`` (int64) chosen now in every instance."""
        return self.argmax(self.scores(context))

    def check_step(self, action: Tensor, reward: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(arms, index, rewards)``: ``action`` as int64 on the state's device, the scatter ``index`` (``[*B, 1]``
        or ``[*B, T]``) and ``reward`` in the state's dtype shaped like it; raises on shapes or a non-integer arm."""
        b, shape = self.batch_size, action.shape
        if shape[: len(b)] != b or len(shape) > len(b) + 1 or reward.shape != shape:
            raise ValueError(f"observe takes action and reward both shaped [*B] = {tuple(b)} (one step) or [*B, T] "
                             f"(T steps); got action {tuple(shape)}, reward {tuple(reward.shape)}")
        check_arm_dtype(action)
        counts = self.counts
        a = action if action.dtype == torch.int64 and action.device == counts.device else \
            action.to(counts.device, torch.int64)
        if reward.dtype != counts.dtype or reward.device != counts.device:
            reward = reward.to(counts.device, counts.dtype)
        index = a if len(shape) > len(b) else a.unsqueeze(-1)
        return a, index, reward.view(index.shape) if reward.is_contiguous() else reward.reshape(index.shape)

    def observe(self, action: Tensor, reward: Tensor, context: Tensor | None = None) -> None:
        """Record rewards: ``n_a += 1``, ``S_a += r`` for each (action, reward) pair, ``[*B]`` or ``[*B, T]``; the
        rounds observed so far, ``t = sum_a n_a`` (equal across instances), are the int ``plays``. Arms must be
        integers in ``[0, K)`` and rewards finite (and within ``reward_bounds``): otherwise a ``ValueError`` names the
        first bad entry and nothing is written."""
        a, index, r = self.check_step(action, reward)
        self.check_entries(a, r)
        self.add_counts(index, r)

    def check_entries(self, a: Tensor, r: Tensor, x: Tensor | None = None) -> None:
        """Raise (as the fused kernel does) on an arm outside ``[0, K)``, a non-finite reward or one outside
        ``reward_bounds`` (and, given contexts ``x``, a non-finite context): one ``aminmax`` over the arms, one over
        the rewards (and ``max |x|``), read in one transfer."""
        if a.numel() == 0:
            return
        (a_lo, a_hi), (r_lo, r_hi) = torch.aminmax(a), torch.aminmax(r)
        x_max = None if x is None else x.abs().amax().to(r.dtype)
        if a.device.type == "cpu":  # reading a CPU scalar is no sync; a few reads beat one stack + tolist here
            a_lo, a_hi, r_lo, r_hi = a_lo.item(), a_hi.item(), r_lo.item(), r_hi.item()
            x_max = 0.0 if x_max is None else x_max.item()
        else:  # one device-to-host transfer
            stats = [a_lo.to(r.dtype), a_hi.to(r.dtype), r_lo, r_hi] + ([] if x_max is None else [x_max])
            a_lo, a_hi, r_lo, r_hi, *x_max = torch.stack(stats).tolist()
            x_max = x_max[0] if x_max else 0.0
        lo, hi = self.reward_bounds if self.reward_bounds is not None else (-math.inf, math.inf)
        # NaN fails every comparison; +-inf fails them unless a bound is infinite, hence the isfinite
        entries_ok = 0 <= a_lo and a_hi < self.num_arms and lo <= r_lo and r_hi <= hi and math.isfinite(r_lo) \
            and math.isfinite(r_hi)
        if entries_ok and math.isfinite(x_max):
            return
        raise self._entry_error(a, r) if not entries_ok else self.context_error(x)

    def context_error(self, x: Tensor) -> ValueError:
        """The error for the first non-finite entry of contexts ``x [*B, d]`` or ``[*B, T, d]``."""
        b, d = tuple(self.batch_size), x.shape[-1]
        flat = x.reshape(-1)
        i = int((~torch.isfinite(flat)).nonzero()[0, 0])
        row, feature = divmod(i, d)
        if x.ndim == len(b) + 1:
            where = f"instance {row} (flat index into batch_size {b})"
        else:
            steps = x.shape[-2]
            where = f"instance {row // steps} (flat index into batch_size {b}), step {row % steps} of T={steps}"
        return ValueError(f"context entry {float(flat[i])} at {where}, feature {feature} is not finite: "
                          f"{type(self).__name__} needs finite contexts; check or normalise the observation "
                          f"(key {self._keys.observation!r})")

    def _entry_error(self, a: Tensor, r: Tensor) -> ValueError:
        """The error for the first bad (arm, reward) entry, worded as ``fused.observe_counts`` words it."""
        k, b = self.num_arms, tuple(self.batch_size)
        lo, hi = self.reward_bounds if self.reward_bounds is not None else (-math.inf, math.inf)
        r = r.reshape(a.shape)
        bad = (a < 0) | (a >= k) | ~torch.isfinite(r) | ~((r >= lo) & (r <= hi))
        row = int(bad.reshape(-1).nonzero()[0, 0])
        arm, value = int(a.reshape(-1)[row]), float(r.reshape(-1)[row])
        if a.ndim == len(b):  # one step: the fused kernel's words
            where = f"instance {row} (flat index into batch_size {b})"
            if not 0 <= arm < k:
                return arm_index_error(a, row, k, b)
        else:
            steps = a.shape[-1]
            where = f"instance {row // steps} (flat index into batch_size {b}), step {row % steps} of T={steps}"
            if not 0 <= arm < k:
                return ValueError(f"action {arm} at {where} is not an arm index in [0, {k})")
        if self.reward_bounds is not None and math.isfinite(value):
            return ValueError(f"reward {value} at {where} lies outside [{lo}, {hi}], which this agent needs"
                              f"{self.bounds_hint}")
        return ValueError(f"reward {value} at {where} is not finite: check the environment's reward")

    def add_counts(self, index: Tensor, r: Tensor) -> None:
        """``n_a += 1``, ``S_a += r`` at ``index`` (from ``check_step``); ``plays`` grows by the steps added."""
        ones = self._ones
        if ones.shape != r.shape or ones.dtype != r.dtype or ones.device != r.device:
            self._ones = ones = torch.ones_like(r)
        self.counts.scatter_add_(-1, index, ones)
        self.sums.scatter_add_(-1, index, r)
        self.plays += index.shape[-1]

    def get_extra_state(self) -> dict:
        return {"plays": self.plays}

    def set_extra_state(self, state: dict) -> None:
        self.plays = int(state["plays"])

    # --- TensorDict layer -------------------------------------------------------------------------------------
    def _context(self, tensordict: TensorDictBase) -> Tensor | None:
        if not self.uses_context:
            return None
        key = self._keys.observation
        if key not in tensordict.keys(include_nested=True):
            raise KeyError(f"{type(self).__name__} reads the context from {key!r}, missing from the TensorDict; "
                           f"rename it with set_keys(observation=...)")
        return tensordict.get(key)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tuple(tensordict.batch_size) != tuple(self.batch_size):
            raise ValueError(f"{type(self).__name__} was built for batch_size {tuple(self.batch_size)}; got a "
                             f"TensorDict of batch_size {tuple(tensordict.batch_size)} (use batch_size=env.batch_size)")
        tensordict.set(self._keys.action, self.select(self._context(tensordict)))
        return tensordict

    def update(self, tensordict: TensorDictBase) -> BanditAgent:
        """Learn from a collected TensorDict shaped ``[*B]`` (one step) or ``[*B, T]`` (T steps, time last)."""
        b, tb = tuple(self.batch_size), tuple(tensordict.batch_size)
        if tb[: len(b)] != b or len(tb) > len(b) + 1:
            raise ValueError(f"update takes a TensorDict shaped [*B] = {b} or [*B, T]; got batch_size {tb}")
        reward = tensordict.get(self._keys.reward)
        if reward.ndim == len(tb) + 1 and reward.shape[-1] == 1:
            reward = reward.squeeze(-1)
        self.observe(tensordict.get(self._keys.action), reward, self._context(tensordict))
        return self


