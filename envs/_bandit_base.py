"""What both bandit envs share (``bandits.BanditEnv``, ``contextual_bandit.ContextualBanditEnv``): specs, seeding,
the fused kernels' stream and the step/reset plumbing. The conventions are in ``bandits.py``'s docstring."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .._native import random_keys
from . import bandit_kernels


def _as_float(x, device) -> Tensor:
    """``x`` as a tensor on ``device``, floating (the default dtype unless it already is floating)."""
    x = torch.as_tensor(x)
    return x.to(device=device, dtype=x.dtype if x.is_floating_point() else torch.get_default_dtype())


def _draw_seed(generator: torch.Generator | None = None) -> int:
    """A seed drawn from ``generator`` (torch's global RNG when None)."""
    return int(torch.empty((), dtype=torch.int64).random_(generator=generator).item())


class _BanditBase(EnvBase):
    """Specs, seeding and the step/reset plumbing shared by both bandits; subclasses implement ``pull``."""

    batch_locked = True

    def __init__(self, batch_size: torch.Size, num_arms: int, dtype: torch.dtype, device, seed: int | None,
                 context_dim: int | None = None):
        super().__init__(device=device, batch_size=batch_size)
        self.num_arms = num_arms
        self._shape = b = tuple(batch_size)  # EnvBase.batch_size is a slow property; the batch is locked anyway
        self.action_spec = Categorical(n=num_arms, shape=b, dtype=torch.int64, device=device)
        obs = {key: Unbounded(shape=(*b, 1), dtype=dtype, device=device) for key in ("optimal_mean", "chosen_mean")}
        if context_dim is not None:
            obs["observation"] = Unbounded(shape=(*b, context_dim), dtype=dtype, device=device)
        self.observation_spec = Composite(obs, shape=b, device=device)
        self.reward_spec = Unbounded(shape=(*b, 1), dtype=dtype, device=device)
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=device),
            terminated=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=device),
            shape=b, device=device,
        )
        self._float = dtype
        self._set_seed(_draw_seed() if seed is None else seed)

    # --- randomness -------------------------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._stream = None  # BanditEnv(fused=True): [key, counter], the key drawn from rng at the first pull
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(_draw_seed() if seed is None else int(seed))

    def _init_fused(self, fused: bool) -> None:
        """``fused=True``: build (or load) the C++ pulls now, so that a missing compiler is said at construction."""
        self.fused = bool(fused)
        if self.fused:
            bandit_kernels.load()

    def _new_stream(self) -> list[int]:
        """The fused kernels' ``[key, counter]``: the key drawn from the generator, the counter at 0."""
        self._stream = [random_keys(1, self._gen(), self.device)[0], 0]
        return self._stream

    def _gen(self) -> torch.Generator:
        if self.rng.device != self.device:  # moved with .to(): continue the stream on the new device
            self._set_seed(_draw_seed(self.rng))
        return self.rng

    def _check_action(self, action: Tensor) -> Tensor:
        if action.shape != self._shape or action.dtype.is_floating_point:
            raise ValueError(f"action must be integer arm indices shaped batch_size = {tuple(self.batch_size)}; got "
                             f"{action.dtype} {tuple(action.shape)}. Squeeze a trailing 1 or cast with .long()")
        return action if action.dtype == torch.int64 and action.device == self.device else \
            action.to(self.device, torch.int64)

    def pull(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def context(self) -> Tensor | None:
        """The context ``x_t [*B, d]`` the next action is chosen for (None for a context-free bandit)."""
        return None

    # --- EnvBase ----------------------------------------------------------------------------------------------
    def _zeros(self) -> TensorDict:
        b = self._shape
        zero = torch.zeros((*b, 1), dtype=self._float, device=self.device)
        false = torch.zeros((*b, 1), dtype=torch.bool, device=self.device)
        data = {"optimal_mean": zero, "chosen_mean": zero.clone(), "done": false, "terminated": false.clone()}
        return TensorDict(data, batch_size=b, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        out = self._zeros()
        self._new_context()
        if self.context is not None:
            out["observation"] = self.context
        return out

    def _new_context(self) -> None:
        pass

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        reward, chosen, optimal = self.pull(tensordict["action"])
        out = self._zeros()
        out["reward"] = reward.unsqueeze(-1)
        out["chosen_mean"] = chosen.unsqueeze(-1)
        out["optimal_mean"] = optimal.unsqueeze(-1)
        if self.context is not None:
            out["observation"] = self.context
        return out
