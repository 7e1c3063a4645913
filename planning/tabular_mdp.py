"""The tabular MDP container: validated transition and reward tensors, batched over leading dims.

A finite discounted MDP (S, A, P, R, gamma, mu) (Puterman 1994, ch. 2) is held as

* ``P``: ``[*B, S, A, S]`` with ``P[..., s, a, s'] = P(s' | s, a)``, dense or torch sparse (COO/CSR);
* ``R``: ``[*B, S, A]`` expected rewards ``r(s, a)``; ``[*B, S, A, S]`` rewards ``r(s, a, s')`` are reduced
  to ``r(s, a) = sum_s' P(s'|s,a) r(s, a, s')``;
* ``gamma``: a scalar or ``[*B]``;
* ``initial``: ``[*B, S]`` start distribution ``mu`` (uniform when omitted);
* ``terminal``: an optional ``[*B, S]`` mask of absorbing states, used by :class:`TabularMDPEnv` to emit
  ``terminated``; the solvers need no special case because such states are absorbing with zero reward.

Every solver reads the MDP through :meth:`TabularMDP.expected_next` (the one place where dense and sparse
differ), so the Bellman operators in :mod:`rlblocks.planning.evaluation` work on both layouts.
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

__all__ = ["TabularMDP"]


def _row_sum_tol(dtype: torch.dtype) -> float:
    return 1e-8 if dtype == torch.float64 else 1e-4


def _to_csr(coo: Tensor) -> Tensor:
    # torch flags CSR as beta with a UserWarning on every conversion; the mat-vec we use is stable.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        csr = coo.to_sparse_csr()
        if max(csr.shape) < 2**31 and csr._nnz() < 2**31:
            # int32 indices: the CPU mat-vec runs ~2x faster (half the index bytes, MKL's LP64 kernel)
            csr = torch.sparse_csr_tensor(
                csr.crow_indices().int(), csr.col_indices().int(), csr.values(), csr.shape, check_invariants=False
            )
        return csr


def _renormalise_rows(P: Tensor) -> Tensor:
    if P.layout == torch.strided:
        return P / P.sum(-1, keepdim=True)
    P = P.to_sparse_coo().coalesce()
    idx, sums = P.indices(), torch.sparse.sum(P, dim=-1).to_dense()
    vals = P.values() / sums[tuple(idx[:-1])]
    return torch.sparse_coo_tensor(idx, vals, P.shape, check_invariants=False).coalesce()


def _locate(flat_index: int, shape: tuple[int, ...]) -> tuple[int, ...]:
    out = []
    for n in reversed(shape):
        out.append(flat_index % n)
        flat_index //= n
    return tuple(reversed(out))


class TabularMDP:
    """A batch of finite MDPs sharing S and A.

    Args:
        P: transition probabilities ``[*B, S, A, S]`` (dense, or a torch sparse tensor of that shape).
        R: rewards ``[*B, S, A]`` or ``[*B, S, A, S]``.
        gamma: discount, a float or a ``[*B]`` tensor, in [0, 1] (the discounted solvers need [0, 1)).
        initial: start distribution ``[*B, S]``; uniform when None.
        terminal: optional boolean mask ``[*B, S]`` of absorbing (episode-ending) states.
        meta: free-form description carried along (e.g. a gridworld's cell coordinates, for plotting).

    Raises:
        ValueError: on shape mismatches, negative probabilities, rows of P not summing to one (the
            worst ``(s, a)`` and its sum are named), or gamma / initial out of range.
    """

    def __init__(
        self,
        P: Tensor,
        R: Tensor,
        gamma: float | Tensor,
        initial: Tensor | None = None,
        *,
        terminal: Tensor | None = None,
        meta: dict | None = None,
    ) -> None:
        if not isinstance(P, Tensor) or not isinstance(R, Tensor):
            raise TypeError("P and R must be torch tensors; wrap numpy arrays with torch.as_tensor(...)")
        if P.dim() < 3:
            raise ValueError(f"P must be shaped [*B, S, A, S]; got {tuple(P.shape)}")
        if not P.dtype.is_floating_point:
            raise TypeError(f"P must be a floating tensor (float32 or float64); got {P.dtype}")
        self.is_sparse = P.layout != torch.strided
        *batch, S, A, S2 = P.shape
        if S != S2:
            raise ValueError(f"P must be [*B, S, A, S] with the same S twice; got {tuple(P.shape)}")
        self.batch_shape = torch.Size(batch)
        self.num_states, self.num_actions = S, A
        self.dtype, self.device = P.dtype, P.device

        if self.is_sparse:
            P = P.to_sparse_coo().coalesce()
            self._check_probabilities(P.values(), torch.sparse.sum(P, dim=-1).to_dense(), sparse=True)
            self._P_rows = self._block_matrix(P)
            self._P_rows_t = None
        else:
            self._check_probabilities(P, P.sum(-1), sparse=False)
        self.P = P

        R = R.to(device=self.device, dtype=self.dtype)
        if R.layout != torch.strided:
            R = R.to_dense()
        if tuple(R.shape) == tuple(P.shape):
            R = (P * R).sum(-1) if not self.is_sparse else torch.sparse.sum(P * R, dim=-1).to_dense()
        if tuple(R.shape) != (*batch, S, A):
            raise ValueError(
                f"R must be [*B, S, A] = {(*batch, S, A)} or [*B, S, A, S] like P; got {tuple(R.shape)}"
            )
        if not torch.isfinite(R).all():
            raise ValueError("R contains NaN or inf; rewards must be finite")
        self.R = R

        gamma = torch.as_tensor(gamma, dtype=self.dtype, device=self.device)
        if gamma.dim() == 0:
            gamma = gamma.expand(self.batch_shape)
        if gamma.shape != self.batch_shape:
            raise ValueError(f"gamma must be a scalar or shaped [*B] = {tuple(batch)}; got {tuple(gamma.shape)}")
        if ((gamma < 0) | (gamma > 1) | ~torch.isfinite(gamma)).any():
            raise ValueError(f"gamma must lie in [0, 1]; got {gamma.flatten()[:8].tolist()}")
        self.gamma = gamma.contiguous()

        if initial is None:
            initial = torch.full((*batch, S), 1.0 / S, dtype=self.dtype, device=self.device)
        initial = initial.to(device=self.device, dtype=self.dtype)
        if tuple(initial.shape) != (*batch, S):
            raise ValueError(f"initial must be shaped [*B, S] = {(*batch, S)}; got {tuple(initial.shape)}")
        if (initial < 0).any() or ((initial.sum(-1) - 1).abs() > _row_sum_tol(self.dtype)).any():
            raise ValueError("initial must be a probability vector over states (non-negative, summing to 1)")
        self.initial = initial

        if terminal is not None:
            terminal = terminal.to(device=self.device, dtype=torch.bool)
            if tuple(terminal.shape) != (*batch, S):
                raise ValueError(f"terminal must be a [*B, S] = {(*batch, S)} mask; got {tuple(terminal.shape)}")
        self.terminal = terminal
        self.meta = dict(meta or {})

    # ------------------------------------------------------------------ validation helpers
    def _check_probabilities(self, values: Tensor, row_sums: Tensor, *, sparse: bool) -> None:
        # one pass over P (torch.isfinite + any() made several, ~10x slower on a large dense P): min and max
        # propagate NaN, and an inf shows up in one of them
        lo, hi = torch.aminmax(values) if values.numel() else (values.new_zeros(()), values.new_zeros(()))
        if not (torch.isfinite(lo) & torch.isfinite(hi)):
            raise ValueError("P contains NaN or inf; transition probabilities must be finite")
        if lo < 0:
            raise ValueError(f"P has negative entries (min {lo.item():.3g}); transition probabilities must be >= 0")
        err = (row_sums - 1).abs()
        worst = int(err.flatten().argmax())
        if err.flatten()[worst] > _row_sum_tol(self.dtype):
            *b, s, a = _locate(worst, tuple(row_sums.shape))
            where = f"batch index {tuple(b)}, " if b else ""
            raise ValueError(
                f"rows of P must sum to 1 over the next state; the worst is {where}(s={s}, a={a}) with sum "
                f"{row_sums.flatten()[worst].item():.6g}. Normalise with P / P.sum(-1, keepdim=True)"
                + (" (sparse: every (s, a) needs at least one successor)" if sparse else "")
            )

    def _block_matrix(self, P: Tensor) -> Tensor:
        """A CSR matrix ``[prod(B) * S * A, prod(B) * S]``, block-diagonal over the batch.

        ``(P V)[b, s, a] = sum_s' P[b, s, a, s'] V[b, s']`` becomes one sparse mat-vec with ``V`` flattened.
        """
        idx, val = P.indices(), P.values()
        S, A = self.num_states, self.num_actions
        nb = len(self.batch_shape)
        b_flat = torch.zeros(idx.shape[1], dtype=torch.long, device=idx.device)
        for d, n in enumerate(self.batch_shape):
            b_flat = b_flat * n + idx[d]
        rows = (b_flat * S + idx[nb]) * A + idx[nb + 1]
        cols = b_flat * S + idx[nb + 2]
        nbatch = int(torch.tensor(self.batch_shape).prod()) if nb else 1
        coo = torch.sparse_coo_tensor(
            torch.stack([rows, cols]), val, (nbatch * S * A, nbatch * S), check_invariants=False
        )
        return _to_csr(coo.coalesce())

    # ------------------------------------------------------------------ the one layout-dependent op
    def expected_next(self, v: Tensor) -> Tensor:
        """``(P v)[*B, s, a] = sum_s' P(s'|s,a) v(s')`` for ``v`` shaped ``[*B, S]``."""
        if tuple(v.shape) != (*self.batch_shape, self.num_states):
            raise ValueError(f"v must be shaped {(*self.batch_shape, self.num_states)}; got {tuple(v.shape)}")
        S, A = self.num_states, self.num_actions
        if self.is_sparse:
            return torch.mv(self._P_rows, v.reshape(-1)).reshape(*self.batch_shape, S, A)
        return (self.P.reshape(*self.batch_shape, S * A, S) @ v.unsqueeze(-1)).reshape(*self.batch_shape, S, A)

    def expected_prev(self, w: Tensor) -> Tensor:
        """The adjoint of :meth:`expected_next`: ``(P^T w)[*B, s'] = sum_{s,a} w(s,a) P(s'|s,a)``."""
        if tuple(w.shape) != self.shape:
            raise ValueError(f"w must be shaped {self.shape}; got {tuple(w.shape)}")
        S, A = self.num_states, self.num_actions
        if self.is_sparse:
            if self._P_rows_t is None:
                self._P_rows_t = _to_csr(self._P_rows.to_sparse_coo().t().coalesce())
            return torch.mv(self._P_rows_t, w.reshape(-1)).reshape(*self.batch_shape, S)
        flat = w.reshape(*self.batch_shape, 1, S * A)
        return (flat @ self.P.reshape(*self.batch_shape, S * A, S)).reshape(*self.batch_shape, S)

    def policy_matrix(self, policy: Tensor) -> Tensor:
        """The dense state-to-state kernel ``P^pi[*B, s, s'] = sum_a pi(a|s) P(s'|s,a)``."""
        if self.is_sparse:
            P = self.P.to_dense()
        else:
            P = self.P
        return torch.einsum("...sa,...sat->...st", policy, P)

    # ------------------------------------------------------------------ conveniences
    @property
    def sweep_nbytes(self) -> int:
        """Bytes of P that one :meth:`expected_next` reads: the dense tensor, or the CSR values and indices."""
        if not self.is_sparse:
            return self.P.numel() * self.P.element_size()
        c = self._P_rows
        return sum(t.numel() * t.element_size() for t in (c.values(), c.col_indices(), c.crow_indices()))

    @property
    def shape(self) -> tuple[int, ...]:
        return (*self.batch_shape, self.num_states, self.num_actions)

    def to(self, *args, **kwargs) -> TabularMDP:
        """Move (and/or cast) every tensor, like ``Tensor.to``."""
        P = self.P.to(*args, **kwargs)
        initial = self.initial.to(*args, **kwargs)
        if P.dtype != self.dtype:
            # rows stochastic to float32 precision are not stochastic to float64's: re-normalise after a cast
            P, initial = _renormalise_rows(P), initial / initial.sum(-1, keepdim=True)
        return TabularMDP(
            P,
            self.R.to(*args, **kwargs),
            self.gamma.to(*args, **kwargs),
            initial,
            terminal=None if self.terminal is None else self.terminal.to(P.device),
            meta=self.meta,
        )

    def __getitem__(self, index) -> TabularMDP:
        """Index the batch dims (dense P only): ``mdp[3]`` is the fourth MDP of a ``[B]`` batch."""
        if self.is_sparse:
            raise TypeError("indexing a sparse TabularMDP's batch is not supported; build each MDP on its own")
        if not self.batch_shape:
            raise IndexError("this TabularMDP has no batch dimension to index")
        return TabularMDP(
            self.P[index],
            self.R[index],
            self.gamma[index],
            self.initial[index],
            terminal=None if self.terminal is None else self.terminal[index],
            meta=self.meta,
        )

    def __repr__(self) -> str:
        layout = "sparse" if self.is_sparse else "dense"
        return (
            f"TabularMDP(batch_shape={tuple(self.batch_shape)}, S={self.num_states}, A={self.num_actions}, "
            f"{layout}, dtype={self.dtype}, device={self.device})"
        )
