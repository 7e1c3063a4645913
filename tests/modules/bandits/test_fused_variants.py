"""fused=True is one backend switch: it builds the agent's C++ subclass (fused.py), the plain classes stay plain torch,
and the two share state: a plain agent's state_dict loads into a fused one and both then choose alike."""

import copy
import inspect

import pytest
import torch

from rlblocks._native import native_available
from rlblocks.modules.bandits import (
    UCB1,
    EpsilonGreedy,
    LinUCB,
    ThompsonSampling,
    agent,
    epsilon_greedy,
    linucb,
    thompson,
    ucb1,
)
from rlblocks.modules.bandits.fused import FusedEpsilonGreedy, FusedThompsonSampling, FusedUCB1

needs_native = pytest.mark.skipif(not native_available(), reason="needs Linux, a C++ compiler and ninja")


def test_plain_classes_read_as_plain_torch():
    # the teaching layer reaches its state through ordinary attributes: no Module internals, no kernels
    for module in (agent, epsilon_greedy, ucb1, thompson, linucb):
        source = inspect.getsource(module)
        for hack in ("_buffers[", "__dict__[", "LazyExtension", "observe_counts(", "thompson_argmax("):
            assert hack not in source, (module.__name__, hack)
    assert type(UCB1(3)) is UCB1 and type(ThompsonSampling(3)) is ThompsonSampling and not UCB1(3).fused


@needs_native
@pytest.mark.parametrize("make, variant, fused", [
    (lambda: UCB1(4, (3,), fused=True), FusedUCB1, True),
    (lambda: EpsilonGreedy(4, (3,), fused=True), FusedEpsilonGreedy, True),
    (lambda: ThompsonSampling(4, (3,), fused=True), FusedThompsonSampling, True),
    (lambda: ThompsonSampling(4, (3,), sampler="fused"), FusedThompsonSampling, True),
    (lambda: ThompsonSampling(4, (3,), sampler="fused", fused=False), FusedThompsonSampling, False),
])
def test_the_switch_builds_the_fused_subclass(make, variant, fused):
    built = make()
    assert type(built) is variant and built.fused is fused
    assert type(copy.deepcopy(built)) is variant  # copies keep the backend


def test_classes_without_kernels_refuse_the_switch():
    with pytest.raises(ValueError, match="compile=True"):
        LinUCB(3, 2, fused=True)

    class Tuned(UCB1):  # a user's subclass: FusedUCB1 would drop its code, so the switch is refused
        def width(self):
            return 0.5 * super().width()

    with pytest.raises(ValueError, match=r"Tuned has no fused C\+\+ kernels: build it with fused=False, or define "
                                         r"Tuned.fused_variant"):
        Tuned(3, fused=True)
    assert type(Tuned(3)) is Tuned


@needs_native
def test_state_moves_between_plain_and_fused():
    g = torch.Generator().manual_seed(0)
    plain = UCB1(5, (40,), dtype=torch.float64)
    for _ in range(30):
        plain.observe(plain.select(), torch.rand(40, generator=g, dtype=torch.float64))
    fused = UCB1(5, (40,), dtype=torch.float64, fused=True)
    fused.load_state_dict(plain.state_dict())
    assert fused.plays == plain.plays == 30 and torch.equal(fused.counts, plain.counts)
    for _ in range(30):
        a = plain.select()
        assert torch.equal(fused.select(), a)
        r = torch.rand(40, generator=g, dtype=torch.float64)
        plain.observe(a, r), fused.observe(a, r)
    assert torch.equal(fused.sums, plain.sums) and fused.plays == plain.plays == 60
