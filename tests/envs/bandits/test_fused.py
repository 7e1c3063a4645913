"""BanditEnv(fused=True): the Bernoulli law and independence of its SplitMix64 stream, exact replay from a seed, the
same chosen / optimal means as the tensor path, and errors that draw nothing."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from rlblocks._native import native_available
from rlblocks.envs.bandits import BanditEnv

pytestmark = pytest.mark.skipif(not native_available(), reason="needs Linux, a C++ compiler and ninja")

MEANS = [0.05, 0.3, 0.77, 0.999]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_pulls_follow_the_bernoulli_law_independently(dtype):
    n, steps = 8000, 30
    means = torch.tensor(MEANS, dtype=dtype).repeat(n, 1)  # contiguous [n, 4]
    env = BanditEnv(means, seed=0, fused=True)
    arm = torch.arange(n) % 4
    r = torch.stack([env.pull(arm)[0] for _ in range(steps)])  # [T, n]
    assert r.dtype == dtype and set(r.unique().tolist()) <= {0.0, 1.0}
    for a, mu in enumerate(MEANS):
        x = r[:, arm == a].double()
        se = (mu * (1 - mu) / x.numel()) ** 0.5
        assert abs(x.mean().item() - mu) < 4 * se + 1e-9, (a, x.mean().item(), mu)
    # consecutive steps and neighbouring instances of the same arm are uncorrelated
    x = r[:, arm == 1].double()
    z = (x - 0.3) / (0.3 * 0.7) ** 0.5
    lag_t = (z[1:] * z[:-1]).mean().item() * (z[1:].numel()) ** 0.5
    lag_i = (z[:, 1:] * z[:, :-1]).mean().item() * (z[:, 1:].numel()) ** 0.5
    assert abs(lag_t) < 4 and abs(lag_i) < 4, (lag_t, lag_i)


def test_fused_stream_replays_and_matches_the_tensor_means():
    def run(seed, fused, steps=40):
        env = BanditEnv.with_gap(5, 0.1, (64,), seed=seed, fused=fused)
        a = torch.arange(64) % 5
        return [torch.stack(x) for x in zip(*(env.pull(a) for _ in range(steps)), strict=True)]

    r0, c0, o0 = run(0, True)
    r1, c1, o1 = run(0, True)
    assert torch.equal(r0, r1)
    assert not torch.equal(r0, run(1, True)[0])
    _, ct, ot = run(0, False)  # another stream, the same means
    assert torch.equal(c0, ct) and torch.equal(o0, ot)
    env = BanditEnv.with_gap(5, 0.1, (64,), seed=0, fused=True)
    env.set_seed(3)
    first = env.pull(torch.zeros(64, dtype=torch.long))[0]
    env.set_seed(3)
    assert torch.equal(first, env.pull(torch.zeros(64, dtype=torch.long))[0])


def test_fused_env_errors_and_specs():
    env = BanditEnv(torch.full((6, 3), 0.5), seed=0, fused=True)
    fresh = BanditEnv(torch.full((6, 3), 0.5), seed=0, fused=True)
    with pytest.raises(ValueError, match="instance 4"):
        env.pull(torch.tensor([0, 1, 2, 0, 3, 1]))
    ok = torch.tensor([0, 1, 2, 0, 2, 1])
    assert torch.equal(env.pull(ok)[0], fresh.pull(ok)[0])  # the failed pull drew nothing
    with pytest.raises(ValueError, match="fused=False"):
        BanditEnv(torch.full((2, 3), 0.5), distribution="gaussian", fused=True)
    with pytest.raises(ValueError, match="fused=False"):
        BanditEnv(torch.full((2, 3), 0.5), common_random_numbers=True, fused=True)
    check_env_specs(BanditEnv(torch.full((4, 3), 0.5), seed=0, fused=True))


def _splitmix_uniforms(key: int, start: int, n: int):
    """The documented stream, computed independently in numpy: u_j = (mix64(key + j G) >> 11) 2^-53."""
    import numpy as np

    with np.errstate(over="ignore"):
        g = np.uint64(0x9E3779B97F4A7C15)
        z = np.uint64(key % 2**64) + (np.arange(start, start + n, dtype=np.uint64) * g)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return torch.from_numpy((z >> np.uint64(11)).astype(np.float64) * 2.0**-53)


def test_fused_stream_is_splitmix64_at_a_counter():
    n = 50
    means = torch.linspace(0.01, 0.99, 3 * n, dtype=torch.float64).view(n, 3)
    env = BanditEnv(means, seed=5, fused=True)
    a = torch.arange(n) % 3
    mu = means.gather(-1, a.unsqueeze(-1)).squeeze(-1)
    first, second = env.pull(a)[0], env.pull(a)[0]
    key = env._stream[0]
    assert env._stream[1] == 2 * n
    assert torch.equal(first, (_splitmix_uniforms(key, 0, n) < mu).double())
    assert torch.equal(second, (_splitmix_uniforms(key, n, n) < mu).double())


@pytest.mark.parametrize("distribution", ["sphere", "gaussian"])
def test_fused_contextual_pulls_follow_the_linear_model(distribution):
    from rlblocks.envs.bandits import ContextualBanditEnv

    n, k, d, sigma = 4000, 3, 5, 0.3
    env = ContextualBanditEnv.random(k, d, (n,), seed=0, noise_std=sigma, context_distribution=distribution,
                                     fused=True)
    theta = env.theta.double()
    a = torch.arange(n) % k
    xs, noise = [], []
    for _ in range(6):
        x = env.context.clone()
        reward, chosen, optimal = env.pull(a)
        mu = (theta @ x.double().unsqueeze(-1)).squeeze(-1)  # [n, K], computed by torch
        assert torch.allclose(chosen.double(), mu.gather(-1, a.unsqueeze(-1)).squeeze(-1), atol=1e-5)
        assert torch.allclose(optimal.double(), mu.amax(-1), atol=1e-5)
        noise.append((reward - chosen).double())
        xs.append(env.context.double())
    noise, xs = torch.cat(noise), torch.cat(xs)
    se = sigma / noise.numel() ** 0.5
    assert abs(noise.mean().item()) < 4 * se and abs(noise.std().item() / sigma - 1) < 0.03
    if distribution == "sphere":
        assert torch.allclose(xs.norm(dim=-1), torch.ones(len(xs), dtype=torch.float64), atol=1e-5)
    cov = xs.T @ xs / len(xs)  # isotropic, E[x x^T] = I / d for both distributions
    assert torch.allclose(cov, torch.eye(d, dtype=torch.float64) / d, atol=0.01)
    assert xs.mean(0).abs().max().item() < 4 / (d * len(xs)) ** 0.5 * 1.5


def test_fused_contextual_replays_and_checks_arms():
    from rlblocks.envs.bandits import ContextualBanditEnv

    def run(seed):
        env = ContextualBanditEnv.random(4, 3, (2, 50), seed=seed, fused=True)
        a = (torch.arange(100) % 4).view(2, 50)
        return torch.stack([torch.cat([env.pull(a)[0].view(-1), env.context.view(-1)]) for _ in range(20)])

    assert torch.equal(run(0), run(0)) and not torch.equal(run(0), run(1))
    env = ContextualBanditEnv.random(4, 3, (6,), seed=0, fused=True)
    x = env.context.clone()
    with pytest.raises(ValueError, match="instance 2"):
        env.pull(torch.tensor([0, 1, 7, 0, 1, 2]))
    assert torch.equal(env.context, x)  # the failed pull drew nothing
    check_env_specs(ContextualBanditEnv.random(4, 3, (5,), seed=0, fused=True))


def test_fused_contextual_stream_is_box_muller_of_splitmix64():
    import numpy as np

    from rlblocks.envs.bandits import ContextualBanditEnv

    n, k, d, sigma = 7, 3, 3, 0.5
    env = ContextualBanditEnv.random(k, d, (n,), seed=4, noise_std=sigma, dtype=torch.float64, fused=True)
    reward, chosen, _ = env.pull(torch.arange(n) % k)
    key, pairs = env._stream[0], (n * (d + 1) + 1) // 2
    assert env._stream[1] == pairs
    with np.errstate(over="ignore"):  # the documented stream: z = mix64(key + p G), w = mix64(z)
        def mix(z):
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            return z ^ (z >> np.uint64(31))

        z = mix(np.uint64(key % 2**64) + np.arange(pairs, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15))
        w = mix(z)
    u1 = ((z >> np.uint64(11)).astype(np.float64) + 0.5) * 2.0**-53
    u2 = (w >> np.uint64(11)).astype(np.float64) * 2.0**-53
    r = np.sqrt(-2 * np.log(u1))
    normals = torch.from_numpy(np.concatenate([r * np.cos(2 * np.pi * u2), r * np.sin(2 * np.pi * u2)]))
    assert torch.allclose(reward - chosen, sigma * normals[:n], atol=1e-9)
    nxt = normals[n:n * (d + 1)].view(n, d)
    assert torch.allclose(env.context, nxt / nxt.norm(dim=-1, keepdim=True), atol=1e-9)
