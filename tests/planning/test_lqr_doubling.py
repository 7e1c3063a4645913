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


# --- the two implementations of the doubling (planning/lqr_doubling.py): the C++ kernel and batched torch ---------


@pytest.mark.parametrize("n,m", [(1, 1), (3, 2), (7, 3), (10, 4), (17, 5)])  # 7 and 17: sizes compiled at run time
def test_native_doubling_equals_the_torch_path(n, m):
    A, B, C, D = _systems(64, n, m, seed=10 + n)
    N = 0.05 * torch.randn(64, n, m, generator=torch.Generator().manual_seed(n), **F64)
    for kw in ({}, {"N": N, "gamma": 0.95}):
        nat, ref = lqr(A, B, C, D, backend="native", **kw), lqr(A, B, C, D, backend="torch", **kw)
        assert torch.equal(nat["iterations"], ref["iterations"])  # the same stopping steps
        scale = ref["P"].abs().amax((-1, -2), keepdim=True)
        assert ((nat["P"] - ref["P"]).abs() <= 1e-12 * scale).all()
        torch.testing.assert_close(nat["K"], ref["K"], atol=1e-11, rtol=0)
        assert (nat["residual"] < 1e-11).all()


def test_native_doubling_at_max_iters_and_on_overflow_matches_the_torch_path():
    from rlblocks.planning.lqr_doubling import doubling

    A, B, C, D = _systems(8, 4, 2, seed=4)
    G = B @ torch.linalg.solve(D, B.mT)
    for tol, iters in ((0.0, 3), (1e-13, 0)):  # never converges within max_iters: stopped there, not done
        nat = doubling(A.mT.contiguous(), G, C, tol, iters, backend="native")
        ref = doubling(A.mT.contiguous(), G, C, tol, iters, backend="torch")
        assert torch.equal(nat[1], ref[1]) and torch.equal(nat[2], ref[2]) and not nat[1].any()
        torch.testing.assert_close(nat[0], ref[0], atol=1e-9 * ref[0].abs().max().item(), rtol=0)
    # an unstabilisable system (an unstable mode B cannot reach) overflows: both paths raise lqr's diverged error
    A2 = torch.diag(torch.tensor([2.0, 0.5], **F64))[None]
    B2, C2, D2 = torch.tensor([[[0.0], [1.0]]], **F64), torch.eye(2, **F64)[None], torch.eye(1, **F64)[None]
    for backend in ("native", "torch"):
        with pytest.raises(ValueError, match="diverged"):
            lqr(A2, B2, C2, D2, backend=backend)


def test_backend_choice_and_its_errors():
    A, B, C, D = _systems(4, 3, 2, seed=5)
    with pytest.raises(ValueError, match="backend must be one of"):
        lqr(A, B, C, D, backend="fast")
    with pytest.raises(ValueError, match="float64 CPU tensors"):
        lqr(A.float(), B.float(), C.float(), D.float(), backend="native")
    Ag = A.clone().requires_grad_(True)
    for backend in ("auto", "native", "torch"):  # the doubling is not differentiable: the error names the fix
        with pytest.raises(ValueError, match="method='riccati'"):
            lqr(Ag, B, C, D, backend=backend)
    with torch.no_grad():
        torch.testing.assert_close(lqr(Ag, B, C, D)["K"], lqr(A, B, C, D)["K"], atol=0, rtol=0)
    K = lqr(Ag, B, C, D, method="riccati")["K"]  # ... and riccati's gain is differentiable
    K.sum().backward()
    assert Ag.grad is not None and torch.isfinite(Ag.grad).all() and Ag.grad.abs().sum() > 0
    # float32 under auto: the torch path, to float32 accuracy
    K32 = lqr(A.float(), B.float(), C.float(), D.float())["K"]
    torch.testing.assert_close(K32.double(), lqr(A, B, C, D)["K"], atol=1e-3, rtol=0)


def test_auto_warns_once_and_uses_torch_when_the_kernel_does_not_build(tmp_path, monkeypatch):
    import importlib

    from rlblocks._native import SharedLibrary

    mod = importlib.import_module("rlblocks.planning.lqr_doubling")
    bad = tmp_path / "broken.cpp"
    bad.write_text("this is not C++\n")
    monkeypatch.setenv("RLBLOCKS_NATIVE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(mod, "_kernel", SharedLibrary("broken", bad, ["-O0"], what="the test kernel",
                                                      fallback="use the other path"))
    monkeypatch.setattr(mod, "_build_failed", [])
    A, B, C, D = _systems(4, 3, 2, seed=6)
    with pytest.warns(RuntimeWarning, match="did not build"):
        K = lqr(A, B, C, D)["K"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once: no second attempt, no second warning
        K2 = lqr(A, B, C, D)["K"]
    torch.testing.assert_close(K, lqr(A, B, C, D, backend="torch")["K"], atol=0, rtol=0)
    assert torch.equal(K, K2)
    with pytest.raises(RuntimeError, match="(?s)compiling broken.cpp failed.*use the other path"):
        lqr(A, B, C, D, backend="native")
    assert not list((tmp_path / "cache").iterdir())  # the failed build left nothing behind


def test_shared_library_builds_once_into_its_cache(tmp_path, monkeypatch):
    from rlblocks._native import SharedLibrary

    src = tmp_path / "twice.cpp"
    src.write_text('extern "C" int twice(int x) { return 2 * x; }\n')
    monkeypatch.setenv("RLBLOCKS_NATIVE_DIR", str(tmp_path / "cache"))
    lib = SharedLibrary("twice", src, ["-O1"], what="t", fallback="f")
    assert lib().twice(21) == 42
    built = list((tmp_path / "cache").iterdir())
    assert len(built) == 1 and built[0].suffix == ".so"  # no temporary folder left
    stamp = built[0].stat().st_mtime_ns
    assert SharedLibrary("twice", src, ["-O1"], what="t", fallback="f").build() == built[0]
    assert built[0].stat().st_mtime_ns == stamp  # loaded from the cache, not rebuilt
    src.write_text('extern "C" int twice(int x) { return x + x; }\n')  # another source: another library
    assert SharedLibrary("twice", src, ["-O1"], what="t", fallback="f").build() != built[0]


def test_native_gains_equal_the_torch_formula_and_decline_an_indefinite_quu():
    from rlblocks.planning.lqr_doubling import native_gains

    A, B, C, D = _systems(6, 5, 3, seed=8)
    P = lqr(A, B, C, D, backend="torch")["P"]
    N = 0.05 * torch.randn(6, 5, 3, generator=torch.Generator().manual_seed(9), **F64)
    g = torch.linspace(0.8, 1.0, 6, **F64)
    for cross in (None, N):
        K, res = native_gains(P, A, B, C, D, cross, g)
        Quu = D + g[:, None, None] * B.mT @ P @ B
        Qux = g[:, None, None] * B.mT @ P @ A + (0 if cross is None else cross.mT)
        Qxx = C + g[:, None, None] * A.mT @ P @ A
        ref = torch.linalg.solve(Quu, Qux)
        torch.testing.assert_close(K, ref, atol=1e-12, rtol=0)
        ric = Qxx - Qux.mT @ ref
        expected = (ric - P).abs().amax((-1, -2)) / P.abs().amax((-1, -2)).clamp_min(1.0)
        torch.testing.assert_close(res, expected, atol=1e-13, rtol=0)
    # a batch broadcast from one shared A and B
    K1, _ = native_gains(P[:2], A[0], B[0], C[:2], D[:2], None, torch.ones(2, **F64))
    torch.testing.assert_close(K1, torch.linalg.solve(D[:2] + B[0].mT @ P[:2] @ B[0], B[0].mT @ P[:2] @ A[0]),
                               atol=1e-12, rtol=0)
    assert native_gains(P, A, B, C, -10 * D, None, g) is None  # Quu not positive definite: torch's error instead
