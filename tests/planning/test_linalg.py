"""Batched linear algebra: the matrix shorthands by hand, matrix-free batched BiCGSTAB against a dense direct solve."""

import pytest
import torch

from rlblocks.envs import random_mdp
from rlblocks.planning import TabularMDP, bicgstab
from rlblocks.planning.linalg import mT, mv, sym

pytestmark = pytest.mark.usefixtures("one_torch_thread")

F64 = torch.float64


def test_bicgstab_solves_a_batch_of_nonsymmetric_systems():
    g = torch.Generator().manual_seed(0)
    M = torch.eye(30, dtype=F64) + 0.3 * torch.randn(4, 30, 30, generator=g, dtype=F64) / 30**0.5
    b = torch.randn(4, 30, generator=g, dtype=F64)
    x, iters, rel = bicgstab(lambda v: (M @ v.unsqueeze(-1)).squeeze(-1), b)
    torch.testing.assert_close(x, torch.linalg.solve(M, b), atol=1e-10, rtol=0)
    assert iters.shape == (4,) and (iters > 0).all() and (rel <= 1e-12).all()


def test_bicgstab_batch_elements_equal_solo_solves():
    g = torch.Generator().manual_seed(0)
    scales = torch.tensor([0.05, 0.5, 0.9], dtype=F64)[:, None, None]
    M = torch.eye(40, dtype=F64) + scales * torch.randn(3, 40, 40, generator=g, dtype=F64) / 40**0.5
    b = torch.randn(3, 40, generator=g, dtype=F64)

    # a row-wise mat-vec, which rounds identically with or without the batch (batched BLAS need not)
    def matvec(A):
        return lambda v: (A * v.unsqueeze(-2)).sum(-1)

    x, iters, _ = bicgstab(matvec(M), b, rtol=1e-10)
    assert len(set(iters.tolist())) == 3  # the elements converge at different steps
    for i in range(3):
        xi, it_i, _ = bicgstab(matvec(M[i]), b[i], rtol=1e-10)
        assert it_i.item() == iters[i].item()
        torch.testing.assert_close(x[i], xi, atol=0, rtol=0)
    # identical elements give identical answers
    x3, it3, _ = bicgstab(matvec(M[[2, 2, 2]]), b[[2, 2, 2]], rtol=1e-10)
    assert (it3 == iters[2]).all() and (x3 == x[2]).all()


def test_bicgstab_does_not_break_down_on_the_occupancy_system_with_a_uniform_start():
    # 1^T (I - gamma P^pi^T) = (1 - gamma) 1^T: the uniform right-hand side is a left eigenvector, which
    # makes the textbook shadow residual r_hat = r_0 orthogonal to every later residual (0/0 -> NaN).
    gamma = 0.95
    mdp = random_mdp(40, 4, branching=5, gamma=gamma, seed=10, dtype=F64)
    sparse = TabularMDP(mdp.P.to_sparse(), mdp.R, gamma)
    for seed in range(5):
        pi = torch.softmax(3 * torch.randn(40, 4, generator=torch.Generator().manual_seed(seed), dtype=F64), -1)
        rhs = (1 - gamma) * mdp.initial
        x, _, rel = bicgstab(lambda d, pi=pi: d - gamma * sparse.expected_prev(d.unsqueeze(-1) * pi), rhs)
        assert torch.isfinite(x).all() and rel <= 1e-12
        ref = torch.linalg.solve(torch.eye(40, dtype=F64) - gamma * mdp.policy_matrix(pi).T, rhs)
        torch.testing.assert_close(x, ref, atol=1e-13, rtol=0)


def test_bicgstab_float32():
    g = torch.Generator().manual_seed(2)
    M = torch.eye(15) + 0.4 * torch.randn(15, 15, generator=g) / 15**0.5
    b = torch.randn(15, generator=g)
    x, _, rel = bicgstab(lambda v: M @ v, b)
    assert x.dtype == torch.float32 and rel <= 1e-6
    torch.testing.assert_close(x, torch.linalg.solve(M, b), atol=1e-5, rtol=1e-5)


def test_matrix_shorthands_by_hand_and_over_a_batch():
    M = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=F64)
    assert mT(M).tolist() == [[1.0, 3.0], [2.0, 4.0]]
    assert mv(M, torch.tensor([1.0, -1.0], dtype=F64)).tolist() == [-1.0, -1.0]
    assert sym(M).tolist() == [[1.0, 2.5], [2.5, 4.0]]
    batch = torch.stack([M, 2 * M, -M])  # [3, 2, 2]: each matrix on its own
    v = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=F64)
    assert mv(batch, v).tolist() == [[1.0, 3.0], [4.0, 8.0], [-3.0, -7.0]]
    assert mT(batch)[1].tolist() == [[2.0, 6.0], [4.0, 8.0]] and sym(batch)[2].tolist() == [[-1.0, -2.5], [-2.5, -4.0]]
