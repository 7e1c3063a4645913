"""Stochastic multi-armed and linear contextual bandits as batched, continuing TorchRL environments.

A batch ``[*B]`` of independent instances with ``K`` arms each. Pulling arm ``a_t`` pays

* ``BanditEnv``: ``r_t ~ Bernoulli(mu_a)`` or ``r_t ~ N(mu_a, sigma^2)`` (Lattimore & Szepesvari 2020, ch. 4);
* ``ContextualBanditEnv``: ``r_t = x_t^T theta_a + eps_t``, ``eps_t ~ N(0, sigma^2)``, with a fresh context ``x_t``
  every step (the disjoint linear model of Li et al. 2010, "A contextual-bandit approach to personalized news").

Regret. With ``mu*_t = max_a mu_{a,t}``, the expected (pseudo-)regret is ``R_T = sum_t (mu*_t - mu_{a_t,t})`` and the
realized regret ``sum_t (mu*_t - r_t)``. Every step writes ``("next", "optimal_mean") = mu*_t`` and
``("next", "chosen_mean") = mu_{a_t,t}`` (shape ``[*B, 1]`` like the reward) for the decision just made, so a collected
rollout gives ``R_T = (td["next", "optimal_mean"] - td["next", "chosen_mean"]).sum(time_dim)``.

Episodes are continuing: ``done`` and ``terminated`` are always False, so a Collector never resets; ``reset()`` only
(re)samples the context and writes zeros for the two means (no decision made yet). TorchRL's time convention: the
context an action was chosen for is ``"observation"`` at the root, its consequences under ``"next"``.

Randomness comes from one ``torch.Generator`` on the env's device, seeded by ``seed`` or ``set_seed`` (``seed=None``
draws the seed from torch's global RNG, so ``torch.manual_seed`` makes runs reproducible). With
``common_random_numbers=True`` a ``BanditEnv`` draws noise for every arm each step and pays the chosen arm's, so two
agents run from the same seed face the same reward table ``[T, *B, K]`` (a paired comparison); otherwise only the
chosen arm's noise is drawn (``[*B]`` numbers a step, faster).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from . import bandit_kernels

__all__ = ["BanditEnv", "ContextualBanditEnv"]


def _seed_from_global() -> int:
    return int(torch.empty((), dtype=torch.int64).random_().item())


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
        self._set_seed(_seed_from_global() if seed is None else seed)

    # --- randomness -------------------------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._stream = None  # BanditEnv(fused=True): [key, counter], the key drawn from rng at the first pull
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(_seed_from_global() if seed is None else int(seed))

    def _new_stream(self) -> list[int]:
        """The fused kernels' ``[key, counter]``: the key drawn from the generator, the counter at 0."""
        self._stream = [int(torch.randint(-(2**63), 2**63 - 1, (), generator=self._gen(), device=self.device)), 0]
        return self._stream

    def _gen(self) -> torch.Generator:
        if self.rng.device != self.device:  # moved with .to(): continue the stream on the new device
            self._set_seed(int(torch.empty((), dtype=torch.int64).random_(generator=self.rng).item()))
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
        b = tuple(self.batch_size)
        zero = torch.zeros((*b, 1), dtype=self._float, device=self.device)
        false = torch.zeros((*b, 1), dtype=torch.bool, device=self.device)
        data = {"optimal_mean": zero, "chosen_mean": zero.clone(), "done": false, "terminated": false.clone()}
        return TensorDict(data, batch_size=self.batch_size, device=self.device)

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


class BanditEnv(_BanditBase):
    """A batch of stochastic K-armed bandits with Bernoulli or Gaussian arms.

    Args:
        means: ``[*B, K]`` arm means ``mu_{b,a}`` (in [0, 1] for Bernoulli arms); its device is the env's.
        distribution: ``"bernoulli"`` (``r ~ Bernoulli(mu_a)``) or ``"gaussian"`` (``r ~ N(mu_a, noise_std^2)``).
        noise_std: the Gaussian arms' standard deviation sigma.
        common_random_numbers: draw the noise of all ``K`` arms every step (see the module docstring).
        seed: seeds the env's ``torch.Generator``; ``None`` draws it from torch's global RNG.
        fused: Bernoulli pulls on CPU in one C++ call (``bandit_kernels``, built on first use), from a SplitMix64
            stream keyed by a number drawn from the generator: the same law as the tensor path, another stream.

    ``pull(action)`` is the tensor fast path behind ``step``; ``optimal_mean [*B]`` and ``gaps [*B, K]`` are exposed.
    """

    def __init__(self, means: Tensor | Sequence, *, distribution: str = "bernoulli", noise_std: float = 1.0,
                 common_random_numbers: bool = False, seed: int | None = None, device=None, fused: bool = False):
        means = torch.as_tensor(means)
        means = means.to(device=device, dtype=means.dtype if means.is_floating_point() else torch.get_default_dtype())
        if means.ndim < 1 or means.shape[-1] < 2:
            raise ValueError(f"means must be [*B, K] with K >= 2 arms; got shape {tuple(means.shape)}")
        if distribution not in ("bernoulli", "gaussian"):
            raise ValueError(f"distribution must be 'bernoulli' or 'gaussian'; got {distribution!r}")
        if distribution == "bernoulli" and ((means < 0) | (means > 1)).any():
            raise ValueError("Bernoulli arm means must lie in [0, 1]; use distribution='gaussian' for other means")
        if not noise_std > 0:
            raise ValueError(f"noise_std must be > 0; got {noise_std}")
        super().__init__(means.shape[:-1], means.shape[-1], means.dtype, means.device, seed)
        self.distribution, self.noise_std, self.common_random_numbers = distribution, float(noise_std), \
            bool(common_random_numbers)
        self.register_buffer("means", means)
        self._optimal = None
        self.fused = bool(fused)
        if self.fused:
            if distribution != "bernoulli" or common_random_numbers:
                raise ValueError("fused=True pulls Bernoulli arms without common random numbers; build this env "
                                 "with fused=False")
            bandit_kernels.load()

    @classmethod
    def with_gap(cls, num_arms: int, gap: float, batch_size: Sequence[int] = (), *, best_mean: float = 0.5,
                 seed: int | None = None, device=None, **kwargs) -> BanditEnv:
        """One best arm of mean ``best_mean`` and ``K - 1`` arms of mean ``best_mean - gap``, the best arm at a
        uniformly random index per instance (drawn from ``seed``), so lowest-index tie-breaking gains nothing."""
        if not 0 < gap <= best_mean:
            raise ValueError(f"need 0 < gap <= best_mean; got gap={gap}, best_mean={best_mean}")
        g = torch.Generator().manual_seed(_seed_from_global() if seed is None else seed + 1)
        means = torch.full((*batch_size, num_arms), best_mean - gap)
        best = torch.randint(num_arms, tuple(batch_size), generator=g)
        means.scatter_(-1, best.unsqueeze(-1), best_mean)
        return cls(means, seed=seed, device=device, **kwargs)

    @property
    def optimal_mean(self) -> Tensor:
        """``mu* = max_a mu_a``, shaped ``[*B]``."""
        return self.means.amax(-1)

    @property
    def gaps(self) -> Tensor:
        """``Delta_a = mu* - mu_a``, shaped ``[*B, K]``."""
        return self.optimal_mean.unsqueeze(-1) - self.means

    def pull(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Pull ``action [*B]`` everywhere; returns ``(reward, chosen_mean, optimal_mean)``, each ``[*B]``."""
        means = self._buffers["means"]  # _buffers: Module.__getattr__ is slow in a hot loop
        if self.fused and action.shape == self._shape:
            pulled = self._pull_fused(means, action)
            if pulled is not None:
                return (*pulled, self._optimal_of(means))
        a = self._check_action(action).unsqueeze(-1)
        g = self._gen()
        chosen = means.gather(-1, a).squeeze(-1)
        if self.common_random_numbers:
            draw = torch.rand if self.distribution == "bernoulli" else torch.randn
            noise = draw(means.shape, generator=g, device=self.device, dtype=means.dtype).gather(-1, a).squeeze(-1)
            reward = (noise < chosen).to(means.dtype) if self.distribution == "bernoulli" else \
                chosen + self.noise_std * noise
        elif self.distribution == "bernoulli":  # faster than torch.bernoulli on CPU
            u = torch.rand(chosen.shape, generator=g, device=self.device, dtype=means.dtype)
            reward = torch.lt(u, chosen, out=u)  # 1{u < mu_a} written over u: one op, no bool temporary
        else:
            reward = torch.randn(chosen.shape, generator=g, device=self.device, dtype=means.dtype)
            reward = reward.mul_(self.noise_std).add_(chosen)
        return reward, chosen, self._optimal_of(means)

    def _optimal_of(self, means: Tensor) -> Tensor:
        if self._optimal is None or self._optimal[0] != (means._version, means.device):  # cache mu* [*B]
            self._optimal = ((means._version, means.device), means.amax(-1))
        return self._optimal[1]

    def _pull_fused(self, means: Tensor, action: Tensor) -> tuple[Tensor, Tensor] | None:
        stream = self._stream or self._new_stream()
        pulled = bandit_kernels.bernoulli_pull(means, action, stream[0], stream[1])
        if pulled is not None:
            stream[1] += pulled[0].numel()
        return pulled


class ContextualBanditEnv(_BanditBase):
    """A batch of linear contextual bandits ``r = x^T theta_a + N(0, noise_std^2)`` with i.i.d. contexts.

    Args:
        theta: ``[*B, K, d]`` arm parameters; its device is the env's.
        noise_std: the reward noise sigma.
        context_distribution: ``"sphere"`` (``x`` uniform on the unit sphere, so ``||x|| = 1`` as in LinUCB's analysis)
            or ``"gaussian"`` (``x ~ N(0, I_d / d)``).
        seed: seeds the env's ``torch.Generator``; ``None`` draws it from torch's global RNG.
        fused: pulls on CPU (the means of every arm, the reward, the next context) in one C++ call
            (``bandit_kernels.contextual_pull``, built on first use), from a SplitMix64 stream keyed by a number drawn
            from the generator: the same law as the tensor path, another stream.

    The context lives in the env (``context``), is written as ``"observation"`` and is redrawn after every pull.
    """

    def __init__(self, theta: Tensor, *, noise_std: float = 0.1, context_distribution: str = "sphere",
                 seed: int | None = None, device=None, fused: bool = False):
        theta = torch.as_tensor(theta)
        theta = theta.to(device=device, dtype=theta.dtype if theta.is_floating_point() else torch.get_default_dtype())
        if theta.ndim < 2 or theta.shape[-2] < 2:
            raise ValueError(f"theta must be [*B, K, d] with K >= 2 arms; got shape {tuple(theta.shape)}")
        if context_distribution not in ("sphere", "gaussian"):
            raise ValueError(f"context_distribution must be 'sphere' or 'gaussian'; got {context_distribution!r}")
        if not noise_std >= 0:
            raise ValueError(f"noise_std must be >= 0; got {noise_std}")
        super().__init__(theta.shape[:-2], theta.shape[-2], theta.dtype, theta.device, seed,
                         context_dim=theta.shape[-1])
        self.noise_std, self.context_distribution = float(noise_std), context_distribution
        self.register_buffer("theta", theta)
        self.register_buffer("_context", None)  # a buffer, so that .to(device) moves it
        self._new_context()
        self.fused = bool(fused)
        self._theta_t = self._context_t = None  # the fused kernel's arm-major copies (see _pull_fused)
        if self.fused:
            bandit_kernels.load()

    @classmethod
    def random(cls, num_arms: int, dim: int, batch_size: Sequence[int] = (), *, seed: int | None = None,
               device=None, dtype: torch.dtype | None = None, **kwargs) -> ContextualBanditEnv:
        """Arm parameters uniform on the unit sphere (drawn from ``seed``), so means ``x^T theta_a`` lie in [-1, 1]."""
        g = torch.Generator().manual_seed(_seed_from_global() if seed is None else seed + 1)
        theta = torch.randn((*batch_size, num_arms, dim), generator=g, dtype=dtype or torch.get_default_dtype())
        return cls(theta / theta.norm(dim=-1, keepdim=True), seed=seed, device=device, **kwargs)

    @property
    def dim(self) -> int:
        return self._buffers["theta"].shape[-1]

    @property
    def context(self) -> Tensor:
        return self._buffers["_context"]

    def _new_context(self) -> None:
        theta = self._buffers["theta"]
        x = torch.randn((*self._shape, theta.shape[-1]), generator=self._gen(), device=theta.device, dtype=theta.dtype)
        x = x / x.norm(dim=-1, keepdim=True) if self.context_distribution == "sphere" else x / theta.shape[-1]**0.5
        self._buffers["_context"] = x

    def _pull_fused(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor] | None:
        """``bandit_kernels.contextual_pull`` on arm-major copies of theta (kept while theta is unchanged) and of the
        context (the kernel returns the next one's with it)."""
        theta, x = self._buffers["theta"], self._buffers["_context"]
        key = (theta._version, theta.data_ptr(), theta.shape)
        if self._theta_t is None or self._theta_t[0] != key:
            n = x.numel() // x.shape[-1]
            self.__dict__["_theta_t"] = (key, theta.reshape(n, *theta.shape[-2:]).permute(1, 2, 0).contiguous())
        if self._context_t is None or self._context_t[0] is not x or self._context_t[1] != x._version:
            self.__dict__["_context_t"] = (x, x._version, x.reshape(-1, x.shape[-1]).t().contiguous())
        stream = self._stream or self._new_stream()
        pulled = bandit_kernels.contextual_pull(self._theta_t[1], self._context_t[2], action.reshape(-1),
                                                self.noise_std, self.context_distribution == "sphere", *stream)
        if pulled is None:
            return None
        reward, chosen, optimal, nxt, nxt_t = pulled
        stream[1] += (nxt.numel() + reward.numel() + 1) // 2  # the normal pairs used
        nxt = nxt.view(x.shape)
        self._buffers["_context"] = nxt
        self.__dict__["_context_t"] = (nxt, nxt._version, nxt_t)  # not Module.__setattr__ in the hot loop
        return reward.view(self._shape), chosen.view(self._shape), optimal.view(self._shape)

    def expected_rewards(self, context: Tensor | None = None) -> Tensor:
        """``mu_a = x^T theta_a`` for every arm, ``[*B, K]`` (at the current context unless one is given)."""
        x = self._buffers["_context"] if context is None else context
        return (self._buffers["theta"] @ x.unsqueeze(-1)).squeeze(-1)

    def pull(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Pull ``action [*B]`` at the current context; returns ``(reward, chosen_mean, optimal_mean)`` ``[*B]`` and
        draws the next context."""
        if self.fused and action.shape == self._shape:
            pulled = self._pull_fused(action)
            if pulled is not None:
                return pulled
        a = self._check_action(action).unsqueeze(-1)
        mu = self.expected_rewards()
        chosen = mu.gather(-1, a).squeeze(-1)
        noise = torch.randn(chosen.shape, generator=self._gen(), device=self.device, dtype=chosen.dtype)
        reward = torch.add(chosen, noise, alpha=self.noise_std)
        optimal = mu.amax(-1)
        self._new_context()
        return reward, chosen, optimal
