"""A tabular policy as a TensorDict module: read a state index (or one-hot), write an action index.

For a probability table ``pi[*B, S, A]`` (``pi(a | s)``; one per MDP of a batched
:class:`~rlblocks.envs.TabularMDPEnv`, or a single ``[S, A]`` table shared by all envs):

* ``mode="greedy"``: ``a = argmax_a pi(a | s)`` (the first maximiser on ties);
* ``mode="sample"``: ``a ~ pi(. | s)``, drawn by inversion, ``a = min{k : sum_{j <= k} pi(j | s) > u}`` with
  ``u ~ U[0, 1)`` from ``generator`` (torch's global RNG when None); actions of probability zero are never drawn.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor

from ..envs.tabular_mdp_env import cdf_table, sample_from_table

__all__ = ["TabularPolicy"]


class TabularPolicy(TensorDictModuleBase):
    """Act from a ``[S, A]`` or ``[*B, S, A]`` table of action probabilities.

    Args:
        table: ``pi[*B, S, A]``, rows non-negative and summing to one (e.g. ``value_iteration(mdp)["policy"]``).

    Keyword Args:
        mode: ``"greedy"`` (argmax) or ``"sample"`` (a categorical draw).
        in_key: the observation, a long state index ``[..., *B]`` or a one-hot ``[..., *B, S]`` (float or bool).
        out_key: where the action index ``[..., *B]`` (long) is written.
        generator: a ``torch.Generator`` for ``mode="sample"`` (draws happen on its device, then move).

    With a batched table the trailing dims of the observation's index must equal ``B`` (env ``(..., b)``
    follows ``pi[b]``), as for a :class:`~rlblocks.envs.TabularMDPEnv` built on a ``[*B]`` batched MDP.
    """

    def __init__(
        self,
        table: Tensor,
        *,
        mode: str = "greedy",
        in_key: NestedKey = "observation",
        out_key: NestedKey = "action",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(table, Tensor) or not table.dtype.is_floating_point or table.dim() < 2:
            raise TypeError(
                "table must be a floating [*B, S, A] tensor of action probabilities; for [*B, S] action indices "
                "pass torch.nn.functional.one_hot(actions, A).float()"
            )
        if mode not in ("greedy", "sample"):
            raise ValueError(f"mode must be 'greedy' or 'sample'; got {mode!r}")
        tol = 1e-8 if table.dtype == torch.float64 else 1e-4
        if not torch.isfinite(table).all() or (table < 0).any() or ((table.sum(-1) - 1).abs() > tol).any():
            raise ValueError("table rows must be distributions over actions (finite, non-negative, summing to 1)")
        self.in_keys, self.out_keys = [in_key], [out_key]
        self.mode, self.generator = mode, generator
        *batch, S, A = table.shape
        self.table_batch_shape = torch.Size(batch)
        self.num_states, self.num_actions = S, A
        flat = table.detach().reshape(-1, A)
        cdf, succ = cdf_table(flat)
        self.register_buffer("table", table.detach().clone())
        self.register_buffer("greedy_action", flat.argmax(-1))
        self.register_buffer("_cdf", cdf)
        self.register_buffer("_succ", succ)

    @classmethod
    def from_solution(cls, solution: TensorDictBase, **kwargs) -> TabularPolicy:
        """The policy of a planner's output, e.g. ``TabularPolicy.from_solution(value_iteration(mdp))``.

        Reads the ``"policy"`` entry ``[*B, S, A]`` of the TensorDict returned by
        :func:`~rlblocks.planning.value_iteration` or :func:`~rlblocks.planning.policy_iteration`.
        """
        if "policy" not in solution.keys():
            raise KeyError("the solution has no 'policy' entry; pass the output of value_iteration/policy_iteration")
        return cls(solution.get("policy"), **kwargs)

    def _state_index(self, obs: Tensor) -> Tensor:
        if obs.dtype.is_floating_point or obs.dtype == torch.bool:
            if obs.shape[-1:] != (self.num_states,):
                raise ValueError(f"a one-hot observation must end in S={self.num_states}; got {tuple(obs.shape)}")
            return obs.argmax(-1)
        return obs.long()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        idx = self._state_index(tensordict.get(self.in_keys[0]))
        nb = len(self.table_batch_shape)
        if nb and idx.shape[idx.dim() - nb :] != self.table_batch_shape:
            raise ValueError(
                f"a table batched as {tuple(self.table_batch_shape)} needs observations whose trailing dims are "
                f"{tuple(self.table_batch_shape)}; got {tuple(idx.shape)}. Use one [S, A] table for copies of "
                "one MDP"
            )
        n_tables = math.prod(self.table_batch_shape)
        table_id = torch.arange(n_tables, device=idx.device)
        rows = (idx.reshape(-1, n_tables) + table_id * self.num_states).reshape(-1)
        if self.mode == "greedy":
            action = self.greedy_action[rows]
        else:
            gen = self.generator
            u_device = gen.device if gen is not None else rows.device
            u = torch.rand(rows.shape, generator=gen, device=u_device, dtype=self._cdf.dtype).to(rows.device)
            action = sample_from_table(self._cdf, self._succ, rows, u)
        tensordict.set(self.out_keys[0], action.reshape(idx.shape))
        return tensordict

    def extra_repr(self) -> str:
        return f"table_shape={tuple(self.table.shape)}, mode={self.mode!r}, in_key={self.in_keys[0]!r}"
