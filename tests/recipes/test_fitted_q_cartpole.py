"""The fitted-Q CartPole recipe runs at a tiny budget with our FittedQLoss and with TorchRL's DQNLoss in the same loop;
checkpoints (replay buffer included) resume where they stopped."""

import math

import pytest
import torch

from rlblocks.recipes.fitted_q_cartpole import main

TINY = ["--total-frames", "200", "--frames-per-batch", "20", "--learning-starts", "100", "--batch-size", "16",
        "--updates-per-batch", "1", "--target-update", "2", "--hidden", "16", "--eval-episodes", "1",
        "--log-every", "1"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Both losses in the same loop, same seed: {loss: (summary, out_dir)}."""
    out = {}
    for loss in ("fitted-q", "torchrl-dqn"):
        path = tmp_path_factory.mktemp(loss)
        out[loss] = main([*TINY, "--loss", loss, "--out-dir", str(path)]), path
    return out


@pytest.mark.parametrize("loss", ["fitted-q", "torchrl-dqn"])
def test_recipe_runs_tiny(loss, runs):
    summary, path = runs[loss]
    assert summary["frames"] == 200
    assert math.isfinite(summary["eval_return"]) and summary["eval_return"] >= 1
    assert (path / "checkpoint.pt").is_file() and (path / "learning_curve.png").is_file()
    scalars = path / loss / "scalars"
    assert (scalars / "train_return.csv").is_file()
    assert (scalars / "loss.csv").is_file()  # FittedQLoss writes "loss" as DQNLoss does (losses/fitted_q.py)


def test_both_losses_train_the_same_weights_in_the_same_loop(runs):
    # equal losses and gradients on every batch (tests/losses/test_fitted_q.py), the same seed and the same loop:
    # the online and target weights after training agree to float precision
    ours = torch.load(runs["fitted-q"][1] / "checkpoint.pt", weights_only=False)["modules"]["loss"]
    theirs = torch.load(runs["torchrl-dqn"][1] / "checkpoint.pt", weights_only=False)["modules"]["loss"]
    common = sorted(set(ours) & set(theirs))
    assert len(common) >= 8 and any(key.startswith("target_") for key in common)
    for key in common:
        torch.testing.assert_close(ours[key], theirs[key], rtol=1e-4, atol=1e-5)
    assert runs["fitted-q"][0]["train_return"] == runs["torchrl-dqn"][0]["train_return"]


def test_soft_target_updates_run(tmp_path):
    summary = main([*TINY, "--tau", "0.05", "--eval-episodes", "0", "--out-dir", str(tmp_path)])
    assert summary["frames"] == 200 and "eval_return" not in summary


def test_resume_continues_from_the_checkpoint(tmp_path):
    args = [*TINY, "--eval-episodes", "0", "--out-dir", str(tmp_path)]
    main([*args[:1], "120", *args[2:]])
    first = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    summary = main([*args, "--resume", "true"])
    second = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert first["frames"] == 120 and summary["frames"] == second["frames"] == 200
    # learning went on from the restored weights, and epsilon kept annealing from where it was
    changed = [not torch.equal(a, b) for a, b in zip(first["modules"]["loss"].values(),
                                                      second["modules"]["loss"].values(), strict=True)]
    assert any(changed)
    assert second["modules"]["exploration"]["eps"] < first["modules"]["exploration"]["eps"] < 1.0
    assert second["extra"]["curve"][0][: len(first["extra"]["curve"][0])] == first["extra"]["curve"][0]


def test_bad_arguments_are_rejected(tmp_path):
    with pytest.raises(SystemExit, match="--loss must be one of"):
        main(["--loss", "sarsa", "--out-dir", str(tmp_path)])
    with pytest.raises(SystemExit, match="must be >= 1"):
        main(["--updates-per-batch", "0", "--out-dir", str(tmp_path)])


def test_backend_and_workers_are_checked_before_anything_is_written(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(SystemExit, match="--workers 2 with --backend direct .* pass --backend process"):
        main([*TINY, "--workers", "2", "--out-dir", str(out)])
    with pytest.raises(SystemExit, match=r"--frames-per-batch \(20\) must be a multiple of --workers \(3\)"):
        main([*TINY, "--backend", "process", "--workers", "3", "--out-dir", str(out)])
    assert not out.exists()


def test_metrics_csv_has_a_row_per_batch(runs):
    import csv

    summary, path = runs["fitted-q"]
    with (path / "fitted-q" / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["frames"]) for r in rows] == list(range(20, 201, 20))
    assert all(r["loss"] == "" for r in rows[:4]) and all(r["loss"] != "" for r in rows[4:])  # learning starts at 100
    returns = [float(r["train_return"]) for r in rows if r["train_return"]]
    assert returns and returns[-1] == summary["train_return"]
