"""lqr: scipy's DARE, the double integrator, a brute-force QP, doubling = 2^k Riccati steps, Monte Carlo noise."""

import numpy as np
import pytest
import scipy.linalg
import torch
from torch.func import grad, jacrev

from rlblocks.planning.lqr import dare_residual, lqr

F64 = dict(dtype=torch.float64)


def random_systems(batch, n, m, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(batch, n, n, generator=g, **F64) / n**0.5 * 1.3  # often open-loop unstable
    B = torch.randn(batch, n, m, generator=g, **F64)  # generic B: (A, B) controllable
    Mc, Md = torch.randn(batch, n, n, generator=g, **F64), torch.randn(batch, m, m, generator=g, **F64)
    C = Mc @ Mc.mT / n + 0.1 * torch.eye(n, **F64)
    D = Md @ Md.mT / m + 0.1 * torch.eye(m, **F64)
    return A, B, C, D


def scipy_gains(A, B, C, D, N=None):
    Ks, Ps = [], []
    for i in range(A.shape[0]):
        a, b, c, d = (t[i].numpy() for t in (A, B, C, D))
        s = None if N is None else N[i].numpy()
        P = scipy.linalg.solve_discrete_are(a, b, c, d, s=s)
        K = np.linalg.solve(d + b.T @ P @ b, b.T @ P @ a + (0 if s is None else s.T))
        Ks.append(K)
        Ps.append(P)
    return torch.as_tensor(np.stack(Ks)), torch.as_tensor(np.stack(Ps))


@pytest.mark.parametrize("method", ["doubling", "riccati"])
def test_gains_equal_scipy_dare_batched(method):
    A, B, C, D = random_systems(32, 5, 2)
    sol = lqr(A, B, C, D, method=method)
    K, P = scipy_gains(A, B, C, D)
    assert sol.batch_size == torch.Size([32])
    torch.testing.assert_close(sol["K"], K, atol=1e-8, rtol=0)
    torch.testing.assert_close(sol["P"], P, atol=1e-8 * P.abs().max().item(), rtol=0)
    assert (sol["residual"] < 1e-10).all() and (sol["iterations"] > 0).all()


def test_cross_term_and_discount_equal_scipy():
    A, B, C, D = random_systems(8, 4, 2, seed=1)
    N = 0.1 * torch.randn(8, 4, 2, generator=torch.Generator().manual_seed(2), **F64)
    gamma = 0.9
    sol = lqr(A, B, C, D, N=N, gamma=gamma)
    # discounting = scaling A and B by sqrt(gamma) in the undiscounted DARE (N unchanged)
    K, P = scipy_gains(gamma**0.5 * A, gamma**0.5 * B, C, D, N=N)
    torch.testing.assert_close(sol["K"], K, atol=1e-8, rtol=0)
    torch.testing.assert_close(sol["P"], P, atol=1e-8 * P.abs().max().item(), rtol=0)


def test_double_integrator_gain_and_finite_horizon_convergence():
    dt = 0.1
    A = torch.tensor([[1.0, dt], [0.0, 1.0]], **F64)
    B = torch.tensor([[dt**2 / 2], [dt]], **F64)  # zero-order hold on a constant acceleration
    C, D = torch.eye(2, **F64), torch.eye(1, **F64)
    K_inf = lqr(A, B, C, D)["K"]
    torch.testing.assert_close(K_inf, torch.tensor([[0.917075, 1.635596]], **F64), atol=1e-6, rtol=0)
    errors = [(lqr(A, B, C, D, horizon=T)["K"][0] - K_inf).abs().max().item() for T in (10, 50, 100, 300)]
    assert all(e2 < e1 for e1, e2 in zip(errors, errors[1:], strict=False)) and errors[-1] < 1e-10


def test_scalar_one_step_by_hand():
    a, b, c, d = 1.2, 0.5, 2.0, 0.3
    sol = lqr(*(torch.tensor([[v]], **F64) for v in (a, b, c, d)), horizon=1)
    # P_1 = c; K_0 = b c a / (d + b^2 c); P_0 = c + a^2 c - (a b c)^2 / (d + b^2 c)
    assert sol["K"][0, 0, 0].item() == pytest.approx(b * c * a / (d + b * b * c), abs=1e-14)
    assert sol["P"][0, 0, 0].item() == pytest.approx(c + a * a * c - (a * b * c) ** 2 / (d + b * b * c), abs=1e-13)
    assert sol["P"][1, 0, 0].item() == c


def test_time_varying_with_all_terms_equals_brute_force_qp():
    T, n, m = 5, 3, 2
    g = torch.Generator().manual_seed(3)
    A, B = torch.randn(T, n, n, generator=g, **F64), torch.randn(T, n, m, generator=g, **F64)
    Mc, Md = torch.randn(T, n, n, generator=g, **F64), torch.randn(T, m, m, generator=g, **F64)
    C, D = Mc @ Mc.mT + torch.eye(n, **F64), Md @ Md.mT + torch.eye(m, **F64)
    N = 0.2 * torch.randn(T, n, m, generator=g, **F64)
    c, d, e = (torch.randn(T, k, generator=g, **F64) for k in (n, m, n))
    Cf, cf, gamma = torch.eye(n, **F64) * 2, torch.randn(n, generator=g, **F64), 0.95
    x0 = torch.randn(n, generator=g, **F64)
    sol = lqr(A, B, C, D, N=N, c=c, d=d, offset=e, C_final=Cf, c_final=cf, gamma=gamma, time_varying=True)

    def total(u):
        x, J = x0, 0.0
        for t in range(T):
            J = J + gamma**t * (x @ C[t] @ x + u[t] @ D[t] @ u[t] + 2 * x @ N[t] @ u[t] + c[t] @ x + d[t] @ u[t])
            x = A[t] @ x + B[t] @ u[t] + e[t]
        return J + gamma**T * (x @ Cf @ x + cf @ x)

    u0 = torch.zeros(T, m, **F64)
    hess = jacrev(jacrev(total))(u0).reshape(T * m, T * m)
    u_star = u0 - torch.linalg.solve(hess, grad(total)(u0).reshape(-1)).view(T, m)
    value = x0 @ sol["P"][0] @ x0 + sol["p"][0] @ x0 + sol["s"][0]
    assert value.item() == pytest.approx(total(u_star).item(), rel=1e-10)
    x = x0
    for t in range(T):  # the feedback policy reproduces the open-loop optimum
        u = -sol["K"][t] @ x + sol["k"][t]
        torch.testing.assert_close(u, u_star[t], atol=1e-9, rtol=0)
        x = A[t] @ x + B[t] @ u + e[t]


def test_batched_equals_loop_and_constant_equals_expanded():
    A, B, C, D = random_systems(6, 3, 2, seed=4)
    batched = lqr(A, B, C, D, horizon=7)
    for i in range(6):
        single = lqr(A[i], B[i], C[i], D[i], horizon=7)
        torch.testing.assert_close(batched["K"][i], single["K"], atol=1e-12, rtol=0)
    expanded = lqr(*(t.unsqueeze(1).expand(-1, 7, -1, -1) for t in (A, B, C, D)), time_varying=True)
    torch.testing.assert_close(expanded["P"], batched["P"], atol=1e-12, rtol=0)


def test_doubling_iterate_equals_2_to_the_k_riccati_steps():
    A, B, C, D = random_systems(1, 3, 1, seed=5)
    for k in (1, 2, 3):
        with pytest.warns(RuntimeWarning, match="max_iters"):
            doubled = lqr(A, B, C, D, max_iters=k, tol=0.0)
        # horizon T with terminal cost C is 2^k Riccati steps from P = 0
        torch.testing.assert_close(doubled["P"], lqr(A, B, C, D, horizon=2**k - 1)["P"][:, 0], atol=1e-10, rtol=0)


def test_noise_constant_and_discounted_stationary_terms():
    A, B, C, D = random_systems(4, 3, 2, seed=6)
    S = 0.1 * torch.eye(3, **F64)
    c = torch.randn(4, 3, generator=torch.Generator().manual_seed(7), **F64)
    inf = lqr(A, B, C, D, noise_cov=S, c=c, gamma=0.9)
    fin = lqr(A, B, C, D, noise_cov=S, c=c, gamma=0.9, horizon=300, C_final=torch.zeros(3, 3, **F64),
              c_final=torch.zeros(3, **F64))
    # gains ignore the noise and the linear terms (to rounding: with c the gains come from torch, without it from the
    # native kernel; backend="torch" makes both torch's, bit for bit)
    torch.testing.assert_close(inf["K"], lqr(A, B, C, D, gamma=0.9)["K"], atol=1e-13, rtol=0)
    torch.testing.assert_close(lqr(A, B, C, D, noise_cov=S, c=c, gamma=0.9, backend="torch")["K"],
                               lqr(A, B, C, D, gamma=0.9, backend="torch")["K"], atol=0, rtol=0)
    for key in ("K", "k", "P", "p", "s", "noise_cost"):
        torch.testing.assert_close(inf[key], fin[key][:, 0], atol=1e-9, rtol=1e-9)
    trace = (inf["P"] * S).sum((-1, -2))
    torch.testing.assert_close(inf["noise_cost"], 0.9 / 0.1 * trace, atol=1e-10, rtol=1e-10)


def test_expected_cost_monte_carlo():
    A, B, C, D = random_systems(1, 2, 1, seed=8)
    A, B, C, D = A[0], B[0], C[0], D[0]
    S, T, n_runs = torch.tensor([[0.2, 0.05], [0.05, 0.1]], **F64), 15, 40_000
    sol = lqr(A, B, C, D, horizon=T, noise_cov=S)
    x0 = torch.tensor([1.0, -0.5], **F64)
    g = torch.Generator().manual_seed(9)
    L = torch.linalg.cholesky(S)
    x, J = x0.expand(n_runs, 2), torch.zeros(n_runs, **F64)
    for t in range(T):
        u = -x @ sol["K"][t].mT
        J = J + ((x @ C) * x).sum(-1) + ((u @ D) * u).sum(-1)
        x = x @ A.mT + u @ B.mT + torch.randn(n_runs, 2, generator=g, **F64) @ L.mT
    J = J + ((x @ C) * x).sum(-1)
    expected = x0 @ sol["P"][0] @ x0 + sol["noise_cost"][0]
    stderr = J.std() / n_runs**0.5
    assert abs(J.mean() - expected) < 4 * stderr
    assert sol["noise_cost"][0] > 10 * stderr  # the noise term matters at this precision


def test_dtype_device_and_errors():
    A, B, C, D = (t.float() for t in random_systems(2, 3, 1, seed=10))
    sol = lqr(A, B, C, D)
    assert sol["K"].dtype == torch.float32 and sol["K"].device == A.device
    assert (dare_residual(sol["P"], A, B, C, D) < 1e-4).all()
    with pytest.raises(ValueError, match="positive definite"):
        lqr(A, B, C, -100 * D, horizon=3)
    with pytest.raises(ValueError, match=r"A must be shaped"):
        lqr(A[..., :2], B, C, D)
    with pytest.raises(ValueError, match="do not broadcast"):
        lqr(A, B, C[:1].expand(3, 3, 3), D)
    with pytest.raises(ValueError, match="horizon"):
        lqr(A, B, C, D, C_final=C)
    with pytest.raises(ValueError, match="method"):
        lqr(A, B, C, D, method="newton")


def test_not_stabilisable_warns():
    A = 1.5 * torch.eye(2, **F64)
    B = torch.tensor([[1.0], [0.0]], **F64)  # the second unstable mode is uncontrollable
    with pytest.warns(RuntimeWarning, match="stabilisable"):
        lqr(A, B, torch.eye(2, **F64), torch.eye(1, **F64), method="riccati", max_iters=200)
