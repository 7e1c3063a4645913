"""The fused Thompson kernel: exact Beta law (KS against scipy, rejection retries included), argmax of its own
samples, seeded replay, the same regret law as the tensor sampler, and clear errors."""

import pytest
import torch

from rlblocks._native import native_available
from rlblocks.modules.bandits.fused import beta_argmax, thompson_argmax
from rlblocks.modules.bandits.thompson import ThompsonSampling

pytestmark = pytest.mark.skipif(not native_available(), reason="needs Linux, a C++ compiler and ninja")

# (a, b): the uniform corner (beta = 1), min(a, b) = 1 on either side (lowest acceptance), moderate, a posterior
# after ~10^3 and ~10^6 pulls.
PARAMS = [(1.0, 1.0), (1.0, 5.0), (20.0, 1.0), (3.0, 7.0), (2.5, 2.5), (400.0, 600.0), (5e5, 4e5)]


def test_samples_follow_the_beta_law():
    stats = pytest.importorskip("scipy.stats")
    n = 60_000
    a = torch.tensor([p[0] for p in PARAMS]).expand(n, -1).contiguous()
    b = torch.tensor([p[1] for p in PARAMS]).expand(n, -1).contiguous()
    x, action = beta_argmax(a, b, torch.Generator().manual_seed(0))
    assert x.shape == (n, len(PARAMS)) and action.shape == (n,) and action.dtype == torch.int64
    assert bool(((x > 0) & (x < 1)).all())
    for k, (ak, bk) in enumerate(PARAMS):
        p = stats.kstest(x[:, k].double().numpy(), stats.beta(ak, bk).cdf).pvalue
        assert p > 1e-4, (ak, bk, p)  # ~11-28% of entries go through the retry rounds


def test_argmax_is_of_the_returned_samples_and_replays():
    g = torch.Generator().manual_seed(1)
    a = 1 + torch.randint(0, 50, (300, 4, 6), generator=g).float()
    b = 1 + torch.randint(0, 50, (300, 4, 6), generator=g).float()
    x, action = beta_argmax(a, b, torch.Generator().manual_seed(7))
    assert action.shape == (300, 4) and torch.equal(action, x.argmax(-1))
    x2, action2 = beta_argmax(a, b, torch.Generator().manual_seed(7))
    assert torch.equal(x, x2) and torch.equal(action, action2)
    x3, _ = beta_argmax(a, b, torch.Generator().manual_seed(8))
    assert not torch.equal(x, x3)


def test_posterior_inside_the_kernel_equals_the_posterior_outside():
    g = torch.Generator().manual_seed(2)
    counts = torch.randint(0, 1000, (50, 8), generator=g).float()
    sums = torch.floor(counts * torch.rand(50, 8, generator=g))
    agent = ThompsonSampling(8, (50,), alpha=2.0, beta=3.0, sampler="fused")
    agent.counts.copy_(counts), agent.sums.copy_(sums)
    x, action = thompson_argmax(counts, sums, 2.0, 3.0, torch.Generator().manual_seed(5))
    y, action2 = beta_argmax(*agent.posterior(), torch.Generator().manual_seed(5))
    assert torch.equal(x, y) and torch.equal(action, action2)


def test_fused_agent_has_the_regret_law_of_the_tensor_sampler():
    from rlblocks.collectors.bandits import run_bandit
    from rlblocks.envs.bandits import BanditEnv

    out = {}
    for sampler in ("fused", "cheng"):
        env = BanditEnv.with_gap(5, 0.2, (400,), seed=3)
        agent = ThompsonSampling(5, (400,), seed=4, sampler=sampler)
        final = run_bandit(env, agent, 800, record_every=800, progress=False)["regret"][:, -1]
        out[sampler] = final.mean().item(), final.std().item() / 400**0.5
        if sampler == "fused":
            scores = agent.scores()
            assert scores.shape == (400, 5) and bool(((scores > 0) & (scores < 1)).all())
    (m1, s1), (m2, s2) = out["fused"], out["cheng"]
    assert abs(m1 - m2) < 4 * (s1**2 + s2**2) ** 0.5, out
    random_regret = 0.2 * 4 / 5 * 800  # a uniform policy's expected regret
    assert m1 < 0.25 * random_regret


def test_errors_name_the_fix():
    with pytest.raises(ValueError, match="alpha, beta >= 1"):
        ThompsonSampling(3, (2,), alpha=0.5, sampler="fused")
    with pytest.raises(ValueError, match="use sample_beta"):
        beta_argmax(torch.tensor([[0.5, 2.0]]), torch.tensor([[1.0, 1.0]]))
    with pytest.raises(ValueError, match="same shape"):
        beta_argmax(torch.ones(2, 3), torch.ones(2, 4))
