"""DAgger where compounding errors matter (issue 16, section 2): BC, DAgger and short-prefix BC on PointMaze Medium.

Runs the ``dagger-pointmaze`` recipe once per seed (``--jobs`` at a time, one torch thread each), each into its
own folder under ``--out``, then reads every run's ``metrics.csv`` and prints (and with ``--update-results``
writes into bench/RESULTS.md, under its own heading) a per-seed table: the expert's success, BC's success against
its labels (full demonstrations), DAgger's per round, the ablation's (BC on ``--prefix``-frame prefixes of many
demonstrations at DAgger's label counts), and the labels each needs to reach 95% of the expert's success
(compared in whole successes: ``rlblocks.imitation.dagger.labels_to_reach``). ``--reuse`` only reads runs that
are already there (a run folder whose metrics are complete).

Usage: ``python bench/dagger_compounding.py --seeds 0,1,2,3,4 --jobs 2 [--reuse] [--update-results bench/RESULTS.md]``
(further recipe flags after ``--``).
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import time
from pathlib import Path

HEADING = "### DAgger where compounding errors matter: PointMaze_Medium-v3 (bench/dagger_compounding.py)"
BEGIN, END = "<!-- dagger_compounding:begin -->", "<!-- dagger_compounding:end -->"
RECIPE = ["--bc-demos", "4,16,64", "--demos", "4", "--rounds", "10", "--frames-per-round", "200", "--beta", "0.7",
          "--ablation-every", "5", "--bc-steps", "1000", "--train-steps", "1000", "--eval-episodes", "50"]


def read_run(folder: Path) -> dict:
    """``{"expert": rate, "bc" | "dagger" | "prefix": [(labels, rate), ...]}`` from a run's ``metrics.csv``."""
    with (folder / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    run = {"expert": None, "bc": [], "dagger": [], "prefix": []}
    for r in rows:
        if r.get("expert/success_rate"):
            run["expert"] = float(r["expert/success_rate"])
        for name in ("bc", "dagger", "prefix"):
            if r.get(f"{name}/success_rate"):
                run[name].append((int(r["labels"]), float(r[f"{name}/success_rate"])))
    return run


def report(runs: dict, episodes: int, target: float) -> str:
    from rlblocks.imitation.dagger import labels_to_reach

    lines = [f"Success over {episodes} episodes (fixed start/goal pairs per seed) at each expert-label count; "
             f"'to {target:.0%}' = fewest labels reaching {target:.0%} of the expert's success in whole successes.",
             "", "| seed | expert | method | labels: success | labels to 95% of expert |", "|---|---|---|---|---|"]
    met = []
    for seed, run in sorted(runs.items()):
        reach = {}
        for name in ("bc", "dagger", "prefix"):
            pts = run[name]
            reach[name] = labels_to_reach([n for n, _ in pts], [s for _, s in pts], episodes, target,
                                          reference=run["expert"])
            curve = ", ".join(f"{n}: {s:.2f}" for n, s in pts)
            lines.append(f"| {seed} | {run['expert']:.2f} | {name} | {curve} | "
                         f"{reach[name] if reach[name] is not None else 'not reached'} |")
        bc_max = max(n for n, _ in run["bc"])
        ok = reach["dagger"] is not None and (reach["bc"] is None and 3 * reach["dagger"] <= bc_max
                                              or reach["bc"] is not None and 3 * reach["dagger"] <= reach["bc"])
        met.append(ok)
    lines += ["", f"- DAgger reaches 95% of the expert with <= 1/3 of BC's labels (BC not reaching it counts as "
              f"needing more than its largest set): {sum(met)} of {len(met)} seeds."]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", default="0,1,2,3,4", help="comma-separated seeds")
    p.add_argument("--jobs", type=int, default=2, help="recipe runs at a time")
    p.add_argument("--out", default="outputs/bench/dagger_compounding", help="one run folder per seed under it")
    p.add_argument("--reuse", action="store_true", help="only read the runs already in --out")
    p.add_argument("--target", type=float, default=0.95, help="fraction of the expert's success")
    p.add_argument("--update-results", default=None, help="write the table into this RESULTS.md (own section)")
    p.add_argument("recipe_args", nargs="*", help="recipe flags after --, replacing the defaults above")
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    recipe_args = args.recipe_args or RECIPE
    out = Path(args.out)
    start = time.perf_counter()
    if not args.reuse:
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        pending, running = list(seeds), []
        out.mkdir(parents=True, exist_ok=True)
        while pending or running:
            while pending and len(running) < args.jobs:
                s = pending.pop(0)
                cmd = [sys.executable, "-m", "rlblocks.recipes.dagger_pointmaze", "--seed", str(s),
                       "--out-dir", str(out / f"seed{s}"), *recipe_args]
                log = open(out / f"seed{s}.log", "w")
                running.append((s, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log))
            time.sleep(5)
            for item in list(running):
                if item[1].poll() is not None:
                    item[2].close()
                    running.remove(item)
                    print(f"seed {item[0]}: exit {item[1].returncode} ({time.perf_counter() - start:.0f} s)",
                          flush=True)
                    if item[1].returncode:
                        raise SystemExit(f"seed {item[0]} failed: see {out / f'seed{item[0]}.log'}")
    runs = {s: read_run(out / f"seed{s}") for s in seeds}
    episodes = int(recipe_args[recipe_args.index("--eval-episodes") + 1]) if "--eval-episodes" in recipe_args else 50
    text = report(runs, episodes, args.target)
    print(text)
    if args.update_results:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from _results import write_block

        command = "python bench/dagger_compounding.py --seeds " + args.seeds + " -- " + " ".join(recipe_args)
        write_block(args.update_results, begin=BEGIN, end=END, heading=HEADING, command=command, report=text)


if __name__ == "__main__":
    main()
