"""DAgger where compounding errors matter (issue 16, section 2): BC, DAgger and two ablations on PointMaze Medium.

Runs the ``dagger-pointmaze`` recipe (at its defaults: one start cell, one far goal cell) once per seed
(``--jobs`` at a time, one torch thread each), each into its own folder under ``--out``, then reads every run's
``metrics.csv`` and prints (and with ``--update-results`` writes into bench/RESULTS.md, under its own heading) a
per-seed table: the expert's success, BC's success against its labels (full demonstrations), DAgger's per round, the
two ablations' at DAgger's label counts (DAgger's loop with the expert driving; BC on ``--prefix``-frame prefixes of
many demonstrations), and the labels each needs to reach 95% of the expert's success (compared in whole successes:
``rlblocks.imitation.dagger.labels_to_reach``); it draws every seed's curves with their mean in ``--figure``.
``--reuse`` only reads runs that are already there.

Usage: ``python bench/dagger_compounding.py --seeds 0,1,2,3,4 --jobs 2 [--reuse] [--update-results bench/RESULTS.md]``
(recipe flags after ``--`` are added to the recipe's defaults).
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
METHODS = ("bc", "dagger", "expert_rounds", "prefix")


def read_run(folder: Path) -> dict:
    """``{"expert": rate, method: [(labels, rate), ...]}`` (methods: ``METHODS``) from a run's ``metrics.csv``."""
    with (folder / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    run = {"expert": None, **{name: [] for name in METHODS}}
    for r in rows:
        if r.get("expert/success_rate"):
            run["expert"] = float(r["expert/success_rate"])
        for name in METHODS:
            if r.get(f"{name}/success_rate"):
                run[name].append((int(r["labels"]), float(r[f"{name}/success_rate"])))
    return run


def verdict(run: dict, episodes: int, target: float) -> dict:
    """Labels to ``target`` of the expert per method, and whether DAgger's claim holds on this run: DAgger reaches it
    with at most a third of BC's labels (BC not reaching it within its largest set counts as needing more than that
    set) and no ablation reaches it within DAgger's labels."""
    from rlblocks.imitation.dagger import labels_to_reach, reaches

    reach = {name: labels_to_reach([n for n, _ in run[name]], [s for _, s in run[name]], episodes, target,
                                   reference=run["expert"]) if run[name] else None for name in METHODS}
    dg, bc, bc_max = reach["dagger"], reach["bc"], max(n for n, _ in run["bc"])
    cheaper = dg is not None and 3 * dg <= (bc if bc is not None else bc_max)
    ablations = all(reach[a] is None or reach[a] > dg for a in ("expert_rounds", "prefix")) if dg else False
    stays = {}  # fewest labels from which every later point reaches the target (None: the last point misses)
    for name in METHODS:
        stays[name] = None
        for n, rate in reversed(run[name]):
            if not reaches(round(rate * episodes), episodes, target, reference=run["expert"]):
                break
            stays[name] = n
    return {"reach": reach, "stays": stays, "cheaper": cheaper, "ablations_behind": ablations,
            "met": cheaper and ablations}


def report(runs: dict, episodes: int, target: float) -> str:
    lines = [f"Success over {episodes} episodes (the same episodes for every method of a seed) at each expert-label "
             f"count; 'to {target:.0%}' = fewest labels reaching {target:.0%} of the expert's success in whole "
             "successes; 'stays from' = fewest labels from which every later point reaches it.", "",
             f"| seed | expert | method | labels: success | labels to {target:.0%} of expert | stays from |",
             "|---|---|---|---|---|---|"]
    verdicts = []
    for seed, run in sorted(runs.items()):
        v = verdict(run, episodes, target)
        verdicts.append(v)
        for name in METHODS:
            if not run[name]:
                continue
            curve = ", ".join(f"{n}: {s:.2f}" for n, s in run[name])
            got, stays = v["reach"][name], v["stays"][name]
            lines.append(f"| {seed} | {run['expert']:.2f} | {name} | {curve} | "
                         f"{got if got is not None else 'not reached'} | {stays if stays is not None else '-'} |")
    n = len(verdicts)
    lines += ["", f"- DAgger reaches {target:.0%} of the expert with <= 1/3 of BC's labels (BC not reaching it counts "
              f"as needing more than its largest set): {sum(v['cheaper'] for v in verdicts)} of {n} seeds.",
              f"- ...and neither ablation reaches it within DAgger's labels: {sum(v['met'] for v in verdicts)} of {n} "
              "seeds."]
    return "\n".join(lines)


def plot_seeds(runs: dict, path: Path, *, target: float, title: str) -> Path:
    """Every seed's success-vs-labels curve (thin) and the mean over seeds at each point index (thick), per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rlblocks.recipes.dagger_pointmaze import label_axis, save_success_figure

    fig, ax = plt.subplots(figsize=(7, 5))
    colours = dict(zip(METHODS, ("tab:blue", "tab:orange", "tab:green", "tab:red"), strict=True))
    for name in METHODS:
        curves = [run[name] for run in runs.values() if run[name]]
        if not curves:
            continue
        for c in curves:
            ax.plot([n for n, _ in c], [s for _, s in c], color=colours[name], alpha=0.25, linewidth=0.8)
        k = min(len(c) for c in curves)
        mean_n = [sum(c[i][0] for c in curves) / len(curves) for i in range(k)]
        mean_s = [sum(c[i][1] for c in curves) / len(curves) for i in range(k)]
        ax.plot(mean_n, mean_s, color=colours[name], marker="o", linewidth=2, label=f"{name} (mean of {len(curves)})")
    expert = sum(run["expert"] for run in runs.values()) / len(runs)
    ax.axhline(target * expert, color="grey", linestyle="--", linewidth=1, label=f"{target:.0%} of the expert")
    label_axis(ax, [n for run in runs.values() for name in METHODS for n, _ in run[name]])
    return save_success_figure(fig, ax, path, title=title)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", default="0,1,2,3,4", help="comma-separated seeds")
    p.add_argument("--jobs", type=int, default=2, help="recipe runs at a time")
    p.add_argument("--out", default="outputs/bench/dagger_compounding", help="one run folder per seed under it")
    p.add_argument("--reuse", action="store_true", help="only read the runs already in --out")
    p.add_argument("--target", type=float, default=0.95, help="fraction of the expert's success")
    p.add_argument("--figure", default="bench/figures/dagger_compounding.png", help="the multi-seed PNG ('' for none)")
    p.add_argument("--update-results", default=None, help="write the table into this RESULTS.md (own section)")
    p.add_argument("recipe_args", nargs="*", help="recipe flags after --, added to the recipe's defaults")
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    if args.jobs < 1 or not seeds:
        p.error("--jobs must be >= 1 and --seeds must name at least one seed")
    recipe_args = args.recipe_args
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
    from rlblocks.recipes.dagger_pointmaze import Config

    episodes = int(recipe_args[recipe_args.index("--eval-episodes") + 1]) if "--eval-episodes" in recipe_args \
        else Config.eval_episodes
    text = report(runs, episodes, args.target)
    print(text)
    if args.figure:
        png = plot_seeds(runs, Path(args.figure), target=args.target,
                         title=f"dagger-pointmaze, {len(runs)} seeds: success over {episodes} episodes vs labels")
        print(f"saved {png}")
    if args.update_results:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from _results import write_block

        command = "python bench/dagger_compounding.py --seeds " + args.seeds + (" -- " + " ".join(recipe_args)
                                                                                 if recipe_args else "")
        write_block(args.update_results, begin=BEGIN, end=END, heading=HEADING, command=command, report=text)


if __name__ == "__main__":
    main()
