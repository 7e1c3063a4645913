"""Exploration in MDPs (issue 5, section 4): regret of PSRL and UCRL2 on RiverSwim, against epsilon-greedy Q-learning.

    python bench/exploration_mdp.py                  # 5000 episodes x 20 steps (1e5 steps), 10 runs per learner
    python bench/exploration_mdp.py --quick          # 500 episodes (1e4 steps), 4 runs
    python bench/exploration_mdp.py --update-results bench/RESULTS.md

Setting (Osband, Russo & Van Roy 2013, sec. 6): RiverSwim with 6 states (``rlblocks.envs.river_swim``: rewards 5/1000
for swimming left at the left end and 1 for swimming right at the right end), episodes of H = 20 steps from the left
end, K = 5000 episodes. Regret is ``sum_k [V*_1(s_1) - V^{pi_k}_1(s_1)]``, the expected regret of the policies played
(exact by backward induction on the true MDP; ``V*_1(s_1) = 3.397``), reported as the mean over ``--runs``
independent runs with its standard deviation, min and max; the realised regret ``sum_k [V*_1(s_1) - return_k]`` is
shown beside it. Targets: PSRL <= 250, UCRL2 <= 3400.

Learners (``rlblocks.planning.optimism``): PSRL with a Dirichlet(1) prior on every transition row and a Beta(1, 1)
prior on every mean reward; UCRL2 in its episodic form (fixed episodes of H steps, finite-horizon extended value
iteration) at delta = 0.05, once with the radii of Jaksch et al.'s eqs. 3-4 and once with the tighter Weissman /
Hoeffding radii of their Appendix C.1 (``bound="tight"``, the bounds that eqs. 3-4 simplify, so the guarantee is
the same); epsilon-greedy Q-learning (eps = 0.1, lr = 0.1, gamma = 0.99, Q_0 = 0). All runs of a learner are batched;
transitions come from ``DirectSampler``, which reproduces ``TabularMDPEnv`` draw for draw (tested); a short timing of
both backends is printed as well.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

from rlblocks.envs import river_swim
from rlblocks.planning.optimism import PSRL, UCRL2, EpsilonGreedyQLearning
from rlblocks.planning.regret import run_episodic

HEADING = "## Exploration in MDPs (issue 5)"
BEGIN, END = "<!-- bench/exploration_mdp.py output: begin -->", "<!-- bench/exploration_mdp.py output: end -->"
TARGETS = {"PSRL": 250.0, "UCRL2 (tight radii)": 3400.0, "UCRL2 (eqs. 3-4 radii)": 3400.0}


def learners(runs: int, horizon: int, seed: int) -> dict:
    return {
        "PSRL": lambda: PSRL(6, 2, horizon, runs, seed=seed + 1000),
        "UCRL2 (tight radii)": lambda: UCRL2(6, 2, horizon, runs, bound="tight"),
        "UCRL2 (eqs. 3-4 radii)": lambda: UCRL2(6, 2, horizon, runs, bound="simplified"),
        "eps-greedy Q-learning": lambda: EpsilonGreedyQLearning(6, 2, horizon, runs),
    }


def table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def backend_timing(episodes: int, runs: int, horizon: int) -> list[list]:
    """Seconds per episode (all runs) of a PSRL learner with each sampler; the regrets must be identical."""
    mdp = river_swim(dtype=torch.float64)
    rows, results = [], {}
    for backend in ("direct", "env"):
        start = time.perf_counter()
        results[backend] = run_episodic(PSRL(6, 2, horizon, runs, seed=1), mdp, episodes, seed=2, backend=backend)
        rows.append([backend, runs, episodes, f"{(time.perf_counter() - start) / episodes * 1e3:.2f}"])
    same = torch.equal(results["direct"]["return"], results["env"]["return"])
    for row in rows:
        row.append("yes" if same else "NO")
    return rows


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="500 episodes, 4 runs")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per run (default 5000; quick 500)")
    parser.add_argument("--runs", type=int, default=None, help="independent runs per learner (default 10; quick 4)")
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", default=None, help="also write the markdown report to this file")
    parser.add_argument("--update-results", default=None, help="rewrite this bench's section of RESULTS.md")
    args = parser.parse_args(argv)
    episodes = args.episodes or (500 if args.quick else 5000)
    runs = args.runs or (4 if args.quick else 10)
    torch.set_num_threads(args.threads)
    mdp = river_swim(dtype=torch.float64)
    load = os.getloadavg()[0]
    rows = []
    for name, make in learners(runs, args.horizon, args.seed).items():
        start = time.perf_counter()
        out = run_episodic(make(), mdp, episodes, seed=args.seed, progress=True, description=name)
        seconds = time.perf_counter() - start
        final, realised = out["regret"].sum(-1), out["realised_regret"].sum(-1)
        mid = out["regret"][:, : episodes // 10].sum(-1)
        target = TARGETS.get(name)
        if target is None:
            verdict = "-"
        elif episodes * args.horizon != 100_000:
            verdict = "(target is at 1e5 steps)"
        else:
            verdict = "met" if float(final.mean()) <= target else "**missed**"
        rows.append([
            name, f"{float(mid.mean()):.1f}", f"**{float(final.mean()):.1f}**", f"{float(final.std()):.1f}",
            f"{float(final.min()):.1f} - {float(final.max()):.1f}", f"{float(realised.mean()):.1f}",
            "-" if target is None else f"<= {target:.0f}", verdict, f"{seconds:.1f}",
        ])
        print(" | ".join(str(c) for c in rows[-1]), flush=True)
    steps = episodes * args.horizon
    timing = backend_timing(min(50, episodes), runs, args.horizon)
    report = "\n\n".join([
        f"RiverSwim (S = 6, H = {args.horizon}), {episodes} episodes = {steps:,} steps, {runs} runs per learner, "
        f"torch threads {args.threads}, load average {load:.1f} -> {os.getloadavg()[0]:.1f}. Expected regret "
        "sum_k V*_1(s_1) - V^{pi_k}_1(s_1) (V*_1(s_1) = 3.397); std / min / max over runs.",
        table(["learner", f"regret @ {steps // 10:,} steps", f"regret @ {steps:,} steps", "std", "min - max",
               "realised regret", "target", "", "seconds"], rows),
        "Sampler cost (PSRL, ms per episode of all runs; `env` is `TabularMDPEnv` through `env.step`):",
        table(["backend", "runs", "episodes", "ms / episode", "same trajectories"], timing),
    ])
    print(report)
    if args.out:
        with open(args.out, "w") as f:
            f.write(report + "\n")
    if args.update_results:
        update_results(args.update_results, report, argv)
    return report


def update_results(path: str, report: str, argv) -> None:
    """Replace this bench's block (between its markers) in ``path``; see ``_results.write_block``."""
    from _results import write_block

    cmd = "python bench/exploration_mdp.py " + " ".join(sys.argv[1:] if argv is None else argv)
    write_block(path, begin=BEGIN, end=END, heading=HEADING, command=cmd, report=report)


if __name__ == "__main__":
    main()
