"""cpi-gridworld: conservative policy iteration (Kakade & Langford 2002) vs greedy policy iteration.

On a slippery gridworld, runs CPI with exact advantages (Theorem 4.1's step and Corollary 4.2's), and CPI and
greedy (approximate) policy iteration with the same approximate advantages: exact ones plus Gaussian noise (an
approximate greedy chooser) and Monte Carlo ones from a restart distribution. CPI's objective never drops (with
sampled advantages: while its estimates are within tol / 3); greedy PI's can. Prints a table, logs every
iterate through TorchRL's CSV logger and saves a PNG of the objective per iteration for each method.

    rlblocks run cpi-gridworld --iterations 150 --num-samples 500 --noise 0.05
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from rlblocks.envs import gridworld
from rlblocks.planning import policy_iteration
from rlblocks.planning.cpi import compare_with_greedy, conservative_policy_iteration
from rlblocks.recipes._config import flag, parse_config, valid_device
from rlblocks.recipes.checkpoint import seed_everything
from rlblocks.recipes.metrics import RunLog, plot_learning_curve
from rlblocks.recipes.run_dir import RunDir, recipe_name

LAYOUTS = {
    "small": ["S....", ".#.#.", ".#X#.", ".....", "X...G"],
    "bridge": ["S......", "XXX.XXX", ".......", "XX.XX.X", "......G"],
}


@dataclass
class Config:
    layout: str = flag("small", f"one of {sorted(LAYOUTS)}")
    slip: float = flag(0.2, "probability that a move is replaced by a random one", range="[0, 1]")
    gamma: float = flag(0.9, "discount factor", range="(0, 1)")
    step_reward: float = flag(-0.01, "reward of every move", range="(-inf, inf)")
    restart: str = flag("uniform", "restart distribution nu: 'uniform' or 'start'")
    iterations: int = flag(150, "most improvement steps per method", range="[1, inf)")
    tol: float = flag(1e-4, "stop when the policy advantage is below this (exact/noisy)", range="(0, inf)")
    sample_tol: float = flag(0.03, "the paper's accuracy eps for sampled advantages", range="(0, inf)")
    num_samples: int = flag(500, "states per Monte Carlo estimate (two per step)", range="[1, inf)")
    noise: float = flag(0.05, "std of the noise added to A for the 'noisy' chooser", range="[0, inf)")
    seed: int = flag(0, "seed of the noise and the rollouts", range="[0, inf)")
    device: str = flag("cpu", "torch device", check=valid_device)
    threads: int = flag(1, "torch intra-op threads (tiny tensors: more only add sync)", range="[1, inf)")
    out_dir: str = flag("outputs/cpi-gridworld", "where the CSV log and PNG go")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def main(argv=None, prog: str = "cpi-gridworld", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    if cfg.layout not in LAYOUTS:
        raise SystemExit(f"--layout must be one of {sorted(LAYOUTS)}; got {cfg.layout!r}")
    if cfg.restart not in ("uniform", "start"):
        raise SystemExit(f"--restart must be 'uniform' or 'start'; got {cfg.restart!r}")
    RunDir(cfg.out_dir, recipe=recipe_name(prog), cfg=cfg, checkpoint=None,
           outputs=["cpi-gridworld", "cpi_objective.png"]).open()
    seed_everything(cfg.seed)
    mdp = gridworld(LAYOUTS[cfg.layout], slip=cfg.slip, gamma=cfg.gamma, step_reward=cfg.step_reward,
                    dtype=torch.float64, device=cfg.device)
    nu = mdp.initial if cfg.restart == "start" else torch.full_like(mdp.initial, 1.0 / mdp.num_states)
    j_star = float((nu * policy_iteration(mdp)["value"]).sum())
    print(f"{mdp}: {mdp.num_states} states, slip {cfg.slip}, gamma {cfg.gamma}; J*_nu = {j_star:.4f} ({cfg.restart})")

    out = Path(cfg.out_dir)
    log = RunLog(out, "cpi-gridworld", step="iteration")
    common = dict(restart=nu, max_iters=cfg.iterations, warn=False)
    runs = {
        "cpi_exact": lambda: {"cpi_exact": conservative_policy_iteration(mdp, tol=cfg.tol, **common)},
        "cpi_corollary_exact": lambda: {"cpi_corollary_exact": conservative_policy_iteration(
            mdp, step_size="corollary", tol=cfg.tol, **common)},
        "noisy": lambda: compare_with_greedy(mdp, advantage="noisy", noise=cfg.noise, tol=cfg.tol, seed=cfg.seed,
                                             **common),
        "sampled": lambda: compare_with_greedy(mdp, advantage="sampled", num_samples=cfg.num_samples,
                                               tol=cfg.sample_tol, seed=cfg.seed, **common),
    }
    results, seconds, threads = {}, {}, torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        for key, run in tqdm(runs.items(), desc=prog, unit="method"):
            start = time.perf_counter()
            res = run()
            elapsed = time.perf_counter() - start
            if key in ("noisy", "sampled"):
                res = {f"cpi_{key}": res["cpi"], f"greedy_{key}": res["greedy"]}
            for name, td in res.items():
                results[name], seconds[name] = td, elapsed / len(res)
    finally:
        torch.set_num_threads(threads)

    print(f"{'method':<22} {'steps':>6} {'J_nu':>9} {'J*-J_nu':>9} {'worst step':>11} {'min slack':>10} {'seconds':>8}")
    summary, curves, rows = {}, {}, {}
    for name, td in results.items():
        objective = td["objective"]
        row = {
            "iterations": int(td["iterations"]),
            "objective": float(objective[-1]),
            "gap": j_star - float(objective[-1]),
            "worst_step": float(td["improvement"].min()),
            "bound_slack": float((td["improvement"] - td["lower_bound"]).min()),  # >= 0 by Theorem 4.1
            "monotone": bool((td["improvement"] >= -1e-12).all()),
            "seconds": seconds[name],
            "objective_curve": objective.tolist(),
        }
        summary[name] = row
        print(f"{name:<22} {row['iterations']:>6d} {row['objective']:>9.4f} {row['gap']:>9.4f} "
              f"{row['worst_step']:>11.2e} {row['bound_slack']:>10.2e} {row['seconds']:>8.2f}")
        for k, value in enumerate(objective.tolist()):
            rows.setdefault(k, {})[f"{name}/objective"] = value
        for k, (alpha, est) in enumerate(zip(td["alpha"].tolist(), td["advantage_estimate"].tolist(), strict=True)):
            rows.setdefault(k, {}).update({f"{name}/alpha": alpha, f"{name}/advantage_estimate": est})
        curves[name] = (range(len(row["objective_curve"])), row["objective_curve"])
    for k in sorted(rows):  # a row per iteration, a column per method and quantity
        log.log(k, rows[k])
    longest = max(len(c[1]) for c in curves.values())
    curves["J* (policy iteration)"] = ([0, longest - 1], [j_star, j_star])
    png = plot_learning_curve(
        curves, out / "cpi_objective.png", xlabel="iteration", ylabel=f"J under the {cfg.restart} restart",
        title=f"CPI vs greedy PI (slip {cfg.slip}, gamma {cfg.gamma})",
    )
    print(f"{prog}: metrics {log.path}, plot {png}")
    return {"J_star": j_star, "png": str(png), "methods": summary}


if __name__ == "__main__":
    main()
