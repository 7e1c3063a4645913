"""The fused count kernels (``fused=True``): the same update as the tensor path, UCB1's same arms (mabwiser's are in
``test_bandits.test_ucb1_matches_mabwiser``), the index table rebuilt whenever the buffers change by other means, and
errors that write nothing."""

import copy

import pytest
import torch

from rlblocks.collectors.bandits import run_bandit
from rlblocks.envs.bandits import BanditEnv
from rlblocks.modules.bandits import UCB1, EpsilonGreedy
from rlblocks.modules.bandits import fused as count_kernels
from rlblocks.modules.bandits.linucb import LinUCB
from rlblocks.modules.bandits.thompson import ThompsonSampling

pytestmark = pytest.mark.skipif(not count_kernels.native_available(), reason="needs Linux, a C++ compiler and ninja")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_observe_equals_scatter_add_and_bumps_versions(dtype):
    g = torch.Generator().manual_seed(0)
    counts = torch.randint(0, 50, (3, 70, 6), generator=g).to(dtype)
    sums = counts * torch.rand(counts.shape, generator=g, dtype=dtype)
    action = torch.randint(0, 6, (3, 70), generator=g)
    reward = torch.rand((3, 70), generator=g, dtype=dtype)
    want_n = counts.scatter_add(-1, action.unsqueeze(-1), torch.ones_like(reward).unsqueeze(-1))
    want_s = sums.scatter_add(-1, action.unsqueeze(-1), reward.unsqueeze(-1))
    versions = counts._version, sums._version
    assert count_kernels.observe_counts(counts, sums, action, reward)
    assert torch.equal(counts, want_n) and torch.equal(sums, want_s)
    assert counts._version > versions[0] and sums._version > versions[1]
    # another dtype / layout is converted: int32 arms, float64 rewards for float32 buffers, a strided reward
    wide = torch.rand((3, 140), generator=g, dtype=torch.float64)[:, ::2]
    assert count_kernels.observe_counts(counts, sums, action.int(), wide)
    assert torch.equal(sums, want_s.scatter_add(-1, action.unsqueeze(-1), wide.to(dtype).unsqueeze(-1)))
    assert not count_kernels.observe_counts(counts, sums, action[:, :5], reward[:, :5])  # not one step: declined


def test_bad_entries_raise_and_write_nothing():
    agent = ThompsonSampling(4, (5,), fused=True)
    before = agent.counts.clone(), agent.sums.clone()
    ok = torch.tensor([0, 1, 2, 3, 0])
    cases = [(torch.tensor([0, 1, 4, 3, 0]), torch.zeros(5), "not an arm index in \\[0, 4\\)"),
             (ok, torch.tensor([0.0, 1.0, float("nan"), 0.0, 1.0]), "not finite"),
             (ok, torch.tensor([0.0, 1.0, 0.0, 1.5, 1.0]), "prior='gaussian'")]
    for action, reward, match in cases:
        with pytest.raises(ValueError, match=match):
            agent.observe(action, reward)
        assert torch.equal(agent.counts, before[0]) and torch.equal(agent.sums, before[1]) and agent.plays == 0
    with pytest.raises(ValueError, match="instance 3"):
        UCB1(4, (5,), fused=True).observe(ok, torch.tensor([0.0, 0.0, 0.0, float("inf"), 0.0]))
    with pytest.raises(ValueError, match="compile=True"):
        LinUCB(3, 2, fused=True)


def _arms(agent, env, steps):
    env.reset()
    out = []
    for _ in range(steps):
        a = agent.select()
        out.append(a)
        agent.observe(a, env.pull(a)[0])
    return torch.stack(out)


@pytest.mark.parametrize("make", [
    lambda f: UCB1(10, (300,), dtype=torch.float64, fused=f),
    lambda f: UCB1(5, (4, 60), c=0.5, dtype=torch.float64, fused=f),
    lambda f: EpsilonGreedy(10, (300,), epsilon=0.1, seed=3, fused=f),
    lambda f: ThompsonSampling(10, (300,), sampler="fused", seed=3, fused=f),
])
def test_fused_agents_play_the_tensor_paths_arms(make):
    fused, plain = make(True), make(False)
    shape = fused.batch_size
    arms = [_arms(agent, BanditEnv.with_gap(fused.num_arms, 0.1, shape, seed=1), 1500) for agent in (fused, plain)]
    assert torch.equal(arms[0], arms[1])
    assert torch.equal(fused.counts, plain.counts) and torch.equal(fused.sums, plain.sums)
    assert fused.plays == plain.plays == 1500


def test_ucb1_index_is_rebuilt_after_other_changes():
    fused, plain = UCB1(6, (200,), dtype=torch.float64, fused=True), UCB1(6, (200,), dtype=torch.float64)
    for agent in (fused, plain):  # the same reward stream for both
        run_bandit(BanditEnv.with_gap(6, 0.1, (200,), seed=2), agent, 300, progress=False)

    def agree():
        assert torch.equal(fused.select(), plain.select())

    agree()
    # T steps at once take the tensor path (scatter_add_): the table must notice
    a, r = torch.randint(0, 6, (200, 7)), torch.rand(200, 7, dtype=torch.float64)
    for agent in (fused, plain):
        agent.observe(a, r)
    agree()
    state = copy.deepcopy(plain.state_dict())
    for agent in (fused, plain):
        agent.reset()
    agree()  # unplayed arms first again
    for agent in (fused, plain):
        agent.load_state_dict(state)
    agree()
    for agent in (fused, plain):
        agent.counts[:, 2] += 50  # in place, by hand
    agree()
