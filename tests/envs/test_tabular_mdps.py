"""The tabular MDP factories: gridworld, RiverSwim, random MDPs, and the chain (transitions and rewards by hand, the
optimal policy (always right) against value iteration with the closed-form value, and a TorchRL rollout of the
right-only policy collecting the far reward after n - 1 steps)."""

import pytest
import torch
from torchrl.envs import StepCounter, TransformedEnv

from rlblocks.envs import GRID_ACTIONS, TabularMDPEnv, chain, gridworld, random_mdp, river_swim
from rlblocks.planning import policy_iteration, value_iteration

F64 = torch.float64
UP, RIGHT, DOWN, LEFT = range(4)


def _dense(P):
    return P.to_dense() if P.layout != torch.strided else P


# ---------------------------------------------------------------------------------------------- gridworld


def test_grid_actions_are_up_right_down_left():
    assert GRID_ACTIONS == ((-1, 0), (0, 1), (1, 0), (0, -1))


@pytest.mark.parametrize("sparse", [False, True])
def test_gridworld_slip_semantics_on_a_hand_computed_1x3_corridor(sparse):
    # "S.G": with prob. slip the move is replaced by a uniformly random one of the 4, so the intended
    # move happens w.p. 1 - slip + slip / 4 = 0.85 and each other move w.p. 0.05; bumping into the
    # border leaves the agent in place.
    mdp = gridworld(["S.G"], slip=0.2, goal_reward=1.0, step_reward=-0.1, sparse=sparse, dtype=F64)
    assert mdp.is_sparse == sparse
    P = _dense(mdp.P)
    expected = torch.tensor(
        [
            # state 0 (start): up / down / left bump into the border
            [[0.95, 0.05, 0.0], [0.15, 0.85, 0.0], [0.95, 0.05, 0.0], [0.95, 0.05, 0.0]],
            # state 1 (middle)
            [[0.05, 0.9, 0.05], [0.05, 0.1, 0.85], [0.05, 0.9, 0.05], [0.85, 0.1, 0.05]],
            # state 2 (goal): absorbing
            [[0.0, 0.0, 1.0]] * 4,
        ],
        dtype=F64,
    )
    torch.testing.assert_close(P, expected)
    # entering the goal pays 1 (in expectation over the slip), every move from a non-terminal cell -0.1
    R = torch.tensor([[-0.1] * 4, [0.05 - 0.1, 0.85 - 0.1, 0.05 - 0.1, 0.05 - 0.1], [0.0] * 4], dtype=F64)
    torch.testing.assert_close(mdp.R, R)
    torch.testing.assert_close(mdp.initial, torch.tensor([1.0, 0.0, 0.0], dtype=F64))
    assert mdp.terminal.tolist() == [False, False, True]
    assert mdp.meta["cells"].tolist() == [[0, 0], [0, 1], [0, 2]] and mdp.meta["grid_shape"] == (1, 3)


def test_gridworld_walls_are_not_states_and_block_moves():
    # S #
    # . G
    mdp = gridworld(["S#", ".G"], slip=0.0, goal_reward=2.0, gamma=0.9, dtype=F64)
    assert mdp.num_states == 3 and mdp.num_actions == 4
    assert mdp.meta["cells"].tolist() == [[0, 0], [1, 0], [1, 1]]
    P = mdp.P
    assert P[0, RIGHT].tolist() == [1.0, 0.0, 0.0]  # into the wall: stay
    assert P[0, UP].tolist() == [1.0, 0.0, 0.0]  # into the border: stay
    assert P[0, DOWN].tolist() == [0.0, 1.0, 0.0]
    assert P[1, RIGHT].tolist() == [0.0, 0.0, 1.0]
    assert P[1, UP].tolist() == [1.0, 0.0, 0.0]
    assert mdp.R[1, RIGHT] == 2.0 and mdp.R[0].abs().sum() == 0
    # the optimum at gamma = 0.9: down then right, V*(0) = 0.9 * 2
    out = policy_iteration(mdp)
    assert out["action"][:2].tolist() == [DOWN, RIGHT]
    torch.testing.assert_close(out["value"], torch.tensor([1.8, 2.0, 0.0], dtype=F64))


@pytest.mark.parametrize("sparse", [False, True])
def test_gridworld_rows_are_stochastic_and_goals_and_pits_absorb(sparse):
    layout = ["S..#....", ".##..X#.", "...#..#G", "X......."]
    mdp = gridworld(layout, slip=0.3, goal_reward=1.0, pit_reward=-1.0, step_reward=-0.02, sparse=sparse, dtype=F64)
    S = sum(row.count(c) for row in layout for c in ".SGX")
    assert mdp.num_states == S
    P = _dense(mdp.P)
    assert (P >= 0).all()
    torch.testing.assert_close(P.sum(-1), torch.ones(S, 4, dtype=F64), atol=1e-12, rtol=0)
    cells = mdp.meta["cells"].tolist()
    kinds = [layout[r][c] for r, c in cells]
    assert "#" not in kinds
    for s, kind in enumerate(kinds):
        if kind in "GX":
            assert mdp.terminal[s]
            torch.testing.assert_close(P[s], torch.nn.functional.one_hot(torch.full((4,), s), S).to(F64))
            assert (mdp.R[s] == 0).all()
        else:
            assert not mdp.terminal[s]
            # only 4 neighbours (or itself) can be reached
            reach = P[s].sum(0).nonzero().flatten().tolist()
            for t in reach:
                assert abs(cells[t][0] - cells[s][0]) + abs(cells[t][1] - cells[s][1]) <= 1
    # the pit pays pit_reward on entry: state (3, 1) moving left goes into the pit at (3, 0) w.p. 0.775
    s = cells.index([3, 1])
    torch.testing.assert_close(mdp.R[s, LEFT], torch.tensor(0.775 * -1.0 - 0.02, dtype=F64))


def test_gridworld_slip_one_ignores_the_action_and_slip_zero_is_deterministic():
    random_walk = gridworld(height=3, width=4, slip=1.0, dtype=F64)
    for a in range(1, 4):
        torch.testing.assert_close(random_walk.P[:, a], random_walk.P[:, 0])
    deterministic = gridworld(height=3, width=4, slip=0.0, dtype=F64)
    assert ((deterministic.P == 0) | (deterministic.P == 1)).all()


def test_gridworld_default_layout_and_dtype():
    mdp = gridworld()
    assert mdp.dtype == torch.float32 and mdp.num_states == 25 and mdp.meta["grid_shape"] == (5, 5)
    assert mdp.initial[0] == 1.0 and mdp.terminal.nonzero().flatten().tolist() == [24]
    torch.testing.assert_close(mdp.gamma, torch.tensor(0.99))


def test_gridworld_without_start_starts_in_the_first_free_cell():
    mdp = gridworld(["#..", "..G"], dtype=F64)
    assert mdp.initial.tolist() == [1.0, 0.0, 0.0, 0.0, 0.0]
    two_starts = gridworld(["S.S", "..G"], dtype=F64)
    assert two_starts.initial.tolist() == [0.5, 0.0, 0.5, 0.0, 0.0, 0.0]


def test_sparse_gridworld_equals_dense_and_is_sparse():
    dense = gridworld(height=12, width=15, slip=0.1, dtype=F64)
    sparse = gridworld(height=12, width=15, slip=0.1, sparse=True, dtype=F64)
    assert sparse.is_sparse and sparse.P._nnz() <= 16 * sparse.num_states
    torch.testing.assert_close(sparse.P.to_dense(), dense.P)
    torch.testing.assert_close(sparse.R, dense.R)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"layout": ["S..", ".G"]}, "equal-length"),
        ({"layout": []}, "non-empty"),
        ({"layout": ["S.a", "..G"]}, r"may only use.*\['a'\]"),
        ({"slip": 1.5}, r"slip must be a probability in \[0, 1\]"),
        ({"slip": -0.1}, r"slip must be a probability in \[0, 1\]"),
    ],
)
def test_gridworld_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gridworld(**kwargs)


def test_gridworld_optimal_policy_heads_for_the_goal():
    # a corridor with the goal on the right: every state's optimal action is RIGHT
    mdp = gridworld(["S....G"], slip=0.1, gamma=0.9, dtype=F64)
    out = value_iteration(mdp, tol=1e-10)
    assert out["action"][:5].tolist() == [RIGHT] * 5
    assert (out["value"][:5].diff() > 0).all()


# ---------------------------------------------------------------------------------------------- RiverSwim


def test_river_swim_has_the_parameters_of_osband_et_al_2013():
    mdp = river_swim(dtype=F64)
    n = 6
    assert (mdp.num_states, mdp.num_actions) == (n, 2)
    P, R = mdp.P, mdp.R
    for s in range(n):  # left (with the current) is deterministic
        assert P[s, 0, max(s - 1, 0)] == 1.0
    # right (against the current)
    assert P[0, 1, 0] == pytest.approx(0.4) and P[0, 1, 1] == pytest.approx(0.6)
    for s in range(1, n - 1):
        assert P[s, 1, s - 1] == pytest.approx(0.05)
        assert P[s, 1, s] == pytest.approx(0.6)
        assert P[s, 1, s + 1] == pytest.approx(0.35)
    assert P[n - 1, 1, n - 2] == pytest.approx(0.4) and P[n - 1, 1, n - 1] == pytest.approx(0.6)
    torch.testing.assert_close(P.sum(-1), torch.ones(n, 2, dtype=F64))
    expected_R = torch.zeros(n, 2, dtype=F64)
    expected_R[0, 0], expected_R[n - 1, 1] = 5 / 1000, 1.0
    torch.testing.assert_close(R, expected_R)
    assert mdp.initial.tolist() == [1.0] + [0.0] * (n - 1)
    torch.testing.assert_close(mdp.gamma, torch.tensor(0.99, dtype=F64))


@pytest.mark.parametrize("n", [6, 12])
def test_river_swim_optimal_policy_is_always_right(n):
    mdp = river_swim(n, gamma=0.99, dtype=F64)
    for out in (policy_iteration(mdp), value_iteration(mdp, tol=1e-10)):
        assert out["action"].tolist() == [1] * n


def test_river_swim_myopic_optimum_is_left_at_the_start():
    # with a short horizon the small sure reward at the left end wins there
    out = policy_iteration(river_swim(gamma=0.5, dtype=F64))
    assert out["action"][0] == 0


def test_river_swim_bad_n_raises():
    with pytest.raises(ValueError, match="n >= 2"):
        river_swim(1)


# ---------------------------------------------------------------------------------------------- random MDPs


@pytest.mark.parametrize("k", [1, 3, 10])
def test_random_mdp_with_branching_has_exactly_k_successors(k):
    mdp = random_mdp(10, 4, batch_shape=(3,), branching=k, seed=1, dtype=F64)
    assert ((mdp.P > 0).sum(-1) == k).all()
    torch.testing.assert_close(mdp.P.sum(-1), torch.ones(3, 10, 4, dtype=F64))


def test_random_mdp_shapes_rewards_and_defaults():
    mdp = random_mdp(7, 3, batch_shape=(2, 5), gamma=0.8, seed=0)
    assert mdp.shape == (2, 5, 7, 3) and mdp.dtype == torch.float32
    assert ((mdp.R >= 0) & (mdp.R < 1)).all()
    assert (mdp.P > 0).all()  # Dirichlet over all states
    torch.testing.assert_close(mdp.initial, torch.full((2, 5, 7), 1 / 7))
    torch.testing.assert_close(mdp.gamma, torch.full((2, 5), 0.8))


def test_random_mdp_is_reproducible_across_dtypes_and_generators():
    a = random_mdp(6, 2, branching=2, seed=3, dtype=F64)
    b = random_mdp(6, 2, branching=2, seed=3, dtype=torch.float32)
    c = random_mdp(6, 2, branching=2, generator=torch.Generator().manual_seed(3), dtype=F64)
    d = random_mdp(6, 2, branching=2, seed=4, dtype=F64)
    torch.testing.assert_close(b.P, a.P.float())
    torch.testing.assert_close(b.R, a.R.float())
    assert torch.equal(a.P, c.P) and torch.equal(a.R, c.R)
    assert not torch.equal(a.P, d.P)


@pytest.mark.parametrize("k", [0, 7])
def test_random_mdp_bad_branching_raises(k):
    with pytest.raises(ValueError, match=r"branching must lie in \[1, num_states=6\]"):
        random_mdp(6, 2, branching=k)


# ---------------------------------------------------------------------------------------------- chain


def test_chain_transitions_and_rewards_by_hand():
    mdp = chain(4, small_reward=0.1, large_reward=2.0, slip=0.25, dtype=torch.float64)
    P, R = mdp.P, mdp.R
    assert torch.equal(P[1, 0], torch.tensor([0.75, 0.0, 0.25, 0.0], dtype=torch.float64))  # left, slips right
    assert torch.equal(P[1, 1], torch.tensor([0.25, 0.0, 0.75, 0.0], dtype=torch.float64))
    assert torch.equal(P[0, 0], torch.tensor([0.75, 0.25, 0.0, 0.0], dtype=torch.float64))  # left bumps the end
    assert torch.equal(P[3, 1], torch.tensor([0.0, 0.0, 0.25, 0.75], dtype=torch.float64))
    assert torch.allclose(P.sum(-1), torch.ones(4, 2, dtype=torch.float64))
    assert R[0, 0] == 0.1 and R[3, 1] == 2.0 and R.sum() == pytest.approx(2.1)
    assert mdp.initial.tolist() == [1.0, 0.0, 0.0, 0.0]


def test_optimal_policy_goes_right_and_the_value_is_closed_form():
    n, gamma = 10, 0.95
    mdp = chain(n, gamma=gamma, dtype=torch.float64)
    out = value_iteration(mdp, tol=1e-12)
    assert out["action"].tolist() == [1] * n
    # V*(s) = gamma^(n-1-s) / (1 - gamma): n-1-s right moves, then the far reward every step
    expected = gamma ** (n - 1 - torch.arange(n, dtype=torch.float64)) / (1 - gamma)
    assert torch.allclose(out["value"], expected, atol=1e-8)


def test_right_only_rollout_collects_the_far_reward_after_n_minus_one_steps():
    n, horizon = 8, 12
    env = TransformedEnv(TabularMDPEnv(chain(n), num_envs=2, seed=0), StepCounter(horizon))
    rollout = env.rollout(horizon, lambda td: td.set("action", torch.ones(2, dtype=torch.long)))
    rewards = rollout["next", "reward"].squeeze(-1)
    assert torch.equal(rewards[:, : n - 1], torch.zeros(2, n - 1))
    assert torch.equal(rewards[:, n - 1:], torch.ones(2, horizon - n + 1))


def test_chain_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n >= 2"):
        chain(1)
    with pytest.raises(ValueError, match="slip"):
        chain(5, slip=1.5)
