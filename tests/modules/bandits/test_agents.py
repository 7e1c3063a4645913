"""Bandit agents: hand-computed indices and posteriors, samplers, LinUCB algebra, batched == loop, UCB1 == mabwiser."""

import math
import shutil

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from rlblocks._native import native_available
from rlblocks.modules.bandits import UCB1, EpsilonGreedy
from rlblocks.modules.bandits.linucb import LinUCB, sherman_morrison
from rlblocks.modules.bandits.thompson import ThompsonSampling, sample_beta, sample_gamma


def _play(agent, actions, rewards):
    for a, r in zip(actions, rewards, strict=True):
        agent.observe(torch.as_tensor(a), torch.as_tensor(r, dtype=agent.counts.dtype))


def test_ucb1_plays_each_arm_once_in_order_then_the_index():
    agent = UCB1(4, dtype=torch.float64)
    for k in range(4):
        assert agent.select().item() == k
        agent.observe(torch.tensor(k), torch.tensor(float(k == 2), dtype=torch.float64))
    _play(agent, [2, 2, 1], [1.0, 0.0, 1.0])
    n = torch.tensor([1.0, 2.0, 3.0, 1.0])
    s = torch.tensor([0.0, 1.0, 2.0, 0.0])
    expected = s / n + torch.sqrt(2 * math.log(7) / n)  # t = 7 plays
    assert torch.allclose(agent.scores(), expected.double())
    assert agent.select().item() == int(expected.argmax())
    assert agent.plays == 7
    clone = UCB1(4, dtype=torch.float64)
    clone.load_state_dict(agent.state_dict())  # plays travels as extra state
    assert clone.plays == 7 and torch.equal(clone.scores(), agent.scores())


def test_epsilon_greedy():
    greedy = EpsilonGreedy(3, epsilon=0.0, seed=0)
    _play(greedy, [0, 1, 2], [0.2, 0.9, 0.5])
    assert all(greedy.select().item() == 1 for _ in range(10))
    # Unplayed arms score initial_value: optimistic values force exploration of arm 2.
    opt = EpsilonGreedy(3, epsilon=0.0, initial_value=5.0, seed=0)
    _play(opt, [0, 1], [0.2, 0.9])
    assert opt.select().item() == 2
    # Random ties cover every tied arm; epsilon = 1 is uniform.
    ties = EpsilonGreedy(4, (2000,), epsilon=0.0, seed=1)
    assert ties.select().unique().numel() == 4
    uniform = EpsilonGreedy(4, (4000,), epsilon=1.0, seed=2)
    _play(uniform, [torch.zeros(4000, dtype=torch.long)], [torch.ones(4000)])
    counts = torch.bincount(uniform.select(), minlength=4).float()
    assert ((counts / 4000 - 0.25).abs() < 0.03).all()


def test_thompson_posteriors_by_hand():
    beta = ThompsonSampling(2, alpha=2.0, beta=3.0, dtype=torch.float64)
    _play(beta, [0, 0, 1], [1.0, 0.0, 1.0])
    a, b = beta.posterior()
    assert a.tolist() == [3.0, 3.0] and b.tolist() == [4.0, 3.0]
    with pytest.raises(ValueError, match="gaussian"):
        beta.observe(torch.tensor(0), torch.tensor(2.0, dtype=torch.float64))
    gauss = ThompsonSampling(2, prior="gaussian", prior_mean=1.0, prior_std=2.0, noise_std=0.5, dtype=torch.float64)
    _play(gauss, [0, 0], [3.0, 4.0])
    mean, std = gauss.posterior()
    tau = 1 / 4 + 2 / 0.25
    assert math.isclose(mean[0].item(), (1.0 / 4 + 7.0 / 0.25) / tau) and math.isclose(std[0].item(), tau**-0.5)
    assert mean[1].item() == 1.0 and std[1].item() == 2.0  # prior


def test_thompson_sample_law():
    # With fixed data, theta_a are posterior draws: check their mean and variance over a batch of 20,000.
    n = 20_000
    agent = ThompsonSampling(2, (n,), seed=0)
    agent.observe(torch.zeros(n, dtype=torch.long), torch.ones(n))  # arm 0: Beta(2, 1); arm 1: Beta(1, 1)
    theta = agent.scores()
    assert abs(theta[:, 0].mean().item() - 2 / 3) < 0.01 and abs(theta[:, 0].var().item() - 1 / 18) < 0.004
    assert abs(theta[:, 1].mean().item() - 0.5) < 0.01 and abs(theta[:, 1].var().item() - 1 / 12) < 0.004


@pytest.mark.parametrize("alpha", [0.3, 1.0, 2.5, 40.0])
def test_sample_gamma_moments(alpha):
    g = torch.Generator().manual_seed(0)
    x = sample_gamma(torch.full((100_000,), alpha, dtype=torch.float64), g)
    assert (x > 0).all() and torch.isfinite(x).all()
    assert abs(x.mean().item() / alpha - 1) < 0.015 and abs(x.var().item() / alpha - 1) < 0.04
    assert torch.equal(x, sample_gamma(torch.full((100_000,), alpha, dtype=torch.float64),
                                       torch.Generator().manual_seed(0)))


def test_sample_beta_moments():
    a, b = torch.tensor([0.5, 3.0, 100.0]), torch.tensor([0.5, 7.0, 1.0])
    x = sample_beta(a.expand(100_000, 3), b.expand(100_000, 3), torch.Generator().manual_seed(1))
    mean, var = a / (a + b), a * b / ((a + b) ** 2 * (a + b + 1))
    assert torch.allclose(x.mean(0), mean, atol=0.005) and torch.allclose(x.var(0), var, rtol=0.05)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sample_beta_cheng_matches_scipy(dtype):
    # One call with a column per (a, b): BB with and without the swap (a > b), min(a, b) = 1 (BB's boundary, and
    # a = b = 1 by continuity), large parameters (the float32 cancellation BB's test is written to avoid), and the
    # Gamma fallback for min(a, b) < 1. Each column is tested against scipy's CDF.
    stats = pytest.importorskip("scipy.stats")
    ab = torch.tensor([[1.5, 1.5], [3.0, 1.01], [2.0, 10.0], [50.0, 50.0], [1.0, 1.0], [1.0, 7.0], [30.0, 1.0],
                       [5000.0, 5000.0], [2e4, 3e5], [0.3, 40.0], [0.5, 0.5]], dtype=dtype)
    n = 20_000
    x = sample_beta(ab[:, 0].expand(n, -1), ab[:, 1].expand(n, -1), torch.Generator().manual_seed(3), method="cheng")
    assert x.dtype == dtype and ((x >= 0) & (x <= 1)).all()
    for k, (a, b) in enumerate(ab.tolist()):
        p = stats.kstest(x[:, k].double().numpy(), stats.beta(a, b).cdf).pvalue
        assert p > 1e-3, (a, b, p)  # fixed seed: a wrong law (e.g. a dropped swap) gives p ~ 0
    again = sample_beta(ab[:, 0].expand(n, -1), ab[:, 1].expand(n, -1), torch.Generator().manual_seed(3),
                        method="cheng")
    assert torch.equal(x, again)
    with pytest.raises(ValueError, match="cheng"):
        sample_beta(ab[:, 0], ab[:, 1], method="inverse")


@pytest.mark.parametrize("a, b", [(1.0, 1.0), (1.0, 3.0), (1.0, 1e5), (1.01, 1.01), (2.0, 2.0), (2.0, 500.0),
                                  (700.0, 800.0)])
def test_cheng_bb_envelope_dominates(a, b):
    # Rejection is exact iff the acceptance probability exp(h(U1)) never exceeds 1, where
    # h = gamma V - log 4 + alpha log(alpha / (b + W)) - 2 log U1 (Cheng 1978, BB with min(a, b) >= 1); it touches
    # 1 at the mode. Checked on a grid of U1 spanning (0, 1) in float64, with BB's lambda (1 at a = b = 1).
    alpha = a + b
    lam = math.sqrt((alpha - 2) / (2 * a * b - alpha)) if alpha > 2 else 1.0
    u = torch.cat((torch.logspace(-300, -1, 4000, dtype=torch.float64), torch.linspace(0.1, 0.9, 4000,
                   dtype=torch.float64), 1 - torch.logspace(-1, -15, 4000, dtype=torch.float64)))
    v = lam * torch.logit(u)
    h = (a + 1 / lam) * v - math.log(4) + alpha * (math.log(alpha) - torch.log(b + a * torch.exp(v))) - 2 * u.log()
    assert h.max().item() < 1e-9 and h.max().item() > -1e-3  # dominated, and tight (the envelope touches)


def test_thompson_samplers_share_the_posterior_law():
    # sampler="cheng" (default) and "gamma" draw theta_a from the same Beta posterior: compare their moments.
    counts = torch.tensor([0.0, 3.0, 40.0, 9.0], dtype=torch.float64)
    sums = torch.tensor([0.0, 1.0, 30.0, 9.0], dtype=torch.float64)
    draws = []
    for sampler in ("cheng", "gamma"):
        agent = ThompsonSampling(4, (50_000,), sampler=sampler, seed=4, dtype=torch.float64)
        agent.counts.copy_(counts), agent.sums.copy_(sums)
        draws.append(agent.scores())
    a, b = 1 + sums, 1 + counts - sums
    mean, var = a / (a + b), a * b / ((a + b) ** 2 * (a + b + 1))
    for theta in draws:
        assert torch.allclose(theta.mean(0), mean, atol=4e-3) and torch.allclose(theta.var(0), var, rtol=0.05)
    with pytest.raises(ValueError, match="sampler"):
        ThompsonSampling(4, sampler="normal")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ucb1_select_equals_argmax_of_scores(dtype):
    # select() maximises the index rescaled by 1/width (one fused op): same arms as argmax of scores().
    g = torch.Generator().manual_seed(0)
    agent = UCB1(6, (500,), dtype=dtype)
    for _ in range(3):
        agent.counts.copy_(torch.randint(0, 30, (500, 6), generator=g).to(dtype))
        agent.counts[:100, 0] = 0  # unplayed arms score +inf
        agent.sums.copy_(agent.counts * torch.rand(500, 6, generator=g, dtype=dtype)).round_()
        agent.plays = int(agent.counts.sum(-1).max())
        assert torch.equal(agent.select(), agent.scores().max(-1).indices)


def test_linucb_float32_tracks_float64():
    # float32 is exact enough: on the same stream of 1500 rank-one updates per instance the inverse stays close to
    # the float64 one and the arms chosen agree at almost every step.
    g = torch.Generator().manual_seed(1)
    theta = torch.randn(32, 5, 6, generator=g, dtype=torch.float64)
    agents = {dt: LinUCB(5, 6, (32,), dtype=dt) for dt in (torch.float32, torch.float64)}
    agree = 0
    for _ in range(1500):
        x = torch.randn(32, 6, generator=g, dtype=torch.float64)
        x = x / x.norm(dim=-1, keepdim=True)
        acts = {dt: ag.select(x.to(dt)) for dt, ag in agents.items()}
        agree += (acts[torch.float32] == acts[torch.float64]).float().mean().item()
        a = acts[torch.float64]
        r = (theta @ x.unsqueeze(-1)).squeeze(-1).gather(-1, a.unsqueeze(-1)).squeeze(-1)
        r = r + 0.1 * torch.randn(32, generator=g, dtype=torch.float64)
        for dt, ag in agents.items():
            ag.observe(a, r.to(dt), x.to(dt))  # both learn from the float64 agent's arms
    assert agree / 1500 > 0.99
    lo, hi = agents[torch.float32], agents[torch.float64]
    assert torch.allclose(lo.a_inv.double(), hi.a_inv, atol=1e-5) and torch.allclose(lo.theta.double(), hi.theta,
                                                                                         atol=1e-4)
    assert torch.allclose(hi.a_inv, hi.a_inv.transpose(-1, -2))  # the rank-one steps keep A^-1 exactly symmetric


def test_sherman_morrison_equals_inverse():
    g = torch.Generator().manual_seed(0)
    a = torch.eye(4, dtype=torch.float64).expand(3, 4, 4) * 2
    a_inv = torch.linalg.inv(a)
    for _ in range(50):
        x = torch.randn(3, 4, generator=g, dtype=torch.float64)
        a = a + x.unsqueeze(-1) * x.unsqueeze(-2)
        a_inv, _ = sherman_morrison(a_inv, x)
    assert torch.allclose(a_inv, torch.linalg.inv(a), atol=1e-12)


def test_linucb_is_ridge_regression():
    g = torch.Generator().manual_seed(0)
    agent = LinUCB(3, 4, (2,), alpha=0.5, l2=2.0, dtype=torch.float64)
    xs, acts, rs = [], [], []
    for _ in range(60):
        x = torch.randn(2, 4, generator=g, dtype=torch.float64)
        a = torch.randint(3, (2,), generator=g)
        r = torch.randn(2, generator=g, dtype=torch.float64)
        agent.observe(a, r, x)
        xs.append(x), acts.append(a), rs.append(r)
    xs, acts, rs = torch.stack(xs, 1), torch.stack(acts, 1), torch.stack(rs, 1)  # [B, T, ...]
    x_new = torch.randn(2, 4, generator=g, dtype=torch.float64)
    for b in range(2):
        for k in range(3):
            sel = acts[b] == k
            A = 2.0 * torch.eye(4, dtype=torch.float64) + xs[b, sel].T @ xs[b, sel]
            theta = torch.linalg.solve(A, xs[b, sel].T @ rs[b, sel])
            assert torch.allclose(agent.theta[b, k], theta, atol=1e-10)
            p = x_new[b] @ theta + 0.5 * torch.sqrt(x_new[b] @ torch.linalg.solve(A, x_new[b]))
            assert torch.allclose(agent.scores(x_new)[b, k], p, atol=1e-10)
    # [*B, T] updates in one call give the same state as T single steps.
    batch = LinUCB(3, 4, (2,), alpha=0.5, l2=2.0, dtype=torch.float64)
    batch.update(TensorDict({"action": acts, "observation": xs, ("next", "reward"): rs.unsqueeze(-1)}, [2, 60]))
    assert torch.allclose(batch.a_inv, agent.a_inv) and torch.allclose(batch.theta, agent.theta)
    assert torch.equal(batch.counts, agent.counts)
    # b is the sum of r x per arm; a_inv and theta are views of the state buffer, saved in state_dict
    b_ref = torch.zeros(2, 3, 4, dtype=torch.float64).index_put_((torch.arange(2).unsqueeze(1).expand(2, 60), acts),
                                                                  rs.unsqueeze(-1) * xs, accumulate=True)
    assert torch.allclose(agent.b, b_ref, atol=1e-12)
    clone = LinUCB(3, 4, (2,), alpha=0.5, l2=2.0, dtype=torch.float64)
    clone.load_state_dict(agent.state_dict())
    assert torch.equal(clone.a_inv, agent.a_inv) and torch.equal(clone.theta, agent.theta)
    assert torch.equal(clone.scores(x_new), agent.scores(x_new))


def _reward_stream(steps, batch, k, seed):
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(batch, k, generator=g, dtype=torch.float64)
    return (torch.rand(steps, batch, k, generator=g, dtype=torch.float64) < means).double()


@pytest.mark.parametrize("make", [lambda b: UCB1(5, b, dtype=torch.float64),
                                  lambda b: EpsilonGreedy(5, b, epsilon=0.0, ties="first", dtype=torch.float64)])
def test_batched_equals_loop(make):
    table = _reward_stream(120, 4, 5, seed=3)  # identical reward streams [T, B, K]
    batched = make((4,))
    singles = [make(()) for _ in range(4)]
    for t in range(120):
        a = batched.select()
        batched.observe(a, table[t].gather(-1, a.unsqueeze(-1)).squeeze(-1))
        for b, agent in enumerate(singles):
            ab = agent.select()
            assert ab.item() == a[b].item()
            agent.observe(ab, table[t, b, ab])
    assert all(torch.equal(s.counts, batched.counts[b]) for b, s in enumerate(singles))


def test_linucb_reuses_the_scored_products_exactly():
    """observe() after select() on the very same context reuses A^-1 x and x^T theta from the scores; the state must
    equal an agent that recomputes them (context passed as a copy) and the ridge solution."""
    g = torch.Generator().manual_seed(3)
    reuse, fresh = (LinUCB(4, 5, (3,), dtype=torch.float64) for _ in range(2))
    xs, acts, rs = [], [], []
    for _ in range(40):
        x = torch.randn(3, 5, generator=g, dtype=torch.float64)
        a = reuse.select(x)
        r = torch.randn(3, generator=g, dtype=torch.float64)
        reuse.observe(a, r, x)  # same tensor as scored: the cached path
        fresh.observe(a, r, x.clone())  # another tensor: products recomputed
        xs.append(x), acts.append(a), rs.append(r)
    assert torch.allclose(reuse.stats, fresh.stats, rtol=0, atol=1e-12)
    x, a = torch.stack(xs, 1), torch.stack(acts, 1)
    for b in range(3):
        for k in range(4):
            sel = a[b] == k
            theta = torch.linalg.solve(torch.eye(5, dtype=torch.float64) + x[b, sel].T @ x[b, sel],
                                       x[b, sel].T @ torch.stack(rs, 1)[b, sel])
            assert torch.allclose(reuse.theta[b, k], theta, atol=1e-10)
    # a context changed in place after scoring is not reused (its version moved), nor one scored before an update
    x = torch.randn(3, 5, generator=g, dtype=torch.float64)
    a = reuse.select(x)
    x.mul_(2.0)
    one = torch.ones(3, dtype=torch.float64)
    for _ in range(2):
        reuse.observe(a, one, x)
        fresh.observe(a, one, x.clone())
    assert torch.allclose(reuse.stats, fresh.stats, rtol=0, atol=1e-12)
    other = LinUCB(4, 5, (3,), dtype=torch.float64)
    other.observe(a, one, x)
    a = reuse.select(x)
    for agent in (reuse, fresh):  # the state changed (loaded in place) after scoring
        agent.load_state_dict(other.state_dict())
    reuse.observe(a, one, x)
    fresh.observe(a, one, x.clone())
    assert torch.allclose(reuse.stats, fresh.stats, rtol=0, atol=1e-12)


@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None, reason="torch.compile needs a C++ "
                    "compiler on CPU")
def test_linucb_compiled_equals_eager():
    from rlblocks.collectors.bandits import run_bandit
    from rlblocks.envs.bandits import ContextualBanditEnv

    out = {}
    for compiled in (False, True):
        env = ContextualBanditEnv.random(5, 6, (64,), seed=0)
        agent = LinUCB(5, 6, (64,), seed=0, compile=compiled)
        regret = run_bandit(env, agent, 150, record_every=150, progress=False)["regret"]
        out[compiled] = agent, regret
    (eager, r0), (comp, r1) = out[False], out[True]
    assert comp.compiled and not eager.compiled
    assert torch.allclose(comp.stats, eager.stats, atol=1e-4) and torch.equal(comp.counts, eager.counts)
    assert torch.allclose(r1, r0)  # the same arms every round (regret sums mu* - mu_a)


def test_linucb_batched_equals_loop():
    g = torch.Generator().manual_seed(0)
    theta, ctx = torch.randn(3, 3, 5, generator=g), torch.randn(80, 3, 5, generator=g)
    batched, singles = LinUCB(3, 5, (3,)), [LinUCB(3, 5) for _ in range(3)]
    for t in range(80):
        a = batched.select(ctx[t])
        mu = (theta @ ctx[t].unsqueeze(-1)).squeeze(-1)
        batched.observe(a, mu.gather(-1, a.unsqueeze(-1)).squeeze(-1), ctx[t])
        for b, agent in enumerate(singles):
            assert agent.select(ctx[t, b]).item() == a[b].item()
            agent.observe(a[b], mu[b, a[b]], ctx[t, b])


@pytest.mark.parametrize("make", [lambda b: ThompsonSampling(4, b, seed=5),
                                  lambda b: ThompsonSampling(4, b, prior="gaussian", seed=5),
                                  lambda b: EpsilonGreedy(4, b, epsilon=0.3, seed=5)])
def test_stochastic_agents_batch_of_one_equals_unbatched(make):
    # The generator is shared by the batch, so stochastic agents match a loop only at B = 1.
    table = _reward_stream(100, 1, 4, seed=0)
    one, none = make((1,)), make(())
    for t in range(100):
        a1, a0 = one.select(), none.select()
        assert a1.item() == a0.item()
        one.observe(a1, table[t, 0, a1])
        none.observe(a0, table[t, 0, a0])


@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("c", [1.0, 0.5])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ucb1_matches_mabwiser(c, seed, fused):
    mab_mod = pytest.importorskip("mabwiser.mab")
    if fused and not native_available():
        pytest.skip("fused=True needs Linux, a C++ compiler and ninja")
    k, steps = 6, 400
    table = _reward_stream(steps, 1, k, seed)[:, 0].numpy()  # [T, K]
    agent = UCB1(k, c=c, ties="first", dtype=torch.float64, fused=fused)  # lowest index on ties, as mabwiser
    ours = []
    for t in range(k):  # each arm once (mabwiser must be fitted before it predicts)
        a = agent.select().item()
        ours.append(a)
        agent.observe(torch.tensor(a), torch.tensor(table[t, a]))
    assert ours == list(range(k))
    mab = mab_mod.MAB(list(range(k)), mab_mod.LearningPolicy.UCB1(alpha=c), seed=seed)
    mab.fit(np.arange(k), table[np.arange(k), np.arange(k)])
    for t in range(k, steps):
        a, theirs = agent.select().item(), mab.predict()
        assert a == theirs, f"step {t}: ours {a}, mabwiser {theirs}"
        agent.observe(torch.tensor(a), torch.tensor(table[t, a]))
        mab.partial_fit([a], [table[t, a]])


def test_keys_batch_checks_and_errors():
    agent = UCB1(3, (2,))
    td = agent(TensorDict({}, [2]))
    assert td["action"].shape == (2,) and agent.out_keys == ["action"]
    agent.set_keys(action="arm", reward="r")
    td = agent(TensorDict({}, [2]))
    agent.update(TensorDict({"arm": td["arm"], "r": torch.ones(2)}, [2]))
    assert agent.counts.sum().item() == 2
    with pytest.raises(ValueError, match="batch_size"):
        agent(TensorDict({}, [3]))
    with pytest.raises(ValueError, match="unknown key"):
        agent.set_keys(context="x")
    with pytest.raises(ValueError, match="num_arms"):
        UCB1(1)
    with pytest.raises(ValueError, match="ties"):
        UCB1(3, ties="last")
    with pytest.raises(KeyError, match="set_keys"):
        LinUCB(3, 2, (2,))(TensorDict({}, [2]))
    with pytest.raises(ValueError, match=r"\[\*B, d\]"):
        LinUCB(3, 2, (2,)).select(torch.zeros(2, 3))
    agent.reset()
    assert agent.counts.sum().item() == 0 and agent.plays == 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_agents():
    for agent in (UCB1(4, (8,), device="cuda"), ThompsonSampling(4, (8,), device="cuda")):
        a = agent.select()
        agent.observe(a, torch.ones(8, device="cuda"))
        assert a.device.type == "cuda" and agent.counts.sum().item() == 8
    lin, x = LinUCB(4, 3, (8,), device="cuda"), torch.randn(8, 3, device="cuda")
    lin.observe(lin.select(x), torch.ones(8, device="cuda"), x)
    assert lin.a_inv.device.type == "cuda"
