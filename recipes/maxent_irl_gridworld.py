"""maxent-irl-gridworld: tabular MaxEnt IRL on the 4x7 cliff world; true vs recovered reward heatmaps.

The expert is soft-optimal (temperature ``--tau-expert``) for the cliff world's true reward (+1 on entering the goal,
-1 on entering one of the five pits between start and goal; slip 0.1, gamma 0.9). Its demonstrations are either
its exact discounted occupancy (``--demos 0``) or ``--demos`` episodes sampled through TorchRL
(``TabularMDPEnv.rollout``). :func:`rlblocks.imitation.maxent_irl` (causal MaxEnt, Ziebart et al. 2008 / 2010)
fits a reward on one-hot state-action features; the soft-optimal policy of the learned reward is scored
under the TRUE reward: return ratio ``J(learner) / J(expert)`` and occupancy gap ``max |rho_E - rho_learner|``
(the settings of ``bench/maxent_irl.py``, setting A). Logs the fit to CSV and saves a 2x2 PNG: true and recovered
reward (averaged over actions), expert and learner state occupancy.

    rlblocks run maxent-irl-gridworld --demos 1000 --iterations 1000
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from rlblocks.recipes._config import flag, parse_config
from rlblocks.recipes.checkpoint import seed_everything
from rlblocks.recipes.figures import save_figure
from rlblocks.recipes.metrics import RunLog
from rlblocks.recipes.run_dir import RunDir, recipe_name

CLIFF = [".......", ".......", ".......", "SXXXXXG"]


@dataclass
class Config:
    demos: int = flag(0, "sampled expert episodes (0: the exact expert occupancy)", range="[0, inf)")
    tau_expert: float = flag(0.02, "the expert's soft-optimality temperature", range="(0, inf)")
    slip: float = flag(0.1, "probability a move is replaced by a random one", range="[0, 1]")
    gamma: float = flag(0.9, "discount", range="(0, 1)")
    iterations: int = flag(1000, "most IRL gradient steps", range="[1, inf)")
    tol: float = flag(1e-4, "stop once the L-inf feature-expectation gap is below", range="[0, inf)")
    seed: int = flag(0, "random seed (demonstration sampling)", range="[0, inf)")
    out_dir: str = flag("outputs/maxent-irl-gridworld", "CSV log and PNG")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def sample_demos(mdp, policy, episodes: int, seed: int):
    """``episodes`` rollouts of a tabular ``policy [S, A]`` through TorchRL (one batched TabularMDPEnv)."""
    from tensordict.nn import TensorDictModule

    from rlblocks.envs import TabularMDPEnv

    g = torch.Generator().manual_seed(seed)
    actor = TensorDictModule(lambda s: torch.multinomial(policy[s], 1, generator=g).squeeze(-1),
                             in_keys=["observation"], out_keys=["action"])
    env = TabularMDPEnv(mdp, num_envs=episodes, seed=seed)
    return env.rollout(300, actor, break_when_any_done=False, break_when_all_done=True)


def _draw(ax, mdp, values, fig, *, per_action: bool):
    """One panel: ``values [S, A]`` as four triangles per cell (pointing where each action moves), or ``[S]``."""
    import matplotlib
    from matplotlib.collections import PolyCollection

    cells, live = mdp.meta["cells"].double(), ~mdp.terminal
    vals = values.detach().double().cpu()
    lim = float(vals[live].abs().max()) or 1.0
    norm = matplotlib.colors.Normalize(-lim, lim) if per_action else None
    polys, colors = [], []
    for s, (r, c) in enumerate(cells.tolist()):
        if not live[s]:
            continue
        if per_action:
            for a, (dr, dc) in enumerate(mdp.meta["actions"]):  # (row, col) moves
                tip, side = (r + dr / 2, c + dc / 2), (dc / 2, dr / 2)
                tri = [(c, r), (tip[1] + side[1], tip[0] + side[0]), (tip[1] - side[1], tip[0] - side[0])]
                polys.append(tri)
                colors.append(float(vals[s, a]))
        else:
            polys.append([(c - 0.5, r - 0.5), (c + 0.5, r - 0.5), (c + 0.5, r + 0.5), (c - 0.5, r + 0.5)])
            colors.append(float(vals[s]))
    coll = PolyCollection(polys, array=colors, cmap="RdBu" if per_action else "viridis", norm=norm,
                          edgecolors="grey" if per_action else "face", linewidths=0.3)
    ax.add_collection(coll)
    fig.colorbar(coll, ax=ax, fraction=0.03)
    for r, row in enumerate(mdp.meta["layout"]):
        for c, ch in enumerate(row):
            if ch in "SGX":
                ax.text(c, r, ch, ha="center", va="center", weight="bold", color="red" if ch == "X" else "black")
    H, W = mdp.meta["grid_shape"]
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_rewards(mdp, panels: dict, path: Path, title: str) -> Path:
    """A 2x2 PNG: ``{name: values}`` with ``[S, A]`` values drawn per action (triangles), ``[S]`` per cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 5))
    for ax, (name, values) in zip(axes.flat, panels.items(), strict=True):
        _draw(ax, mdp, values, fig, per_action=values.dim() == 2)
        ax.set_title(name)
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


def main(argv=None, prog: str = "maxent-irl-gridworld", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    if cfg.demos < 0 or cfg.iterations <= 0:
        raise SystemExit("--demos must be >= 0 and --iterations > 0")
    RunDir(cfg.out_dir, recipe=recipe_name(prog), cfg=cfg, checkpoint=None,
           outputs=["maxent-irl-gridworld", "maxent_irl_rewards.png"]).open()
    seed_everything(cfg.seed)
    from rlblocks.envs import gridworld
    from rlblocks.imitation import maxent_irl
    from rlblocks.imitation.maxent_irl import empirical_visitation
    from rlblocks.planning import occupancy, policy_evaluation
    from rlblocks.planning.soft import soft_value_iteration

    f64 = torch.float64
    mdp = gridworld(CLIFF, slip=cfg.slip, gamma=cfg.gamma, dtype=f64)
    S, A = mdp.num_states, mdp.num_actions
    expert = soft_value_iteration(mdp, temperature=cfg.tau_expert, method="policy")["policy"]
    rho_e = occupancy(mdp, expert, episodic=True)

    def J(pi):  # expected discounted return from the start, under the TRUE reward
        return (mdp.initial * policy_evaluation(mdp, pi)["value"]).sum().item()

    j_e = J(expert)
    if cfg.demos:
        rollouts = sample_demos(mdp, expert, cfg.demos, cfg.seed)
        demos = empirical_visitation(rollouts, S, A, gamma=cfg.gamma, discounted=True, first_episode_only=True)
    else:
        demos = rho_e
    features = torch.eye(S * A, dtype=f64).reshape(S, A, S * A)  # one-hot r(s, a): the reward is a free table
    log = RunLog(cfg.out_dir, "maxent-irl-gridworld", step="iteration")
    start = time.perf_counter()
    with tqdm(total=cfg.iterations, desc=prog, unit="it") as bar:  # one call; the bar reports the steps it took
        fit = maxent_irl(mdp, features, demos, iterations=cfg.iterations, tol=cfg.tol)
        bar.update(fit["metrics"].shape[0])
    seconds = time.perf_counter() - start
    m, done = fit["metrics"], fit["metrics"].shape[0]
    for i in range(done):
        log.log(i + 1, {key: m[key][i].item() for key in ("loss", "feature_gap", "occupancy_gap")})
    policy = fit["policy"]
    rho = occupancy(mdp, policy, episodic=True)
    summary = {
        "return_ratio": J(policy) / j_e,
        "occupancy_gap": (rho - rho_e).abs().max().item(),
        "demo_occupancy_gap": (demos - rho_e).abs().max().item(),
        "iterations": done, "seconds": seconds, "J_expert": j_e,
    }
    for key in ("return_ratio", "occupancy_gap"):
        log.logger.log_scalar(key, summary[key], step=done)  # the final figures; metrics.csv: a row per iteration
    panels = {"true reward r(s, a)": mdp.R, "recovered reward x tau_E (defined up to shaping)":
              fit["reward"] * cfg.tau_expert,
              "expert state occupancy": rho_e.sum(-1), "learner state occupancy": rho.sum(-1)}
    source = f"{cfg.demos} sampled episodes" if cfg.demos else "exact occupancy"
    png = plot_rewards(mdp, panels, Path(cfg.out_dir) / "maxent_irl_rewards.png",
                       f"MaxEnt IRL on the cliff world ({source}): return ratio {summary['return_ratio']:.4f}, "
                       f"occupancy gap {summary['occupancy_gap']:.1e}")
    summary["png"] = str(png)
    print(f"{prog}: {done} iterations in {seconds:.2f} s; return ratio J(learner)/J(expert) = "
          f"{summary['return_ratio']:.4f}, occupancy gap (L-inf) = {summary['occupancy_gap']:.2e} "
          f"(demos' own gap {summary['demo_occupancy_gap']:.2e})")
    print(f"{prog}: metrics {log.path}, plot {png}")
    return summary


if __name__ == "__main__":
    main()
