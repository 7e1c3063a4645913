"""Bad input to the planners gets an error (or, for a well-posed but unstable LQR optimum, a warning) that names the
cause: LQR stabilisability / detectability, iLQR NaNs (where and when), value iteration overflow."""

import math
import time
import warnings

import numpy as np
import pytest
import scipy.linalg
import torch

from rlblocks.planning.dynamic_programming import value_iteration
from rlblocks.planning.ilqr import ilqr
from rlblocks.planning.lqr import lqr
from rlblocks.planning.tabular_mdp import TabularMDP

F64 = dict(dtype=torch.float64)
NAN = float("nan")


def _systems(batch, n, m, seed):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(batch, n, n, generator=g, **F64) / n**0.5 * 1.3  # often open-loop unstable, (A, B) controllable
    B = torch.randn(batch, n, m, generator=g, **F64)
    Mc, Md = torch.randn(batch, n, n, generator=g, **F64), torch.randn(batch, m, m, generator=g, **F64)
    return A, B, Mc @ Mc.mT / n + 0.1 * torch.eye(n, **F64), Md @ Md.mT / m + 0.1 * torch.eye(m, **F64)


def _radius(A, B, K):
    """Spectral radius of each closed loop A - B K, by numpy."""
    return torch.as_tensor(np.abs(np.linalg.eigvals((A - B @ K).numpy())).max(-1))


# --- LQR --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["doubling", "riccati"])
def test_lqr_uncontrollable_unstable_mode_is_not_stabilisable(method):
    A = torch.diag(torch.tensor([1.2, 0.5], **F64))
    B = torch.tensor([[0.0], [1.0]], **F64)  # B reaches the stable mode only
    with pytest.raises(ValueError, match=r"diverged.*\(A, B\) is not stabilisable: the unstable mode\(s\) 1\.2 of A "
                                         r"cannot be reached from B.*gamma < 1 / \|lambda\|\^2 = 0\.6944"):
        lqr(A, B, torch.eye(2, **F64), torch.eye(1, **F64), method=method)
    # the discount the message names makes the cost finite, but no gain can stabilise that mode: a warning says so
    with pytest.warns(RuntimeWarning, match=r"spectral radius 1\.2 >= 1\) for the system: B cannot reach the unstable "
                                            r"mode\(s\) 1\.2 of A"):
        sol = lqr(A, B, torch.eye(2, **F64), torch.eye(1, **F64), method=method, gamma=0.69)
    assert torch.isfinite(sol["P"]).all() and sol["K"][0, 0] == 0  # the unreachable mode gets no gain


def test_lqr_names_the_bad_systems_of_a_batch():
    A, B, C, D = _systems(5, 2, 1, seed=3)
    A[3], B[3] = torch.diag(torch.tensor([1.2, 0.5], **F64)), torch.tensor([[0.0], [1.0]], **F64)
    with pytest.raises(ValueError, match=r"for 1 of 5 systems \(\[3\], flat indices into the batch \(5,\)\).*not "
                                         r"stabilisable for 1 of them \(system 3 shown\)"):
        lqr(A, B, C, D)
    C[3] = torch.zeros(2, 2, **F64)  # now the unstable mode is not penalised either: a finite optimum, K ignores it
    with pytest.warns(RuntimeWarning, match=r"closed loop A - B K is unstable \(spectral radius 1\.2 >= 1\) for 1 of 5 "
                                            r"systems \(\[3\],.*B cannot reach the unstable mode\(s\) 1\.2 .*C does "
                                            r"not penalise them either"):
        sol = lqr(A, B, C, D)
    rho = _radius(A, B, sol["K"])
    assert (rho[[0, 1, 2, 4]] < 1).all() and rho[3].item() == pytest.approx(1.2, abs=1e-12)


@pytest.mark.parametrize("method", ["doubling", "riccati"])
def test_lqr_non_detectable_mode_gives_k_zero_and_a_warning(method):
    A, B = torch.tensor([[1.2]], **F64), torch.tensor([[1.0]], **F64)
    C, D = torch.zeros(1, 1, **F64), torch.eye(1, **F64)  # the cost never sees the unstable state
    with pytest.warns(RuntimeWarning, match=r"spectral radius 1\.2 >= 1\) for the system: C does not penalise the "
                                            r"unstable mode\(s\) 1\.2 of A \(\(A, C\) is not detectable.*penalise them "
                                            r"in C"):
        sol = lqr(A, B, C, D, method=method)
    assert sol["K"].item() == 0 and sol["P"].item() == 0  # the optimum of the stated cost, returned as such
    assert _radius(A, B, sol["K"]).item() == pytest.approx(1.2, abs=1e-12)
    with warnings.catch_warnings():  # penalising the mode fixes it: no warning, a stabilising gain
        warnings.simplefilter("error")
        fixed = lqr(A, B, torch.eye(1, **F64), D, method=method)
    assert _radius(A, B, fixed["K"]).item() < 1
    # the finite horizon has no stability requirement: no warning there
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert (lqr(A, B, C, D, horizon=20)["K"] == 0).all()


def test_lqr_discount_that_lets_the_state_grow_warns():
    A, B, C, D = (torch.tensor([[v]], **F64) for v in (2.0, 1.0, 1.0, 100.0))
    with pytest.warns(RuntimeWarning, match=r"spectral radius 1\.98.*the discount makes letting the state grow "
                                            r"cheaper.*raise gamma"):
        sol = lqr(A, B, C, D, gamma=0.2)
    assert 1 < _radius(A, B, sol["K"]).item() < 1 / 0.2**0.5  # unstable, yet sqrt(gamma) (A - B K) is stable


@pytest.mark.parametrize("method", ["doubling", "riccati"])
def test_lqr_stabilisable_systems_are_unaffected(method):
    A, B, C, D = _systems(16, 4, 2, seed=11)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sol = lqr(A, B, C, D, method=method)
    for i in range(16):
        a, b, c, d = (t[i].numpy() for t in (A, B, C, D))
        P = scipy.linalg.solve_discrete_are(a, b, c, d)
        K = np.linalg.solve(d + b.T @ P @ b, b.T @ P @ a)
        np.testing.assert_allclose(sol["K"][i].numpy(), K, atol=1e-9, rtol=0)
        assert np.abs(np.linalg.eigvals(a - b @ K)).max() < 1
    # stable but far from normal (||A^16|| > 1 although rho = 0.99), B without effect: K = 0, still no warning
    A = torch.tensor([[0.99, 10.0], [0.0, 0.99]], **F64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sol = lqr(A, torch.zeros(2, 1, **F64), torch.eye(2, **F64), torch.eye(1, **F64), method=method)
    assert (sol["K"] == 0).all() and torch.linalg.matrix_power(A, 16).abs().sum(-1).max() > 1
    # and just unstable (1.0001, unpenalised) is caught
    with pytest.warns(RuntimeWarning, match=r"spectral radius 1\.0001 >= 1"):
        lqr(torch.tensor([[1.0001]], **F64), torch.ones(1, 1, **F64), torch.zeros(1, 1, **F64), torch.eye(1, **F64),
            method=method)


def test_lqr_unconverged_warning_says_whether_b_can_stabilise():
    A = 1.5 * torch.eye(2, **F64)
    B = torch.tensor([[1.0], [0.0]], **F64)
    with pytest.warns(RuntimeWarning, match=r"stopped at max_iters=50 .*not stabilisable: the unstable mode\(s\) "
                                            r"1\.5, 1\.5 of A cannot be reached"):
        lqr(A, B, torch.eye(2, **F64), torch.eye(1, **F64), method="riccati", max_iters=50)
    A, B, C, D = _systems(3, 3, 1, seed=5)
    with pytest.warns(RuntimeWarning, match=r"stopped at max_iters=1 .*\(A, B\) is stabilisable \(PBH test\): raise "
                                            r"max_iters"):
        lqr(A, B, C, D, max_iters=1, tol=0.0)


def test_lqr_non_finite_inputs_and_finite_horizon_overflow():
    A, B, C, D = _systems(2, 2, 1, seed=1)
    C[1, 0, 0] = NAN
    with pytest.raises(ValueError, match="must be finite: C has NaN or inf"):
        lqr(A, B, C, D)
    A = torch.diag(torch.tensor([3.0, 0.5], **F64))
    B = torch.tensor([[0.0], [1.0]], **F64)
    assert torch.isfinite(lqr(A, B, torch.eye(2, **F64), torch.eye(1, **F64), horizon=300)["P"]).all()
    with pytest.raises(ValueError, match=r"P overflowed to inf/NaN at t=\d+ .*shorten the horizon"):
        lqr(A, B, torch.eye(2, **F64), torch.eye(1, **F64), horizon=400)  # 9^(T - t) > 1.8e308


# --- iLQR -------------------------------------------------------------------------------------------------------------
A2 = torch.tensor([[1.0, 0.1], [0.0, 1.0]], **F64)
B2 = torch.tensor([[0.0], [0.1]], **F64)


def _linear(x, u):
    return A2 @ x + B2 @ u


def _quadratic(x, u):
    return x @ x + 0.01 * u @ u


X0 = torch.tensor([[3.0, 0.0], [1.0, 0.0], [-2.0, 0.5]], **F64)
U0 = torch.zeros(8, 1, **F64)


def test_ilqr_baseline_is_finite():
    res = ilqr(_linear, _quadratic, X0, U0, max_iters=5)
    assert torch.isfinite(res["cost"]).all() and (res["cost"] < res["costs"][:, 0]).all()


def test_ilqr_nan_inputs():
    x0 = X0.clone()
    x0[1, 1] = NAN
    with pytest.raises(ValueError, match=r"x0 = \[1\.0, nan\] has a NaN or inf entry for batch element 1 \(flat index "
                                         r"into the batch \(3,\)\): the initial states must be finite"):
        ilqr(_linear, _quadratic, x0, U0)
    u0 = U0.clone()
    u0[4, 0] = NAN
    with pytest.raises(ValueError, match=r"u_init has the NaN or inf control \[nan\] at time step 4"):
        ilqr(_linear, _quadratic, X0, u0)
    with pytest.raises(ValueError, match=r"u_init .*\[inf\] at time step 0"):
        ilqr(_linear, _quadratic, X0, torch.full((8, 1), math.inf, **F64))
    ilqr(_linear, _quadratic, X0, torch.full((8, 1), math.inf, **F64), u_max=1.0, max_iters=2)  # clipped: finite


def test_ilqr_dynamics_nan_in_the_initial_rollout_names_the_time_step():
    def drift(x, u):  # x_t = (t, 0): NaN from f(x_4) on (sqrt of 3.5 - 4)
        return x + torch.tensor([1.0, 0.0], **F64) + torch.sqrt(3.5 - x[0]) * 0 + u * 0

    with pytest.raises(ValueError, match=r"dynamics returned \[nan, nan\] at time step 4: f\(x_4, u_4\) is not "
                                         r"finite for finite x_4 = \[4\.0, 0\.0\].*batch element 0 .*in the rollout "
                                         r"of u_init"):
        ilqr(drift, _quadratic, torch.zeros(2, **F64).expand(3, 2), U0)


def test_ilqr_cost_nan_names_the_time_step_and_final_cost():
    def cost(x, u):  # NaN once x[0] > 1.5: the state of element 0 drifts there at t = 2
        return _quadratic(x, u) + torch.log(1.5 - x[0]) * 0

    def drift(x, u):
        return x + torch.tensor([1.0, 0.0], **F64) + u * 0

    with pytest.raises(ValueError, match=r"cost returned nan at time step 2 for finite x_2 = \[2\.0, 0\.0\]"):
        ilqr(drift, cost, torch.zeros(1, 2, **F64), U0)
    with pytest.raises(ValueError, match=r"final_cost returned nan for the finite x_8.*batch element 0"):
        ilqr(_linear, _quadratic, X0, U0, final_cost=lambda x: torch.sqrt(-x[0] - 10))


def test_ilqr_nan_in_the_line_search_names_the_iteration():
    def limited(x, u):  # defined for |u| <= 1 only; the unconstrained first step asks for more
        return _linear(x, u) + torch.sqrt(1 - u.abs()).sum() * 0

    with pytest.raises(ValueError, match=r"dynamics returned \[nan, nan\] at time step 0: .* batch element 0 .*in the "
                                         r"line search of iteration \d+ \(step size alpha=1\)"):
        ilqr(limited, _quadratic, X0, U0)
    res = ilqr(limited, _quadratic, X0, U0, u_min=-0.9, u_max=0.9, max_iters=5)  # within the domain: fine
    assert torch.isfinite(res["cost"]).all()


def test_ilqr_non_differentiable_cost_names_the_derivative():
    def kink(x, u):  # d sqrt(v^2)/dv is NaN at v = 0, where elements 0 and 1 start
        return _quadratic(x, u) + torch.sqrt(x[1] ** 2)

    with pytest.raises(ValueError, match=r"derivative dl/dx of cost is NaN or inf at time step 0 for batch element 0 "
                                         r".*backward pass of iteration 1.*not differentiable there"):
        ilqr(_linear, kink, X0, U0)


# --- value iteration --------------------------------------------------------------------------------------------------
def _mdp(scale=1.0, gamma=0.99, dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    P = torch.rand(6, 2, 6, generator=g, dtype=torch.float64)
    return TabularMDP((P / P.sum(-1, keepdim=True)).to(dtype),
                      (scale * torch.rand(6, 2, generator=g, dtype=torch.float64)).to(dtype), gamma)


def test_value_iteration_refuses_values_that_would_overflow(one_torch_thread):
    with pytest.raises(ValueError, match=r"would overflow torch.float32 for the MDP: its rewards \|R\| <= \d\.\d+e\+36 "
                                         r"and gamma = 0\.99.*rescale the rewards.*lower gamma, or use float64"):
        value_iteration(_mdp(1e37))
    # what it suggests works, and large-but-safe rewards solve as before: V scales with R
    ref = value_iteration(_mdp(1.0, dtype=torch.float64), tol=1e-10)
    big = value_iteration(_mdp(1e37, dtype=torch.float64), tol=1e27)
    torch.testing.assert_close(big["value"] / 1e37, ref["value"], atol=1e-8, rtol=0)
    assert torch.equal(big["action"], ref["action"])
    with pytest.raises(ValueError, match="gamma in \\[0, 1\\)"):  # gamma = 1: refused before any sweep
        value_iteration(_mdp(1.0, gamma=1.0))


def test_value_iteration_non_finite_start_or_rewards(one_torch_thread):
    mdp = _mdp()
    with pytest.raises(ValueError, match="v0 has NaN or inf entries"):
        value_iteration(mdp, v0=torch.tensor([0.0, NAN, 0, 0, 0, 0]))
    mdp.R = mdp.R.clone()
    mdp.R[2, 1] = math.inf  # changed after the constructor checked it
    with pytest.raises(ValueError, match=r"mdp\.R has NaN or inf entries \(changed after the TabularMDP was built\?\)"):
        value_iteration(mdp)


def test_value_iteration_divergence_is_named_not_blamed_on_max_iters(one_torch_thread):
    mdp = _mdp(gamma=0.9)
    mdp.P = 2 * mdp.P  # rows summing to 2 behind the constructor's back: gamma P expands, V grows to inf
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"value iteration diverged: the values of 1 of 1 MDPs became inf/NaN by sweep "
                                         r"\d+ .*gamma = 0\.9.*rows of P summing to more than 1"):
        value_iteration(mdp, max_iters=100_000)
    assert time.perf_counter() - start < 5  # stopped at the overflow (~150 sweeps), not after 100k
