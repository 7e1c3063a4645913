"""VectorGymCollector: TorchRL's Collector's batches, key for key and bit for bit, from the same seed; make_collector
takes it only where it applies."""

import pytest
import torch
from torchrl.collectors import Collector

from rlblocks.collectors.build import keep_rng_state, make_collector, reseed_collector
from rlblocks.collectors.vector_gym_env import VectorGymCollector, VectorGymEnv
from rlblocks.modules import GaussianSampler, mlp_actor_critic


def sampler(env_id):
    torch.manual_seed(0)
    env = VectorGymEnv(env_id, 1)
    actor, _ = mlp_actor_critic(env, 16)
    actor(env.reset())
    return actor, GaussianSampler(actor)


def batches(cls, policy, env_id, n, frames_per_batch, **kwargs):
    torch.manual_seed(123)
    with keep_rng_state():  # as make_collector builds (TorchRL's Collector draws from the generator at build time)
        collector = cls(VectorGymEnv(env_id, n), policy, frames_per_batch=frames_per_batch, total_frames=-1, **kwargs)
        reseed_collector(collector, 3)
    it, out = iter(collector), []
    for i in range(3):
        out.append(next(it))
        if i == 1:  # a reseed mid-run (the recipes' checkpoints) restarts both the same way
            reseed_collector(collector, 11)
    collector.shutdown()
    return out


@pytest.mark.parametrize("env_id, n, frames", [("Pendulum-v1", 3, 480), ("MountainCarContinuous-v0", 2, 1400)])
def test_batches_equal_torchrls_collector_bit_for_bit(env_id, n, frames):
    _, policy = sampler(env_id)
    ours = batches(VectorGymCollector, policy, env_id, n, frames)
    ref = batches(Collector, policy, env_id, n, frames, auto_register_policy_transforms=False)
    assert sum(int(b["next", "done"].sum()) for b in ref) > 0  # episodes end (and restart) inside the batches
    for a, b in zip(ours, ref, strict=True):
        assert a.batch_size == b.batch_size == torch.Size([n, frames // n])
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in b.keys(True, True):
            assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key


def test_make_collector_takes_it_only_where_it_applies():
    actor, policy = sampler("Pendulum-v1")

    def env():
        return VectorGymEnv("Pendulum-v1", 2)

    fast = make_collector(env, policy, frames_per_batch=8, total_frames=16, seed=0)
    assert isinstance(fast, VectorGymCollector) and [b.shape for b in fast] == [torch.Size([2, 4])] * 2
    fast.shutdown()
    for other in (dict(policy=actor), dict(policy=policy, postproc=lambda td: td)):  # another policy, Collector options
        other = {"frames_per_batch": 8, "total_frames": 16, **other}
        collector = make_collector(env, other.pop("policy"), seed=0, **other)
        assert isinstance(collector, Collector)
        collector.shutdown()


def test_refuses_what_it_cannot_reproduce_naming_the_fallback():
    actor, policy = sampler("Pendulum-v1")
    with pytest.raises(TypeError, match="use torchrl.collectors.Collector"):
        VectorGymCollector(VectorGymEnv("Pendulum-v1", 2), actor, frames_per_batch=8)
    with pytest.raises(TypeError, match="multiples of num_envs"):
        VectorGymCollector(VectorGymEnv("Pendulum-v1", 2), policy, frames_per_batch=7)
    with pytest.raises(TypeError, match="MLP actor"):
        VectorGymCollector(VectorGymEnv("CartPole-v1", 2), policy, frames_per_batch=8)
