"""Stochastic multi-armed and linear contextual bandits as batched, continuing TorchRL environments, in plain torch
(the conventions are in the package docstring, ``rlblocks.envs.bandits``; the C++ pulls of ``fused=True`` are the
subclasses of ``fused.py``)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["BanditEnv", "ContextualBanditEnv"]


def _as_float(x, device) -> Tensor:
    """``x`` as a tensor on ``device``, floating (the default dtype unless it already is floating)."""
    x = torch.as_tensor(x)
    return x.to(device=device, dtype=x.dtype if x.is_floating_point() else torch.get_default_dtype())


def _draw_seed(generator: torch.Generator | None = None) -> int:
    """A seed drawn from ``generator`` (torch's global RNG when None)."""
    return int(torch.empty((), dtype=torch.int64).random_(generator=generator).item())


class _BanditBase(EnvBase):
    """Specs, seeding and the step/reset plumbing shared by both bandits; subclasses implement ``pull``.

    ``fused=True`` (a keyword of every subclass) builds the subclass's C++ variant instead, named by
    ``fused_variant`` (``fused.FusedBanditEnv``, ``fused.FusedContextualBanditEnv``)."""

    batch_locked = True
    fused = False  # the C++ variants (fused.py) set it
    context: Tensor | None  # the context x_t [*B, d] the next action is chosen for (None for a context-free bandit)

    def __new__(cls, *args, fused: bool = False, **kwargs):
        target = cls.fused_variant() if fused else cls
        return super(_BanditBase, target).__new__(*args, **kwargs)  # (EnvBase.__new__ is a classmethod)

    @classmethod
    def fused_variant(cls) -> type:
        """The class that ``fused=True`` builds (a subclass has none of its own unless it defines this)."""
        raise ValueError(f"{cls.__name__} has no fused variant: build it with fused=False, or define "
                         f"{cls.__name__}.fused_variant")

    def __init__(self, batch_size: torch.Size, num_arms: int, dtype: torch.dtype, device, seed: int | None,
                 context_dim: int | None = None):
        super().__init__(device=device, batch_size=batch_size)
        self.num_arms = num_arms
        self.batch_shape = b = tuple(batch_size)  # EnvBase.batch_size is a slow property; the batch is locked anyway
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
        self.float_dtype = dtype
        self._set_seed(_draw_seed() if seed is None else seed)

    # --- randomness -------------------------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(_draw_seed() if seed is None else int(seed))

    @property
    def generator(self) -> torch.Generator:
        """The env's generator, on its device (after ``.to()``: reseeded from the old one, continuing the stream)."""
        if self.rng.device != self.device:
            self._set_seed(_draw_seed(self.rng))
        return self.rng

    def check_action(self, action: Tensor) -> Tensor:
        """``action`` as int64 arm indices on the env's device; raises unless shaped ``batch_size`` and integer."""
        if action.shape != self.batch_shape or action.dtype.is_floating_point:
            raise ValueError(f"action must be integer arm indices shaped batch_size = {tuple(self.batch_size)}; got "
                             f"{action.dtype} {tuple(action.shape)}. Squeeze a trailing 1 or cast with .long()")
        return action if action.dtype == torch.int64 and action.device == self.device else \
            action.to(self.device, torch.int64)

    def pull(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    # --- EnvBase ----------------------------------------------------------------------------------------------
    def _zeros(self) -> TensorDict:
        b = self.batch_shape
        zero = torch.zeros((*b, 1), dtype=self.float_dtype, device=self.device)
        false = torch.zeros((*b, 1), dtype=torch.bool, device=self.device)
        data = {"optimal_mean": zero, "chosen_mean": zero.clone(), "done": false, "terminated": false.clone()}
        return TensorDict(data, batch_size=b, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        out = self._zeros()
        self.new_context()
        if self.context is not None:
            out["observation"] = self.context
        return out

    def new_context(self) -> None:
        """Draw the next context (nothing for a context-free bandit)."""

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
        common_random_numbers: draw the noise of all ``K`` arms every step (see the package docstring).
        seed: seeds the env's ``torch.Generator``; ``None`` draws it from torch's global RNG.
        fused: build ``fused.FusedBanditEnv`` instead: Bernoulli pulls on CPU in one C++ call, from a SplitMix64
            stream keyed by a number drawn from the generator: the same law as this class, another stream.

    ``pull(action)`` is the tensor fast path behind ``step``; ``optimal_mean [*B]`` and ``gaps [*B, K]`` are exposed.
    """

    context = None  # context-free

    @classmethod
    def fused_variant(cls) -> type:
        if cls is not BanditEnv:  # a subclass would lose its own code in FusedBanditEnv
            return super().fused_variant()
        from .fused import FusedBanditEnv

        return FusedBanditEnv

    def __init__(self, means: Tensor | Sequence, *, distribution: str = "bernoulli", noise_std: float = 1.0,
                 common_random_numbers: bool = False, seed: int | None = None, device=None, fused: bool = False):
        means = _as_float(means, device)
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

    @classmethod
    def with_gap(cls, num_arms: int, gap: float, batch_size: Sequence[int] = (), *, best_mean: float = 0.5,
                 seed: int | None = None, device=None, **kwargs) -> BanditEnv:
        """One best arm of mean ``best_mean`` and ``K - 1`` arms of mean ``best_mean - gap``, the best arm at a
        uniformly random index per instance (drawn from ``seed``), so lowest-index tie-breaking gains nothing."""
        if not 0 < gap <= best_mean:
            raise ValueError(f"need 0 < gap <= best_mean; got gap={gap}, best_mean={best_mean}")
        g = torch.Generator().manual_seed(_draw_seed() if seed is None else seed + 1)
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
        a = self.check_action(action).unsqueeze(-1)
        means, g = self.means, self.generator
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
        return reward, chosen, means.amax(-1)


class ContextualBanditEnv(_BanditBase):
    """A batch of linear contextual bandits ``r = x^T theta_a + N(0, noise_std^2)`` with i.i.d. contexts (the
    disjoint model of Li et al. 2010).

    Args:
        theta: ``[*B, K, d]`` arm parameters; its device is the env's.
        noise_std: the reward noise sigma.
        context_distribution: ``"sphere"`` (``x`` uniform on the unit sphere, so ``||x|| = 1`` as in LinUCB's analysis)
            or ``"gaussian"`` (``x ~ N(0, I_d / d)``).
        seed: seeds the env's ``torch.Generator``; ``None`` draws it from torch's global RNG.
        fused: build ``fused.FusedContextualBanditEnv`` instead: pulls on CPU (the means of every arm, the reward,
            the next context) in one C++ call, from a SplitMix64 stream keyed by a number drawn from the generator:
            the same law as this class, another stream.

    The context lives in the env (the buffer ``context``), is written as ``"observation"`` and is redrawn after every
    pull.
    """

    @classmethod
    def fused_variant(cls) -> type:
        if cls is not ContextualBanditEnv:  # a subclass would lose its own code in FusedContextualBanditEnv
            return super().fused_variant()
        from .fused import FusedContextualBanditEnv

        return FusedContextualBanditEnv

    def __init__(self, theta: Tensor, *, noise_std: float = 0.1, context_distribution: str = "sphere",
                 seed: int | None = None, device=None, fused: bool = False):
        theta = _as_float(theta, device)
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
        self.register_buffer("context", None)  # x_t [*B, d]; a buffer, so that .to(device) moves it
        self.new_context()

    @classmethod
    def random(cls, num_arms: int, dim: int, batch_size: Sequence[int] = (), *, seed: int | None = None,
               device=None, dtype: torch.dtype | None = None, **kwargs) -> ContextualBanditEnv:
        """Arm parameters uniform on the unit sphere (drawn from ``seed``), so means ``x^T theta_a`` lie in [-1, 1]."""
        g = torch.Generator().manual_seed(_draw_seed() if seed is None else seed + 1)
        theta = torch.randn((*batch_size, num_arms, dim), generator=g, dtype=dtype or torch.get_default_dtype())
        return cls(theta / theta.norm(dim=-1, keepdim=True), seed=seed, device=device, **kwargs)

    @property
    def dim(self) -> int:
        return self.theta.shape[-1]

    def new_context(self) -> None:
        theta = self.theta
        x = torch.randn((*self.batch_shape, theta.shape[-1]), generator=self.generator, device=theta.device,
                        dtype=theta.dtype)
        x = x / x.norm(dim=-1, keepdim=True) if self.context_distribution == "sphere" else x / theta.shape[-1]**0.5
        self.context = x

    def expected_rewards(self, context: Tensor | None = None) -> Tensor:
        """``mu_a = x^T theta_a`` for every arm, ``[*B, K]`` (at the current context unless one is given)."""
        x = self.context if context is None else context
        return (self.theta @ x.unsqueeze(-1)).squeeze(-1)

    def pull(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Pull ``action [*B]`` at the current context; returns ``(reward, chosen_mean, optimal_mean)`` ``[*B]`` and
        draws the next context."""
        a = self.check_action(action).unsqueeze(-1)
        mu = self.expected_rewards()
        chosen = mu.gather(-1, a).squeeze(-1)
        noise = torch.randn(chosen.shape, generator=self.generator, device=self.device, dtype=chosen.dtype)
        reward = torch.add(chosen, noise, alpha=self.noise_std)
        optimal = mu.amax(-1)
        self.new_context()
        return reward, chosen, optimal
