"""Every on-policy recipe (ppo, trpo, reinforce and their presets) runs at a tiny budget; checkpoints resume where
they stopped; the metrics CSV and the CLI behave."""

import math

import pytest
import torch

from rlblocks.recipes import RECIPES
from rlblocks.recipes.ppo import main

TINY = ["--total-frames", "256", "--frames-per-batch", "128", "--epochs", "1", "--eval-episodes", "1"]
ON_POLICY = ("rlblocks.recipes.ppo", "rlblocks.recipes.trpo", "rlblocks.recipes.reinforce")
PG_RECIPES = [name for name, (module, _) in RECIPES.items() if module in ON_POLICY]


def test_every_preset_is_registered_and_every_registered_name_has_its_preset():
    import importlib

    for module in ON_POLICY:
        presets = importlib.import_module(module).PRESETS
        assert {n for n, (m, _) in RECIPES.items() if m == module} == set(presets)


@pytest.mark.parametrize("name", PG_RECIPES)
def test_recipe_runs_tiny(name, tmp_path):
    import importlib

    module = RECIPES[name][0]
    tiny = TINY if module != "rlblocks.recipes.reinforce" else TINY[:4] + TINY[6:]  # one step a batch: no --epochs
    summary = importlib.import_module(module).main([*tiny, "--out-dir", str(tmp_path)], prog=name)
    assert summary["frames"] == 256
    assert math.isfinite(summary["eval_return"])
    assert (tmp_path / "checkpoint.pt").is_file()


def test_torchrl_ppo_runs_in_the_same_loop(tmp_path):
    summary = main([*TINY, "--loss", "torchrl-ppo", "--out-dir", str(tmp_path)], prog="ppo-pendulum")
    assert summary["frames"] == 256


def test_resume_continues_from_the_checkpoint(tmp_path):
    args = ["--frames-per-batch", "128", "--epochs", "1", "--eval-episodes", "0", "--out-dir", str(tmp_path)]
    main([*args, "--total-frames", "256"], prog="ppo-pendulum")
    first = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    summary = main([*args, "--total-frames", "384", "--resume", "true"], prog="ppo-pendulum")
    second = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert first["frames"] == 256 and summary["frames"] == second["frames"] == 384
    # one more batch of learning moved the weights; the learning curve kept its earlier points
    changed = [not torch.equal(a, b) for a, b in zip(first["modules"]["loss"].values(),
                                                      second["modules"]["loss"].values(), strict=True)]
    assert any(changed)
    assert second["extra"]["curve"][0][: len(first["extra"]["curve"][0])] == first["extra"]["curve"][0]


def test_bad_loss_name_is_rejected(tmp_path):
    with pytest.raises(SystemExit, match="--loss"):
        main(["--loss", "a2c", "--out-dir", str(tmp_path)])
    assert not tmp_path.exists() or not any(tmp_path.iterdir())


WORKERS = pytest.param(["--num-envs", "4", "--backend", "process", "--workers", "2"], marks=[pytest.mark.slow])
LAYOUTS = [["--num-envs", "1", "--policy", "tanh-normal"], WORKERS]


@pytest.mark.parametrize("extra", LAYOUTS)
def test_env_layouts_and_policies_run(extra, tmp_path):
    summary = main([*TINY, *extra, "--out-dir", str(tmp_path)], prog="ppo-pendulum")
    assert summary["frames"] == 256 and math.isfinite(summary["eval_return"])


def test_frames_per_batch_must_split_over_the_envs(tmp_path):
    with pytest.raises(SystemExit, match="multiple of --num-envs"):
        main([*TINY, "--num-envs", "3", "--out-dir", str(tmp_path)])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ppo-pendulum", "trpo-pendulum"])
def test_compiled_minibatch_loss_runs(name, tmp_path):
    import importlib

    summary = importlib.import_module(RECIPES[name][0]).main([*TINY, "--compile", "true", "--out-dir", str(tmp_path)],
                                                              prog=name)
    assert summary["frames"] == 256 and math.isfinite(summary["eval_return"])


def test_metrics_csv_has_a_header_and_a_row_per_batch_equal_to_the_scalar_logs(tmp_path, capsys):
    summary = main([*TINY, "--total-frames", "384", "--num-envs", "1", "--out-dir", str(tmp_path)], prog="ppo-pendulum")
    import csv

    with (tmp_path / "ppo" / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["frames"]) for r in rows] == [128, 256, 384]
    phases = [[float(r[f"time/{k}"]) for k in ("collect", "update", "sync")] for r in rows]  # TorchRL's timeit
    assert all(t > 0 for row in phases for t in row[:2])
    assert sum(map(sum, phases)) <= summary["seconds"]  # the phases of the batches lie within the run
    scalar = (tmp_path / "ppo" / "scalars" / "loss_objective.csv").read_text().splitlines()  # TorchRL's: step,value
    assert [float(r["loss_objective"]) for r in rows] == pytest.approx([float(line.split(",")[1]) for line in scalar])
    last = capsys.readouterr().out.strip().splitlines()[-1]  # where everything is, in one line
    for name in ("ppo/metrics.csv", "learning_curve.png", "checkpoint.pt"):
        assert str(tmp_path / name) in last and (tmp_path / name).is_file()


def test_metrics_csv_widens_for_a_new_metric_and_continues_an_existing_file(tmp_path):
    from rlblocks.recipes.metrics import MetricsCSV

    path = tmp_path / "log" / "metrics.csv"
    table = MetricsCSV(path)
    table.log(10, {"a": 1.5})
    table.log(20, {"a": 2.0, "b": -1.0})  # b first seen here: a new column, earlier rows get an empty cell
    table.log(30, {"b": 3.0})
    assert path.read_text().splitlines() == ["frames,a,b", "10,1.5,", "20,2.0,-1.0", "30,,3.0"]
    MetricsCSV(path).log(40, {"a": 4.0})  # a resumed run keeps the columns
    assert path.read_text().splitlines()[-1] == "40,4.0,"
    assert not (tmp_path / "log" / "metrics.csv.tmp").exists()
    (tmp_path / "other.csv").write_text("step,value\n1,2\n")
    with pytest.raises(SystemExit, match="not a metrics file of this run"):
        MetricsCSV(tmp_path / "other.csv")
    assert (tmp_path / "other.csv").read_text() == "step,value\n1,2\n"


def test_cli_without_arguments_prints_the_help(capsys):
    from rlblocks.cli import main as cli_main

    assert cli_main([]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: rlblocks") and "list" in out and "run" in out and "ppo-pendulum" in out


@pytest.mark.parametrize(("argv", "hint"), [
    (["run", "ppo-pendulm"], "Did you mean 'ppo-pendulum'?"),
    (["run", "dagger"], "Did you mean 'dagger-fetchreach'?"),
    (["lsit"], "Did you mean 'list'?"),
    (["ppo-pendulum"], "type rlblocks run ppo-pendulum"),
])
def test_cli_typos_get_a_did_you_mean(argv, hint, capsys):
    from rlblocks.cli import main as cli_main

    with pytest.raises(SystemExit) as err:
        cli_main(argv)
    assert err.value.code == 2 and hint in capsys.readouterr().err


def test_cli_list_into_a_closed_pipe_ends_without_a_traceback():
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "rlblocks.cli", "list"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # as `| head` does once it has its lines
    with proc.stderr:
        err = proc.stderr.read().decode()
    proc.wait()
    assert "Traceback" not in err and "BrokenPipe" not in err and proc.returncode == 1
