"""The exploration-riverswim recipe at a tiny budget: every learner runs, the CSV log and the PNG are written,
and the TorchRL-env backend gives the same regrets as the direct sampler."""

import pytest

from rlblocks.recipes.exploration_riverswim import main


def test_recipe_runs_and_writes_log_and_png(tmp_path):
    summary = main(["--out-dir", str(tmp_path), "--episodes", "30", "--runs", "2", "--log-every", "10"])
    assert set(summary) == {"psrl", "ucrl2", "qlearning"}
    for row in summary.values():
        assert 0 <= row["regret_min"] <= row["regret_mean"] <= row["regret_max"] <= 30 * 3.4
    # 30 episodes: epsilon-greedy has learned nothing (regret ~3.3 per episode), PSRL already swims right
    assert summary["psrl"]["regret_mean"] < summary["qlearning"]["regret_mean"]
    assert (tmp_path / "riverswim_regret.png").stat().st_size > 10_000
    scalars = tmp_path / "exploration-riverswim" / "scalars"
    for name in summary:
        lines = (scalars / name / "cumulative_regret.csv").read_text().strip().splitlines()
        assert len(lines) == 3  # episodes 10, 20, 30
    import csv

    with (tmp_path / "exploration-riverswim" / "metrics.csv").open() as f:  # the same numbers, one table
        rows = list(csv.DictReader(f))
    assert [int(r["steps"]) for r in rows] == [200, 400, 600]  # H = 20
    for name in summary:
        values = [float(line.split(",")[1]) for line in (scalars / name / "cumulative_regret.csv").read_text().split()]
        assert [float(r[f"{name}/cumulative_regret"]) for r in rows] == pytest.approx(values)


def test_env_backend_matches_direct(tmp_path):
    args = ["--episodes", "3", "--runs", "2", "--algorithms", "psrl,qlearning"]
    direct = main([*args, "--out-dir", str(tmp_path / "d")])
    env = main([*args, "--out-dir", str(tmp_path / "e"), "--backend", "env"])
    for name in direct:
        assert env[name]["regret_mean"] == pytest.approx(direct[name]["regret_mean"], abs=1e-12)
        assert env[name]["realised_regret_mean"] == pytest.approx(direct[name]["realised_regret_mean"], abs=1e-12)


def test_recipe_rejects_unknown_algorithm(tmp_path):
    with pytest.raises(SystemExit):
        main(["--out-dir", str(tmp_path), "--algorithms", "psrl,dqn"])
