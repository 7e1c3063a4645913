"""The in-process vector env steps like independent Gymnasium envs (partial resets, true final observations)."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from rlblocks.collectors.vector_gym_env import VectorGymEnv


def test_vector_env_steps_each_copy_like_its_own_gymnasium_env():
    env = VectorGymEnv("CartPole-v1", 3)
    assert env.batch_size == torch.Size([3])
    check_env_specs(env)
    td = env.reset()
    raw = [gym.make("CartPole-v1") for _ in range(3)]
    for i, e in enumerate(raw):  # start each reference env in the vector copy's state
        e.reset(seed=i)
        e.unwrapped.state = td["observation"][i].double().numpy()
    rng = np.random.default_rng(0)
    dones, returns = 0, [0.0] * 3
    for _ in range(60):
        actions = rng.integers(0, 2, size=3)
        td["action"] = torch.as_tensor(actions)
        out, td = env.step_and_maybe_reset(td)
        for i, e in enumerate(raw):
            obs, reward, terminated, truncated, _ = e.step(int(actions[i]))
            np.testing.assert_allclose(out["next", "observation"][i].numpy(), obs, rtol=1e-6, atol=1e-6)
            returns[i] = returns[i] + reward
            assert out["next", "episode_reward"][i].item() == pytest.approx(returns[i])
            assert out["next", "reward"][i].item() == reward
            assert out["next", "terminated"][i].item() == terminated
            if terminated or truncated:  # only this copy restarts; the reference follows its new state
                dones += 1
                returns[i] = 0.0
                e.reset()
                e.unwrapped.state = td["observation"][i].double().numpy()
                assert td["observation"][i].abs().max() <= 0.05  # a fresh CartPole start state
    assert dones >= 3  # episodes ended, at different times


def test_continuous_actions_are_clipped_on_the_way_in_and_stored_as_sampled():
    seen = {}
    for clip in (True, False):
        env = VectorGymEnv("Pendulum-v1", 2, clip_actions=clip)
        check_env_specs(env)
        for i, copy in enumerate(env._envs):  # what each Gymnasium copy is stepped with
            def spy(action, inner_step=copy.step, clip=clip, i=i):
                seen.setdefault(clip, {})[i] = np.array(action).tolist()
                return inner_step(action)

            copy.step = spy
        td = env.reset()
        td["action"] = torch.tensor([[5.0], [-7.0]])
        out = env.step(td)
        assert out["action"].tolist() == [[5.0], [-7.0]]  # the data keeps the policy's sample
    assert seen[True] == {0: [2.0], 1: [-2.0]} and seen[False] == {0: [5.0], 1: [-7.0]}


def test_collector_batches_keep_the_final_observation_and_restart_per_copy():
    from torchrl.collectors import Collector

    env = VectorGymEnv("CartPole-v1", 4)
    policy = TensorDictModule(lambda obs: (obs[..., 2] > 0).long(), in_keys=["observation"], out_keys=["action"])
    collector = Collector(env, policy, frames_per_batch=400, total_frames=400)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == torch.Size([4, 100])
    done = batch["next", "done"].squeeze(-1)
    assert done.any()
    following = batch["observation"][:, 1:]
    nxt = batch["next", "observation"][:, :-1]
    cont = ~done[:, :-1]
    torch.testing.assert_close(following[cont], nxt[cont])  # within an episode, s_{t+1} is the next state
    ended = done[:, :-1]
    assert (following[ended] - nxt[ended]).abs().max() > 0.05  # after an end: a reset, not the final state
    assert following[ended].abs().max() <= 0.05


def test_vector_env_rejects_bad_inputs():
    with pytest.raises(ValueError, match="num_envs"):
        VectorGymEnv("CartPole-v1", 0)
    with pytest.raises(TypeError, match="use GymEnv"):
        VectorGymEnv("Blackjack-v1", 2)


def test_set_seed_seeds_copy_i_with_seed_plus_i():
    env = VectorGymEnv("Pendulum-v1", 3)
    env.set_seed(11)
    td = env.reset()
    for i in range(3):  # set_seed resets each copy with its seed; the reset after it draws the next start
        ref = gym.make("Pendulum-v1")
        ref.reset(seed=11 + i)
        np.testing.assert_allclose(td["observation"][i].numpy(), ref.reset()[0], rtol=1e-6)
    env.set_seed(11)  # replays
    assert torch.equal(env.reset()["observation"], td["observation"])
