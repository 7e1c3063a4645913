"""HopperDirect: Hopper-v5 stepped through MuJoCo directly gives Gymnasium's own step bit for bit, through
terminations, time limits and resets; VectorGymEnv takes it only where it applies."""

import pytest
import torch

from rlblocks.collectors.build import keep_rng_state, reseed_collector
from rlblocks.collectors.vector_gym_env import VectorGymCollector, VectorGymEnv
from rlblocks.envs.mujoco_direct import HopperDirect
from rlblocks.modules import GaussianSampler, mlp_actor_critic


def hopper_batches(direct: bool, n: int = 3, steps: int = 120, limit: int = 20):
    torch.manual_seed(0)
    env = VectorGymEnv("Hopper-v5", n, direct=direct, max_episode_steps=limit)
    assert env.direct == direct
    actor, _ = mlp_actor_critic(env, 16)
    actor(env.reset())
    with keep_rng_state():
        collector = VectorGymCollector(env, GaussianSampler(actor), frames_per_batch=n * steps, total_frames=-1)
        reseed_collector(collector, 7)
    it = iter(collector)
    out = [next(it), next(it)]
    collector.shutdown()
    return out


def test_direct_step_equals_gymnasiums_bit_for_bit():
    ours, ref = hopper_batches(True), hopper_batches(False)
    terminated = sum(int(b["next", "terminated"].sum()) for b in ref)
    truncated = sum(int((b["next", "truncated"] & ~b["next", "terminated"]).sum()) for b in ref)
    assert terminated > 0 and truncated > 0  # both kinds of episode end, and the resets after them
    for a, b in zip(ours, ref, strict=True):
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in b.keys(True, True):
            assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key


def test_vector_env_takes_it_only_where_it_applies():
    assert HopperDirect.applies("Hopper-v5", {}) and HopperDirect.applies("Hopper-v5", {"max_episode_steps": 5})
    assert not HopperDirect.applies("Hopper-v5", {"ctrl_cost_weight": 0.1})
    assert not HopperDirect.applies("Walker2d-v5", {})
    assert VectorGymEnv("Hopper-v5", 1).direct  # default: where it applies
    assert not VectorGymEnv("Hopper-v5", 1, ctrl_cost_weight=0.1).direct
    assert not VectorGymEnv("Hopper-v5", 1, direct=False).direct
    with pytest.raises(ValueError, match="direct=True"):
        VectorGymEnv("Pendulum-v1", 1, direct=True)
