"""The MLP actor-critic: the distribution per action space, SB3's orthogonal-init gains, and bad input named."""

import pytest
import torch
from torchrl.modules import IndependentNormal, TanhNormal

from rlblocks.collectors import VectorGymEnv
from rlblocks.modules import mlp_actor_critic, orthogonal_init_


def test_orthogonal_init_matches_stable_baselines3_gains():
    actor, critic = mlp_actor_critic(VectorGymEnv("Pendulum-v1"), 64)
    orthogonal_init_(actor, 0.01)
    layers = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)]
    hidden, head = layers[1].weight, layers[-1].weight  # 64 x 64, and 1 x 64
    torch.testing.assert_close(hidden @ hidden.T, 2.0 * torch.eye(64), atol=1e-5, rtol=0)
    torch.testing.assert_close(head.norm(), torch.tensor(0.01), atol=1e-6, rtol=0)
    assert all(torch.count_nonzero(m.bias) == 0 for m in layers)


@pytest.mark.parametrize(("env_id", "policy", "dist"), [("Pendulum-v1", "normal", IndependentNormal),
                                                        ("Pendulum-v1", "tanh-normal", TanhNormal),
                                                        ("CartPole-v1", "normal", torch.distributions.Categorical)])
def test_each_action_space_gets_its_distribution_and_a_scalar_value(env_id, policy, dist):
    env = VectorGymEnv(env_id, 3)
    actor, critic = mlp_actor_critic(env, 8, policy)
    td = env.reset()
    with torch.no_grad():
        actor(td), critic(td)
        assert isinstance(actor.get_dist(td), dist)
    assert td["action_log_prob"].shape == (3,) and td["state_value"].shape == (3, 1)
    assert env.action_spec.is_in(td["action"]) or policy == "normal"  # the Gaussian's samples are clipped by the env


def test_unknown_policy_is_named():
    with pytest.raises(ValueError, match="policy must be one of"):
        mlp_actor_critic(VectorGymEnv("Pendulum-v1"), 8, "beta")
