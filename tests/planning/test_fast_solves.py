"""The fast paths of the tabular solvers (issue 18) give the answers of the plain ones: numpy's LAPACK for dense
solves, BiCGSTAB before the LU for large dense evaluations (and the LU after it where it stalls), the dense LU
after a few BiCGSTAB steps on small sparse MDPs, and value iteration's first sweep from zero without reading P."""

import warnings

import numpy as np
import pytest
import torch

from rlblocks.envs import gridworld, random_mdp
from rlblocks.planning import TabularMDP, policy_evaluation, policy_iteration, value_iteration
from rlblocks.planning.evaluation import KRYLOV_MIN_STATES
from rlblocks.planning.linalg import NUMPY_LU_MIN_STATES, dense_solve

pytestmark = pytest.mark.usefixtures("one_torch_thread")

F64 = torch.float64


def _maze(corridors: int, length: int) -> list[str]:
    """A snake maze (bench/tabular.py's): one long corridor, slow mixing, so BiCGSTAB stalls on it."""
    rows = []
    for i in range(corridors):
        rows.append("." * length)
        if i < corridors - 1:
            gap = length - 1 if i % 2 == 0 else 0
            rows.append("".join("." if j == gap else "#" for j in range(length)))
    rows[0] = "S" + rows[0][1:]
    rows[-1] = rows[-1][:-1] + "G" if corridors % 2 == 1 else "G" + rows[-1][1:]
    return rows


def _lu_value(mdp: TabularMDP, action: torch.Tensor) -> torch.Tensor:
    """V^pi by torch's own LU on the dense P^pi: the reference computed another way."""
    P = mdp.P.to_dense() if mdp.is_sparse else mdp.P
    idx = action[..., None, None].expand(*action.shape, 1, mdp.num_states)
    p_pi = P.gather(-2, idx).squeeze(-2)
    r_pi = mdp.R.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    eye = torch.eye(mdp.num_states, dtype=mdp.dtype)
    return torch.linalg.solve(eye - mdp.gamma.reshape(*mdp.batch_shape, 1, 1) * p_pi, r_pi)


@pytest.mark.parametrize("S", [50, NUMPY_LU_MIN_STATES])  # torch's LU, numpy's
@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("batch", [(), (2,)])
def test_dense_solve_equals_torch_solve(S, dtype, batch):
    g = torch.Generator().manual_seed(0)
    M = torch.randn(*batch, S, S, generator=g, dtype=dtype) / S**0.5 + 3 * torch.eye(S, dtype=dtype)
    b = torch.randn(*batch, S, generator=g, dtype=dtype)
    x = dense_solve(M, b)
    assert x.dtype == dtype and x.shape == b.shape
    torch.testing.assert_close(x, torch.linalg.solve(M, b))


def test_dense_solve_keeps_autograd_and_names_bad_input():
    M = (torch.eye(4, dtype=F64) * 3).requires_grad_()
    b = torch.ones(4, dtype=F64)
    dense_solve(M, b).sum().backward()  # torch's path: d(sum M^-1 b)/dM = -M^-T 1 (M^-1 b)^T
    torch.testing.assert_close(M.grad, torch.full((4, 4), -1 / 9, dtype=F64))
    for S in (3, NUMPY_LU_MIN_STATES):  # both LUs raise torch's error type
        with pytest.raises(torch.linalg.LinAlgError, match="singular"):
            dense_solve(torch.zeros(S, S, dtype=F64), torch.ones(S, dtype=F64))
    with pytest.raises(ValueError, match=r"M \[\*B, S, S\] and b \[\*B, S\]"):
        dense_solve(torch.eye(3, dtype=F64), torch.ones(4, dtype=F64))


def test_large_dense_evaluation_takes_bicgstab_and_equals_the_lu():
    S = KRYLOV_MIN_STATES
    mdp = random_mdp(S, 3, gamma=0.99, seed=1, dtype=F64)  # fast mixing: BiCGSTAB converges in a few steps
    action = torch.randint(3, (S,), generator=torch.Generator().manual_seed(2))
    out = policy_evaluation(mdp, action)
    assert 0 < out["iterations"].item() <= 3 + max(6, S // 300)
    torch.testing.assert_close(out["value"], _lu_value(mdp, action), atol=1e-11, rtol=0)
    assert out["residual"] < 1e-11


@pytest.mark.parametrize("sparse", [False, True])
def test_slow_mixing_maze_falls_back_to_the_lu_without_a_warning(sparse):
    mdp = gridworld(_maze(13, 80), gamma=0.99, sparse=sparse, dtype=F64)  # S = 1052 >= KRYLOV_MIN_STATES
    assert mdp.num_states >= KRYLOV_MIN_STATES
    action = torch.zeros(mdp.num_states, dtype=torch.long)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # BiCGSTAB stalls here: the LU must take over silently, not warn
        out = policy_evaluation(mdp, action)
    # sparse: the BiCGSTAB steps tried first; dense: 0, the LU gave the value
    assert (out["iterations"].item() > 0) == sparse
    if not sparse:  # BiCGSTAB was tried and left: with krylov=False the same LU value, bit for bit
        assert torch.equal(policy_evaluation(mdp, action, krylov=False)["value"], out["value"])
    torch.testing.assert_close(out["value"], _lu_value(mdp, action), atol=1e-12, rtol=0)
    assert out["residual"] < 1e-12


def test_policy_iteration_on_the_bicgstab_path_matches_pymdptoolbox():
    mdptoolbox_mdp = pytest.importorskip("mdptoolbox.mdp")
    mdp = random_mdp(KRYLOV_MIN_STATES, 4, gamma=0.99, seed=3, dtype=F64)
    ref = mdptoolbox_mdp.PolicyIteration(mdp.P.permute(1, 0, 2).contiguous().numpy(), mdp.R.numpy(), 0.99,
                                         eval_type=0)
    ref.run()
    ours = policy_iteration(mdp)
    assert ours["action"].tolist() == list(ref.policy)
    assert ref.iter == ours["iterations"].item() + 1
    np.testing.assert_allclose(ours["value"].numpy(), np.asarray(ref.V), rtol=0, atol=1e-10)


def test_value_iteration_from_zero_reads_p_once_per_sweep_after_the_first(monkeypatch):
    mdp = random_mdp(20, 3, gamma=0.9, seed=4, dtype=F64)
    reference = value_iteration(mdp, tol=1e-6, v0=torch.zeros(20, dtype=F64))  # the first sweep reads P here
    calls = []
    plain = TabularMDP.expected_next
    monkeypatch.setattr(TabularMDP, "expected_next", lambda self, v: calls.append(1) or plain(self, v))
    out = value_iteration(mdp, tol=1e-6)
    k = out["iterations"].item()
    assert k == reference["iterations"].item() > 1
    assert len(calls) == k  # sweeps 2..k and the returned Q(V): T 0 = max_a r needs no pass over P
    for key in ("value", "q", "action"):
        assert torch.equal(out[key], reference[key])


def test_sweep_nbytes_counts_what_a_sweep_reads():
    mdp = random_mdp(30, 4, gamma=0.9, seed=5, dtype=F64)
    assert mdp.sweep_nbytes == 30 * 4 * 30 * 8  # the dense float64 P
    sparse = TabularMDP(mdp.P.to_sparse(), mdp.R, mdp.gamma)
    nnz = int((mdp.P != 0).sum())
    # CSR [S * A, S] with int32 indices: values, column indices, S * A + 1 row pointers
    assert sparse.sweep_nbytes == nnz * 8 + nnz * 4 + (30 * 4 + 1) * 4
