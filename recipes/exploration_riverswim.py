"""exploration-riverswim: regret of PSRL, UCRL2 and epsilon-greedy Q-learning on RiverSwim.

RiverSwim with the parameters of Osband, Russo & Van Roy (2013): 6 states, episodes of 20 steps, 5000 episodes
(1e5 steps) by default. Every learner runs ``--runs`` independent seeds batched as one tensor program; the regret of
episode k is ``V*_1(s_1) - V^{pi_k}_1(s_1)`` (exact, see ``rlblocks.planning.regret``). Prints the final cumulative
regret (mean, std, min, max over runs), logs the mean cumulative regret through TorchRL's CSV logger and saves a PNG
of the regret curves (mean +- one standard deviation over runs).

    rlblocks run exploration-riverswim --runs 10 --episodes 5000
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch

from rlblocks.envs import river_swim
from rlblocks.planning.optimism import PSRL, UCRL2, EpsilonGreedyQLearning
from rlblocks.planning.regret import run_episodic
from rlblocks.recipes._config import flag, parse_config, valid_device
from rlblocks.recipes.figures import save_figure
from rlblocks.recipes.metrics import RunLog
from rlblocks.recipes.run_dir import RunDir, recipe_name

LABELS = {"psrl": "PSRL", "ucrl2": "UCRL2", "qlearning": "eps-greedy Q-learning"}


@dataclass
class Config:
    algorithms: str = flag("psrl,ucrl2,qlearning", "comma-separated subset")
    states: int = flag(6, "RiverSwim chain length", range="[2, inf)")
    horizon: int = flag(20, "steps per episode (H)", range="[1, inf)")
    episodes: int = flag(5000, "episodes per run (steps = episodes x horizon)", range="[1, inf)")
    runs: int = flag(10, "independent seeds, batched", range="[1, inf)")
    seed: int = flag(0, "seed of the sampler (runs differ through their random draws)", range="[0, inf)")
    ucrl2_bound: str = flag("tight", "UCRL2 radii: 'simplified' (eqs. 3-4) or 'tight'", choices=("simplified", "tight"))
    delta: float = flag(0.05, "UCRL2 confidence parameter", range="(0, 1)")
    transition_prior: float = flag(1.0, "PSRL Dirichlet concentration per next state", range="(0, inf)")
    epsilon: float = flag(0.1, "Q-learning exploration rate", range="[0, 1]")
    lr: float = flag(0.1, "Q-learning step size", range="(0, 1]")
    gamma: float = flag(0.99, "Q-learning discount", range="(0, 1]")
    backend: str = flag("direct", "'direct' (fast sampler) or 'env' (TabularMDPEnv)", choices=("direct", "env"))
    log_every: int = flag(50, "episodes between CSV log points", range="[1, inf)")
    device: str = flag("cpu", "torch device", check=valid_device)
    out_dir: str = flag("outputs/exploration-riverswim", "where the CSV log and PNG go")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def make_learner(name: str, cfg: Config):
    common = dict(num_runs=cfg.runs, device=cfg.device)
    if name == "psrl":
        return PSRL(cfg.states, 2, cfg.horizon, transition_prior=cfg.transition_prior, seed=cfg.seed + 1000, **common)
    if name == "ucrl2":
        return UCRL2(cfg.states, 2, cfg.horizon, delta=cfg.delta, bound=cfg.ucrl2_bound, **common)
    if name == "qlearning":
        return EpsilonGreedyQLearning(cfg.states, 2, cfg.horizon, epsilon=cfg.epsilon, lr=cfg.lr, gamma=cfg.gamma,
                                      **common)
    raise SystemExit(f"--algorithms takes psrl, ucrl2, qlearning; got {name!r}")


def plot_regret(curves: dict[str, torch.Tensor], path: Path, *, horizon: int, title: str) -> Path:
    """One line per learner: mean cumulative regret over runs against steps, with a +- one std band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for label, cum in curves.items():
        steps = (torch.arange(cum.shape[1]) + 1) * horizon
        mean = cum.mean(0)
        std = cum.std(0) if cum.shape[0] > 1 else torch.zeros_like(mean)
        ax.plot(steps.numpy(), mean.numpy(), label=label)
        ax.fill_between(steps.numpy(), (mean - std).numpy(), (mean + std).numpy(), alpha=0.25)
    ax.set_xlabel("steps")
    ax.set_ylabel("cumulative regret")
    ax.set_yscale("symlog", linthresh=10)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


def main(argv=None, prog: str = "exploration-riverswim", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    names = [n.strip() for n in cfg.algorithms.split(",") if n.strip()]
    for n in names:
        if n not in LABELS:
            raise SystemExit(f"--algorithms takes psrl, ucrl2, qlearning; got {n!r}")
    RunDir(cfg.out_dir, recipe=recipe_name(prog), cfg=cfg, checkpoint=None,
           outputs=["exploration-riverswim", "riverswim_regret.png"]).open()
    mdp = river_swim(cfg.states, dtype=torch.float64, device=cfg.device)
    print(f"RiverSwim S={cfg.states}, H={cfg.horizon}, {cfg.episodes} episodes ({cfg.episodes * cfg.horizon} steps) "
          f"x {cfg.runs} runs, backend={cfg.backend}")

    out = Path(cfg.out_dir)
    log = RunLog(out, "exploration-riverswim", step="steps")
    curves, summary, rows = {}, {}, {}
    for name in names:
        start = time.perf_counter()
        result = run_episodic(make_learner(name, cfg), mdp, cfg.episodes, seed=cfg.seed, backend=cfg.backend,
                              progress=True, description=LABELS[name])
        seconds = time.perf_counter() - start
        cum = result["regret"].cumsum(-1).cpu()
        curves[LABELS[name]] = cum
        final = cum[:, -1]
        summary[name] = {
            "regret_mean": float(final.mean()),
            "regret_std": float(final.std()) if cfg.runs > 1 else 0.0,
            "regret_min": float(final.min()),
            "regret_max": float(final.max()),
            "realised_regret_mean": float(result["realised_regret"].sum(-1).mean()),
            "seconds": seconds,
        }
        for k in range(cfg.log_every - 1, cfg.episodes, cfg.log_every):
            rows.setdefault((k + 1) * cfg.horizon, {})[f"{name}/cumulative_regret"] = float(cum[:, k].mean())
        row = summary[name]
        print(f"{LABELS[name]:<22} regret {row['regret_mean']:9.1f} +- {row['regret_std']:7.1f} "
              f"[{row['regret_min']:.1f}, {row['regret_max']:.1f}]  ({seconds:.1f} s)")
    for step in sorted(rows):  # a row per logged step, a column per learner
        log.log(step, rows[step])
    png = plot_regret(curves, out / "riverswim_regret.png", horizon=cfg.horizon,
                      title=f"RiverSwim (S={cfg.states}, H={cfg.horizon}), {cfg.runs} runs")
    print(f"{prog}: metrics {log.path}, plot {png}")
    return summary


if __name__ == "__main__":
    main()
