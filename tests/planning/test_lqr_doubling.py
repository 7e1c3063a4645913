"""The doubling DARE solver of lqr (issue 18): systems leave the batch when they stop, so each result is that of a
solve of the system alone (across the CPU chunks of 512 too), and the a-priori bound on ``max |P* - P_k|`` stops a
step before the difference rule while P is still within tol of the fixed point."""

import warnings

import pytest
import torch

from rlblocks.planning.lqr import lqr

F64 = dict(dtype=torch.float64)


def _systems(batch, n, m, seed):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(batch, n, n, generator=g, **F64) * (1.3 / n**0.5)
    B = torch.randn(batch, n, m, generator=g, **F64)
    Mc, Md = torch.randn(batch, n, n, generator=g, **F64), torch.randn(batch, m, m, generator=g, **F64)
    return A, B, Mc @ Mc.mT / n + 0.1 * torch.eye(n, **F64), Md @ Md.mT / m + 0.1 * torch.eye(m, **F64)


def test_each_system_of_a_large_batch_equals_its_solo_solve():
    A, B, C, D = _systems(530, 3, 2, seed=0)  # more than one CPU chunk of 512
    sol = lqr(A, B, C, D)
    assert sol["iterations"].unique().numel() > 1  # systems stop at different steps
    for i in (0, 1, 300, 511, 512, 529):
        one = lqr(A[i], B[i], C[i], D[i])
        assert one["iterations"].item() == sol["iterations"][i].item()
        torch.testing.assert_close(sol["P"][i], one["P"], atol=1e-12 * one["P"].abs().max().item(), rtol=0)
        torch.testing.assert_close(sol["K"][i], one["K"], atol=1e-12, rtol=0)


def test_the_bound_stops_a_step_early_and_p_is_within_tol_of_the_fixed_point():
    A, B, C, D = _systems(256, 6, 2, seed=1)
    sol = lqr(A, B, C, D)
    k = sol["iterations"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # tol=0 never converges: the max_iters warning
        ref = lqr(A, B, C, D, tol=0.0, max_iters=int(k.max()) + 3)["P"]  # three more doublings: the fixed point
        steps = [lqr(A, B, C, D, tol=0.0, max_iters=j)["P"] for j in range(int(k.max()) + 2)]
    scale = ref.abs().amax((-1, -2)).clamp_min(1.0)
    err = (sol["P"] - ref).abs().amax((-1, -2)) / scale
    assert (err <= 2e-13).all()  # tol 1e-13, and rounding
    # the difference rule alone, max |P_{k+1} - P_k| <= tol max(1, max |P_{k+1}|), fires at k + 1 or later
    stacked = torch.stack(steps)  # [steps, batch, n, n]
    change = (stacked[1:] - stacked[:-1]).abs().amax((-1, -2))
    diff_rule = change <= 1e-13 * stacked[1:].abs().amax((-1, -2)).clamp_min(1.0)
    first = diff_rule.float().argmax(0) + 1  # the first step at which it holds
    assert (first >= k).all() and (first > k).any()  # the bound was sooner for some systems, never later


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_doubling_equals_riccati_with_cross_terms(gamma):
    A, B, C, D = _systems(40, 4, 2, seed=2)
    N = 0.1 * torch.randn(40, 4, 2, generator=torch.Generator().manual_seed(3), **F64)
    dbl, ric = lqr(A, B, C, D, N=N, gamma=gamma), lqr(A, B, C, D, N=N, gamma=gamma, method="riccati")
    torch.testing.assert_close(dbl["K"], ric["K"], atol=1e-9, rtol=0)
    assert (dbl["residual"] < 1e-11).all()
