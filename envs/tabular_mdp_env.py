"""A batched, seeded TorchRL environment that samples from a :class:`~rlblocks.planning.TabularMDP`.

Environment ``i`` of the batch holds a state ``s_i`` and, given an action ``a_i``, draws

    s'_i ~ P_i(. | s_i, a_i),    r_i = R_i(s_i, a_i) (the expected reward),    terminated_i = 1[s'_i in terminal_i]

from its own MDP (the MDP of a batched TabularMDP, or a copy of an unbatched one). ``done = terminated``;
truncation is left to TorchRL's ``StepCounter`` transform.

Sampling is by inversion: with ``u ~ U[0, 1)`` from the env's ``torch.Generator``, the next state is the
first successor ``s'`` (in increasing order) with ``F(s') = sum_{x <= s'} P(x | s, a) > u``. The cumulative
tables ``F`` are built once, in float64 on the CPU with a sequential sum, over the successors of each
``(s, a)`` only (padded to the largest out-degree), so a sparse P is never densified and a dense and a sparse
copy of the same MDP produce the same trajectories for the same seed. The last successor's ``F`` is set to
``+inf``, so rounding can never select a state of probability zero.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from ..planning.tabular_mdp import TabularMDP

__all__ = ["TabularMDPEnv", "cdf_table", "sample_from_table"]


def _padded_cdf(row: Tensor, col: Tensor, val: Tensor, n_rows: int, n_cols: int) -> tuple[Tensor, Tensor | None]:
    """Cumulative tables from the positive entries ``(row, col, val)`` sorted by ``(row, col)``.

    Returns ``cdf [n_rows, K]`` (float64, ``+inf`` from each row's last entry on) and ``succ [n_rows, K]``, the
    column of each entry (None when every row is full, i.e. ``succ[r, k] = k``).
    """
    counts = torch.bincount(row, minlength=n_rows)
    if (counts == 0).any():
        r = int((counts == 0).nonzero()[0])
        raise ValueError(f"row {r} of the probability table has no positive entry; every row must sum to 1")
    K = int(counts.max())
    start = torch.cumsum(counts, 0) - counts
    pos = torch.arange(row.numel()) - start[row]
    probs = torch.zeros(n_rows, K, dtype=torch.float64)
    probs[row, pos] = val.double()
    cdf = probs.cumsum(-1)
    cdf[torch.arange(K)[None, :] >= (counts - 1)[:, None]] = math.inf
    if K == n_cols and bool((counts == n_cols).all()):
        return cdf, None
    succ = torch.zeros(n_rows, K, dtype=torch.long)
    succ[row, pos] = col  # padding is never selected: cdf is +inf from each row's last entry on
    return cdf, succ


def cdf_table(probs: Tensor, *, dtype: torch.dtype | None = None) -> tuple[Tensor, Tensor | None]:
    """Inversion tables for the rows of a dense ``[N, C]`` probability matrix.

    Returns ``(cdf, succ)`` as :func:`sample_from_table` reads them, on ``probs``' device, in ``dtype``
    (default ``probs.dtype``).
    """
    n_rows, n_cols = probs.shape
    device, dtype = probs.device, dtype or probs.dtype
    dense = probs.detach().cpu().double()
    if bool((dense > 0).all()):
        cdf = dense.cumsum(-1)
        cdf[:, -1] = math.inf
        return cdf.to(device=device, dtype=dtype), None
    row, col = (dense > 0).nonzero(as_tuple=True)
    cdf, succ = _padded_cdf(row, col, dense[row, col], n_rows, n_cols)
    return cdf.to(device=device, dtype=dtype), None if succ is None else succ.to(device)


def _sparse_transition_table(mdp: TabularMDP) -> tuple[Tensor, Tensor | None]:
    """:func:`cdf_table` of the ``[prod(B) * S * A, S]`` rows of a sparse (coalesced COO) P, never densified."""
    P = mdp.P if mdp.P.layout == torch.sparse_coo and mdp.P.is_coalesced() else mdp.P.to_sparse_coo().coalesce()
    idx, val = P.indices().cpu(), P.values().cpu()
    S, A = mdp.num_states, mdp.num_actions
    rows = torch.zeros(idx.shape[1], dtype=torch.long)
    for d, n in enumerate((*mdp.batch_shape, S, A)):
        rows = rows * n + idx[d]
    keep = val > 0  # coalesced: sorted by (row, s'), so each row's successors are increasing
    cdf, succ = _padded_cdf(rows[keep], idx[-1][keep], val[keep], math.prod(mdp.batch_shape) * S * A, S)
    return cdf.to(device=mdp.device, dtype=mdp.dtype), None if succ is None else succ.to(mdp.device)


def sample_from_table(cdf: Tensor, succ: Tensor | None, rows: Tensor, u: Tensor) -> Tensor:
    """Draw one column per entry of ``rows`` by inversion: the first ``k`` with ``cdf[row, k] > u``."""
    k = (cdf[rows] <= u.unsqueeze(-1)).sum(-1)  # = searchsorted(right=True); a gather of K is O(K) anyway
    return k if succ is None else succ[rows, k]


class TabularMDPEnv(EnvBase):
    """A batched TorchRL environment sampling trajectories of a :class:`~rlblocks.planning.TabularMDP`.

    Args:
        mdp: the MDP (dense or sparse P, batched or not).

    Keyword Args:
        num_envs: number of independent copies. With an unbatched ``mdp`` the batch size is ``[num_envs]``
            (``[]`` when None); with a ``[*B]`` batched ``mdp`` it is ``[num_envs, *B]`` (``[*B]`` when None),
            and env ``(..., b)`` samples from MDP ``b``.
        observation: ``"index"`` (a long state index, ``Categorical(S)`` spec) or ``"onehot"`` (a float one-hot
            vector of length S in the MDP's dtype, ``OneHot(S)`` spec).
        device: where the env runs (default: the MDP's device; the MDP is moved there).
        seed: seed of the env's ``torch.Generator`` (default: drawn from torch's global RNG, so that
            ``torch.manual_seed`` makes it reproducible too).

    Keys: ``"observation"``, ``"action"`` (integer index in ``[0, A)``; a one-hot action is accepted too),
    ``("next", "reward")`` shaped ``[*batch, 1]``, ``("next", "done")`` and ``("next", "terminated")``.
    Partial resets follow TorchRL's ``"_reset"`` mask. Wrap with ``TransformedEnv(env, StepCounter(T))`` for a
    time limit (and call ``env.train()`` after ``append_transform``).
    """

    def __init__(
        self,
        mdp: TabularMDP,
        *,
        num_envs: int | None = None,
        observation: str = "index",
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        if not isinstance(mdp, TabularMDP):
            raise TypeError(f"mdp must be a rlblocks.planning.TabularMDP; got {type(mdp).__name__}")
        if observation not in ("index", "onehot"):
            raise ValueError(f"observation must be 'index' or 'onehot'; got {observation!r}")
        if num_envs is not None and (not isinstance(num_envs, int) or num_envs < 1):
            raise ValueError(f"num_envs must be a positive int or None; got {num_envs!r}")
        if device is not None and torch.device(device) != mdp.device:
            mdp = mdp.to(device)
        mdp_batch = tuple(mdp.batch_shape)
        batch_size = torch.Size(mdp_batch if num_envs is None else (num_envs, *mdp_batch))
        super().__init__(device=mdp.device, batch_size=batch_size)
        self.mdp = mdp
        self.observation_type = observation
        S, A = mdp.num_states, mdp.num_actions
        n_mdps = math.prod(mdp_batch)
        dev = mdp.device

        # which MDP of the (flattened) batch each env samples from
        self._mdp_index = torch.arange(n_mdps, device=dev).reshape(mdp_batch).expand(batch_size).reshape(-1)
        self._init_cdf, self._init_succ = cdf_table(mdp.initial.reshape(n_mdps, S))
        if mdp.is_sparse:
            self._cdf, self._succ = _sparse_transition_table(mdp)
        else:
            self._cdf, self._succ = cdf_table(mdp.P.reshape(n_mdps * S * A, S))
        self._reward = mdp.R.reshape(-1)
        self._terminal = None if mdp.terminal is None else mdp.terminal.reshape(-1)
        self._state = torch.zeros(batch_size, dtype=torch.long, device=dev)
        self._generator = torch.Generator(device=dev)

        if observation == "index":
            obs_spec = Categorical(S, shape=batch_size, dtype=torch.long, device=dev)
        else:
            obs_spec = OneHot(S, shape=(*batch_size, S), dtype=mdp.dtype, device=dev)
        self.observation_spec = Composite(observation=obs_spec, shape=batch_size, device=dev)
        self.action_spec = Categorical(A, shape=batch_size, dtype=torch.long, device=dev)
        self.reward_spec = Unbounded(shape=(*batch_size, 1), dtype=mdp.dtype, device=dev)
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(*batch_size, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(*batch_size, 1), dtype=torch.bool, device=dev),
            shape=batch_size,
            device=dev,
        )
        self.set_seed(seed)

    # ------------------------------------------------------------------ EnvBase hooks
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
        self._generator.manual_seed(int(seed))

    def _uniform(self) -> Tensor:
        n = self._mdp_index.numel()
        return torch.rand(n, generator=self._generator, device=self.device, dtype=self._cdf.dtype)

    def _observe(self, state: Tensor) -> Tensor:
        if self.observation_type == "index":
            return state.clone()
        return torch.nn.functional.one_hot(state, self.mdp.num_states).to(self.mdp.dtype)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        s0 = sample_from_table(self._init_cdf, self._init_succ, self._mdp_index, self._uniform())
        s0 = s0.reshape(self.batch_size)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None:
            s0 = torch.where(mask.reshape(self.batch_size), s0, self._state)
        self._state = s0
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            {"observation": self._observe(s0), "done": false, "terminated": false.clone()},
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        S, A = self.mdp.num_states, self.mdp.num_actions
        action = tensordict.get("action")
        if action.shape == (*self.batch_size, A) and (action.dtype == torch.bool or action.dtype.is_floating_point):
            action = action.argmax(-1)
        if action.shape != self.batch_size:
            raise ValueError(
                f"action must be a {tuple(self.batch_size)} tensor of indices in [0, {A}) (or one-hot "
                f"{(*self.batch_size, A)}); got shape {tuple(action.shape)}"
            )
        a = action.reshape(-1).long()
        if bool(((a < 0) | (a >= A)).any()):
            raise ValueError(f"actions must lie in [0, {A}); got min {int(a.min())}, max {int(a.max())}")
        rows = (self._mdp_index * S + self._state.reshape(-1)) * A + a
        nxt = sample_from_table(self._cdf, self._succ, rows, self._uniform())
        reward = self._reward[rows].reshape(*self.batch_size, 1)
        if self._terminal is None:
            terminated = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        else:
            terminated = self._terminal[self._mdp_index * S + nxt].reshape(*self.batch_size, 1)
        self._state = nxt.reshape(self.batch_size)
        return TensorDict(
            {
                "observation": self._observe(self._state),
                "reward": reward,
                "done": terminated,
                "terminated": terminated.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    # ------------------------------------------------------------------ inspection
    @property
    def state(self) -> Tensor:
        """The current state index of every env, ``[*batch]`` (a copy)."""
        return self._state.clone()

    def __repr__(self) -> str:
        return (
            f"TabularMDPEnv(batch_size={tuple(self.batch_size)}, S={self.mdp.num_states}, "
            f"A={self.mdp.num_actions}, observation={self.observation_type!r}, "
            f"{'sparse' if self.mdp.is_sparse else 'dense'}, device={self.device})"
        )
