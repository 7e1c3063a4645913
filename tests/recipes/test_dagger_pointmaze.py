"""dagger-pointmaze at a tiny budget, and the whole-success threshold (float32 0.95 against 95%)."""

import csv

import pytest
import torch

from rlblocks.imitation.dagger import labels_to_reach, reaches
from rlblocks.recipes import RECIPES, dagger_pointmaze


def test_reaches_counts_whole_successes():
    rate = torch.tensor(19 / 20, dtype=torch.float32).item()  # 0.949999988...
    assert rate < 0.95 and reaches(round(rate * 20), 20, 0.95)  # the float comparison would say no
    assert not reaches(18, 20, 0.95)
    assert reaches(19, 20, 0.95, reference=1.0) and not reaches(18, 20, 0.95, reference=1.0)
    assert reaches(38, 50, 0.95, reference=0.8)  # 95% of an expert at 80%: 38 of 50
    assert not reaches(37, 50, 0.95, reference=0.8)
    with pytest.raises(ValueError, match="successes <= episodes"):
        reaches(21, 20, 0.95)
    with pytest.raises(ValueError, match="fractions"):
        reaches(19, 20, 95)


def test_labels_to_reach_reads_float32_rates():
    rates = torch.tensor([0.5, 19 / 20, 1.0], dtype=torch.float32).tolist()
    assert labels_to_reach([10, 20, 30], rates, 20, 0.95) == 20
    assert labels_to_reach([10, 20, 30], rates, 20, 1.0) == 30
    assert labels_to_reach([10, 20], rates[:2], 20, 1.0) is None
    with pytest.raises(ValueError):
        labels_to_reach([10], rates, 20, 0.95)  # lengths differ


def test_recipe_runs_at_a_tiny_budget(tmp_path, capsys):
    assert RECIPES["dagger-pointmaze"][0] == "rlblocks.recipes.dagger_pointmaze"
    out = tmp_path / "run"
    s = dagger_pointmaze.main(["--out-dir", str(out), "--bc-demos", "1,2", "--rounds", "2", "--frames-per-round",
                               "20", "--prefix", "10", "--ablation-every", "1", "--bc-steps", "20", "--bc-epochs",
                               "0", "--train-steps", "10", "--batch-size", "32", "--hidden", "16", "--eval-episodes",
                               "4", "--max-steps", "60", "--start-cell", "6,6", "--heldout-demos", "2"])
    assert s["expert_success"] == 1.0  # one cell from start to goal: the expert makes it in 60 steps
    assert s["bc"]["demos"] == [1, 2] and s["bc"]["labels"][0] < s["bc"]["labels"][1] <= 120
    first = s["dagger"]["labels"][0]
    assert s["dagger"]["labels"] == [first, first + 20, first + 40]  # round 0 (1 demo) then 20 labels a round
    # the ablation: 10-frame prefixes of as many demos as it takes to reach DAgger's label counts
    assert all(d <= a < d + 10 for a, d in zip(s["prefix"]["labels"], s["dagger"]["labels"][1:], strict=True))
    assert len(s["prefix"]["labels"]) == 2 and s["prefix"]["demos"][0] >= (first + 20) // 10
    assert all(0.0 <= x <= 1.0 for c in ("bc", "dagger", "expert_rounds", "prefix") for x in s[c]["success"])
    # the expert-driven ablation runs DAgger's loop: the same label counts, round by round
    assert s["expert_rounds"]["labels"] == s["dagger"]["labels"][1:]
    assert len(s["bc"]["heldout_mse"]) == 2 and len(s["dagger"]["onpolicy_mse"]) == 3
    assert all(x >= 0.0 for c in ("bc", "dagger") for x in s[c]["onpolicy_mse"] + s[c]["heldout_mse"])
    with (out / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["bc/success_rate"] != "" for r in rows].count(True) == 2
    assert [r["dagger/success_rate"] != "" for r in rows].count(True) == 3
    assert [r["expert_rounds/success_rate"] != "" for r in rows].count(True) == 2
    assert [r["bc/onpolicy_mse"] != "" for r in rows].count(True) == 2
    assert (out / "success_vs_labels.png").stat().st_size > 5_000
    assert "labels to 95% of the expert" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="overwrite"):  # the run folder is guarded
        dagger_pointmaze.main(["--out-dir", str(out)])
    with pytest.raises(SystemExit, match="increasing"):
        dagger_pointmaze.main(["--out-dir", str(tmp_path / "b"), "--bc-demos", "4,2"])


@pytest.mark.slow
def test_recipe_collects_dagger_rounds_in_worker_processes(tmp_path):
    s = dagger_pointmaze.main(["--out-dir", str(tmp_path / "run"), "--bc-demos", "1", "--rounds", "2",
                               "--frames-per-round", "20", "--ablation-every", "0", "--bc-steps", "10",
                               "--train-steps", "10", "--batch-size", "16", "--hidden", "16", "--eval-episodes", "2",
                               "--max-steps", "40", "--backend", "process", "--workers", "2"])
    first = s["dagger"]["labels"][0]
    assert s["dagger"]["labels"] == [first, first + 20, first + 40]  # each round's 20 frames from 2 workers


def test_workers_without_a_backend_that_has_them_are_refused(tmp_path):
    with pytest.raises(SystemExit, match="pass --backend process"):
        dagger_pointmaze.main(["--out-dir", str(tmp_path / "run"), "--workers", "2"])
    assert not (tmp_path / "run").exists()


def test_goal_cell_fixes_every_goal_in_that_cell_and_rejects_walls():
    from rlblocks.envs.goal_env import make_goal_env

    maze = dagger_pointmaze.maze_kwargs("PointMaze_Medium-v3", "6,6")
    env = make_goal_env("PointMaze_Medium-v3", seed=0, **maze)
    scale = env.base_env._env.unwrapped.maze.maze_size_scaling
    centre = env.base_env._env.unwrapped.maze.cell_rowcol_to_xy((6, 6))
    goals, starts = [], []
    for _ in range(20):
        td = env.reset()
        goals.append(td["observation"][4:6]), starts.append(td["observation"][:2])
    goals, starts = torch.stack(goals), torch.stack(starts)
    assert (goals - torch.as_tensor(centre, dtype=goals.dtype)).abs().max() <= 0.25 * scale + 1e-6  # the goal cell
    assert starts.std(0).min() > 0.3 * scale  # the starts spread over the maze
    assert dagger_pointmaze.maze_kwargs("PointMaze_Medium-v3", "") == {}
    with pytest.raises(SystemExit, match="not a free cell"):
        dagger_pointmaze.maze_kwargs("PointMaze_Medium-v3", "0,0")


def test_start_cell_fixes_every_start_in_that_cell():
    from rlblocks.envs.goal_env import make_goal_env

    maze = dagger_pointmaze.maze_kwargs("PointMaze_Medium-v3", "6,5", "1,1")
    assert maze["maze_map"][1][1] == "r" and maze["maze_map"][6][5] == "g"
    env = make_goal_env("PointMaze_Medium-v3", seed=0, **maze)
    inner = env.base_env._env.unwrapped.maze
    scale = inner.maze_size_scaling
    for _ in range(10):
        td = env.reset()
        for at, cell in ((slice(0, 2), (1, 1)), (slice(4, 6), (6, 5))):
            centre = torch.as_tensor(inner.cell_rowcol_to_xy(cell), dtype=td["observation"].dtype)
            assert (td["observation"][at] - centre).abs().max() <= 0.25 * scale + 1e-6
    with pytest.raises(SystemExit, match="already the goal cell"):
        dagger_pointmaze.maze_kwargs("PointMaze_Medium-v3", "6,5", "6,5")
    with pytest.raises(SystemExit, match="needs a --goal-cell"):
        dagger_pointmaze.maze_kwargs("PointMaze_Medium-v3", "", "1,1")
    with pytest.raises(SystemExit, match="--start-cell 0,3: not a free cell"):
        dagger_pointmaze.maze_kwargs("PointMaze_Medium-v3", "6,5", "0,3")


def test_rollout_score_measures_the_action_error_on_the_policys_own_states():
    from tensordict.nn import TensorDictModule

    from rlblocks.imitation import pointmaze_expert

    maze = dagger_pointmaze.maze_kwargs("PointMaze_Medium-v3", "6,5", "6,6")
    env = dagger_pointmaze.make_batched_maze_env("PointMaze_Medium-v3", 3, seed=0, max_steps=80, **maze)
    expert = pointmaze_expert(maze["maze_map"])
    got = dagger_pointmaze.rollout_score(env, expert, expert, 80)
    assert got == {"success": 1.0, "action_mse": 0.0}
    offset = torch.tensor([0.1, -0.2])  # the expert's action shifted: error 0.1^2 + 0.2^2 on every visited state

    class Shifted(torch.nn.Module):
        def forward(self, obs):
            return expert.module(obs) + offset

    got = dagger_pointmaze.rollout_score(env, TensorDictModule(Shifted(), ["observation"], ["action"]), expert, 80)
    assert got["action_mse"] == pytest.approx(0.05, rel=1e-4)
    env.close()


def test_fit_steps_and_lr_phases(monkeypatch):
    import rlblocks.imitation

    assert dagger_pointmaze.fit_steps(1000, steps=10, epochs=5, batch_size=100) == 50
    assert dagger_pointmaze.fit_steps(100, steps=10, epochs=5, batch_size=100) == 10
    calls = []

    def spy(actor, buffer, *, steps, optimizer, batch_size, progress):
        calls.append((steps, optimizer.param_groups[0]["lr"]))
        return {"loss": torch.full((steps,), float(len(calls)))}

    monkeypatch.setattr(rlblocks.imitation, "train_bc", spy)
    actor = dagger_pointmaze.make_actor(6, 2, 8)
    loss = dagger_pointmaze.train_phases(actor, None, 7, lr=0.9, phases=3, batch_size=4)
    assert [n for n, _ in calls] == [3, 2, 2]
    assert [lr for _, lr in calls] == pytest.approx([0.9, 0.3, 0.1])
    assert loss == 3.0  # the mean over the last 10% of the steps: the last phase's
