"""LearnedReward: writes exactly reward_fn(s_t, a_t) (or of s_{t+1}) in env steps, collectors and stored data."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Unbounded
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from rlblocks.collectors.learned_reward import LearnedReward
from rlblocks.envs.control import LinearQuadraticEnv
from rlblocks.imitation.maxent_irl_features import LinearReward, RBFFeatures, StateActionFeatures


def lq(rows: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    A, B = torch.randn(2, 2, generator=g) * 0.5, torch.randn(2, 1, generator=g)
    C, D = torch.eye(2) * 2.0, torch.eye(1) * 0.3
    return LinearQuadraticEnv(A.expand(rows, 2, 2), B.expand(rows, 2, 1), C.expand(rows, 2, 2),
                              D.expand(rows, 1, 1), seed=seed)


def reward_fn(s, a):
    return torch.sin(s).sum(-1) - 0.5 * a.squeeze(-1) ** 2


def test_replaces_the_reward_with_reward_fn_of_s_and_a_and_keeps_the_true_one():
    env = TransformedEnv(lq(), LearnedReward(reward_fn, original_key="true_reward"))
    env.append_transform(StepCounter(6))
    check_env_specs(env)
    spec = env.full_reward_spec
    assert isinstance(spec["reward"], Unbounded) and spec["reward"].shape == (3, 1)
    assert set(env.reward_keys) == {"reward", "true_reward"}
    td = env.rollout(6)
    torch.testing.assert_close(td["next", "reward"], reward_fn(td["observation"], td["action"]).unsqueeze(-1))
    # the env's own reward -(x^T C x + u^T D u), from the same (s_t, a_t), survives at true_reward
    x, u = td["observation"], td["action"]
    true = -(2.0 * (x**2).sum(-1) + 0.3 * (u**2).sum(-1))
    torch.testing.assert_close(td["next", "true_reward"].squeeze(-1), true)


def test_next_keys_read_the_state_after_the_step_and_a_new_key_keeps_the_env_reward():
    env = TransformedEnv(lq(seed=1), LearnedReward(lambda s1: (s1**2).sum(-1), in_keys=[("next", "observation")],
                                                   out_key="irl_reward"))
    check_env_specs(env)
    td = env.rollout(4)
    torch.testing.assert_close(td["next", "irl_reward"].squeeze(-1), (td["next", "observation"] ** 2).sum(-1))
    x, u = td["observation"], td["action"]
    torch.testing.assert_close(td["next", "reward"].squeeze(-1), -(2.0 * (x**2).sum(-1) + 0.3 * (u**2).sum(-1)))


def test_a_collector_sees_the_current_weights_of_a_reward_module():
    from torchrl.collectors import Collector

    reward = LinearReward(StateActionFeatures(RBFFeatures.grid([-2.0, -2.0], [2.0, 2.0], [3, 3])))
    env = TransformedEnv(lq(rows=2, seed=2), LearnedReward(reward))
    collector = Collector(env, None, frames_per_batch=8, total_frames=16)
    batches = iter(collector)
    first = next(batches)
    assert (first["next", "reward"] == 0).all()  # theta starts at zero
    with torch.no_grad():
        reward.theta.copy_(torch.linspace(-1, 1, 9))
    second = next(batches)
    collector.shutdown()
    with torch.no_grad():
        expected = reward(second["observation"]).unsqueeze(-1)
    torch.testing.assert_close(second["next", "reward"], expected)
    assert second["next", "reward"].abs().sum() > 0


def test_forward_relabels_stored_transitions():
    data = TensorDict({"observation": torch.randn(5, 2), "action": torch.randn(5, 1),
                       ("next", "reward"): torch.zeros(5, 1)}, batch_size=[5])
    out = LearnedReward(reward_fn)(data.clone())
    torch.testing.assert_close(out["next", "reward"].squeeze(-1), reward_fn(data["observation"], data["action"]))


def test_bad_input_names_the_fix():
    env = TransformedEnv(lq(), LearnedReward(lambda s, a: s))  # [*B, 2]: not a scalar reward
    with pytest.raises(ValueError, match="reward_fn returned shape"):
        env.rollout(2)
    env = TransformedEnv(lq(), LearnedReward(reward_fn, in_keys=["pixels", "action"]))
    with pytest.raises(KeyError, match="set in_keys="):
        env.rollout(2)
    with pytest.raises(KeyError, match="original_key"):
        check_env_specs(TransformedEnv(lq(), LearnedReward(reward_fn, out_key="irl", original_key="true")))
    with pytest.raises(ValueError, match="already written under 'next'"):
        LearnedReward(reward_fn, out_key=("next", "reward"))
    with pytest.raises(TypeError, match="callable"):
        LearnedReward(3.0)
