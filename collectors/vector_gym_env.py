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

__all__ = ["VectorGymCollector", "VectorGymEnv"]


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
        direct: step ``Hopper-v5`` through MuJoCo directly (:class:`rlblocks.envs.mujoco_direct.HopperDirect`: the
            same data bit for bit, ~30% less CPU a step); default None: wherever it applies (Hopper-v5 at its
            default arguments); False: Gymnasium's own ``env.step``.
        device: the device of the returned tensors.
        **make_kwargs: passed to ``gymnasium.make`` for every copy.
    """

    def __init__(self, env_id: str, num_envs: int = 1, *, clip_actions: bool = True, direct: bool | None = None,
                 device="cpu", **make_kwargs):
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
        from rlblocks.envs.mujoco_direct import HopperDirect

        applies = HopperDirect.applies(env_id, make_kwargs)
        if direct and not applies:
            raise ValueError(f"direct=True steps {HopperDirect.ids} at their default arguments through MuJoCo; got "
                             f"{env_id!r} with {sorted(make_kwargs)}: pass direct=None or False")
        self._direct = HopperDirect(self._envs) if (applies if direct is None else direct) else None

    @property
    def direct(self) -> bool:
        """Whether the copies step through MuJoCo directly (:class:`~rlblocks.envs.mujoco_direct.HopperDirect`)."""
        return self._direct is not None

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
        self._reset_copies(which)
        no = np.zeros(self.batch_size[0], dtype=bool)
        return self._out(done=no, terminated=no, truncated=no)

    def _reset_copies(self, which) -> None:
        for i in which:
            self._obs[i] = self._envs[i].reset()[0]
            self._return[i] = 0.0
        if self._direct is not None:
            self._direct.restart(list(which))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        terminated, truncated = self._step_arrays(tensordict.get("action").detach().cpu().numpy())
        return self._out(reward=self._reward, done=terminated | truncated, terminated=terminated, truncated=truncated)

    def _step_arrays(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step every copy with ``action`` (clipped first where ``clip_actions``), in place into ``_obs``,
        ``_reward``, ``_return``; returns ``(terminated, truncated)`` (arrays that the next step overwrites)."""
        if self._low is not None:
            action = np.clip(action, self._low, self._high)
        obs, reward, terminated, truncated = self._obs, self._reward, self._terminated, self._truncated
        if self._direct is not None:
            self._direct.step(action, obs, reward, terminated, truncated)
            self._return += reward
            return terminated, truncated
        for i, env in enumerate(self._envs):
            obs[i], reward[i], terminated[i], truncated[i], _ = env.step(action[i])
        self._return += reward
        return terminated, truncated

    def _set_seed(self, seed: int | None) -> None:
        for i, env in enumerate(self._envs):  # copy i gets seed + i (Gymnasium's vector convention)
            self._obs[i] = env.reset(seed=None if seed is None else seed + i)[0]
        self._return[:] = 0.0
        if self._direct is not None:
            self._direct.restart(slice(None))

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self._envs:
            env.close()
        super().close(raise_if_closed=raise_if_closed)


class VectorGymCollector:
    """TorchRL ``Collector``'s batches for a :class:`VectorGymEnv` and a plain-tensor
    :class:`~rlblocks.modules.GaussianSampler`, from a loop that writes straight into preallocated arrays.

    Why not TorchRL's ``Collector`` here (the project uses what TorchRL ships unless ours is measurably better):
    on Pendulum-v1 with 8 copies, a 1024-frame batch took 71-79 ms of CPU in ``Collector`` against 12 ms for the
    1024 raw Gymnasium steps (15 ms through Gymnasium's ``SyncVectorEnv``): ``EnvBase.step`` and
    ``step_and_maybe_reset`` add ~18 ms, the sampler on TensorDicts ~8 ms, and the collector's per-step bookkeeping
    (carrier updates, per-step TensorDicts and their stack, trajectory ids) ~35 ms. This loop collects the same
    batch in 27-31 ms, 0.39x (one thread, load ~10 on 2 cores; ``bench/RESULTS.md``, issue 18).

    The batch is the one ``Collector(env, sampler, frames_per_batch=..., total_frames=...)`` yields, key for key and
    bit for bit from the same seed (``tests/collectors/test_vector_gym_env.py``): shape ``[num_envs, T]``, the
    policy's keys, ``("next", ...)``, ``("collector", "traj_ids")``, the envs that end an episode reset at once (the
    true final observation kept in ``next``), the same draws from torch's global generator (one ``randn`` per step).
    :func:`rlblocks.collectors.make_collector` uses it on the ``"direct"`` backend wherever it applies.

    It answers what the recipes call on a collector: iteration, ``set_seed``, ``reset``, ``update_policy_weights_``
    (a no-op: the sampler reads the actor's own parameters) and ``shutdown``.
    """

    def __init__(self, env: VectorGymEnv, policy, *, frames_per_batch: int, total_frames: int = -1):
        if not self.applies(env, policy, frames_per_batch=frames_per_batch, total_frames=total_frames):
            raise TypeError("VectorGymCollector needs a CPU VectorGymEnv with a Box action space, a GaussianSampler "
                            "with an MLP actor, and frames_per_batch (and total_frames, unless -1) multiples of "
                            "num_envs: use torchrl.collectors.Collector otherwise")
        self.env, self.policy = env, policy
        self.frames_per_batch, self.total_frames = frames_per_batch, total_frames
        self.frames = 0
        self._next_traj = 0
        self._traj_ids = None
        self.reset()

    @staticmethod
    def applies(env, policy, *, frames_per_batch: int, total_frames: int) -> bool:
        """Whether this loop reproduces ``Collector``'s batches for ``env`` and ``policy`` (else use ``Collector``)."""
        from rlblocks.modules.gaussian_sampler import GaussianSampler

        if type(env) is not VectorGymEnv or env.device.type != "cpu" or isinstance(env.action_spec, Categorical):
            return False
        if not isinstance(policy, GaussianSampler) or policy.mlp is None or policy.in_keys != ["observation"] \
                or policy.action_key != "action":
            return False
        n = env.batch_size[0]
        return frames_per_batch > 0 and frames_per_batch % n == 0 and (total_frames < 0 or total_frames %
                                                                       frames_per_batch == 0)

    def set_seed(self, seed: int | None, static_seed: bool = False) -> int | None:
        """Seed the envs as ``Collector.set_seed`` does (copy ``i`` gets ``seed + i``); the next seed."""
        return self.env.set_seed(seed, static_seed=static_seed)

    def reset(self) -> None:
        """Restart every copy (a new episode and trajectory id each), as ``Collector.reset`` does."""
        self.env._reset_copies(range(self.env.batch_size[0]))
        n = self.env.batch_size[0]
        self._traj_ids = np.arange(self._next_traj, self._next_traj + n)
        self._next_traj += n

    def update_policy_weights_(self, *args, **kwargs) -> None:
        """Nothing to do: the sampler reads the actor's own parameters in this process."""

    def shutdown(self, *args, **kwargs) -> None:
        self.env.close(raise_if_closed=False)

    def __iter__(self):
        while self.total_frames < 0 or self.frames < self.total_frames:
            batch = self.rollout()
            self.frames += batch.numel()
            yield batch

    @torch.no_grad()
    def rollout(self) -> TensorDict:
        """One ``[num_envs, frames_per_batch / num_envs]`` batch."""
        env, policy = self.env, self.policy
        n = env.batch_size[0]
        steps = self.frames_per_batch // n
        obs_shape = env._obs.shape[1:]
        obs = np.empty((steps, n, *obs_shape), np.float32)
        next_obs = np.empty_like(obs)
        ret, next_ret, reward = (np.empty((steps, n), np.float32) for _ in range(3))
        terminated, truncated = np.empty((steps, n), bool), np.empty((steps, n), bool)
        traj = np.empty((steps, n), np.int64)
        locs, scales, actions, log_probs = [], [], [], []
        for t in range(steps):
            obs[t] = env._obs
            ret[t] = env._return
            traj[t] = self._traj_ids
            loc, scale, action, log_prob = policy.sample(torch.from_numpy(obs[t]))
            locs.append(loc), scales.append(scale), actions.append(action), log_probs.append(log_prob)
            term, trunc = env._step_arrays(action.numpy())
            next_obs[t], reward[t], next_ret[t], terminated[t], truncated[t] = env._obs, env._reward, env._return, \
                term, trunc
            done = np.flatnonzero(term | trunc)
            if done.size:
                env._reset_copies(done)
                self._traj_ids = self._traj_ids.copy()
                self._traj_ids[done] = np.arange(self._next_traj, self._next_traj + done.size)
                self._next_traj += done.size

        def batch_first(a: np.ndarray, flag: bool = False) -> torch.Tensor:
            x = torch.from_numpy(np.ascontiguousarray(a.swapaxes(0, 1)))
            return x.unsqueeze(-1) if flag else x

        done = terminated | truncated
        no = torch.zeros(n, steps, 1, dtype=torch.bool)
        shape = torch.Size([n, steps])
        return TensorDict({
            "observation": batch_first(obs), "episode_reward": batch_first(ret, True),
            policy.loc_key: torch.stack(locs, 1), policy.scale_key: torch.stack(scales, 1),
            "action": torch.stack(actions, 1),
            **({policy.log_prob_key: torch.stack(log_probs, 1)} if policy.log_prob_key is not None else {}),
            "done": no, "terminated": no.clone(), "truncated": no.clone(),
            "collector": TensorDict({"traj_ids": batch_first(traj)}, shape),
            "next": TensorDict({
                "observation": batch_first(next_obs), "episode_reward": batch_first(next_ret, True),
                "reward": batch_first(reward, True), "done": batch_first(done, True),
                "terminated": batch_first(terminated, True), "truncated": batch_first(truncated, True),
            }, shape),
        }, shape)
