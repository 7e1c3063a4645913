"""Scripted experts: hand-computed actions, the maze planner, success in the real envs; the goal-env flattening."""

from pathlib import Path

import numpy as np
import pytest
import torch

from rlblocks.envs.goal_env import make_goal_env
from rlblocks.imitation.experts import (
    FetchReachController,
    MazePDController,
    fetch_reach_expert,
    maze_next_cells,
    pointmaze_expert,
)
from rlblocks.imitation.lerobot import load_lerobot

REACH = Path(__file__).resolve().parents[1] / "data" / "lerobot" / "reach"
U_MAZE = [[1, 1, 1, 1, 1], [1, 0, 0, 0, 1], [1, 1, 1, 0, 1], [1, 0, 0, 0, 1], [1, 1, 1, 1, 1]]


def success_rate(env, policy, episodes, max_steps):
    wins = []
    with torch.no_grad():
        for _ in range(episodes):
            td = env.rollout(max_steps, policy, break_when_any_done=True)
            wins.append(bool(td["next", "success"][-1]))
    return float(np.mean(wins))


def test_fetch_controller_by_hand():
    obs = torch.zeros(2, 13)
    obs[0, :3], obs[0, 10:] = torch.tensor([1.0, 0.5, 0.4]), torch.tensor([1.02, 0.3, 0.45])
    a = FetchReachController(gain=10.0)(obs)
    torch.testing.assert_close(a[0], torch.tensor([0.2, -1.0, 0.5, 0.0]))  # 10 * (0.02, -0.2, 0.05), clipped
    torch.testing.assert_close(a[1], torch.zeros(4))


def test_fetch_expert_is_the_reach_datasets_controller_up_to_its_noise():
    td = load_lerobot(REACH, key_map={"observation.state": "observation"})[:]
    a = fetch_reach_expert()(td.select("observation"))["action"]
    assert (a[:, 3] == td["action"][:, 3]).all()
    assert (a - td["action"]).abs().mean() < 0.1  # the recorded expert added N(0, 0.1^2) noise


def test_goal_env_flattens_observation_then_desired_goal():
    env = make_goal_env("FetchReach-v4", seed=3)
    td = env.reset()
    raw = env.base_env._env.unwrapped._get_obs()  # the gym env's own dict observation
    want = np.concatenate([raw["observation"], raw["desired_goal"]]).astype(np.float32)
    np.testing.assert_allclose(td["observation"].numpy(), want, rtol=1e-6)
    assert td["observation"].dtype == torch.float32 and "desired_goal" not in td.keys()
    assert "achieved_goal" not in env.observation_spec.keys()
    assert env.observation_spec["observation"].shape == (13,)
    step = env.rand_step(td)
    assert step["next", "success"].dtype == torch.bool and step["next", "success"].shape == (1,)


def test_maze_planner_by_hand():
    nxt = maze_next_cells(U_MAZE)
    cell = lambda i, j: i * 5 + j  # noqa: E731
    goal = cell(3, 1)
    path, c = [], cell(1, 1)
    while c != goal:
        c = int(nxt[goal, c])
        path.append(divmod(c, 5))
    assert path == [(1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
    assert int(nxt[goal, goal]) == goal and int(nxt[cell(0, 0), cell(1, 1)]) == cell(1, 1)  # wall goal: stay


def test_maze_cells_match_gymnasium_robotics():
    env = make_goal_env("PointMaze_UMaze-v3", seed=0)
    maze = env.base_env._env.unwrapped.maze
    ctrl = pointmaze_expert(env).module
    assert isinstance(ctrl, MazePDController)
    for i in range(5):
        for j in range(5):
            xy = maze.cell_rowcol_to_xy(np.array([i, j]))
            torch.testing.assert_close(ctrl.centers[i * 5 + j], torch.tensor(xy, dtype=torch.float32))
            if U_MAZE[i][j] == 0:
                assert int(ctrl.cell_of(torch.tensor(xy + 0.3, dtype=torch.float32))) == i * 5 + j


def test_pointmaze_expert_reaches_the_goal():
    env = make_goal_env("PointMaze_UMaze-v3", seed=1)
    assert env.observation_spec["observation"].shape == (6,)
    assert success_rate(env, pointmaze_expert(env), episodes=8, max_steps=300) >= 0.75


def test_fetch_expert_reaches_the_goal_quick():
    env = make_goal_env("FetchReach-v4", seed=2)
    assert success_rate(env, fetch_reach_expert(), episodes=3, max_steps=50) == 1.0


@pytest.mark.slow
def test_fetch_expert_reaches_the_goal_in_95_percent():
    env = make_goal_env("FetchReach-v4", seed=4)
    assert success_rate(env, fetch_reach_expert(), episodes=20, max_steps=50) >= 0.95


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["PointMaze_UMaze-v3", "PointMaze_Medium-v3"])
def test_pointmaze_expert_reaches_the_goal_in_most_episodes(env_id):
    env = make_goal_env(env_id, seed=5)
    assert success_rate(env, pointmaze_expert(env), episodes=20, max_steps=1000) >= 0.9
