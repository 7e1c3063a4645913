"""Soft value iteration and state-action visitation: closed forms, limits, Bellman residuals, Monte Carlo."""

import math

import pytest
import torch

from rlblocks.envs import gridworld, random_mdp
from rlblocks.planning import TabularMDP, occupancy, policy_evaluation, value_iteration
from rlblocks.planning.soft import soft_bellman_optimality, soft_value_iteration

F64 = torch.float64
CLIFF = [".......", ".......", ".......", "SXXXXXG"]


def _mdps():
    return {
        "random": random_mdp(12, 3, batch_shape=(2,), gamma=0.9, seed=0, dtype=F64),
        "cliff": gridworld(CLIFF, slip=0.1, gamma=0.9, dtype=F64),
    }


@pytest.fixture(scope="module")
def reference():
    """Soft values at tau = 0.2 by plain sweeps to 1e-12, once per MDP."""
    return {k: soft_value_iteration(m, temperature=0.2, tol=1e-12)["value"] for k, m in _mdps().items()}


def _entropy(logp):
    return -(logp.exp() * logp).sum(-1)


def _live(mdp):
    if mdp.terminal is None:
        return torch.ones(mdp.batch_shape + (mdp.num_states,), dtype=F64)
    return (~mdp.terminal).double()


# ------------------------------------------------------------------------------------------ closed forms


def test_one_state_closed_form():
    """One state, two actions, rewards r1, r2: V = tau log(e^{r1/tau} + e^{r2/tau}) / (1 - gamma)."""
    P = torch.ones(1, 2, 1, dtype=F64)
    R = torch.tensor([[1.0, 0.5]], dtype=F64)
    tau, gamma = 0.3, 0.8
    out = soft_value_iteration(TabularMDP(P, R, gamma), temperature=tau, tol=1e-12)
    lse = tau * math.log(math.exp(1.0 / tau) + math.exp(0.5 / tau))
    assert out["value"].item() == pytest.approx(lse / (1 - gamma), abs=1e-10)
    expected = torch.softmax(R / tau, -1)
    torch.testing.assert_close(out["policy"], expected)
    fh = soft_value_iteration(TabularMDP(P, R, 1.0), temperature=tau, horizon=3)
    assert fh["value"][:, 0].tolist() == pytest.approx([3 * lse, 2 * lse, lse])


@pytest.mark.parametrize("name", ["random", "cliff"])
def test_temperature_to_zero_approaches_hard_value_iteration(name):
    """V* <= V_tau <= V* + tau log(A) / (1 - gamma), so V_tau -> V* as tau -> 0."""
    mdp = _mdps()[name]
    v_star = value_iteration(mdp, tol=1e-12)["value"]
    gaps = []
    for tau in (1.0, 0.1, 0.01, 1e-3, 1e-4):
        v = soft_value_iteration(mdp, temperature=tau, method="policy", tol=1e-12)["value"]
        bound = tau * math.log(mdp.num_actions) / (1 - 0.9)
        assert (v - v_star).min() >= -1e-9
        assert (v - v_star).max() <= bound + 1e-9
        gaps.append((v - v_star).max().item())
    assert gaps == sorted(gaps, reverse=True) and gaps[-1] < 5e-3


@pytest.mark.parametrize("name", ["random", "cliff"])
@pytest.mark.parametrize("method", ["value", "policy"])
@pytest.mark.parametrize("sparse", [False, True])
def test_soft_bellman_residual_is_zero(name, method, sparse, reference):
    mdp = _mdps()[name]
    if sparse:
        mdp = TabularMDP(mdp.P.to_sparse(), mdp.R, mdp.gamma, mdp.initial, terminal=mdp.terminal)
    out = soft_value_iteration(mdp, temperature=0.2, method=method, tol=1e-11)
    assert out["converged"].all()
    residual = soft_bellman_optimality(mdp, out["value"], temperature=0.2) - out["value"]
    assert residual.abs().max() < 1e-9
    torch.testing.assert_close(out["value"], reference[name], atol=1e-8, rtol=0)
    assert (out["iterations"] < 20).all() if method == "policy" else (out["iterations"] > 100).all()


@pytest.mark.parametrize("name", ["random", "cliff"])
def test_soft_value_is_policy_evaluation_of_entropy_regularised_reward(name):
    """V_tau = V^pi for the reward r(s,a) + tau H(pi(.|s)), pi = softmax(Q / tau) (terminal states end it)."""
    mdp = _mdps()[name]
    tau = 0.5
    out = soft_value_iteration(mdp, temperature=tau, method="policy", tol=1e-12)
    bonus = tau * _entropy(out["log_policy"]) * _live(mdp)
    reg = TabularMDP(mdp.P, mdp.R + bonus.unsqueeze(-1), mdp.gamma, mdp.initial)
    v_pi = policy_evaluation(reg, out["policy"])["value"]
    torch.testing.assert_close(out["value"], v_pi, atol=1e-9, rtol=0)
    # and the soft policy beats any other policy on that regularised objective (here: the greedy one)
    greedy = value_iteration(mdp)["policy"]  # zero entropy: its regularised value is its plain value
    other = policy_evaluation(mdp, greedy)["value"]
    assert (out["value"] >= other - 1e-9).all()


def test_long_finite_horizon_converges_to_discounted():
    mdp = _mdps()["random"]
    disc = soft_value_iteration(mdp, temperature=0.3, tol=1e-12)
    fh = soft_value_iteration(mdp, temperature=0.3, horizon=400)
    assert fh["value"].shape == (2, 400, 12) and fh["policy"].shape == (2, 400, 12, 3)
    torch.testing.assert_close(fh["value"][:, 0], disc["value"], atol=1e-9, rtol=0)
    # V_t is non-increasing in t when rewards are non-negative (fewer steps to go)
    assert (fh["value"][:, :-1] >= fh["value"][:, 1:] - 1e-12).all()


def test_batched_equals_each_mdp_alone():
    mdp = _mdps()["random"]
    tau = torch.tensor([0.2, 1.0], dtype=F64)
    out = soft_value_iteration(mdp, temperature=tau, tol=1e-12)
    for b in range(2):
        one = soft_value_iteration(mdp[b], temperature=float(tau[b]), tol=1e-12)
        torch.testing.assert_close(out["value"][b], one["value"], atol=1e-10, rtol=0)
        assert out["iterations"][b] == one["iterations"]


# ------------------------------------------------------------------------------------------ visitation


def _monte_carlo_counts(mdp, policy_t, T, N, seed, episodic=True):
    """Per-trajectory discounted (s, a) counts of N sampled trajectories: [N, S, A]."""
    g = torch.Generator().manual_seed(seed)
    S, A = mdp.num_states, mdp.num_actions
    gamma = float(mdp.gamma)
    s = torch.multinomial(mdp.initial, N, replacement=True, generator=g)
    term = mdp.terminal if (episodic and mdp.terminal is not None) else torch.zeros(S, dtype=torch.bool)
    alive = ~term[s]
    counts = torch.zeros(N, S * A, dtype=F64)
    rows = torch.arange(N)
    for t in range(T):
        a = torch.multinomial(policy_t[t][s], 1, generator=g).squeeze(-1)
        counts.index_put_((rows, s * A + a), gamma**t * alive.double(), accumulate=True)
        s = torch.multinomial(mdp.P[s, a], 1, generator=g).squeeze(-1)
        alive = alive & ~term[s]
    return counts.reshape(N, S, A)


@pytest.mark.parametrize("episodic", [False, True])
def test_finite_horizon_counts_sum_to_horizon_and_match_monte_carlo(episodic):
    T = 12
    mdp = gridworld(CLIFF, slip=0.2, gamma=1.0, dtype=F64)
    out = soft_value_iteration(mdp, temperature=0.3, horizon=T, episodic=episodic)
    counts = occupancy(mdp, out["policy"], episodic=episodic)
    per_step = occupancy(mdp, out["policy"], episodic=episodic, per_step=True)
    torch.testing.assert_close(per_step.sum(0), counts)
    mc = _monte_carlo_counts(mdp, out["policy"], T, 20_000, seed=0, episodic=episodic)
    if not episodic:
        assert counts.sum().item() == pytest.approx(T, abs=1e-10)
        torch.testing.assert_close(per_step.sum((-1, -2)), torch.ones(T, dtype=F64))
    else:  # terminal states end the episode: the counts sum to the expected episode length (<= T)
        assert counts.sum().item() < T
        assert counts.sum().item() == pytest.approx(mc.sum((-1, -2)).mean().item(), abs=0.1)
    se = mc.std(0) / math.sqrt(mc.shape[0])
    assert ((mc.mean(0) - counts).abs() <= 5 * se + 1e-3).all()


def test_discounted_counts_match_monte_carlo_with_gamma():
    T, mdp = 8, random_mdp(6, 2, gamma=0.7, seed=3, dtype=F64)
    out = soft_value_iteration(mdp, temperature=0.5, horizon=T)
    counts = occupancy(mdp, out["policy"], episodic=True)
    assert counts.sum().item() == pytest.approx((1 - 0.7**T) / 0.3, abs=1e-10)
    mc = _monte_carlo_counts(mdp, out["policy"], T, 20_000, seed=1)
    assert ((mc.mean(0) - counts).abs() <= 5 * mc.std(0) / math.sqrt(20_000) + 1e-3).all()


def test_discounted_visitation_is_occupancy_and_long_horizon_limit():
    mdp = gridworld(CLIFF, slip=0.1, gamma=0.9, dtype=F64)
    pi = soft_value_iteration(mdp, temperature=0.1, method="policy")["policy"]
    d = occupancy(mdp, pi, episodic=True)
    live = (~mdp.terminal).double().unsqueeze(-1)
    torch.testing.assert_close(d, occupancy(mdp, pi) * live)
    torch.testing.assert_close(occupancy(mdp, pi, episodic=False), occupancy(mdp, pi))
    # a stationary policy over a long horizon: (1 - gamma) * counts -> d
    long = occupancy(mdp, pi, horizon=400, episodic=True)
    torch.testing.assert_close((1 - 0.9) * long, d, atol=1e-12, rtol=0)


@pytest.mark.parametrize("horizon", [None, 6])
def test_gradient_of_soft_value_is_visitation(horizon):
    """d/dr [c mu^T V_0] = visitation (c = 1 - gamma discounted, 1 finite): the identity MaxEnt IRL rests on."""
    mdp = gridworld(CLIFF, slip=0.1, gamma=0.9, dtype=F64)
    r = mdp.R.clone().requires_grad_(True)
    out = soft_value_iteration(mdp, temperature=0.4, horizon=horizon, reward=r, method="policy", tol=1e-12)
    v0 = out["value"] if horizon is None else out["value"][0]
    c = 0.1 if horizon is None else 1.0
    (grad,) = torch.autograd.grad(c * (mdp.initial * v0).sum(), r)
    torch.testing.assert_close(grad, occupancy(mdp, out["policy"].detach(), episodic=True), atol=1e-9, rtol=0)


# ------------------------------------------------------------------------------------------ errors


def test_errors_name_the_fix():
    mdp = _mdps()["cliff"]
    with pytest.raises(ValueError, match="temperature must be > 0"):
        soft_value_iteration(mdp, temperature=0.0)
    with pytest.raises(ValueError, match="horizon must be a positive"):
        soft_value_iteration(mdp, horizon=0)
    with pytest.raises(ValueError, match="method must be"):
        soft_value_iteration(mdp, method="newton")
    with pytest.raises(ValueError, match="finite horizon"):
        soft_value_iteration(TabularMDP(mdp.P, mdp.R, 1.0))
    with pytest.raises(ValueError, match="reward must broadcast"):
        soft_value_iteration(mdp, reward=torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="policy must be"):
        occupancy(mdp, torch.ones(mdp.num_states, 3, dtype=F64) / 3, episodic=True)
    pi_t = torch.ones(5, mdp.num_states, 4, dtype=F64) / 4
    with pytest.raises(ValueError, match="time steps but horizon"):
        occupancy(mdp, pi_t, horizon=4, episodic=True)
    with pytest.warns(RuntimeWarning, match="max_iters"):
        soft_value_iteration(mdp, max_iters=3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("sparse", [False, True])
def test_runs_on_cuda_and_agrees_with_cpu(sparse):
    mdp = gridworld(CLIFF, slip=0.1, gamma=0.9, dtype=F64, sparse=sparse)
    for kw in ({"method": "policy"}, {"method": "value"}, {"horizon": 9}):
        cpu, gpu = soft_value_iteration(mdp, temperature=0.3, **kw), soft_value_iteration(mdp.to("cuda"),
                                                                                         temperature=0.3, **kw)
        assert gpu["value"].device.type == "cuda"
        torch.testing.assert_close(gpu["value"].cpu(), cpu["value"], atol=1e-7, rtol=0)
        d_cpu = occupancy(mdp, cpu["policy"], episodic=True)
        torch.testing.assert_close(occupancy(mdp.to("cuda"), gpu["policy"], episodic=True).cpu(), d_cpu, atol=1e-7,
                                   rtol=0)
