"""Factories for the tabular MDPs of the course: slippery gridworlds, RiverSwim, the chain and random MDPs.

Each returns a :class:`~rlblocks.planning.TabularMDP`; wrap it in :class:`~rlblocks.envs.TabularMDPEnv` to sample
from it through TorchRL. The chain (:func:`chain`) is the sparse-reward exploration benchmark of ``ppo-bonus``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..planning.tabular_mdp import TabularMDP

__all__ = ["gridworld", "river_swim", "chain", "random_mdp", "GRID_ACTIONS"]

#: Gridworld actions as (row, column) moves: up, right, down, left.
GRID_ACTIONS = ((-1, 0), (0, 1), (1, 0), (0, -1))


def _default_layout(height: int, width: int) -> list[str]:
    rows = [["."] * width for _ in range(height)]
    rows[0][0], rows[-1][-1] = "S", "G"
    return ["".join(r) for r in rows]


def gridworld(
    layout: Sequence[str] | None = None,
    *,
    height: int = 5,
    width: int = 5,
    slip: float = 0.1,
    gamma: float = 0.99,
    goal_reward: float = 1.0,
    pit_reward: float = -1.0,
    step_reward: float = 0.0,
    sparse: bool = False,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> TabularMDP:
    """A slippery gridworld as a TabularMDP.

    ``layout`` is a list of equal-length strings: ``.`` free, ``#`` wall, ``S`` start, ``G`` goal,
    ``X`` pit (default: an open ``height x width`` grid, start top-left, goal bottom-right). Walls are not
    states. Actions are up, right, down, left; with probability ``slip`` the move is replaced by a uniformly
    random one, and a move into a wall or the border leaves the agent in place. Entering a goal (pit) pays
    ``goal_reward`` (``pit_reward``); every move from a non-terminal cell also pays ``step_reward``.
    Goals and pits are absorbing with zero reward (marked ``terminal``). ``sparse=True`` builds a torch
    sparse P (use it for large grids: nnz <= 16 S). ``mdp.meta`` holds ``cells [S, 2]`` (row, col) and
    ``grid_shape``, for plotting.
    """
    layout = list(layout) if layout is not None else _default_layout(height, width)
    if not layout or len({len(r) for r in layout}) != 1:
        raise ValueError("layout must be a non-empty list of equal-length strings")
    bad = set("".join(layout)) - set(".#SGX")
    if bad:
        raise ValueError(f"layout may only use '.', '#', 'S', 'G', 'X'; found {sorted(bad)}")
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must be a probability in [0, 1]; got {slip}")
    H, W = len(layout), len(layout[0])
    chars = torch.tensor([[ord(c) for c in row] for row in layout])
    free = chars != ord("#")
    ids = torch.full((H, W), -1, dtype=torch.long)
    S = int(free.sum())
    ids[free] = torch.arange(S)
    cells = free.nonzero()  # [S, 2], row-major like ids
    kind = chars[free]
    goal, pit, start = kind == ord("G"), kind == ord("X"), kind == ord("S")
    terminal = goal | pit
    if not start.any():
        start = torch.zeros(S, dtype=torch.bool)
        start[0] = True

    moves = torch.tensor(GRID_ACTIONS)  # [4, 2]
    target = cells[:, None, :] + moves[None, :, :]  # [S, 4(outcome), 2]
    inside = (target[..., 0] >= 0) & (target[..., 0] < H) & (target[..., 1] >= 0) & (target[..., 1] < W)
    tgt = ids[target[..., 0].clamp(0, H - 1), target[..., 1].clamp(0, W - 1)]
    nxt = torch.where(inside & (tgt >= 0), tgt, torch.arange(S)[:, None])  # [S, 4]
    nxt = torch.where(terminal[:, None], torch.arange(S)[:, None], nxt)
    w = (1 - slip) * torch.eye(4, dtype=torch.float64) + slip / 4  # w[a, outcome]

    s_idx = torch.arange(S)[:, None, None].expand(S, 4, 4)
    a_idx = torch.arange(4)[None, :, None].expand(S, 4, 4)
    n_idx = nxt[:, None, :].expand(S, 4, 4)
    vals = w[None].expand(S, 4, 4)
    cell_reward = torch.where(goal, goal_reward, torch.where(pit, pit_reward, 0.0)).double()
    R = (vals * cell_reward[n_idx]).sum(-1) + step_reward
    R = torch.where(terminal[:, None], 0.0, R)
    index = torch.stack([s_idx.reshape(-1), a_idx.reshape(-1), n_idx.reshape(-1)])
    P = torch.sparse_coo_tensor(index, vals.reshape(-1), (S, 4, S), check_invariants=False).coalesce()
    if not sparse:
        P = P.to_dense()
    initial = start.double() / start.sum()
    return TabularMDP(
        P.to(dtype=dtype, device=device),
        R.to(dtype=dtype, device=device),
        gamma,
        initial.to(dtype=dtype, device=device),
        terminal=terminal.to(device),
        meta={"cells": cells, "grid_shape": (H, W), "layout": layout, "actions": GRID_ACTIONS},
    )


def river_swim(
    n: int = 6,
    *,
    gamma: float = 0.99,
    small_reward: float = 5 / 1000,
    large_reward: float = 1.0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> TabularMDP:
    """RiverSwim (Strehl & Littman 2008) with the parameters of Osband, Russo & Van Roy 2013.

    A chain of ``n`` states starting at the left end; action 0 (left, with the current) always moves left;
    action 1 (right, against the current) moves right w.p. 0.35, stays w.p. 0.6 and drifts left w.p. 0.05
    in the middle (0.6 right / 0.4 stay at the left end; 0.6 stay / 0.4 left at the right end). Swimming left
    at the left end pays ``small_reward`` (5/1000); swimming right at the right end pays ``large_reward``.
    """
    if n < 2:
        raise ValueError(f"river_swim needs n >= 2 states; got {n}")
    P = torch.zeros(n, 2, n, dtype=torch.float64)
    for s in range(n):
        P[s, 0, max(s - 1, 0)] = 1.0
        if s == 0:
            P[s, 1, 0], P[s, 1, 1] = 0.4, 0.6
        elif s == n - 1:
            P[s, 1, s - 1], P[s, 1, s] = 0.4, 0.6
        else:
            P[s, 1, s - 1], P[s, 1, s], P[s, 1, s + 1] = 0.05, 0.6, 0.35
    return _two_ended(P, small_reward, large_reward, gamma, dtype, device, {"name": "river_swim"})


def chain(
    n: int = 20,
    *,
    small_reward: float = 0.01,
    large_reward: float = 1.0,
    slip: float = 0.0,
    gamma: float = 0.99,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> TabularMDP:
    """The chain MDP as a :class:`~rlblocks.planning.TabularMDP` (2 actions: 0 left, 1 right): a long chain with a
    distractor.

    States ``0 .. n-1``, start at 0. Action 0 (left) moves to ``max(s - 1, 0)``; action 1 (right) moves to
    ``min(s + 1, n - 1)`` (with probability ``1 - slip``; otherwise the other move). Going left at the left end pays
    ``small_reward``, going right at the right end pays ``large_reward``, nothing else pays: a dithering agent finds
    the small reward at once and the large one only after ``n - 1`` right moves in a row-ish (Strens 2000's chain,
    Osband et al. 2016's "deep exploration" chain). Wrap in :class:`~rlblocks.envs.TabularMDPEnv` with a
    ``StepCounter`` horizon.
    """
    if n < 2:
        raise ValueError(f"chain needs n >= 2 states; got {n}")
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must be a probability in [0, 1]; got {slip}")
    s = torch.arange(n)
    left, right = (s - 1).clamp_min(0), (s + 1).clamp_max(n - 1)
    P = torch.zeros(n, 2, n, dtype=torch.float64)
    for a, (intended, other) in enumerate(((left, right), (right, left))):
        P[s, a, intended] += 1.0 - slip
        P[s, a, other] += slip
    return _two_ended(P, small_reward, large_reward, gamma, dtype, device, {"name": "chain", "n": n})


def random_mdp(
    num_states: int,
    num_actions: int,
    *,
    batch_shape: Sequence[int] = (),
    branching: int | None = None,
    gamma: float = 0.9,
    generator: torch.Generator | None = None,
    seed: int | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> TabularMDP:
    """A batch of random MDPs: rows of P ~ Dirichlet(1) over all states, or over ``branching`` random
    successors; rewards ~ U[0, 1); uniform start distribution. Sampled on the CPU in float64 from
    ``generator`` (or ``torch.Generator().manual_seed(seed)``), then cast, so every dtype and device sees
    the same MDP for the same seed."""
    if generator is None:
        generator = torch.Generator()
        generator.manual_seed(0 if seed is None else seed)
    S, A, B = num_states, num_actions, tuple(batch_shape)
    if branching is not None and not 1 <= branching <= S:
        raise ValueError(f"branching must lie in [1, num_states={S}]; got {branching}")
    k = S if branching is None else branching
    weights = -torch.rand(*B, S, A, k, generator=generator, dtype=torch.float64).log()
    weights = weights / weights.sum(-1, keepdim=True)
    if branching is None:
        P = weights
    else:
        succ = torch.rand(*B, S, A, S, generator=generator, dtype=torch.float64).argsort(-1)[..., :k]
        P = torch.zeros(*B, S, A, S, dtype=torch.float64).scatter_(-1, succ, weights)
    R = torch.rand(*B, S, A, generator=generator, dtype=torch.float64)
    return TabularMDP(P.to(dtype=dtype, device=device), R.to(dtype=dtype, device=device), gamma)


def _two_ended(P, small_reward, large_reward, gamma, dtype, device, meta) -> TabularMDP:
    """River swim's and the chain's shared end: ``small_reward`` for "left" in state 0, ``large_reward`` for "right"
    in state ``n - 1``, every episode starting in state 0."""
    n = P.shape[0]
    R = torch.zeros(n, 2, dtype=torch.float64)
    R[0, 0], R[n - 1, 1] = small_reward, large_reward
    initial = torch.zeros(n, dtype=torch.float64)
    initial[0] = 1.0
    return TabularMDP(P.to(dtype=dtype, device=device), R.to(dtype=dtype, device=device), gamma,
                      initial.to(dtype=dtype, device=device), meta=meta)
