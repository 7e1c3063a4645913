"""The recipe's advantages equal stable-baselines3's on the same trajectory, truncations and terminations included.

The on-policy recipe collects with :class:`~rlblocks.collectors.VectorGymEnv` and runs TorchRL's GAE once per batch;
stable-baselines3 folds ``gamma V(final observation)`` into the reward of a truncated step and cuts the trace at
every episode end. Both must give the same advantages and value targets: the check feeds the same steps, values
and final observations to sb3's own ``RolloutBuffer``.
"""

import numpy as np
import pytest
import torch
from torchrl.objectives import ValueEstimators

from rlblocks.collectors import VectorGymEnv
from rlblocks.losses import TRPOLoss
from rlblocks.modules import mlp_actor_critic

buffers = pytest.importorskip("stable_baselines3.common.buffers")

GAMMA, LAMBDA, STEPS, ENVS = 0.99, 0.95, 150, 3


def test_torchrl_gae_on_vector_gym_env_equals_sb3_rollout_buffer():
    torch.manual_seed(0)
    env = VectorGymEnv("Hopper-v5", ENVS, max_episode_steps=21)  # random episodes here end both ways
    env.set_seed(0)
    actor, critic = mlp_actor_critic(env, 16)
    with torch.no_grad():
        data = env.rollout(STEPS, actor, break_when_any_done=False)  # [ENVS, STEPS], auto-reset
        loss = TRPOLoss(actor, critic, functional=False)
        loss.make_value_estimator(ValueEstimators.GAE, gamma=GAMMA, lmbda=LAMBDA)
        loss.value_estimator(data)
        # the critic's values recomputed here, not the estimator's cached ones: a wrong observation there must show
        values = critic(data.select("observation").clone())["state_value"].squeeze(-1)
        next_values = critic(data["next"].select("observation").clone())["state_value"].squeeze(-1)
    nxt = data["next"]
    terminated, truncated = nxt["terminated"].squeeze(-1), nxt["truncated"].squeeze(-1)
    truncated = truncated & ~terminated
    assert int(terminated.sum()) >= 3 and int(truncated.sum()) >= 3  # both kinds of episode end happen

    space = env._envs[0]
    buf = buffers.RolloutBuffer(STEPS, space.observation_space, space.action_space, gae_lambda=LAMBDA, gamma=GAMMA,
                                n_envs=ENVS)
    done = terminated | truncated
    for t in range(STEPS):
        reward = nxt["reward"][:, t, 0].clone()
        reward[truncated[:, t]] += GAMMA * next_values[truncated[:, t], t]  # sb3's timeout bootstrap
        start = np.ones(ENVS, bool) if t == 0 else done[:, t - 1].numpy()
        buf.add(data["observation"][:, t].numpy(), data["action"][:, t].numpy(), reward.numpy(), start,
                values[:, t], data["action_log_prob"][:, t])
    # sb3 bootstraps the last step with V(new obs); where that step ended an episode the trace is cut anyway
    buf.compute_returns_and_advantage(last_values=next_values[:, -1], dones=done[:, -1].numpy())
    ours = data["advantage"].squeeze(-1).T.numpy()  # sb3 stores [STEPS, ENVS]
    np.testing.assert_allclose(ours, buf.advantages, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(data["value_target"].squeeze(-1).T.numpy(), buf.returns, rtol=1e-4, atol=1e-4)
