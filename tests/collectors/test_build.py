"""make_collector: batches of the documented shape on each backend (direct, process; ray in
tests/recipes/test_ray_backend.py), seeding that draws nothing from the global generators, the weights reaching the
workers, and bad settings refused with the fix named, before anything is built or written."""

import functools
import sys

import pytest
import torch

from rlblocks.collectors import VectorGymEnv
from rlblocks.collectors.build import BACKENDS, RAY_INSTALL, check_backend, make_collector, reseed_collector
from rlblocks.modules import GaussianSampler, mlp_actor_critic

make_env = functools.partial(VectorGymEnv, "Pendulum-v1", 2)  # module level: the process workers unpickle it


@pytest.fixture
def policy():
    torch.manual_seed(0)
    env = VectorGymEnv("Pendulum-v1", 1)
    actor, _ = mlp_actor_critic(env, 8)
    actor(env.reset())
    return actor, GaussianSampler(actor)


def test_direct_batches_have_the_env_batch_then_time(policy):
    _, sampler = policy
    collector = make_collector(make_env, sampler, frames_per_batch=32, total_frames=64, seed=1)
    shapes = [batch.shape for batch in collector]
    collector.shutdown()
    assert shapes == [torch.Size([2, 16])] * 2  # [*env batch, frames / env copies], time last


def test_seeding_is_reproducible_and_leaves_the_global_generators_alone():
    def first_obs(collector):
        obs = next(iter(collector))["observation"]
        collector.shutdown()
        return obs

    state = torch.get_rng_state()
    built = make_collector(make_env, None, frames_per_batch=8, total_frames=8, seed=5)
    assert torch.equal(torch.get_rng_state(), state)  # building + seeding drew nothing
    a = first_obs(built)
    b = first_obs(make_collector(make_env, None, frames_per_batch=8, total_frames=8, seed=5))
    c = first_obs(make_collector(make_env, None, frames_per_batch=8, total_frames=8, seed=6))
    assert torch.equal(a[:, 0], b[:, 0]) and not torch.equal(a[:, 0], c[:, 0])
    # reseeding a used collector restarts it exactly where a fresh one with that seed starts
    collector = make_collector(make_env, None, frames_per_batch=8, total_frames=24, seed=6)
    it = iter(collector)
    next(it)
    reseed_collector(collector, 5)
    again = next(it)["observation"]
    collector.shutdown()
    assert torch.equal(again[:, 0], a[:, 0])


@pytest.mark.slow  # two worker processes start in ~10-20 s on 2 cores
def test_process_backend_stacks_one_batch_per_worker_and_syncs_weights(policy):
    actor, sampler = policy
    collector = make_collector(make_env, sampler, frames_per_batch=32, total_frames=96, backend="process",
                               workers=2, seed=1)
    try:
        it = iter(collector)
        first = next(it)
        assert first.shape == torch.Size([2, 2, 8])  # [workers, env batch, time]
        with torch.no_grad():  # a policy with a huge mean: the workers' actions show whether they got it
            [m for m in actor.modules() if isinstance(m, torch.nn.Linear)][-1].bias.fill_(1000.0)
        collector.update_policy_weights_()
        second = next(it)
    finally:
        collector.shutdown()
    assert first["action"].abs().max() < 100 and (second["action"] > 900).all()


@pytest.mark.parametrize(("kwargs", "message"), [
    (dict(backend="threads"), "backend must be one of direct, process, ray; got 'threads'"),
    (dict(backend="process", workers=0), "workers must be an integer >= 1; got 0"),
    (dict(workers=2), "pass backend 'process'"),
    (dict(backend="process", workers=3), "frames_per_batch=32 must be divisible by workers=3"),
    (dict(ray_init_config={"address": "auto"}), "ray_init_config and remote_configs are for backend 'ray'"),
])
def test_bad_settings_are_refused_before_anything_is_built(kwargs, message):
    def never(*args, **kw):
        raise AssertionError("built an env")

    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make_collector(never, None, frames_per_batch=32, total_frames=64, **kwargs)


def test_ray_not_installed_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now fails, find_spec says missing
    with pytest.raises(ValueError, match=r"needs Ray, which is not installed: pip install 'rlblocks\[ray\]'"):
        make_collector(make_env, None, frames_per_batch=32, total_frames=64, backend="ray", workers=2)
    assert RAY_INSTALL == "pip install 'rlblocks[ray]'" and check_backend("process", 2) == "process"
    assert BACKENDS == ("direct", "process", "ray")


def test_recipe_flags_one_line_and_nothing_written(tmp_path, capsys, monkeypatch):
    from rlblocks.recipes._config import FlagError
    from rlblocks.recipes.ppo import main

    out = tmp_path / "run"
    with pytest.raises(FlagError, match="argument --backend: backend must be one of direct, process, ray"):
        main(["--backend", "mpi", "--out-dir", str(out)])
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    with pytest.raises(SystemExit, match="--workers 2 with --backend direct .* pass --backend process"):
        main(["--workers", "2", "--out-dir", str(out)])
    with pytest.raises(SystemExit, match="multiple of --num-envs x --workers"):
        main(["--backend", "process", "--workers", "3", "--out-dir", str(out)])
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(FlagError, match=r"argument --backend: .*pip install 'rlblocks\[ray\]'"):
        main(["--backend", "ray", "--workers", "2", "--out-dir", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'rlblocks[ray]'" in err[0]
    assert not out.exists()
