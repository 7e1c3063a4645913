"""A dynamics function and a cost as a TorchRL model-based env, so that TorchRL's MPC planners (CEM) plan on it.

:class:`ModelEnv` turns ``x' = f(x, u)`` (a learned :class:`rlblocks.planning.learned_model.DynamicsModel` or a true
model such as :func:`rlblocks.envs.control.pendulum_dynamics`) and a stage cost ``l(x, u)`` into a
``torchrl.envs.model_based.ModelBasedEnvBase`` with

    observation' = obs(f(state(observation), action)),        reward = -l(state(observation), action),

where ``state`` / ``obs`` map the real env's observation to the model state and back (for gymnasium's
``Pendulum-v1``, :func:`pendulum_state` and :func:`pendulum_observation`). The reward is that of the real env's step
from the same observation (gymnasium's Pendulum pays ``-l`` of the state before the step), so the return of an
imagined rollout is the real return under a perfect model. The env is not batch-locked: any leading batch of
observations steps at once, which is what ``torchrl.modules.planners.CEMPlanner`` needs (it expands the real env's
tensordict over ``num_candidates`` and rolls the model env out for ``planning_horizon`` steps).

CEM (Rubinstein 1999; Botev et al. 2013, "The cross-entropy method for optimization") as model-predictive control
is the planner of PETS (Chua et al. 2018, "Deep reinforcement learning in a handful of trials using probabilistic
dynamics models"): sample action sequences from ``N(mu, sigma^2)``, roll them out in the model, refit ``mu, sigma``
to the ``top_k`` best returns, apply the first action of ``mu``. :func:`cem_planner` builds TorchRL's planner on a
:class:`ModelEnv` and works around its limits in TorchRL 0.15:

* ``top_k = 1`` makes the refitted standard deviation NaN (``std`` of one sample, with a PyTorch warning); rejected.
* the sampling distribution starts at ``N(0, 1)`` in action units at every call (no warm start from the previous
  plan, no scaling to the action bounds; samples are projected onto the action spec): fine for Pendulum's
  ``[-2, 2]``; for other ranges rescale the action to order 1 (e.g. ``torchrl.envs.ActionScaling`` on the real
  env, the same scale in the model); :func:`cem_planner` warns when the bounds are far from it.
* its internal policy writes the key ``"action"`` whatever ``action_key`` is: the model env must use ``"action"``.
* it rolls the model env out through ``EnvBase.rollout``, about 1 ms of TorchRL overhead per imagined step on a
  CPU, so a call costs ``optim_steps * planning_horizon`` such steps whatever the model.
* it does not disable autograd: :class:`ModelEnv` steps under ``torch.no_grad()`` unless ``differentiable=True``, so
  a learned model's parameters do not build graphs during planning.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.model_based import ModelBasedEnvBase

__all__ = ["ModelEnv", "cem_planner", "pendulum_observation", "pendulum_state"]


def pendulum_state(obs: Tensor) -> Tensor:
    """gymnasium ``Pendulum-v1``'s observation ``(cos theta, sin theta, theta_dot)`` -> the state ``(theta, thdot)``."""
    return torch.stack([torch.atan2(obs[..., 1], obs[..., 0]), obs[..., 2]], -1)


def pendulum_observation(x: Tensor) -> Tensor:
    """The state ``(theta, theta_dot)`` -> ``Pendulum-v1``'s observation ``(cos theta, sin theta, theta_dot)``."""
    return torch.stack([torch.cos(x[..., 0]), torch.sin(x[..., 0]), x[..., 1]], -1)


class _ModelStep(nn.Module):
    """``(observation, action) -> (observation', reward)`` with reward ``-cost(x, u)`` of the state before the step."""

    def __init__(self, dynamics: Callable, cost: Callable, state_fn: Callable | None, observation_fn: Callable | None,
                 differentiable: bool) -> None:
        super().__init__()
        self.dynamics, self.cost = dynamics, cost  # an nn.Module dynamics (a learned model) is registered
        self.state_fn, self.observation_fn, self.differentiable = state_fn, observation_fn, differentiable

    def forward(self, observation: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        with torch.set_grad_enabled(self.differentiable and torch.is_grad_enabled()):
            x = observation if self.state_fn is None else self.state_fn(observation)
            u = action.to(x.dtype)
            x_next = self.dynamics(x, u)
            reward = -self.cost(x, u).unsqueeze(-1)
            obs = x_next if self.observation_fn is None else self.observation_fn(x_next)
        return obs.to(observation.dtype), reward.to(observation.dtype)


class ModelEnv(ModelBasedEnvBase):
    """``observation' = obs(f(state(obs), action))``, ``reward = -cost(state(obs), action)``; never done.

    Args:
        dynamics: ``f(x [..., n], u [..., m]) -> x' [..., n]`` broadcasting over leading dims (a learned model or
            :mod:`rlblocks.envs.control`'s dynamics).
        cost: ``l(x, u) -> [...]``; the reward is ``-l``.
        env: copy the observation, action, reward and done specs from this env (e.g. ``GymEnv("Pendulum-v1")``; its
            batch dims are dropped), so that the real env's tensordicts step here unchanged. Otherwise give
            ``state_dim`` and ``action_dim`` (the observation is then the state) and optionally ``u_min`` / ``u_max``.
        state_fn, observation_fn: observation -> model state and back (None: the identity); for Pendulum-v1
            :func:`pendulum_state` and :func:`pendulum_observation`.
        reset_fn: ``shape -> observations [*shape, obs_dim]`` for :meth:`reset` without a given observation (default:
            a draw from the observation spec). A reset tensordict that holds the observation keeps it.
        differentiable: step with autograd on (default off: planners only compare returns).
        device, dtype: of the specs built from ``state_dim`` / ``action_dim`` (with ``env``: those of its specs).
    """

    def __init__(self, dynamics: Callable, cost: Callable, *, env: EnvBase | None = None, state_dim: int | None = None,
                 action_dim: int | None = None, u_min: float | None = None, u_max: float | None = None,
                 state_fn: Callable | None = None, observation_fn: Callable | None = None,
                 reset_fn: Callable | None = None, differentiable: bool = False, observation_key="observation",
                 device=None, dtype: torch.dtype = torch.float32) -> None:
        if env is None and (state_dim is None or action_dim is None):
            raise ValueError("give env= (to copy its specs, e.g. GymEnv('Pendulum-v1')) or both state_dim and "
                             "action_dim")
        device = torch.device("cpu") if device is None and env is None else (env.device if device is None else device)
        step = _ModelStep(dynamics, cost, state_fn, observation_fn, differentiable)
        world = TensorDictModule(step, in_keys=[observation_key, "action"], out_keys=[observation_key, "reward"])
        super().__init__(world, device=device)
        self.observation_key, self.reset_fn = observation_key, reset_fn
        if env is not None:
            index = (0,) * env.batch_dims
            self.__dict__["_output_spec"] = (env.output_spec[index] if index else env.output_spec).clone().to(device)
            self.__dict__["_input_spec"] = (env.input_spec[index] if index else env.input_spec).clone().to(device)
            self.empty_cache()
            if observation_key not in self.observation_spec.keys(True):
                raise ValueError(f"{observation_key!r} is not an observation of env; pass observation_key=")
            if self.action_keys != ["action"]:
                raise ValueError(f"TorchRL's CEMPlanner writes the key 'action'; env's action keys are "
                                 f"{self.action_keys}")
        else:
            self.observation_spec = Composite({observation_key: Unbounded(shape=(state_dim,), dtype=dtype,
                                                                          device=device)})
            if u_min is None and u_max is None:
                self.action_spec = Unbounded(shape=(action_dim,), dtype=dtype, device=device)
            else:
                lo, hi = -math.inf if u_min is None else u_min, math.inf if u_max is None else u_max
                self.action_spec = Bounded(lo, hi, shape=(action_dim,), dtype=dtype, device=device)
            self.reward_spec = Unbounded(shape=(1,), dtype=dtype, device=device)

    def _done(self, batch: torch.Size) -> TensorDict:
        return TensorDict({key: torch.zeros(*batch, *spec.shape, dtype=spec.dtype, device=self.device)
                           for key, spec in self.full_done_spec.items(True, True)}, batch_size=batch)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super()._step(tensordict)
        return out.update(self._done(tensordict.batch_size))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = self.batch_size if tensordict is None else tensordict.batch_size
        key = self.observation_key
        if tensordict is not None and key in tensordict.keys(True):
            obs = tensordict.get(key)
        elif self.reset_fn is not None:
            obs = self.reset_fn(batch)
        else:
            obs = self.observation_spec[key].expand(*batch, *self.observation_spec[key].shape).rand()
        out = self._done(batch)
        out.set(key, obs.to(self.device))
        return out

    def _set_seed(self, seed: int | None) -> None:
        """A no-op: the env is deterministic; its default resets (and CEM's samples) use torch's global generator."""


def cem_planner(env: ModelEnv, *, horizon: int, optim_steps: int = 5, num_candidates: int = 200, top_k: int = 20):
    """TorchRL's ``CEMPlanner`` on a model env, with the checks of the module docstring (a TorchRL policy module).

    Use it as the policy of the real env (``real_env.rollout(steps, cem_planner(model_env, horizon=20))``); each call
    runs ``optim_steps`` CEM iterations of ``num_candidates`` imagined rollouts of ``horizon`` steps from the current
    observation and returns the first action of the refitted mean.
    """
    from torchrl.modules.planners import CEMPlanner

    if horizon < 1 or optim_steps < 1:
        raise ValueError(f"horizon and optim_steps must be positive; got {horizon}, {optim_steps}")
    if not 2 <= top_k <= num_candidates:
        raise ValueError(f"need 2 <= top_k <= num_candidates (TorchRL's CEM refits a std over the top_k: one sample "
                         f"gives NaN); got top_k={top_k}, num_candidates={num_candidates}")
    spec = env.action_spec
    if isinstance(spec, Bounded):
        width = (spec.space.high - spec.space.low).abs()
        if torch.isfinite(width).all() and ((width < 0.2) | (width > 20)).any():
            warnings.warn(f"CEMPlanner samples N(0, 1) actions whatever the bounds (widths {width.tolist()}); "
                          f"rescale actions to order 1 for it to search the whole range", stacklevel=2)
    return CEMPlanner(env, planning_horizon=horizon, optim_steps=optim_steps, num_candidates=num_candidates,
                      top_k=top_k)
