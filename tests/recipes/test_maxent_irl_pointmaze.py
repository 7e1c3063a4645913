"""maxent-irl-pointmaze at a tiny budget: records LeRobot demos, runs the IRL loop, evaluates, writes CSV + PNG."""

import json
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
        "--policy-steps", "1", "--episodes-per-batch", "2", "--epochs", "1", "--minibatch-size", "40",
        "--hidden", "16", "--eval-episodes", "1", "--bc-steps", "20", "--keep-best", "true",
        "--transfer-batches", "2", "--out-dir", str(tmp_path),
    ])
    demos = load_lerobot(tmp_path / "demos", key_map=KEY_MAP)[:]  # recorded (no --dataset), in LeRobot v3.0
    assert demos.shape == (80,) and demos["episode"].unique().tolist() == [0, 1]
    goal = demos["observation"][:, 4:6]  # the goal cell (3, 3) is centred at (1, -1); the env jitters it by 0.25
    assert demos["observation"].shape == (80, 6) and (goal - torch.tensor([1.0, -1.0])).abs().max() <= 0.25
    assert summary["demos"] == 2 and summary["frames"] == 3 * 2 * 40
    restarts = len(summary["transfer_restarts"])  # the default --transfer-restarts 6, ended by --transfer-stop
    assert 1 <= restarts <= 6 and summary["transfer_frames"] == restarts * 2 * 2 * 40
    assert summary["expert_success_rate"] == 1.0 and summary["expert_return"] > 0  # the goal is one cell away
    assert 0.0 <= summary["irl_success_rate"] <= 1.0 and math.isfinite(summary["irl_return"])
    assert 0.0 <= summary["bc_success_rate"] <= 1.0 and 0.0 <= summary["transfer_success_rate"] <= 1.0
    assert summary["transfer_vs_expert"] == summary["transfer_success_rate"]  # the expert's rate is 1
    assert math.isfinite(summary["feature_gap_first"]) and summary["feature_gap_first"] > 0
    rows = (tmp_path / "maxent-irl-pointmaze" / "scalars" / "feature_gap.csv").read_text().split()
    gaps = [float(row.split(",")[1]) for row in rows]
    assert len(gaps) == 3
    # --keep-best: the returned iterate is the one of the smallest logged feature gap
    best = min(range(3), key=gaps.__getitem__)
    assert summary["best_iteration"] == best + 1 and summary["feature_gap_best"] == pytest.approx(gaps[best])
    if best == 0:  # the reward before the first step: theta = 0
        assert summary["reward_goal"] == summary["reward_start"] == 0.0
    else:  # the expert spends its time at the goal, the policy less so: the first steps raise r there
        assert summary["reward_goal"] > summary["reward_start"]
    # the noise floor: sqrt(tr Cov (1/N + 1/M)) of the 2 demos' discounted RBF sums, M = 2 policy episodes
    from rlblocks.imitation.maxent_irl_features import discounted_episode_sums

    phi = maxent_irl_pointmaze.rbf_features(maxent_irl_pointmaze.Config())(demos["observation"]).reshape(2, 40, -1)
    sums = discounted_episode_sums(phi, torch.zeros(2, 40, dtype=torch.bool), 1.0)  # --irl-gamma 1
    assert summary["feature_gap_noise"] == pytest.approx(float((sums.var(0).sum() * (1 / 2 + 1 / 2)).sqrt()),
                                                         rel=1e-5)
    # the transfer agent trained on the learned reward alone: 2 logged batches
    transfer = (tmp_path / "transfer" / "metrics.csv").read_text().splitlines()
    assert transfer[0].startswith("batch,") and len(transfer) == 3
    assert json.loads((tmp_path / "summary.json").read_text())["reward_peak_to_goal"] == summary["reward_peak_to_goal"]
    assert Path(summary["png"]).stat().st_size > 20_000
    with pytest.raises(SystemExit, match="not a free cell"):
        maxent_irl_pointmaze.main(["--start", "2,2", "--out-dir", str(tmp_path / "bad")])
    with pytest.raises(SystemExit, match="pass one of them"):
        maxent_irl_pointmaze.main(["--average-last", "3", "--keep-best", "true", "--out-dir", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()


def test_the_vector_env_is_the_goal_env():
    """The training env (episodes side by side in one VectorGymEnv) observes and moves as make_env's goal env."""
    cfg = maxent_irl_pointmaze.Config(start="1,1", goal="3,3", max_steps=30)
    goal_env = maxent_irl_pointmaze.make_env(cfg, 5)
    vec = maxent_irl_pointmaze.make_train_env(cfg, 5, 2)  # copy 0 seeded 5, as the goal env
    a = goal_env.reset()
    b = vec.reset()
    torch.testing.assert_close(b["observation"][0], a["observation"])
    actions = torch.rand(30, 2) * 2 - 1
    for t in range(30):
        a = goal_env.step(a.set("action", actions[t]))["next"]
        b = vec.step(b.set("action", actions[t].expand(2, 2)))["next"]
        torch.testing.assert_close(b["observation"][0], a["observation"])
        assert bool(b["reward"][0, 0] > 0) == bool(a["success"])  # the continuing task pays 1 exactly at success
    assert not torch.equal(b["observation"][0], b["observation"][1])  # copy 1: another seed, another start jitter
    assert vec.batch_size == (2,) and b["observation"].dtype == torch.float32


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


def features(**settings):
    """The recipe's reward features for these Config settings (the others at their defaults)."""
    return maxent_irl_pointmaze.rbf_features(maxent_irl_pointmaze.Config(**settings))


def test_goal_rbf_adds_one_feature_of_the_offset_from_the_goal():
    plain = features(rbf_frame="maze", goal_rbf=0.0, goal_rbf_wide=0.0)
    cfg = maxent_irl_pointmaze.Config(rbf_frame="maze", goal_rbf=0.3, goal_rbf_wide=0.0)
    both = maxent_irl_pointmaze.rbf_features(cfg)
    assert plain.num_features == 49 and both.num_features == 50
    obs = torch.tensor([[0.9, -0.8, 0.5, 0.0, 1.1, -1.2], [-1.0, 1.0, 0.0, 0.0, 1.0, -1.0]])
    phi = both(obs)
    torch.testing.assert_close(phi[:, :49], plain(obs))  # the maze's RBFs read the position alone
    offset = obs[:, :2] - obs[:, 4:6]
    torch.testing.assert_close(phi[:, 49], torch.exp(-(offset**2).sum(-1) / (2 * 0.3**2)))
    # the reward map puts the goal at its cell's centre: there the offset feature is 1
    from rlblocks.imitation.maxent_irl_features import LinearReward

    reward = LinearReward(both)
    with torch.no_grad():
        reward.theta[49] = 1.0
    xx, yy, r = maxent_irl_pointmaze.reward_map(reward, cfg, n=101)
    peak = maxent_irl_pointmaze.reward_peak(reward, cfg)
    torch.testing.assert_close(peak, maxent_irl_pointmaze.cell_center(cfg.goal))
    assert torch.isnan(r).any() and float(torch.nan_to_num(r, nan=0.0).max()) == pytest.approx(1.0)


def test_goal_frame_rbfs_move_with_the_goal_in_the_observation():
    """--rbf-frame goal: the maze grid read at (x, y) - desired_goal + the goal cell's centre (the env's goal jitter
    undone), so at the cell-centred goal it is the maze frame's map, and shifting goal and ball together keeps it."""
    maze = features(rbf_frame="maze", goal_rbf=0.0, goal_rbf_wide=0.0)
    goal = features(rbf_frame="goal", goal_rbf=0.0, goal_rbf_wide=0.0)
    assert goal.num_features == maze.num_features == 49
    centred = torch.tensor([[0.9, -0.8, 0.5, 0.0, 1.0, -1.0], [-1.0, 1.0, 0.0, 0.0, 1.0, -1.0]])
    torch.testing.assert_close(goal(centred), maze(centred))
    jitter = torch.tensor([0.2, -0.15])
    moved = centred.clone()
    moved[:, :2] += jitter
    moved[:, 4:6] += jitter
    torch.testing.assert_close(goal(moved), maze(centred))
    assert not torch.allclose(maze(moved), maze(centred))  # the maze frame does not follow the goal
    with pytest.raises(SystemExit, match="rbf-frame"):
        maxent_irl_pointmaze.main(["--rbf-frame", "ball"])


def test_goal_rbf_wide_adds_a_second_offset_rbf():
    """--goal-rbf-wide: one more plain RBF of the offset from the goal, after the narrow one."""
    cfg = maxent_irl_pointmaze.Config(rbf_frame="goal", goal_rbf=0.3, goal_rbf_wide=1.0)
    phi = maxent_irl_pointmaze.rbf_features(cfg)
    narrow = maxent_irl_pointmaze.rbf_features(maxent_irl_pointmaze.Config(rbf_frame="goal", goal_rbf=0.3,
                                                                            goal_rbf_wide=0.0))
    assert phi.num_features == 51 and narrow.num_features == 50
    obs = torch.tensor([[0.9, -0.8, 0.5, 0.0, 1.1, -1.2], [-1.0, 1.0, 0.0, 0.0, 1.0, -1.0]])
    torch.testing.assert_close(phi(obs)[:, :50], narrow(obs))
    d2 = ((obs[:, :2] - obs[:, 4:6]) ** 2).sum(-1)
    torch.testing.assert_close(phi(obs)[:, 50], torch.exp(-d2 / 2.0))


def test_return_scaled_update_divides_rewards_by_the_running_std_of_discounted_sums():
    """--scale-rewards: the inner update sees reward / std of all running discounted sums so far (reset after done);
    the collected batch itself is left as it was."""
    from tensordict import TensorDict

    seen = []
    update = maxent_irl_pointmaze.ReturnScaledUpdate(lambda b: seen.append(b["next", "reward"].clone()) or {"x": 1.0},
                                                     gamma=0.5)
    g = torch.Generator().manual_seed(0)
    batches = []
    for _ in range(2):
        r = torch.randn(3, 4, 1, generator=g) * 10
        done = torch.zeros(3, 4, 1, dtype=torch.bool)
        done[0, 1] = True  # row 0: an episode ends after step 1, its sum restarts at step 2
        batches.append(TensorDict({"next": {"reward": r, "done": done}}, batch_size=[3, 4]))
    sums = []
    for b in batches:
        out = update(b)
        r, d = b["next", "reward"][..., 0].tolist(), b["next", "done"][..., 0].tolist()
        for row, ends in zip(r, d, strict=True):
            acc = 0.0
            for value, end in zip(row, ends, strict=True):
                acc = 0.5 * acc + value
                sums.append(acc)
                acc = 0.0 if end else acc
        std = torch.tensor(sums).var(unbiased=False).sqrt().item()
        assert out["x"] == 1.0 and out["reward_scale"] == pytest.approx(std, rel=1e-5)
        torch.testing.assert_close(seen[-1], b["next", "reward"] / out["reward_scale"])
    assert not torch.equal(seen[-1], batches[-1]["next", "reward"])  # the batch kept its own (unscaled) rewards


def test_best_restart_keeps_the_highest_learned_return():
    runs = [{"learned_return": r} for r in (3.0, 7.5, -1.0, 7.5)]
    assert maxent_irl_pointmaze.best_restart(runs) == 1  # the highest; of equals, the first
    assert maxent_irl_pointmaze.best_restart(runs[:1]) == 0 and maxent_irl_pointmaze.best_restart(runs[2:]) == 1
    with pytest.raises(ValueError, match="no runs"):
        maxent_irl_pointmaze.best_restart([])


def test_transfer_progress_ignores_a_constant_in_the_reward_and_flags_a_wrong_ranking():
    progress, reaches = maxent_irl_pointmaze.transfer_progress, maxent_irl_pointmaze.reaches
    assert progress(550.0, 100.0, 1000.0) == pytest.approx(0.5) and progress(100.0, 100.0, 1000.0) == 0.0
    for c in (-5.0, 3.0):  # a constant c per step over a 200-step horizon moves every return by 200 c
        assert progress(550.0 + 200 * c, 100.0 + 200 * c, 1000.0 + 200 * c) == pytest.approx(0.5)
    assert progress(400.0, 380.0, -320.0) == -float("inf")  # the demonstrations below a fresh policy
    assert reaches(0.5, 0.5) and not reaches(0.49, 0.5) and not reaches(1e9, float("inf"))


RESTART_TINY = ["--start", "3,2", "--goal", "3,3", "--max-steps", "40", "--record-episodes", "2", "--iterations",
                "1", "--policy-steps", "1", "--episodes-per-batch", "2", "--epochs", "1", "--minibatch-size", "40",
                "--hidden", "16", "--eval-episodes", "1", "--transfer-batches", "6", "--transfer-restarts", "1"]


def learned_returns(path: Path) -> list:
    import csv

    with path.open() as f:
        return [float(row["learned_return"]) for row in csv.DictReader(f)]


@pytest.mark.slow
def test_transfer_restarts_keep_the_run_of_the_highest_learned_return(tmp_path, monkeypatch):
    """--transfer-restarts 2: run 0 is the run of --transfer-restarts 1 (the default), batch for batch; the kept agent
    (checkpointed and evaluated) is the one best_restart picks from the learned returns."""
    one = maxent_irl_pointmaze.main([*RESTART_TINY, "--out-dir", str(tmp_path / "one")])
    demos = ["--dataset", str(tmp_path / "one" / "demos")]  # the same demonstrations
    two = maxent_irl_pointmaze.main([*RESTART_TINY, *demos, "--transfer-restarts", "2", "--transfer-stop", "inf",
                                     "--out-dir", str(tmp_path / "two")])
    ret_one = learned_returns(tmp_path / "one" / "transfer" / "metrics.csv")
    assert len(ret_one) == 6 and ret_one == learned_returns(tmp_path / "two" / "transfer" / "metrics.csv")
    ret_two = learned_returns(tmp_path / "two" / "transfer" / "metrics_restart1.csv")
    assert len(ret_two) == 6 and ret_two != ret_one  # another fresh agent
    [only] = one["transfer_restarts"]
    assert only["restart"] == 0 and only["learned_return"] == pytest.approx(sum(ret_one[-5:]) / 5)
    assert one["transfer_kept"] == 0 and two["transfer_frames"] == 2 * one["transfer_frames"] == 2 * 6 * 2 * 40
    runs = two["transfer_restarts"]
    assert [r["learned_return"] for r in runs] == pytest.approx([sum(ret_one[-5:]) / 5, sum(ret_two[-5:]) / 5])
    kept = 0 if runs[0]["learned_return"] >= runs[1]["learned_return"] else 1
    assert two["transfer_kept"] == kept and two["transfer_success_rate"] == runs[kept]["success_rate"]
    marker = json.loads((tmp_path / "two" / "rlblocks-run.json").read_text())
    assert marker["config"]["transfer_restarts"] == 2

    def agent(name):
        return torch.load(tmp_path / name / "checkpoint.pt", weights_only=False)["modules"]["fresh_actor"]

    monkeypatch.setattr(maxent_irl_pointmaze, "best_restart", lambda runs: len(runs) - 1)  # always the last run
    maxent_irl_pointmaze.main([*RESTART_TINY, *demos, "--transfer-restarts", "2", "--transfer-stop", "inf",
                               "--out-dir", str(tmp_path / "last")])
    first, last = agent("one"), agent("last")
    assert any(not torch.equal(first[k], last[k]) for k in first)  # run 1's agent replaced run 0's
    for k, v in agent("two").items():
        torch.testing.assert_close(v, (first, last)[kept][k], rtol=0, atol=0)
    with pytest.raises(SystemExit, match=r"--transfer-restarts 1 \(saved run: 2\)"):
        maxent_irl_pointmaze.main([*RESTART_TINY, *demos, "--resume", "true", "--out-dir", str(tmp_path / "two")])


def test_transfer_restarts_stop_at_the_first_run_that_reaches_the_demonstrations(tmp_path, monkeypatch):
    """The restarts end at the first run for which ``reaches`` holds; the demonstrations' learned return the
    progress reads equals the frozen reward summed over every demonstration frame, divided by the episodes."""
    from rlblocks.imitation import GOAL_ENV_KEY_MAP, load_lerobot
    from rlblocks.imitation.maxent_irl_features import LinearReward

    calls, seen = [], []
    progress = maxent_irl_pointmaze.transfer_progress

    def spy(learned, first, demo):
        calls.append((learned, first, demo))
        return progress(learned, first, demo)

    def reaches(p, fraction):
        seen.append((p, fraction))
        return len(seen) == 2  # the second run reaches it

    monkeypatch.setattr(maxent_irl_pointmaze, "transfer_progress", spy)
    monkeypatch.setattr(maxent_irl_pointmaze, "reaches", reaches)
    out = maxent_irl_pointmaze.main([*RESTART_TINY[:-2], "--transfer-restarts", "4", "--transfer-stop", "0.7",
                                     "--out-dir", str(tmp_path / "run")])
    runs = out["transfer_restarts"]
    assert len(calls) == len(seen) == len(runs) == 2 and out["transfer_frames"] == 2 * 6 * 2 * 40
    assert [c[0] for c in calls] == [r["learned_return"] for r in runs] and {f for _, f in seen} == {0.7}
    for k, r in enumerate(runs):  # the first batch's learned return, from each run's own log
        path = tmp_path / "run" / "transfer" / ("metrics.csv" if k == 0 else f"metrics_restart{k}.csv")
        assert r["first_learned_return"] == pytest.approx(learned_returns(path)[0]) == calls[k][1]
        assert r["progress"] == seen[k][0]
    cfg = maxent_irl_pointmaze.parse_config(maxent_irl_pointmaze.Config, RESTART_TINY, prog="t", description="")
    reward = LinearReward(maxent_irl_pointmaze.rbf_features(cfg))
    saved = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)["modules"]["reward"]
    reward.load_state_dict(saved)
    demos = load_lerobot(tmp_path / "run" / "demos", key_map=GOAL_ENV_KEY_MAP)
    every = demos[:]
    with torch.no_grad():
        total = reward(every["observation"], every["action"]).sum().item()
    assert calls[0][2] == pytest.approx(total / len(demos.meta.episodes), rel=1e-5)
    assert out["transfer_demo_learned_return"] == calls[0][2] == calls[1][2]


def test_medium_preset_puts_start_goal_and_features_where_the_env_has_them(tmp_path):
    """maxent-irl-pointmaze-medium: PointMaze_Medium-v3 with the start and goal cells at the centres cell_center
    gives (the env's own placement, read back from the recorded demos), and the RBF grid over its 6 x 6 free area."""
    out = tmp_path / "medium"
    summary = maxent_irl_pointmaze.main(
        ["--record-episodes", "2", "--iterations", "2", "--policy-steps", "1", "--episodes-per-batch", "2",
         "--epochs", "1", "--minibatch-size", "100", "--hidden", "16", "--eval-episodes", "1", "--transfer-batches",
         "1", "--transfer-restarts", "1", "--out-dir", str(out)], prog="rlblocks run maxent-irl-pointmaze-medium")
    cfg = json.loads((out / "rlblocks-run.json").read_text())["config"]
    assert cfg["maze"] == "medium" and cfg["goal"] == "2,5" and cfg["max_steps"] == 200 and cfg["rbf_grid"] == 13
    # of two iterates, the first (theta = 0) scores the demos no higher than the untrained policy: the second is kept
    assert cfg["keep_best"] and summary["best_iteration"] == 2
    demos = load_lerobot(out / "demos", key_map=KEY_MAP)[:]
    goal = maxent_irl_pointmaze.cell_center("2,5", "medium")
    start = maxent_irl_pointmaze.cell_center("1,1", "medium")
    assert torch.allclose(goal, torch.tensor([1.5, 1.5])) and torch.allclose(start, torch.tensor([-2.5, 2.5]))
    assert (demos["observation"][:, 4:6] - goal).abs().max() <= 0.25  # the env's goal, jittered by up to 0.25
    first = demos["observation"][demos["episode"].diff(prepend=torch.tensor([-1])) != 0][:, :2]
    assert (first - start).abs().max() <= 0.25  # each episode starts in the start cell
    assert summary["expert_success_rate"] == 1.0 and summary["demo_frames"] == 2 * 200
    features = maxent_irl_pointmaze.rbf_features(maxent_irl_pointmaze.Config(maze="medium", rbf_grid=13))
    assert features(demos["observation"][:1]).shape[-1] == 13 * 13 + 2
    with pytest.raises(SystemExit, match="not a free cell of the medium map"):
        maxent_irl_pointmaze.maze_map("1,3", "2,5", "medium")  # (1, 3) is a wall of Medium
