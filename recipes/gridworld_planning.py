"""gridworld-planning: solve a slippery gridworld with value iteration and policy iteration.

Prints iterations, wall time and the distance to V* of each solver, logs them through TorchRL's CSV
logger, and saves a PNG of the optimal value map with the greedy policy as arrows.

    rlblocks run gridworld-planning --slip 0.2 --gamma 0.99
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch

from rlblocks.envs import gridworld
from rlblocks.envs.gridworld_plot import plot_gridworld
from rlblocks.planning import policy_evaluation, policy_iteration, value_iteration
from rlblocks.recipes._config import flag, parse_config, valid_device
from rlblocks.recipes.run_dir import RunDir, recipe_name

FOUR_ROOMS = [
    "S....#.....",
    ".....#.....",
    "...........",
    ".....#.....",
    ".....#.....",
    "#.####.....",
    ".....###.##",
    ".....#.....",
    ".X...#.....",
    "...........",
    ".....#....G",
]


@dataclass
class Config:
    layout: str = flag("four-rooms", "'four-rooms' or 'open' (see --size)")
    size: int = flag(10, "side of the 'open' layout", range="[2, inf)")
    slip: float = flag(0.2, "probability that a move is replaced by a random one", range="[0, 1]")
    gamma: float = flag(0.99, "discount factor", range="(0, 1)")
    tol: float = flag(1e-8, "stopping threshold of VI (sup norm) / iterative PE", range="(0, inf)")
    sparse: bool = flag(False, "store P as a torch sparse tensor")
    device: str = flag("cpu", "torch device", check=valid_device)
    out_dir: str = flag("outputs/gridworld-planning", "where the CSV log and PNG go")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def main(argv=None, prog: str = "gridworld-planning", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    if cfg.layout == "four-rooms":
        layout = FOUR_ROOMS
    elif cfg.layout == "open":
        layout = None
    else:
        raise SystemExit(f"--layout must be 'four-rooms' or 'open'; got {cfg.layout!r}")
    mdp = gridworld(
        layout, height=cfg.size, width=cfg.size, slip=cfg.slip, gamma=cfg.gamma,
        sparse=cfg.sparse, dtype=torch.float64, device=cfg.device,
    )
    RunDir(cfg.out_dir, recipe=recipe_name(prog), cfg=cfg, checkpoint=None,
           outputs=["gridworld-planning", "gridworld_values.png"]).open()
    print(f"{mdp}: {mdp.num_states} states, slip {cfg.slip}, gamma {cfg.gamma}")

    from torchrl.record.loggers import CSVLogger

    out = Path(cfg.out_dir)
    logger = CSVLogger(exp_name="gridworld-planning", log_dir=str(out))
    solvers = {
        "value_iteration(sup)": lambda: value_iteration(mdp, tol=cfg.tol, stop="sup"),
        "value_iteration(span)": lambda: value_iteration(mdp, tol=cfg.tol, stop="span"),
        "policy_iteration(exact)": lambda: policy_iteration(mdp, evaluation="exact"),
        "policy_iteration(iterative)": lambda: policy_iteration(mdp, evaluation="iterative", tol=cfg.tol),
    }
    results, times = {}, {}
    for name, solve in solvers.items():
        start = time.perf_counter()
        results[name] = solve()
        times[name] = time.perf_counter() - start
    v_star = results["policy_iteration(exact)"]["value"]
    print(f"{'solver':<28} {'iterations':>10} {'seconds':>9} {'max|V-V*|':>11} {'max|V^greedy-V*|':>17}")
    summary = {}
    for step, (name, res) in enumerate(results.items()):
        greedy_value = policy_evaluation(mdp, res["action"])["value"]
        row = {
            "iterations": int(res["iterations"]),
            "seconds": times[name],
            "value_error": float((res["value"] - v_star).abs().max()),
            "greedy_error": float((greedy_value - v_star).abs().max()),
        }
        summary[name] = row
        print(f"{name:<28} {row['iterations']:>10d} {row['seconds']:>9.4f} {row['value_error']:>11.2e} "
              f"{row['greedy_error']:>17.2e}")
        for key, value in row.items():
            logger.log_scalar(f"{name}/{key}", value, step=step)
    png = plot_gridworld(
        mdp, v_star, results["policy_iteration(exact)"]["action"], out / "gridworld_values.png",
        title=f"V* and greedy policy (slip {cfg.slip}, gamma {cfg.gamma})",
    )
    print(f"saved {png}")
    return summary


if __name__ == "__main__":
    main()
