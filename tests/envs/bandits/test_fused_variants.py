"""fused=True on the bandit envs builds their C++ subclasses (fused.py); the plain classes stay plain torch."""

import copy
import inspect

import pytest
import torch

from rlblocks._native import native_available
from rlblocks.envs.bandits import BanditEnv, ContextualBanditEnv, env
from rlblocks.envs.bandits.fused import FusedBanditEnv, FusedContextualBanditEnv


def test_plain_envs_read_as_plain_torch():
    source = inspect.getsource(env)
    for hack in ("_buffers[", "__dict__[", "LazyExtension", "_stream"):
        assert hack not in source, hack
    assert type(BanditEnv([0.1, 0.9], seed=0)) is BanditEnv and not BanditEnv([0.1, 0.9], seed=0).fused
    assert type(ContextualBanditEnv.random(3, 2, seed=0)) is ContextualBanditEnv


@pytest.mark.skipif(not native_available(), reason="needs Linux, a C++ compiler and ninja")
def test_the_switch_builds_the_fused_subclass_with_the_same_means():
    fused = BanditEnv.with_gap(4, 0.2, (6,), seed=0, fused=True)
    assert type(fused) is FusedBanditEnv and type(copy.deepcopy(fused)) is FusedBanditEnv and fused.fused
    assert torch.equal(fused.means, BanditEnv.with_gap(4, 0.2, (6,), seed=0).means)
    contextual = ContextualBanditEnv.random(3, 2, (5,), seed=0, fused=True)
    plain = ContextualBanditEnv.random(3, 2, (5,), seed=0)
    assert type(contextual) is FusedContextualBanditEnv
    assert torch.equal(contextual.context, plain.context)  # the first context comes from the generator in both
    _, chosen, optimal = contextual.pull(torch.zeros(5, dtype=torch.long))
    _, chosen_plain, optimal_plain = plain.pull(torch.zeros(5, dtype=torch.long))
    assert torch.allclose(chosen, chosen_plain, atol=1e-6) and torch.allclose(optimal, optimal_plain, atol=1e-6)


def test_a_subclass_without_its_own_variant_refuses_the_switch():
    class Shifted(BanditEnv):
        pass

    with pytest.raises(ValueError, match="Shifted has no fused variant: build it with fused=False"):
        Shifted([0.1, 0.9], fused=True)
    assert type(Shifted([0.1, 0.9])) is Shifted
