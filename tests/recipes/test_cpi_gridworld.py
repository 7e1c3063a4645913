"""The cpi-gridworld recipe at a tiny budget: CPI never loses value, greedy PI with noisy advantages does."""

import pytest
import torch

from rlblocks.recipes import RECIPES
from rlblocks.recipes.cpi_gridworld import main

TINY = ["--iterations", "8", "--num-samples", "60", "--noise", "0.05", "--seed", "0"]


def test_recipe_cpi_is_monotone_and_writes_png(tmp_path):
    summary = main([*TINY, "--out-dir", str(tmp_path)])
    methods = summary["methods"]
    assert set(methods) == {"cpi_exact", "cpi_corollary_exact", "cpi_noisy", "greedy_noisy", "cpi_sampled",
                            "greedy_sampled"}
    for name, row in methods.items():
        assert row["bound_slack"] >= -1e-10, name  # Theorem 4.1 holds for every step taken
        assert max(row["objective_curve"]) <= summary["J_star"] + 1e-10, name
        assert len(row["objective_curve"]) <= 9 and row["iterations"] <= 8, name
    for name in ("cpi_exact", "cpi_corollary_exact", "cpi_noisy"):  # guaranteed: exact AA of the step taken
        assert methods[name]["monotone"] and methods[name]["objective"] > methods[name]["objective_curve"][0]
    assert methods["greedy_noisy"]["worst_step"] < 0  # the jump to a noisy greedy policy loses value
    assert methods["cpi_exact"]["iterations"] == 8
    png = tmp_path / "cpi_objective.png"
    assert png.stat().st_size > 10_000 and summary["png"] == str(png)
    scalars = tmp_path / "cpi-gridworld" / "scalars"
    assert (scalars / "cpi_exact" / "objective.csv").read_text().count("\n") == 9
    table = (tmp_path / "cpi-gridworld" / "metrics.csv").read_text().splitlines()
    header = table[0].split(",")
    assert header[0] == "iteration" and len(table) == 1 + max(len(r["objective_curve"]) for r in methods.values())
    column = header.index("cpi_exact/objective")
    exact = methods["cpi_exact"]["objective_curve"]
    assert [float(row.split(",")[column]) for row in table[1:]] == pytest.approx(exact)


def test_recipe_rejects_bad_flags(tmp_path):
    with pytest.raises(SystemExit):
        main(["--layout", "maze", "--out-dir", str(tmp_path)])
    with pytest.raises(SystemExit):
        main(["--restart", "sometimes", "--out-dir", str(tmp_path)])


def test_cli_runs_the_recipe(tmp_path, monkeypatch):
    from rlblocks.cli import main as cli_main

    if "cpi-gridworld" not in RECIPES:  # the entry the registry is to carry
        monkeypatch.setitem(RECIPES, "cpi-gridworld", (
            "rlblocks.recipes.cpi_gridworld",
            "Conservative vs greedy policy iteration (exact, noisy, Monte Carlo advantages) on a slippery gridworld.",
            {},
        ))
    assert RECIPES["cpi-gridworld"][0] == "rlblocks.recipes.cpi_gridworld"
    threads = torch.get_num_threads()
    assert cli_main(["run", "cpi-gridworld", *TINY, "--out-dir", str(tmp_path)]) == 0
    assert (tmp_path / "cpi_objective.png").is_file()
    assert torch.get_num_threads() == threads  # --threads is restored on exit
