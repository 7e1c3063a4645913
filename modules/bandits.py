"""Batched bandit agents as TensorDict modules: the base class, epsilon-greedy and UCB1 (Thompson sampling:
``thompson.py``; LinUCB: ``linucb.py``).

Every agent keeps the state of a batch ``[*B]`` of independent instances in registered buffers (``counts [*B, K]``
``n_a``, ``sums [*B, K]`` ``S_a = sum of rewards of arm a``, plus what the algorithm needs), on the device given at
construction (``.to()`` moves it), and the rounds observed ``t = sum_a n_a`` (the same in every instance) as the int
``plays``, saved in ``state_dict`` as extra state. Two layers:

* tensors: ``select(context=None) -> action [*B]`` and ``observe(action, reward, context=None)`` (``[*B]`` for one
  step or ``[*B, T]`` for T steps at once), the fast path of ``rlblocks.collectors.run_bandit``;
* TensorDict: ``forward(td)`` writes ``td["action"]`` (so an agent is a ``torchrl.collectors.Collector`` policy) and
  ``update(td)`` reads ``action``, ``("next", "reward")`` and (contextual agents) ``"observation"`` from a collected
  TensorDict shaped ``[*B]`` or ``[*B, T]``. Keys are renamed with ``set_keys``.

Ties. ``ties="first"`` takes the lowest arm index among exact maxima (``torch.argmax``'s rule, and mabwiser's);
``ties="random"`` takes a uniform arm among them with the agent's own ``torch.Generator``. Randomness (exploration,
posterior samples, random ties) comes only from that generator, seeded by ``seed`` / ``set_seed`` (``None``: from
torch's global RNG).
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

from .._native import arm_index_error
from . import count_kernels

__all__ = ["BanditAgent", "EpsilonGreedy", "UCB1", "check_arm_dtype"]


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

    ``fused=True`` runs the one-step ``observe`` on CPU (and ``UCB1.select`` with ``ties="first"``) as C++ kernels
    (``count_kernels``: built on first use, ~30 s once per machine, with Linux, a C++ compiler and ninja);
    multi-step ``[*B, T]`` updates and other devices take the tensor path. Both refuse, with the same words and
    before writing anything, a float arm, an arm outside ``[0, K)``, a non-finite reward and one outside
    ``reward_bounds`` (the tensor path: two ``aminmax`` and one host read per update).
    """

    uses_context = False
    default_ties = "first"
    reward_bounds: tuple[float, float] | None = None  # rewards outside raise in observe (None: any finite reward)
    _bounds_hint = ""  # appended to the error on a reward outside reward_bounds
    _index = None  # UCB1's count_kernels.UCBIndex with fused=True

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
        self.fused = bool(fused)
        if self.fused:  # build (or load) the C++ kernels now, so that a missing compiler is said at construction
            count_kernels.load()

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

    # Hot paths read buffers as self._buffers[name]: Module.__getattr__ costs ~2 us a lookup, a few % of a step.
    @property
    def device(self) -> torch.device:
        return self._buffers["counts"].device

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

    def _check_step(self, action: Tensor, reward: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        b, shape = self.batch_size, action.shape
        if shape[: len(b)] != b or len(shape) > len(b) + 1 or reward.shape != shape:
            raise ValueError(f"observe takes action and reward both shaped [*B] = {tuple(b)} (one step) or [*B, T] "
                             f"(T steps); got action {tuple(shape)}, reward {tuple(reward.shape)}")
        check_arm_dtype(action)
        counts = self._buffers["counts"]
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
        first bad entry and nothing is written. With ``fused=True`` a one-step update on CPU is one C++ call that
        makes the same checks."""
        if self.fused:
            check_arm_dtype(action)  # the kernel itself would convert a float arm
            if self._observe_fused(action, reward):
                return
        a, index, r = self._check_step(action, reward)
        self._check_entries(a, r)
        self._count(index, r)

    def _check_entries(self, a: Tensor, r: Tensor, x: Tensor | None = None) -> None:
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
        raise self._entry_error(a, r) if not entries_ok else self._context_error(x)

    def _context_error(self, x: Tensor) -> ValueError:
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
        """The error for the first bad (arm, reward) entry, worded as ``count_kernels.observe_counts`` words it."""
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
                              f"{self._bounds_hint}")
        return ValueError(f"reward {value} at {where} is not finite: check the environment's reward")

    def _observe_fused(self, action: Tensor, reward: Tensor) -> bool:
        """One step ``[*B]`` through ``count_kernels.observe_counts``; False (nothing done) where it does not apply."""
        b = self.batch_size
        if action.shape != b or reward.shape != b or not count_kernels.observe_counts(
                self._buffers["counts"], self._buffers["sums"], action, reward, self.reward_bounds, self._index,
                self._bounds_hint):
            return False
        self.__dict__["plays"] += 1
        return True

    def _count(self, index: Tensor, r: Tensor) -> None:
        ones = self._ones
        if ones.shape != r.shape or ones.dtype != r.dtype or ones.device != r.device:
            self._ones = ones = torch.ones_like(r)
        self._buffers["counts"].scatter_add_(-1, index, ones)
        self._buffers["sums"].scatter_add_(-1, index, r)
        self.__dict__["plays"] += index.shape[-1]  # not Module.__setattr__ (~20 us with its checks)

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


class EpsilonGreedy(BanditAgent):
    """Epsilon-greedy (Sutton & Barto 2018, sec. 2.2-2.3): with probability ``epsilon`` a uniformly random arm, else
    ``argmax_a Q_a`` with ``Q_a = S_a / n_a`` and ``Q_a = initial_value`` for arms never pulled (optimistic if large).
    Ties default to random, so the greedy choice among equal estimates is not always arm 0."""

    default_ties = "random"

    def __init__(self, num_arms: int, batch_size: Sequence[int] = (), *, epsilon: float = 0.1,
                 initial_value: float = 0.0, **kwargs):
        if not 0 <= epsilon <= 1:
            raise ValueError(f"epsilon must lie in [0, 1]; got {epsilon}")
        super().__init__(num_arms, batch_size, **kwargs)
        self.epsilon, self.initial_value = float(epsilon), float(initial_value)

    def scores(self, context: Tensor | None = None) -> Tensor:
        return torch.where(self.counts > 0, self.means, self.initial_value)

    def select(self, context: Tensor | None = None) -> Tensor:
        greedy = self.argmax(self.scores())
        if self.epsilon == 0:
            return greedy
        g = self.generator
        explore = torch.rand(self.batch_size, generator=g, device=self.device) < self.epsilon
        uniform = torch.randint(self.num_arms, self.batch_size, generator=g, device=self.device)
        return torch.where(explore, uniform, greedy)


class UCB1(BanditAgent):
    """UCB1 (Auer, Cesa-Bianchi & Fischer 2002, "Finite-time analysis of the multiarmed bandit problem", Fig. 1).

    Play each arm once (in index order: unplayed arms score ``+inf`` and ``ties="first"``), then
    ``a_t = argmax_a  S_a / n_a + c sqrt(2 ln t / n_a)`` with ``t = sum_a n_a`` the plays so far. With ``c = 1`` and
    rewards in [0, 1], Theorem 1 bounds the expected regret by ``sum_{a: Delta_a > 0} 8 ln T / Delta_a
    + (1 + pi^2 / 3) sum_a Delta_a``. ``c`` is mabwiser's ``alpha``.
    """

    def __init__(self, num_arms: int, batch_size: Sequence[int] = (), *, c: float = 1.0, **kwargs):
        if not c > 0:
            raise ValueError(f"c must be > 0 (c = 0 is greedy: use EpsilonGreedy(epsilon=0)); got {c}")
        super().__init__(num_arms, batch_size, **kwargs)
        self.c = float(c)
        if self.fused and self.ties == "first":  # ties="random" keeps the tensor choice (observe is fused)
            self._index = count_kernels.UCBIndex(self.counts.dtype)

    def _width(self) -> float:
        # t >= 2 inside the log only matters while some arm is unplayed, where n_a = 0 scores +inf anyway.
        return self.c * math.sqrt(2.0 * math.log(max(self.plays, 2)))

    def scores(self, context: Tensor | None = None) -> Tensor:
        counts, sums = self._buffers["counts"], self._buffers["sums"]
        return (sums / counts.clamp_min(1)).add_(counts.rsqrt(), alpha=self._width())  # +inf where n_a = 0

    def select(self, context: Tensor | None = None) -> Tensor:
        counts, sums = self._buffers["counts"], self._buffers["sums"]
        if self._index is not None:
            chosen = self._index.select(counts, sums, self._width())
            if chosen is not None:
                return chosen
        # argmax_a S_a/n_a + w n_a^(-1/2) = argmax_a n_a^(-1/2) + (S_a/n_a) / w for w > 0: one fused op fewer.
        return self.argmax(torch.addcdiv(counts.rsqrt(), sums, counts.clamp_min(1), value=1.0 / self._width()))
