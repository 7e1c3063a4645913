"""Gymnasium's ``Hopper-v5`` step computed from its MuJoCo model and data directly, for several copies at once.

Where a Hopper batch's CPU goes (2048 frames, 8 copies; ``bench/RESULTS.md``, issue 18): MuJoCo's own
``mj_step`` (4 substeps a frame) is ~60% of Gymnasium's ``env.step``; the rest is Python around it, per copy and
per step: the wrapper chain (``TimeLimit``, ``OrderEnforcing``), the action-shape check, ``mj_rnePostConstraint``
(force outputs that Hopper's observation does not read), ``state_vector`` and the health test on small arrays, the
info dict. :class:`HopperDirect` keeps the substeps and does the rest once for all copies on ``[n, 6]`` arrays:

    x_t = qpos_0,   (qpos, qvel) <- mj_step^4(qpos, qvel; ctrl = a_t)
    o_{t+1} = (qpos_{1:}, clip(qvel, -10, 10))
    healthy = all(|(qpos_{2:}, qvel)| < 100) and z > 0.7 and -0.2 < angle < 0.2      (z, angle = qpos_1, qpos_2)
    r_t = (qpos_0 - x_t) / dt + healthy - 1e-3 ||a_t||^2,   terminated = not healthy,   truncated = t >= T

which is Hopper-v5's step at its defaults (Gymnasium 1.x, ``gymnasium/envs/mujoco/hopper_v5.py``), bit for bit:
the same MuJoCo calls on the same data, the same float64 (and float32 for the control cost) arithmetic
(``tests/envs/test_mujoco_direct.py`` steps both side by side through terminations and time limits). Resets go
through the Gymnasium env itself, so its seeding and reset noise are untouched.

:class:`~rlblocks.collectors.vector_gym_env.VectorGymEnv` uses it for ``"Hopper-v5"`` where it applies
(:meth:`HopperDirect.applies`); ``direct=False`` there keeps Gymnasium's own step.
"""

from __future__ import annotations

import mujoco
import numpy as np

__all__ = ["HopperDirect"]


class HopperDirect:
    """Step ``n`` Gymnasium ``Hopper-v5`` envs (made by ``gymnasium.make``) through MuJoCo directly.

    Args:
        envs: the Gymnasium envs, all ``Hopper-v5`` at the default constructor arguments (any
            ``max_episode_steps``). Their MuJoCo data are stepped in place; reset them with their own ``reset``
            and then call :meth:`restart` for those copies.
    """

    ids = ("Hopper-v5",)
    #: Hopper-v5's defaults, which the step below hard-codes
    forward_reward_weight, ctrl_cost_weight, healthy_reward = 1.0, 1e-3, 1.0
    healthy_state, healthy_z, healthy_angle = 100.0, 0.7, 0.2

    @classmethod
    def applies(cls, env_id: str, make_kwargs: dict) -> bool:
        """Whether ``gymnasium.make(env_id, **make_kwargs)`` is an env this class reproduces: Hopper-v5 with the
        default constructor arguments (only ``max_episode_steps`` may be given)."""
        return env_id in cls.ids and set(make_kwargs) <= {"max_episode_steps"}

    def __init__(self, envs):
        from gymnasium.envs.mujoco.hopper_v5 import HopperEnv

        envs = list(envs)
        self.raw = [env.unwrapped for env in envs]
        for raw in self.raw:
            if type(raw) is not HopperEnv or raw.frame_skip != 4 or raw.spec.kwargs:
                raise ValueError("HopperDirect reproduces Hopper-v5 at its default arguments only (frame_skip 4, "
                                 "no constructor kwargs); use the Gymnasium env's own step")
        limit = envs[0].spec.max_episode_steps
        self.max_steps = np.inf if limit is None else int(limit)
        self.dt = float(self.raw[0].dt)
        n, nq = len(self.raw), self.raw[0].model.nq
        self.steps = np.zeros(n, dtype=np.int64)  # steps since each copy's reset (Gymnasium's TimeLimit count)
        self._qpos, self._qvel = np.empty((n, nq)), np.empty((n, self.raw[0].model.nv))
        self._x_before = np.empty(n)

    def restart(self, which) -> None:
        """Zero the time-limit count of the copies in ``which`` (after their Gymnasium ``reset``)."""
        self.steps[which] = 0

    def step(self, action: np.ndarray, obs: np.ndarray, reward: np.ndarray, terminated: np.ndarray,
             truncated: np.ndarray) -> None:
        """Step copy ``i`` with ``action[i]``; writes ``obs [n, 11]``, ``reward [n]``, ``terminated [n]``,
        ``truncated [n]`` in place (any float dtype for the first two: cast on assignment, as from Gymnasium's
        float64)."""
        qpos, qvel, x_before = self._qpos, self._qvel, self._x_before
        for i, raw in enumerate(self.raw):
            data = raw.data
            x_before[i] = data.qpos[0]
            data.ctrl[:] = action[i]
            mujoco.mj_step(raw.model, data, nstep=4)
            qpos[i], qvel[i] = data.qpos, data.qvel
        obs[:, : qpos.shape[1] - 1] = qpos[:, 1:]
        obs[:, qpos.shape[1] - 1:] = np.clip(qvel, -10, 10)
        z, angle = qpos[:, 1], qpos[:, 2]
        bound = self.healthy_state
        healthy = ((-bound < qpos[:, 2:]) & (qpos[:, 2:] < bound)).all(1) & ((-bound < qvel) & (qvel < bound)).all(1)
        healthy &= (self.healthy_z < z) & (z < np.inf) & (-self.healthy_angle < angle) & (angle < self.healthy_angle)
        # Gymnasium: forward (float64) + healthy - ctrl_cost, the cost summed in the action's own dtype
        cost = self.ctrl_cost_weight * np.square(action).sum(1)
        reward[:] = (self.forward_reward_weight * ((qpos[:, 0] - x_before) / self.dt)
                     + healthy * self.healthy_reward) - cost
        terminated[:] = ~healthy
        self.steps += 1
        truncated[:] = self.steps >= self.max_steps
