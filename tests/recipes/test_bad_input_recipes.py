"""Bad input to the recipes: one clear error naming the flag or path to fix, and nothing on disk changed."""

import dataclasses
import hashlib
import importlib
from pathlib import Path

import pytest
import torch

from rlblocks.recipes import RECIPES
from rlblocks.recipes._config import FlagError, parse_config
from rlblocks.recipes.run_dir import RUN_MARKER, default_out_dir

REACH = Path(__file__).resolve().parents[1] / "data" / "lerobot" / "reach"  # 20 FetchReach episodes
PG = "rlblocks.recipes.ppo"
ON_POLICY = ("rlblocks.recipes.ppo", "rlblocks.recipes.trpo", "rlblocks.recipes.reinforce")
TINY = ["--total-frames", "128", "--frames-per-batch", "64", "--epochs", "1", "--eval-episodes", "0",
        "--hidden", "16"]


def snapshot(folder: Path) -> dict:
    """Every file and folder under ``folder`` with its content's hash (None for folders)."""
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
            for p in sorted(folder.rglob("*"))}


def run_pg(args, out, name="ppo-pendulum"):
    main = importlib.import_module(RECIPES[name][0]).main
    return main([*TINY, *args, "--out-dir", str(out)], prog=f"rlblocks run {name}")


BAD_FLAGS = [
    (PG, "--total-frames", "0", ">= 1"), (PG, "--total-frames", "-5", ">= 1"), (PG, "--frames-per-batch", "0", ">= 1"),
    (PG, "--epochs", "0", ">= 1"), (PG, "--gamma", "2", "in (0, 1]"), (PG, "--lr", "-1", "> 0"),
    (PG, "--checkpoint-every", "0", ">= 1"), (PG, "--gae-lambda", "nan", "in [0, 1]"),
    (PG, "--critic-loss", "l3", "one of"), ("rlblocks.recipes.fitted_q_cartpole", "--gamma", "0", "in (0, 1]"),
    ("rlblocks.recipes.fitted_q_cartpole", "--tau", "1.5", "in [0, 1]"),
    ("rlblocks.recipes.bc_fetchreach", "--steps", "0", ">= 1"),
    ("rlblocks.recipes.bc_fetchreach", "--noise", "-0.1", ">= 0"),
    ("rlblocks.recipes.dagger_fetchreach", "--rounds", "-1", ">= 0"),
    ("rlblocks.recipes.dagger_fetchreach", "--beta", "0,2", "[0, 1]"),
    ("rlblocks.recipes.dagger_fetchreach", "--bc-demos", "1,x", "positive integers"),
    ("rlblocks.recipes.maxent_irl_pointmaze", "--iterations", "0", ">= 1"),
    ("rlblocks.recipes.ppo_bonus", "--chain", "1", ">= 2"),
    ("rlblocks.recipes.gridworld_planning", "--slip", "2", "in [0, 1]"),
    ("rlblocks.recipes.cpi_gridworld", "--threads", "0", ">= 1"),
    ("rlblocks.recipes.exploration_riverswim", "--episodes", "0", ">= 1"),
    ("rlblocks.recipes.maxent_irl_gridworld", "--gamma", "1", "in (0, 1)"),
]


@pytest.mark.parametrize(("module", "flag", "value", "expected"), BAD_FLAGS)
def test_bad_numeric_flag_is_one_line_naming_the_flag(module, flag, value, expected, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(FlagError) as err:
        importlib.import_module(module).main([flag, value, "--out-dir", str(out)])
    assert err.value.code == 2  # argparse's usage-error status
    assert f"argument {flag}: " in str(err.value) and expected in str(err.value) and value in str(err.value)
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"argument {flag}" in lines[0]
    assert not out.exists()


@pytest.mark.parametrize("module", sorted({m for m, _ in RECIPES.values()} - {"rlblocks.recipes.record"}))
def test_every_numeric_field_declares_its_range(module):
    cfg = importlib.import_module(module).Config
    for field in dataclasses.fields(cfg):
        if field.type in ("int", "float", int, float):
            assert "range" in field.metadata or "check" in field.metadata, f"{module}: --{field.name}"


def test_unknown_env_and_missing_gpu_are_one_line(tmp_path, capsys):
    with pytest.raises(FlagError, match="argument --env: 'NoSuchEnv-v0' is not a registered Gymnasium id"):
        run_pg(["--env", "NoSuchEnv-v0"], tmp_path / "a")
    if not torch.cuda.is_available():
        with pytest.raises(FlagError, match="argument --device: 'cuda': no CUDA device .* pass --device cpu"):
            run_pg(["--device", "cuda"], tmp_path / "b")
    with pytest.raises(FlagError, match="argument --device: 'gpu0' is not a torch device"):
        run_pg(["--device", "gpu0"], tmp_path / "c")
    assert not any(tmp_path.iterdir())


def test_each_recipe_has_its_own_default_folder():
    names = [n for n, (m, _) in RECIPES.items() if m in ON_POLICY]
    dirs = set()
    for n in names:
        module = importlib.import_module(RECIPES[n][0])
        dirs.add(parse_config(module.Config, [], prog=f"rlblocks run {n}", description="",
                              defaults=default_out_dir(f"rlblocks run {n}", module.PRESETS[n])).out_dir)
    assert dirs == {f"outputs/{n}" for n in names}


def test_resume_without_a_run_names_the_fix(tmp_path):
    with pytest.raises(SystemExit, match="--resume true: .* holds no run to continue; run without --resume"):
        run_pg(["--resume", "true"], tmp_path / "new")
    assert not (tmp_path / "new").exists()


def test_a_folder_that_is_not_a_run_is_never_touched(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    before = snapshot(out)
    for extra in ([], ["--overwrite", "true"], ["--resume", "true"]):
        with pytest.raises(SystemExit, match="not an rlblocks run folder .* pass a new or empty --out-dir"):
            run_pg(extra, out)
        assert snapshot(out) == before


def test_rerun_resume_and_overwrite_in_the_same_folder(tmp_path):
    out = tmp_path / "run"
    run_pg([], out)
    (out / "notes.txt").write_text("mine")
    before = snapshot(out)
    with pytest.raises(SystemExit, match="holds an earlier ppo-pendulum run: pass --resume true .* --overwrite true"):
        run_pg([], out)
    with pytest.raises(SystemExit, match="holds a run of ppo-pendulum, not ppo-hopper: pass another --out-dir"):
        run_pg([], out, name="ppo-hopper")
    with pytest.raises(SystemExit, match=r"--hidden 32 \(saved run: 16\).*Pass the saved values"):
        run_pg(["--hidden", "32", "--resume", "true"], out)
    with pytest.raises(SystemExit, match="exclude each other"):
        run_pg(["--resume", "true", "--overwrite", "true"], out)
    assert snapshot(out) == before
    # --overwrite: the recipe's own files are replaced (one run's rows, not two), the user's file stays
    rows = (out / "ppo" / "scalars" / "loss_objective.csv").read_text()
    run_pg(["--overwrite", "true"], out)
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "ppo" / "scalars" / "loss_objective.csv").read_text() == rows  # same seed: the same two rows
    assert len(rows.splitlines()) == 2 and (out / RUN_MARKER).is_file()


def bc(args, out):
    from rlblocks.recipes.bc_fetchreach import main

    return main(["--steps", "10", "--log-every", "5", "--hidden", "16", "--eval-episodes", "0", *args,
                 "--out-dir", str(out)])


def test_bc_never_records_into_a_folder_that_is_not_empty(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "photo.jpg").write_bytes(b"\xff\xd8 not a dataset")
    before = snapshot(data)
    with pytest.raises(SystemExit, match=r"not empty and is not a LeRobot dataset .* pass another --dataset"):
        bc(["--dataset", str(data)], tmp_path / "out")
    assert snapshot(data) == before and not (tmp_path / "out").exists()


def test_cached_demos_that_contradict_the_flags_stop_the_run(tmp_path):
    before = snapshot(REACH)
    with pytest.raises(SystemExit, match="holds 20 episodes but --record-episodes asks for 5: pass "
                                         "--record-episodes 20 to train on it, or pass another --dataset"):
        bc(["--dataset", str(REACH), "--record-episodes", "5"], tmp_path / "out")
    from rlblocks.recipes.maxent_irl_pointmaze import main as pointmaze

    with pytest.raises(SystemExit, match="robot_type 'fetch' episodes, not 'point' ones"):
        pointmaze(["--dataset", str(REACH), "--out-dir", str(tmp_path / "out")])
    assert snapshot(REACH) == before and not (tmp_path / "out").exists()


def test_a_recording_of_this_run_with_other_settings_stops_the_run(tmp_path):
    data, out = tmp_path / "demos", tmp_path / "out"
    bc(["--dataset", str(data), "--record-episodes", "1"], out)  # records 1 episode into the missing folder
    before, before_out = snapshot(data), snapshot(out)
    with pytest.raises(SystemExit, match=r"recorded with other settings: --noise 0.3 \(recorded with 0.1\)"):
        bc(["--dataset", str(data), "--record-episodes", "1", "--noise", "0.3", "--overwrite", "true"], out)
    assert snapshot(data) == before and snapshot(out) == before_out


def test_summaries_never_print_none(tmp_path, capsys):
    from rlblocks.recipes.ppo_bonus import main

    results = main(["--variants", "plain", "--chain", "20", "--total-frames", "1000", "--out-dir", str(tmp_path)])
    assert results["plain"]["first_far_frame"] is None
    out = capsys.readouterr().out
    assert "None" not in out and "first reached at frame never" in out
