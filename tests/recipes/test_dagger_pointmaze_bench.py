"""bench/dagger_compounding.py's reading and verdict (no recipe run): metrics.csv -> curves -> the claim per seed."""

import importlib.util
import pathlib

import torch

from rlblocks.recipes.metrics import MetricsCSV

BENCH = pathlib.Path(__file__).resolve().parents[2] / "bench" / "dagger_compounding.py"


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_dagger_compounding", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_read_run_takes_every_method_from_the_recipes_csv(tmp_path):
    bench = load_bench()
    log = MetricsCSV(tmp_path / "metrics.csv", step="labels")
    log.log(0, {"expert/success_rate": 1.0})
    log.log(240, {"bc/success_rate": 0.5, "bc/demos": 1})
    log.log(240, {"dagger/success_rate": 0.5})
    log.log(440, {"dagger/success_rate": 0.9, "dagger/onpolicy_mse": 1.2})
    log.log(440, {"expert_rounds/success_rate": 0.1})
    log.log(450, {"prefix/success_rate": 0.0})
    run = bench.read_run(tmp_path)
    assert run == {"expert": 1.0, "bc": [(240, 0.5)], "dagger": [(240, 0.5), (440, 0.9)],
                   "expert_rounds": [(440, 0.1)], "prefix": [(450, 0.0)]}


def test_verdict_counts_whole_successes_and_checks_both_ablations():
    bench = load_bench()
    rate95 = torch.tensor(0.95, dtype=torch.float32).item()  # 0.949999988: 95 of 100, which reaches 95%
    run = {"expert": 1.0, "bc": [(200, 0.3), (2000, 0.6)], "dagger": [(200, 0.3), (600, rate95), (800, 0.9)],
           "expert_rounds": [(600, 0.2)], "prefix": [(600, 0.0)]}
    v = bench.verdict(run, 100, 0.95)
    assert v["reach"]["dagger"] == 600 and v["reach"]["bc"] is None
    assert v["stays"]["dagger"] is None  # the last point (90 of 100) misses
    assert v["cheaper"] and v["met"]  # 3 x 600 <= 2000, BC's largest set, which never reaches it
    run["dagger"][-1] = (800, 0.96)
    assert bench.verdict(run, 100, 0.95)["stays"]["dagger"] == 600
    run["expert_rounds"] = [(600, 0.97)]  # an ablation as good at DAgger's labels: the gain is not DAgger's
    v = bench.verdict(run, 100, 0.95)
    assert v["cheaper"] and not v["ablations_behind"] and not v["met"]
    run["expert_rounds"], run["bc"] = [(600, 0.2)], [(200, 0.3), (1500, 0.95)]  # BC reaches it at 1500 < 3 x 600
    assert not bench.verdict(run, 100, 0.95)["cheaper"]
    text = bench.report({3: run}, 100, 0.95)
    assert "| 3 | 1.00 | dagger | 200: 0.30, 600: 0.95, 800: 0.96 | 600 | 600 |" in text
    assert "1/3 of BC's labels (BC not reaching it counts as needing more than its largest set): 0 of 1" in text
