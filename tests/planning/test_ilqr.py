"""ilqr: one step on a linear-quadratic problem is LQR, linearisations equal finite differences, box QP vs scipy,
batched equals per-element, control limits hold, and the pendulum swings up for every element of a batch."""

import math

import numpy as np
import pytest
import scipy.optimize
import torch

from rlblocks.envs.control import angle_normalize, cartpole_cost, cartpole_dynamics, pendulum_cost, pendulum_dynamics
from rlblocks.planning.box_qp import box_qp
from rlblocks.planning.ilqr import ilqr
from rlblocks.planning.linearize import linearize, quadratize, quadratize_final
from rlblocks.planning.lqr import lqr

F64 = dict(dtype=torch.float64)


def smooth_pendulum_cost(x, u):
    return 2 * (1 - torch.cos(x[..., 0])) + 0.1 * x[..., 1] ** 2 + 0.001 * u[..., 0] ** 2


def test_linear_quadratic_converges_in_one_iteration_to_lqr():
    g = torch.Generator().manual_seed(0)
    n, m, T = 3, 2, 12
    A, B = 0.6 * torch.randn(n, n, generator=g, **F64), torch.randn(n, m, generator=g, **F64)
    C, D = torch.eye(n, **F64), 0.5 * torch.eye(m, **F64)
    N, c, d = 0.1 * torch.randn(n, m, generator=g, **F64), torch.randn(n, generator=g, **F64), torch.randn(m, **F64)
    Cf = 3 * torch.eye(n, **F64)
    x0 = torch.randn(5, n, generator=g, **F64)

    def cost(x, u):
        return x @ C @ x + u @ D @ u + 2 * x @ N @ u + c @ x + d @ u

    res = ilqr(lambda x, u: A @ x + B @ u, cost, x0, torch.zeros(T, m, **F64), final_cost=lambda x: x @ Cf @ x,
               mu_init=0.0)
    sol = lqr(A, B, C, D, N=N, c=c, d=d, C_final=Cf, c_final=torch.zeros(n, **F64), horizon=T)
    assert (res["iterations"] == 1).all() and res["converged"].all()
    torch.testing.assert_close(res["K"], sol["K"].expand(5, T, m, n), atol=1e-10, rtol=0)
    torch.testing.assert_close(res["k"], sol["k"].expand(5, T, m), atol=1e-10, rtol=0)
    value = torch.einsum("bi,ij,bj->b", x0, sol["P"][0], x0) + x0 @ sol["p"][0] + sol["s"][0]
    torch.testing.assert_close(res["cost"], value, atol=1e-10, rtol=1e-12)
    torch.testing.assert_close(res["costs"][:, 1], res["cost"], atol=1e-12, rtol=0)
    x = x0
    for t in range(T):
        torch.testing.assert_close(res["x"][:, t], x, atol=1e-10, rtol=0)
        x = x @ A.mT + (-x @ sol["K"][t].mT + sol["k"][t]) @ B.mT


@pytest.mark.parametrize("system", ["pendulum", "cartpole"])
def test_linearisations_equal_finite_differences(system):
    dyn, cost, n = (pendulum_dynamics, pendulum_cost, 2) if system == "pendulum" else (
        cartpole_dynamics, cartpole_cost, 4)
    g = torch.Generator().manual_seed(1)
    x, u = torch.randn(3, 4, n, generator=g, **F64), 0.5 * torch.randn(3, 4, 1, generator=g, **F64)
    fx, fu = linearize(dyn, x, u)
    lx, lu, lxx, lux, luu = quadratize(cost, x, u)
    assert fx.shape == (3, 4, n, n) and fu.shape == (3, 4, n, 1) and lux.shape == (3, 4, 1, n)
    eps = 1e-6
    for i in range(n):
        e = torch.zeros(n, **F64)
        e[i] = eps
        torch.testing.assert_close(fx[..., i], (dyn(x + e, u) - dyn(x - e, u)) / (2 * eps), atol=1e-7, rtol=0)
        torch.testing.assert_close(lx[..., i], (cost(x + e, u) - cost(x - e, u)) / (2 * eps), atol=1e-6, rtol=0)
        gp, gm = quadratize(cost, x + e, u), quadratize(cost, x - e, u)
        torch.testing.assert_close(lxx[..., i], (gp[0] - gm[0]) / (2 * eps), atol=1e-5, rtol=0)
        torch.testing.assert_close(lux[..., 0, i], (gp[1] - gm[1])[..., 0] / (2 * eps), atol=1e-5, rtol=0)
    du = torch.tensor([eps], **F64)
    torch.testing.assert_close(fu[..., 0], (dyn(x, u + du) - dyn(x, u - du)) / (2 * eps), atol=1e-7, rtol=0)
    torch.testing.assert_close(lu[..., 0], (cost(x, u + du) - cost(x, u - du)) / (2 * eps), atol=1e-6, rtol=0)
    torch.testing.assert_close(luu[..., 0, 0], torch.full_like(luu[..., 0, 0], 0.002 if n == 2 else 0.02))
    # the autograd path for broadcasting functions gives the same numbers as vmap(jacrev)
    for a, b in zip((fx, fu, lx, lu, lxx, lux, luu),
                    (*linearize(dyn, x, u, vectorized=True), *quadratize(cost, x, u, vectorized=True)), strict=True):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    for vectorized in (False, True):
        fx_, fxx = quadratize_final(lambda z: (z**3).sum(-1), x, vectorized=vectorized)
        torch.testing.assert_close(fx_, 3 * x**2)
        torch.testing.assert_close(fxx, torch.diag_embed(6 * x))


def test_box_qp_equals_scipy():
    g = torch.Generator().manual_seed(2)
    M = torch.randn(20, 4, 4, generator=g, **F64)
    H = M @ M.mT + 0.1 * torch.eye(4, **F64)
    q = 3 * torch.randn(20, 4, generator=g, **F64)
    lo, hi = -torch.ones(20, 4, **F64), torch.rand(20, 4, generator=g, **F64)
    x, free, _ = box_qp(H, q, lo, hi)
    assert ((x >= lo) & (x <= hi)).all() and (~free).any()
    for i in range(20):
        Hi, qi = H[i].numpy(), q[i].numpy()
        ref = scipy.optimize.minimize(lambda z, Hi=Hi, qi=qi: 0.5 * z @ Hi @ z + qi @ z, np.zeros(4),
                                      jac=lambda z, Hi=Hi, qi=qi: Hi @ z + qi, method="L-BFGS-B",
                                      bounds=list(zip(lo[i].numpy(), hi[i].numpy(), strict=True)),
                                      options=dict(ftol=1e-15, gtol=1e-12))
        assert (0.5 * x[i] @ H[i] @ x[i] + q[i] @ x[i]).item() == pytest.approx(ref.fun, abs=1e-9)


def test_batch_equals_per_element_and_limits_hold():
    x0 = torch.tensor([[math.pi - 0.2, 0.0], [math.pi + 0.1, 0.5], [0.5, -1.0]], **F64)
    kw = dict(u_min=-2.0, u_max=2.0, max_iters=8, vectorized=True)
    res = ilqr(pendulum_dynamics, smooth_pendulum_cost, x0, torch.zeros(40, 1, **F64), **kw)
    assert (res["u"].abs() <= 2.0).all()
    assert (res["costs"].diff(dim=-1) <= 0).all()  # only decreasing steps are accepted
    for i in range(3):
        one = ilqr(pendulum_dynamics, smooth_pendulum_cost, x0[i], torch.zeros(40, 1, **F64), **kw)
        torch.testing.assert_close(one["u"], res["u"][i], atol=1e-9, rtol=0)
        assert one["iterations"] == res["iterations"][i]
    # vmap path (functions for one sample) equals the vectorised path
    slow = ilqr(pendulum_dynamics, smooth_pendulum_cost, x0, torch.zeros(40, 1, **F64), **{**kw, "vectorized": False})
    torch.testing.assert_close(slow["u"], res["u"], atol=1e-9, rtol=0)


def test_local_policy_reproduces_the_trajectory():
    x0 = torch.tensor([[math.pi - 0.3, 0.0], [1.0, 0.2]], **F64)
    res = ilqr(pendulum_dynamics, pendulum_cost, x0, torch.zeros(30, 1, **F64), u_min=-2.0, u_max=2.0, max_iters=5,
               vectorized=True)
    x = x0
    for t in range(30):
        torch.testing.assert_close(x, res["x"][:, t], atol=1e-10, rtol=0)
        u = (-(res["K"][:, t] @ x.unsqueeze(-1)).squeeze(-1) + res["k"][:, t]).clamp(-2, 2)
        x = pendulum_dynamics(x, u)


def test_input_errors():
    x0, u = torch.zeros(2, **F64), torch.zeros(5, 1, **F64)
    with pytest.raises(ValueError, match="horizon"):
        ilqr(pendulum_dynamics, pendulum_cost, x0, u, horizon=4)
    with pytest.raises(ValueError, match="u_min"):
        ilqr(pendulum_dynamics, pendulum_cost, x0, u, u_min=1.0, u_max=-1.0)
    with pytest.raises(ValueError, match="scalar"):
        ilqr(pendulum_dynamics, lambda x, u: x, x0, u)


@pytest.mark.slow
def test_pendulum_swings_up_for_every_batch_element():
    theta0 = math.pi + torch.linspace(-0.3, 0.3, 8, **F64)  # around hanging, both sides
    x0 = torch.stack([theta0, torch.linspace(-0.2, 0.2, 8, **F64)], -1)
    res = ilqr(pendulum_dynamics, smooth_pendulum_cost, x0, torch.zeros(100, 1, **F64), u_min=-2.0, u_max=2.0,
               max_iters=300, vectorized=True)
    angle = angle_normalize(res["x"][..., 0])
    assert res["converged"].all()
    assert (res["u"].abs() <= 2.0).all()
    assert (angle[:, -20:].abs() < 0.05).all() and (res["x"][:, -1, 1].abs() < 0.1).all()  # upright, at rest
    assert (angle[:, 0].abs() > 2.8).all()


def cartpole_swing_up(x0, *, max_iters):
    """iLQR on the cart-pole swing-up of envs.control over 2 s (T = 100, tau = 0.02), force limits +-10 N.

    Settings that converge: a light running cost (the default weights / 10 on the state, 0.01 on the force) and a
    heavy terminal cost ``cartpole_cost(x_T, 0)`` with weights 100 that asks for the cart upright and at rest at the
    origin. (With the default weights as the running cost, with or without a terminal cost of 100 times them,
    iLQR stalls in local minima: over T = 150, after 300 iterations half of six carts still swing.)
    Exactly hanging at rest is a stationary point of the cost for zero force (every gradient vanishes there by
    symmetry), so the starts are perturbed.
    """
    def cost(x, u):
        return cartpole_cost(x, u, weights=(0.1, 0.01, 1.0, 0.01), action_weight=0.01)

    def final_cost(x):
        return cartpole_cost(x, torch.zeros_like(x[..., :1]), weights=(100.0, 100.0, 100.0, 100.0), action_weight=0.0)

    return ilqr(cartpole_dynamics, cost, x0, torch.zeros(100, 1, **F64), final_cost=final_cost, u_min=-10.0,
                u_max=10.0, max_iters=max_iters, vectorized=True)


def hanging_cartpoles(batch):
    s = torch.linspace(-1, 1, batch, **F64)
    return torch.stack([0.5 * s, torch.zeros(batch, **F64), math.pi + 0.2 * s, -0.2 * s], -1)


def test_cartpole_ilqr_decreases_the_cost_at_every_iteration():
    x0 = hanging_cartpoles(4)
    res = cartpole_swing_up(x0, max_iters=8)
    assert (res["iterations"] == 8).all()  # every iteration found a decreasing step
    assert (res["costs"].diff(dim=-1) < 0).all(), res["costs"]
    assert (res["cost"] < 0.9 * res["costs"][:, 0]).all(), res["costs"]
    assert (res["u"].abs() <= 10.0).all()
    x = x0  # the returned trajectory is the rollout of the returned controls
    for t in range(100):
        torch.testing.assert_close(res["x"][:, t], x, atol=1e-10, rtol=0)
        x = cartpole_dynamics(x, res["u"][:, t])


@pytest.mark.slow
def test_cartpole_swings_up_and_comes_to_rest_for_every_batch_element():
    x0 = hanging_cartpoles(6)
    res = cartpole_swing_up(x0, max_iters=100)
    assert res["converged"].all(), res["iterations"]
    assert (res["u"].abs() <= 10.0).all()
    xT = res["x"][:, -1]
    assert (angle_normalize(res["x"][:, 0, 2]).abs() > 2.9).all()  # started hanging
    assert (angle_normalize(xT[:, 2]).abs() < 0.05).all(), xT  # upright (modulo full turns)
    assert (xT[:, [1, 3]].abs() < 0.05).all() and (xT[:, 0].abs() < 0.1).all(), xT  # at rest near the origin
    assert (angle_normalize(res["x"][:, -10:, 2]).abs() < 0.1).all()  # and already there 10 steps before the end
    # the pole cannot swing up with the cart standing still: the cart moves on the way
    assert (res["x"][:, :, 1].abs().amax(-1) > 0.5).all()
