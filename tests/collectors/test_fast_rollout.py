"""The in-process vector env steps like independent Gymnasium envs (partial resets, true final observations) and
the one-gather minibatches are the per-minibatch-indexing loop's minibatches."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.utils import check_env_specs
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss

from rlblocks.collectors.fast_rollout import VectorGymEnv, epoch_minibatches, loss_data_keys
from rlblocks.losses import PPOLoss, TRPOLoss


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


def test_epoch_minibatches_equal_the_per_minibatch_indexing_loop():
    n, mb, epochs = 50, 8, 3
    data = TensorDict({"a": torch.arange(n).float().unsqueeze(-1), "b": torch.randn(n, 2), "c": torch.zeros(n)}, [n])
    got = list(epoch_minibatches(data, mb, epochs=epochs, keys=["a", "b", "missing"],
                                 generator=torch.Generator().manual_seed(3)))
    g = torch.Generator().manual_seed(3)
    expected = []
    for _ in range(epochs):
        perm = torch.randperm(n, generator=g)
        expected += [data[perm[i : i + mb]] for i in range(0, n - mb + 1, mb)]
    assert len(got) == len(expected) == epochs * (n // mb)
    for x, y in zip(got, expected, strict=True):
        assert set(x.keys()) == {"a", "b"}
        torch.testing.assert_close(x["a"], y["a"])
        torch.testing.assert_close(x["b"], y["b"])
    for e in range(epochs):  # without replacement within an epoch
        seen = torch.cat([x["a"] for x in got[e * (n // mb) : (e + 1) * (n // mb)]]).flatten()
        assert seen.unique().numel() == seen.numel()


def test_epoch_minibatches_reject_bad_inputs():
    data = TensorDict({"a": torch.zeros(4, 5)}, [4, 5])
    with pytest.raises(ValueError, match="flat"):
        next(epoch_minibatches(data, 2))
    with pytest.raises(ValueError, match="minibatch_size"):
        next(epoch_minibatches(data.reshape(-1), 21))
    with pytest.raises(ValueError, match="num_envs"):
        VectorGymEnv("CartPole-v1", 0)
    with pytest.raises(TypeError, match="use GymEnv"):
        VectorGymEnv("Blackjack-v1", 2)


def _actor_critic():
    net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2))
    from tensordict.nn import NormalParamExtractor

    module = TensorDictModule(nn.Sequential(net, NormalParamExtractor()), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    actor = ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=IndependentNormal,
                               return_log_prob=True)
    return actor, ValueOperator(nn.Linear(3, 1), in_keys=["observation"])


@pytest.mark.parametrize("cls", [PPOLoss, ClipPPOLoss, TRPOLoss])
def test_loss_data_keys_are_the_root_keys_the_loss_reads(cls):
    loss = cls(*_actor_critic())
    keys = loss_data_keys(loss)
    assert {"observation", "action", "action_log_prob", "advantage", "value_target", "state_value"} <= set(keys)
    assert not any(isinstance(k, tuple) and k[0] == "next" for k in keys)
    loss.set_keys(advantage="adv")
    assert "adv" in loss_data_keys(loss) and "advantage" not in loss_data_keys(loss)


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
