"""ppo-pendulum on a local Ray with 2 workers (``--backend ray``): the batches, the weight sync (after each update the
workers' policy equals the trainer's, as ``sync=True`` promises) and learning that matches the in-process run.

Slow (a local Ray and its actors start in 10-20 s on 2 cores); skipped where Ray is not installed
(``pip install 'rlblocks[ray]'``)."""

import functools
import math

import pytest
import torch

pytest.importorskip("ray")

from rlblocks.collectors import VectorGymEnv  # noqa: E402
from rlblocks.collectors.build import make_collector  # noqa: E402
from rlblocks.losses import OnPolicyUpdate  # noqa: E402
from rlblocks.modules import (
    GaussianSampler,  # noqa: E402
    mlp_actor_critic,  # noqa: E402
)
from rlblocks.recipes.ppo import Config, main, make_loss  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ray_runtime():
    import ray

    yield ray
    if ray.is_initialized():
        ray.shutdown()


def _params(module) -> dict:
    return {k: v.detach().clone() for k, v in module.named_parameters()}


def test_ray_batches_and_weight_sync_after_each_update(ray_runtime):
    torch.manual_seed(0)
    cfg = Config(epochs=1, minibatch_size=64)
    env = VectorGymEnv("Pendulum-v1", 1)
    actor, critic = mlp_actor_critic(env, 16)
    with torch.no_grad():
        actor(env.reset()), critic(env.reset())
    loss = make_loss(cfg, actor, critic)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    update = OnPolicyUpdate(loss, optim, epochs=cfg.epochs, minibatch_size=cfg.minibatch_size)
    sampler = GaussianSampler(actor)
    collector = make_collector(functools.partial(VectorGymEnv, "Pendulum-v1", 4), sampler, frames_per_batch=256,
                               total_frames=-1, backend="ray", workers=2, seed=0)  # -1: endless, here too
    try:
        for i, batch in enumerate(collector):
            # one batch per worker stacked on a new leading dim: [workers, env copies, time]
            assert batch.shape == torch.Size([2, 4, 32])
            assert not torch.equal(batch["observation"][0, :, 0], batch["observation"][1, :, 0])  # own seeds
            before = _params(sampler)
            update(batch)
            collector.update_policy_weights_()
            mine = _params(sampler)
            assert any(not torch.equal(before[k], mine[k]) for k in mine)  # the update moved the weights
            for remote in collector.get_distant_attr("policy"):  # each worker's copy of the policy
                theirs = _params(remote)
                assert set(theirs) == set(mine) and all(torch.equal(theirs[k], mine[k]) for k in mine)
            if i == 2:
                break
    finally:
        collector.shutdown()
    assert i == 2


def test_ppo_pendulum_on_ray_learns_as_in_process(tmp_path, ray_runtime, capsys):
    frames = 40_960
    common = ["--total-frames", str(frames), "--eval-episodes", "5", "--seed", "0"]
    local = main([*common, "--num-envs", "8", "--out-dir", str(tmp_path / "direct")], prog="ppo-pendulum")
    distributed = main([*common, "--backend", "ray", "--workers", "2", "--num-envs", "4",
                        "--out-dir", str(tmp_path / "ray")], prog="ppo-pendulum")
    def rates(run) -> str:  # frames/s with and without building the collector (a Ray start: several seconds)
        return (f"{run['frames_per_second']:.0f} frames/s in {run['seconds']:.1f} s, "
                f"{frames / (run['seconds'] - run['collector_seconds']):.0f} after a {run['collector_seconds']:.1f} s "
                "start")

    with capsys.disabled():
        print(f"\nppo-pendulum {frames} frames: in-process {rates(local)}; Ray x2 {rates(distributed)}; eval return "
              f"{local['eval_return']:.0f} vs {distributed['eval_return']:.0f}, last train return "
              f"{local['train_return']:.0f} vs {distributed['train_return']:.0f}")
    assert local["frames"] == distributed["frames"] == frames
    # Both learn (a random policy scores about -1200) and end level within the run-to-run noise of 5 episodes
    for run in (local, distributed):
        assert math.isfinite(run["eval_return"]) and run["eval_return"] > -900
    assert abs(local["eval_return"] - distributed["eval_return"]) < 400
    rows = (tmp_path / "ray" / "ppo" / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("frames,") and len(rows) == 1 + frames // 1024  # a header, a row per batch
