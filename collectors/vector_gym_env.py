"""An in-process vectorised Gymnasium env for CPU on-policy loops: :class:`VectorGymEnv`.

Where the time of a TorchRL on-policy loop goes on one CPU thread (profiled on Pendulum-v1, see
``bench/RESULTS.md``): a ``GymEnv`` step with the usual transforms costs about ten raw Gymnasium steps (TensorDict
and spec bookkeeping per key and per transform), and the collector and the policy module add as much again. All
of it is paid per *call*, not per environment, so stepping many copies in one call divides it by their number.

:class:`VectorGymEnv` is a TorchRL ``EnvBase`` over ``num_envs`` Gymnasium envs stepped in a loop in this process
(no worker processes to feed on a small machine; the loop writes into preallocated arrays, without the info
merging and copies of Gymnasium's ``SyncVectorEnv``), with no auto-reset, so that TorchRL's own partial resets
(``"_reset"``) apply and the true final observation of every episode is kept. It does in NumPy, inside its step,
what would otherwise be three transforms: the float32 cast (``DoubleToFloat``), the action clip to the bounds
(an inverse ``ClipTransform``: the stored action stays the policy's sample) and the running episode return
(``RewardSum``'s ``episode_reward``). It halves the env's share of a collector step.

It is a plain TorchRL env: it goes into ``torchrl.collectors.Collector`` (or ``MultiSyncCollector``, through
:func:`rlblocks.collectors.make_collector`). The minibatch side of the same loop is
:mod:`rlblocks.losses.on_policy_update`.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["VectorGymEnv"]


class VectorGymEnv(EnvBase):
    """``num_envs`` copies of the Gymnasium env ``env_id`` stepped together in this process, as a TorchRL env.

    Batch size ``[num_envs]``; keys ``observation`` (float32), ``action``, ``("next", "reward")`` (float32,
    ``[num_envs, 1]``), ``done`` / ``terminated`` / ``truncated`` (bool, ``[num_envs, 1]``) and ``episode_reward``
    (the return of the current episode so far, as TorchRL's ``RewardSum`` writes it). Episodes end and restart
    independently (partial reset through Gymnasium's ``reset_mask``), so a ``Collector`` over it returns
    ``[num_envs, frames_per_batch / num_envs]`` batches with bootstrapping-safe ``terminated`` / ``truncated``.
    Seeding with ``set_seed(s)`` seeds copy ``i`` with ``s + i`` (Gymnasium's vector convention).

    Args:
        env_id: a registered Gymnasium id with a ``Box`` observation space and a ``Box`` or ``Discrete`` action
            space, e.g. ``"Pendulum-v1"``, ``"Hopper-v5"``, ``"CartPole-v1"`` (other spaces: TorchRL's ``GymEnv``).
        num_envs: number of copies (>= 1).

    Keyword Args:
        clip_actions: clip continuous actions to the space's bounds before stepping (default True), as
            stable-baselines3 does for its Gaussian policies; the action in the data is left as sampled.
        device: the device of the returned tensors.
        **make_kwargs: passed to ``gymnasium.make`` for every copy.
    """

    def __init__(self, env_id: str, num_envs: int = 1, *, clip_actions: bool = True, device="cpu", **make_kwargs):
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer; got {num_envs}")
        import gymnasium as gym

        n = int(num_envs)
        super().__init__(batch_size=torch.Size([n]), device=device)
        self.env_id = env_id
        self._envs = [gym.make(env_id, disable_env_checker=True, **make_kwargs) for _ in range(n)]
        obs_space, act_space = self._envs[0].observation_space, self._envs[0].action_space
        if not isinstance(obs_space, gym.spaces.Box):
            raise TypeError(f"VectorGymEnv needs a Box observation space; {env_id} has {obs_space}: use GymEnv")
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, *obs_space.shape), dtype=torch.float32, device=device),
            episode_reward=Unbounded(shape=(n, 1), dtype=torch.float32, device=device),
            shape=(n,), device=device,
        )  # fmt: skip
        if isinstance(act_space, gym.spaces.Discrete):
            self.action_spec = Categorical(int(act_space.n), shape=(n,), dtype=torch.int64, device=device)
            self._low = self._high = None
        elif isinstance(act_space, gym.spaces.Box):
            low = torch.as_tensor(act_space.low, dtype=torch.float32).expand(n, *act_space.shape)
            high = torch.as_tensor(act_space.high, dtype=torch.float32).expand(n, *act_space.shape)
            self.action_spec = Bounded(low, high, shape=(n, *act_space.shape), dtype=torch.float32, device=device)
            self._low, self._high = (act_space.low, act_space.high) if clip_actions else (None, None)
        else:
            raise TypeError(f"VectorGymEnv needs a Box or Discrete action space; {env_id} has {act_space}: use GymEnv")
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=device)
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool, device=device)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(n,), device=device
        )
        self._return = np.zeros(n, dtype=np.float32)
        self._obs = np.zeros((n, *obs_space.shape), dtype=np.float32)  # the latest observation of every copy
        self._reward = np.zeros(n, dtype=np.float32)
        self._terminated, self._truncated = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)

    def _out(self, **entries) -> TensorDict:
        n = self.batch_size[0]
        data = {
            "observation": torch.from_numpy(self._obs.copy()),
            "episode_reward": torch.from_numpy(self._return.copy()).unsqueeze(-1),
        }
        for key, value in entries.items():  # fresh arrays: the tensors may outlive the next step
            data[key] = torch.from_numpy(np.array(value).reshape(n, 1))
        td = TensorDict(data, self.batch_size)
        return td if self.device.type == "cpu" else td.to(self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        which = range(len(self._envs)) if mask is None else np.flatnonzero(mask.reshape(-1).cpu().numpy())
        for i in which:
            self._obs[i] = self._envs[i].reset()[0]
            self._return[i] = 0.0
        no = np.zeros(self.batch_size[0], dtype=bool)
        return self._out(done=no, terminated=no, truncated=no)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy()
        if self._low is not None:
            action = np.clip(action, self._low, self._high)
        obs, reward, terminated, truncated = self._obs, self._reward, self._terminated, self._truncated
        for i, env in enumerate(self._envs):
            obs[i], reward[i], terminated[i], truncated[i], _ = env.step(action[i])
        self._return += reward
        return self._out(reward=reward, done=terminated | truncated, terminated=terminated, truncated=truncated)

    def _set_seed(self, seed: int | None) -> None:
        for i, env in enumerate(self._envs):  # copy i gets seed + i (Gymnasium's vector convention)
            self._obs[i] = env.reset(seed=None if seed is None else seed + i)[0]
        self._return[:] = 0.0

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self._envs:
            env.close()
        super().close(raise_if_closed=raise_if_closed)
