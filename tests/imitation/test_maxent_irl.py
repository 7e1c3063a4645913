"""Tabular MaxEnt IRL: demo statistics by hand, the gradient against autograd and finite differences, the
objective against the expected causal log-likelihood, and the 4x7 cliff-world target (return ratio >= 0.99,
occupancy gap <= 0.02) from exact occupancies and from demonstrations sampled through TorchRL."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, ReplayBuffer

from rlblocks.envs import TabularMDPEnv, gridworld
from rlblocks.imitation.maxent_irl import (
    empirical_visitation,
    expert_feature_expectations,
    maxent_irl,
    maxent_irl_objective,
)
from rlblocks.planning import TabularMDP, occupancy, policy_evaluation
from rlblocks.planning.soft import soft_value_iteration

F64 = torch.float64
CLIFF = [".......", ".......", ".......", "SXXXXXG"]  # start bottom-left, goal bottom-right, pits between
TAU_EXPERT = 0.02  # the expert is soft-optimal for the true reward at this temperature


@pytest.fixture(autouse=True)
def _one_torch_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _cliff():
    return gridworld(CLIFF, slip=0.1, gamma=0.9, dtype=F64)


def _onehot_sa(mdp):
    S, A = mdp.num_states, mdp.num_actions
    return torch.eye(S * A, dtype=F64).reshape(S, A, S * A)


def _expert(mdp, horizon=None):
    return soft_value_iteration(mdp, temperature=TAU_EXPERT, horizon=horizon, method="policy")["policy"]


def _discounted_return(mdp, pi):
    return (mdp.initial * policy_evaluation(mdp, pi)["value"]).sum().item()


def _rollouts(mdp, pi, n, seed):
    """n expert episodes through TabularMDPEnv; rows stop changing once done (break_when_all_done)."""
    g = torch.Generator().manual_seed(seed)
    policy = TensorDictModule(lambda s: torch.multinomial(pi[s], 1, generator=g).squeeze(-1),
                              in_keys=["observation"], out_keys=["action"])
    env = TabularMDPEnv(mdp, num_envs=n, seed=seed)
    return env.rollout(200, policy, break_when_any_done=False, break_when_all_done=True)


# ------------------------------------------------------------------------------------------ demo statistics


def _hand_demos():
    """Two episodes in a flat buffer: (0,1) (1,0)|done, then (2,1) (0,0) cut short."""
    return TensorDict({"observation": torch.tensor([0, 1, 2, 0]), "action": torch.tensor([1, 0, 1, 0]),
                       ("next", "done"): torch.tensor([[False], [True], [False], [False]])}, batch_size=[4])


def test_empirical_visitation_by_hand():
    rho = empirical_visitation(_hand_demos(), 3, 2, gamma=0.5)
    expected = torch.tensor([[0.5 * 0.5, 0.5 * 1.0], [0.5 * 0.5, 0.0], [0.0, 0.5 * 1.0]], dtype=F64)
    torch.testing.assert_close(rho, expected)
    torch.testing.assert_close(empirical_visitation(_hand_demos(), 3, 2, gamma=0.5, discounted=True), 0.5 * expected)
    first = empirical_visitation(_hand_demos(), 3, 2, gamma=0.5, horizon=1)
    torch.testing.assert_close(first, torch.tensor([[0.0, 0.5], [0.0, 0.0], [0.0, 0.5]], dtype=F64))
    only = empirical_visitation(_hand_demos(), 3, 2, gamma=0.5, first_episode_only=True)
    torch.testing.assert_close(only, torch.tensor([[0.0, 1.0], [0.5, 0.0], [0.0, 0.0]], dtype=F64))


def test_demonstration_formats_agree():
    td = _hand_demos()
    ref = empirical_visitation(td, 3, 2, gamma=0.5)
    onehot = td.clone()
    onehot["observation"] = torch.nn.functional.one_hot(td["observation"], 3).float()
    rb = ReplayBuffer(storage=LazyTensorStorage(10))
    rb.extend(td)
    trajs = [(torch.tensor([0, 1]), torch.tensor([1, 0])), (torch.tensor([2, 0]), torch.tensor([1, 0]))]
    for demos in (onehot, rb, trajs, [td[:2], td[2:]]):
        torch.testing.assert_close(empirical_visitation(demos, 3, 2, gamma=0.5), ref)
    phi = torch.randn(3, 2, 4, dtype=F64)
    torch.testing.assert_close(expert_feature_expectations(td, phi, gamma=0.5), torch.einsum("sa,saf->f", ref, phi))
    phi_s = torch.randn(3, 4, dtype=F64)
    torch.testing.assert_close(expert_feature_expectations(td, phi_s, num_actions=2, gamma=0.5), ref.sum(-1) @ phi_s)


def test_sampled_visitation_converges_to_exact_occupancy():
    mdp = _cliff()
    pi = _expert(mdp)
    td = _rollouts(mdp, pi, 2000, seed=0)
    rho = empirical_visitation(td, mdp.num_states, 4, gamma=0.9, discounted=True, first_episode_only=True)
    assert (rho - occupancy(mdp, pi, episodic=True)).abs().max() < 0.01


# ------------------------------------------------------------------------------------------ the gradient


@pytest.mark.parametrize("horizon", [None, 7])
@pytest.mark.parametrize("state_only", [False, True])
def test_gradient_is_autograd_and_finite_difference_of_the_log_likelihood(horizon, state_only):
    mdp = _cliff()
    g = torch.Generator().manual_seed(0)
    S, A, F = mdp.num_states, 4, 5
    phi = torch.randn(S, F, generator=g, dtype=F64) if state_only else torch.randn(S, A, F, generator=g, dtype=F64)
    rho_e = occupancy(mdp, _expert(mdp, horizon), horizon=horizon, episodic=True)
    theta = torch.randn(F, generator=g, dtype=F64).requires_grad_(True)

    def objective(th):
        r = phi @ th
        r = r.unsqueeze(-1).expand(S, A) if state_only else r
        return maxent_irl_objective(mdp, r, rho_e, horizon=horizon, temperature=0.7), r

    out, r = objective(theta)
    (auto,) = torch.autograd.grad(out["log_likelihood"], theta, retain_graph=True)
    (analytic,) = torch.autograd.grad(r, theta, out["grad_reward"])  # phi^T (rho_E - rho_theta) / tau
    torch.testing.assert_close(analytic, auto, atol=1e-8, rtol=1e-6)
    eps, fd = 1e-5, torch.zeros(F, dtype=F64)
    with torch.no_grad():
        for i in range(F):
            e = torch.zeros(F, dtype=F64)
            e[i] = eps
            fd[i] = (objective(theta + e)[0]["log_likelihood"] - objective(theta - e)[0]["log_likelihood"]) / (2 * eps)
    torch.testing.assert_close(analytic, fd, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("horizon", [None, 7])
def test_objective_is_the_expected_causal_log_likelihood(horizon):
    """With exact rho_E, L = E_expert[sum_t gamma^t log pi_theta(a_t|s_t)] (normalised by 1 - gamma discounted)."""
    mdp = _cliff()
    expert = _expert(mdp, horizon)
    r = torch.randn(mdp.num_states, 4, generator=torch.Generator().manual_seed(1), dtype=F64)
    out = maxent_irl_objective(mdp, r, occupancy(mdp, expert, horizon=horizon, episodic=True), horizon=horizon,
                               temperature=0.5)
    logp = out["policy"].log()
    if horizon is None:
        expected = (occupancy(mdp, expert, episodic=True) * logp).sum()
    else:
        per_step = occupancy(mdp, expert, per_step=True, episodic=True)
        disc = 0.9 ** torch.arange(horizon, dtype=F64)
        expected = (per_step * logp * disc.reshape(-1, 1, 1)).sum()
    assert out["log_likelihood"].item() == pytest.approx(expected.item(), abs=1e-9)
    assert out["log_likelihood"] <= 0


# ------------------------------------------------------------------------------------------ the cliff world


def test_cliff_world_from_exact_occupancy_discounted():
    mdp = _cliff()
    expert = _expert(mdp)
    res = maxent_irl(mdp, _onehot_sa(mdp), occupancy(mdp, expert, episodic=True), iterations=300, tol=1e-4)
    m = res["metrics"]
    assert m["loss"][-1] < m["loss"][0] and len(m) < 300  # stopped on the feature-gap tolerance
    ratio = _discounted_return(mdp, res["policy"]) / _discounted_return(mdp, expert)
    gap = (res["visitation"] - occupancy(mdp, expert, episodic=True)).abs().max().item()
    assert ratio >= 0.99 and gap <= 0.02
    assert gap == pytest.approx(m["occupancy_gap"][-1].item(), abs=1e-3)


def test_cliff_world_from_exact_occupancy_finite_horizon():
    T, mdp = 15, gridworld(CLIFF, slip=0.1, gamma=1.0, dtype=F64)
    expert = _expert(mdp, T)
    n_e = occupancy(mdp, expert, horizon=T, episodic=True)
    res = maxent_irl(mdp, _onehot_sa(mdp), n_e, horizon=T, iterations=300, tol=1e-3)
    assert res["policy"].shape == (T, mdp.num_states, 4)
    n = occupancy(mdp, res["policy"], episodic=True)
    ratio = (n * mdp.R).sum() / (n_e * mdp.R).sum()
    assert ratio >= 0.99 and (n - n_e).abs().max() / T <= 0.02


def test_cliff_world_from_sampled_demonstrations_via_replay_buffer():
    mdp = _cliff()
    expert = _expert(mdp)
    td = _rollouts(mdp, expert, 1000, seed=1)
    done = td["next", "done"].squeeze(-1)
    td["mask"] = (done.long().cumsum(-1) - done.long()) == 0  # drop the repeated steps after each row's end
    rb = ReplayBuffer(storage=LazyTensorStorage(td.numel()))
    rb.extend(td.reshape(-1))
    res = maxent_irl(mdp, _onehot_sa(mdp), rb, iterations=200, demo_kwargs={"mask_key": "mask"})
    ratio = _discounted_return(mdp, res["policy"]) / _discounted_return(mdp, expert)
    gap = (res["visitation"] - occupancy(mdp, expert, episodic=True)).abs().max().item()
    assert ratio >= 0.99 and gap <= 0.02


def test_neural_reward_matches_the_expert():
    mdp = _cliff()
    expert = _expert(mdp)
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(mdp.num_states * 4, 32), torch.nn.Tanh(), torch.nn.Linear(32, 1))
    res = maxent_irl(mdp, _onehot_sa(mdp), occupancy(mdp, expert, episodic=True), reward_model=net, iterations=300)
    m = res["metrics"]
    assert "theta" not in res.keys() and m["loss"][-1] < m["loss"][0] and len(m) < 300
    ratio = _discounted_return(mdp, res["policy"]) / _discounted_return(mdp, expert)
    assert ratio >= 0.99 and m["occupancy_gap"][-1] <= 1e-4


def test_plain_gradient_ascent_also_converges():
    mdp = gridworld(["S..", ".XG"], slip=0.1, gamma=0.8, dtype=F64)
    expert = _expert(mdp)
    res = maxent_irl(mdp, _onehot_sa(mdp), occupancy(mdp, expert, episodic=True), optimizer="sgd", iterations=400,
                     tol=1e-3)
    assert res["metrics"]["occupancy_gap"][-1] <= 0.01
    assert torch.all(res["metrics"]["loss"][1:] <= res["metrics"]["loss"][:-1] + 1e-9)  # monotone on a concave L


def test_errors_name_the_fix():
    mdp = _cliff()
    phi, rho = _onehot_sa(mdp), torch.zeros(mdp.num_states, 4, dtype=F64)
    with pytest.raises(ValueError, match="one MDP"):
        maxent_irl(TabularMDP(mdp.P.expand(2, -1, -1, -1), mdp.R.expand(2, -1, -1), 0.9), phi, rho)
    with pytest.raises(ValueError, match="features must be"):
        maxent_irl(mdp, phi[:, :2], rho)
    with pytest.raises(ValueError, match="reward_model must be"):
        maxent_irl(mdp, phi, rho, reward_model="quadratic")
    with pytest.raises(ValueError, match="visitation tensor must be"):
        maxent_irl(mdp, phi, rho[:3])
    with pytest.raises(TypeError, match="demonstrations must be"):
        empirical_visitation(42, 3, 2)
    with pytest.raises(ValueError, match="indices must lie"):
        empirical_visitation([(torch.tensor([5]), torch.tensor([0]))], 3, 2)
    with pytest.raises(ValueError, match="pass num_actions"):
        expert_feature_expectations(_hand_demos(), torch.ones(3, 2, dtype=F64))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_runs_on_cuda_and_agrees_with_cpu():
    mdp = _cliff()
    expert = _expert(mdp)
    demos = _rollouts(mdp, expert, 200, seed=2)
    cpu = maxent_irl(mdp, _onehot_sa(mdp), demos, iterations=20, demo_kwargs={"first_episode_only": True})
    gpu = maxent_irl(mdp.to("cuda"), _onehot_sa(mdp).cuda(), demos.cuda(), iterations=20,
                     demo_kwargs={"first_episode_only": True})
    assert gpu["policy"].device.type == "cuda"
    torch.testing.assert_close(gpu["policy"].cpu(), cpu["policy"], atol=1e-8, rtol=0)
