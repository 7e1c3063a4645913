"""The imitation recipes (record, bc-fetchreach, dagger-fetchreach, maxent-irl-gridworld) at tiny budgets."""

import math
from pathlib import Path

import pytest
import torch

from rlblocks.imitation import fetch_reach_expert, load_lerobot
from rlblocks.recipes import bc_fetchreach, dagger_fetchreach, maxent_irl_gridworld, record

REACH = Path(__file__).resolve().parents[1] / "data" / "lerobot" / "reach"  # 20 noisy expert episodes x 50 frames
KEY_MAP = {"observation.state": "observation"}


def test_record_writes_a_dataset_that_loads_back(tmp_path):
    root = tmp_path / "reach"
    summary = record.main(["--episodes", "2", "--noise", "0", "--dataset", str(root), "--out-dir", str(tmp_path),
                           "--task", "reach it"])
    rb = load_lerobot(root, key_map=KEY_MAP)
    td = rb[:]
    assert summary["episodes"] == 2 and summary["frames"] == len(rb) == 100  # FetchReach episodes: 50 steps
    assert td["episode"].unique().tolist() == [0, 1] and rb.meta.fps == 25 and rb.meta.info["robot_type"] == "fetch"
    assert td["observation"].shape == (100, 13) and td["action"].shape == (100, 4)
    assert td["next", "truncated"].sum() == 2 and td["task"].tolist() == ["reach it"] * 100
    # noise 0: every stored action is the scripted expert's action on the stored observation
    torch.testing.assert_close(td["action"], fetch_reach_expert()(td.select("observation"))["action"])
    assert summary["success_rate"] == 1.0 and -50 < summary["mean_return"] < 0
    assert (tmp_path / "episode_returns.png").stat().st_size > 5_000
    with pytest.raises(SystemExit, match="overwrite"):
        record.main(["--episodes", "1", "--dataset", str(root), "--out-dir", str(tmp_path)])


def test_record_noise_moves_the_actions_and_bad_env_is_rejected(tmp_path):
    record.main(["--episodes", "1", "--noise", "0.3", "--dataset", str(tmp_path / "d"), "--out-dir", str(tmp_path)])
    td = load_lerobot(tmp_path / "d", key_map=KEY_MAP)[:]
    gap = (td["action"] - fetch_reach_expert()(td.select("observation"))["action"]).abs()
    assert 0.1 < gap[:, :3].mean() < 0.4 and td["action"].abs().max() <= 1.0  # noise, clipped to the action box
    with pytest.raises(SystemExit, match="FetchReach or PointMaze"):
        record.main(["--env", "CartPole-v1", "--dataset", str(tmp_path / "c"), "--out-dir", str(tmp_path)])


def test_bc_recipe_tiny(tmp_path):
    summary = bc_fetchreach.main(["--dataset", str(REACH), "--demos", "2", "--steps", "40", "--log-every", "10",
                                  "--hidden", "32", "--eval-episodes", "2", "--out-dir", str(tmp_path)])
    assert summary["demos"] == 2 and summary["labels"] == 100
    assert 0.0 <= summary["success_rate"] <= 1.0 and math.isfinite(summary["eval_return"])
    assert -100 <= summary["eval_return"] <= 0  # FetchReach pays -1 per step away from the goal, 50 steps
    assert Path(summary["png"]).stat().st_size > 5_000 and (tmp_path / "bc-fetchreach" / "scalars").is_dir()
    csv = (tmp_path / "bc-fetchreach" / "scalars" / "loss_bc.csv").read_text().split()
    losses = [float(line.split(",")[1]) for line in csv]
    assert len(losses) == 4 and losses[-1] < losses[0]  # 4 logged chunks; 40 Adam steps lower the regression loss
    with pytest.raises(SystemExit, match="holds only 20 episodes"):
        bc_fetchreach.main(["--dataset", str(REACH), "--demos", "21", "--out-dir", str(tmp_path / "again")])
    assert not (tmp_path / "again").exists()  # refused before anything was written


def test_dagger_recipe_tiny_records_its_own_demos(tmp_path):
    summary = dagger_fetchreach.main([
        "--record-episodes", "1", "--demos", "1", "--bc-demos", "1", "--rounds", "2", "--frames-per-round", "5",
        "--train-steps", "5", "--bc-steps", "5", "--hidden", "16", "--eval-episodes", "1", "--out-dir", str(tmp_path),
    ])
    assert (tmp_path / "demos" / "meta" / "info.json").is_file()  # no --dataset: recorded with the expert
    assert summary["bc"]["labels"] == [50]
    assert summary["dagger"]["round"] == [0, 1, 2] and summary["dagger"]["labels"] == [50, 55, 60]
    assert all(0.0 <= s <= 1.0 for s in summary["bc"]["success"] + summary["dagger"]["success"])
    assert Path(summary["png"]).stat().st_size > 5_000
    assert (tmp_path / "dagger-fetchreach" / "scalars" / "dagger" / "success_rate.csv").is_file()


def test_labels_to_reach():
    assert dagger_fetchreach.to_target([50, 60, 70], [0.2, 0.96, 0.9], 100, 0.95) == 60
    assert dagger_fetchreach.to_target([50, 60], [0.2, 0.5], 100, 0.95) is None
    rate = torch.tensor(19 / 20, dtype=torch.float32).item()  # 0.949999988: 19 of 20 is 95%
    assert dagger_fetchreach.to_target([50, 60], [0.5, rate], 20, 0.95) == 60
    assert dagger_fetchreach.to_target([50, 60], [0.5, rate], 0, 0.95) is None


def test_maxent_irl_recipe_tiny_meets_loose_targets(tmp_path):
    summary = maxent_irl_gridworld.main(["--iterations", "30", "--out-dir", str(tmp_path)])
    assert summary["iterations"] == 30  # not converged at 30 steps: the budget ends the fit
    assert summary["return_ratio"] > 0.98 and summary["occupancy_gap"] < 0.02
    assert summary["demo_occupancy_gap"] == 0.0  # exact expert occupancy
    assert Path(summary["png"]).stat().st_size > 20_000
    csv = (tmp_path / "maxent-irl-gridworld" / "scalars" / "feature_gap.csv").read_text().split()
    gaps = [float(line.split(",")[1]) for line in csv]
    assert len(gaps) == 30 and gaps[-1] < 0.2 * gaps[0]


def test_maxent_irl_recipe_from_sampled_demos(tmp_path):
    summary = maxent_irl_gridworld.main(["--demos", "200", "--iterations", "30", "--out-dir", str(tmp_path)])
    assert 0.0 < summary["demo_occupancy_gap"] < 0.05  # sampling error of 200 episodes
    assert summary["return_ratio"] > 0.9
    with pytest.raises(SystemExit, match="--demos"):
        maxent_irl_gridworld.main(["--demos", "-1", "--out-dir", str(tmp_path)])
