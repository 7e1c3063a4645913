"""maxent-irl-pointmaze at a tiny budget: records LeRobot demos, runs the IRL loop, evaluates, writes CSV + PNG."""

import math
from pathlib import Path

import pytest
import torch

from rlblocks.imitation import load_lerobot
from rlblocks.recipes import maxent_irl_pointmaze
from rlblocks.recipes.record import KEY_MAP


def test_maxent_irl_pointmaze_tiny(tmp_path):
    summary = maxent_irl_pointmaze.main([
        "--start", "3,2", "--goal", "3,3", "--max-steps", "40", "--record-episodes", "2", "--iterations", "3",
        "--policy-steps", "1", "--episodes-per-batch", "1", "--epochs", "1", "--minibatch-size", "40",
        "--hidden", "16", "--eval-episodes", "1", "--bc-steps", "20", "--out-dir", str(tmp_path),
    ])
    demos = load_lerobot(tmp_path / "demos", key_map=KEY_MAP)[:]  # recorded (no --dataset), in LeRobot v3.0
    assert demos.shape == (80,) and demos["episode"].unique().tolist() == [0, 1]
    goal = demos["observation"][:, 4:6]  # the goal cell (3, 3) is centred at (1, -1); the env jitters it by 0.25
    assert demos["observation"].shape == (80, 6) and (goal - torch.tensor([1.0, -1.0])).abs().max() <= 0.25
    assert summary["demos"] == 2 and summary["frames"] == 3 * 40
    assert summary["expert_success_rate"] == 1.0 and summary["expert_return"] > 0  # the goal is one cell away
    assert 0.0 <= summary["irl_success_rate"] <= 1.0 and math.isfinite(summary["irl_return"])
    assert 0.0 <= summary["bc_success_rate"] <= 1.0 and 0.0 <= summary["irl_last_success_rate"] <= 1.0
    assert math.isfinite(summary["feature_gap_first"]) and summary["feature_gap_first"] > 0
    rows = (tmp_path / "maxent-irl-pointmaze" / "scalars" / "feature_gap.csv").read_text().split()
    gaps = [float(row.split(",")[1]) for row in rows]
    assert len(gaps) == 3
    # --keep-best (default): the returned iterate is the one of the smallest logged feature gap
    best = min(range(3), key=gaps.__getitem__)
    assert summary["best_iteration"] == best + 1 and summary["feature_gap_best"] == pytest.approx(gaps[best])
    if best == 0:  # the reward before the first step: theta = 0
        assert summary["reward_goal"] == summary["reward_start"] == 0.0
    else:  # the expert spends its time at the goal, the policy less so: the first steps raise r there
        assert summary["reward_goal"] > summary["reward_start"]
    assert Path(summary["png"]).stat().st_size > 20_000
    with pytest.raises(SystemExit, match="not a free cell"):
        maxent_irl_pointmaze.main(["--start", "2,2", "--out-dir", str(tmp_path / "bad")])
