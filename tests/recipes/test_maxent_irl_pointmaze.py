"""maxent-irl-pointmaze at a tiny budget: records LeRobot demos, runs the IRL loop, evaluates, writes CSV + PNG."""

import math
from pathlib import Path

import pytest
import torch

from rlblocks.imitation import GOAL_ENV_KEY_MAP as KEY_MAP
from rlblocks.imitation import load_lerobot
from rlblocks.recipes import maxent_irl_pointmaze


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


TINY = ["--start", "3,2", "--goal", "3,3", "--max-steps", "40", "--record-episodes", "2", "--iterations", "2",
        "--policy-steps", "1", "--episodes-per-batch", "2", "--epochs", "1", "--minibatch-size", "40",
        "--hidden", "16", "--eval-episodes", "1", "--bc-steps", "20"]


def test_workers_must_split_the_episodes(tmp_path):
    with pytest.raises(SystemExit, match="--episodes-per-batch 2 must be a multiple of --workers 3"):
        maxent_irl_pointmaze.main([*TINY, "--backend", "process", "--workers", "3", "--out-dir", str(tmp_path / "r")])
    with pytest.raises(SystemExit, match="pass --backend process"):
        maxent_irl_pointmaze.main([*TINY, "--workers", "2", "--out-dir", str(tmp_path / "r")])
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_process_workers_get_the_learned_reward_from_the_trainer(tmp_path):
    """Two worker processes; the learned reward labels their batches here: the IRL loop reads the same keys."""
    summary = maxent_irl_pointmaze.main([*TINY, "--backend", "process", "--workers", "2", "--out-dir", str(tmp_path)])
    assert summary["frames"] == 2 * 2 * 40 and summary["iterations"] == 2
    assert math.isfinite(summary["feature_gap_first"]) and summary["feature_gap_first"] > 0
    assert math.isfinite(summary["policy_learned_return"]) and math.isfinite(summary["expert_learned_return"])
    # the batches carried the env's own reward as true_reward beside the learned one (else no true_return logged)
    scalars = tmp_path / "maxent-irl-pointmaze" / "scalars"
    assert len((scalars / "true_return.csv").read_text().splitlines()) == 2
    rows = (tmp_path / "maxent-irl-pointmaze" / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,") and "true_return" in rows[0].split(",") and len(rows) == 3


def test_labelling_each_batch_equals_the_reward_in_the_env():
    """What --backend process / ray do (the learned reward labels the batch here) gives the env transform's values."""
    from rlblocks.collectors.build import make_collector
    from rlblocks.collectors.learned_reward import LearnedReward
    from rlblocks.imitation.maxent_irl_features import LinearReward, RBFFeatures, StateActionFeatures

    cfg = maxent_irl_pointmaze.Config(start="3,2", goal="3,3", max_steps=40)
    reward = LinearReward(StateActionFeatures(RBFFeatures.grid([-1.5, -1.5], [1.5, 1.5], [3, 3], dims=[0, 1])))
    with torch.no_grad():
        for p in reward.parameters():
            p.normal_()
    batches = []
    for make, postproc in [(lambda: maxent_irl_pointmaze.make_env(cfg, 0, reward), None),
                           (lambda: maxent_irl_pointmaze.make_env(cfg, 0), LearnedReward(reward,
                                                                                         original_key="true_reward"))]:
        collector = make_collector(make, None, frames_per_batch=40, total_frames=40, seed=0, postproc=postproc,
                                   reset_at_each_iter=True)
        torch.manual_seed(0)  # the same random actions
        batches.append(next(iter(collector)))
        collector.shutdown()
    in_env, labelled = batches
    assert torch.equal(in_env["action"], labelled["action"])
    assert in_env["next", "reward"].abs().sum() > 0 and not torch.equal(in_env["next", "reward"],
                                                                        in_env["next", "true_reward"])
    assert torch.equal(in_env["next", "true_reward"], labelled["next", "true_reward"])
    # the same values up to float rounding (one call over the batch instead of one per step)
    torch.testing.assert_close(in_env["next", "reward"], labelled["next", "reward"], rtol=1e-6, atol=1e-6)
