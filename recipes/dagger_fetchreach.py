"""dagger-fetchreach: success vs expert labels on FetchReach-v4, BC on growing demo sets against DAgger.

BC: for each count in ``--bc-demos`` a fresh actor is cloned (``train_bc``) from that many LeRobot demonstrations
(50 labels each) and evaluated. DAgger (Ross, Gordon & Bagnell 2011; ``rlblocks.imitation.dagger``): start from
``--demos`` demonstrations, then each round a TorchRL ``Collector`` runs the learner (the expert with probability
``beta_i``) for ``--frames-per-round`` steps from a reset, the scripted expert labels the visited states, the
labels join the buffer and the actor is retrained (warm start). Both are scored by the success rate over
``--eval-episodes`` episodes; the PNG plots success against the number of expert labels, the CSV log holds both
curves. Without ``--dataset`` a dataset is recorded with the scripted expert into the output folder.

    rlblocks run dagger-fetchreach --demos 1 --rounds 10 --frames-per-round 10 --bc-demos 1,2,4,8,12
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from rlblocks.recipes._config import (
    BACKEND_HELP,
    WORKERS_HELP,
    check_workers,
    flag,
    parse_config,
    registered_env,
    valid_backend,
    valid_device,
)
from rlblocks.recipes.checkpoint import load_checkpoint, save_checkpoint, seed_everything
from rlblocks.recipes.demo_folders import ensure_dataset
from rlblocks.recipes.figures import save_figure
from rlblocks.recipes.metrics import RunLog
from rlblocks.recipes.run_dir import RunDir, recipe_name


def _betas(text: str) -> str:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"expected comma-separated numbers in [0, 1], got {text!r}") from None
    if not all(0.0 <= v <= 1.0 for v in values):
        raise ValueError(f"every beta must be in [0, 1], got {text!r}")
    return text


def _counts(text: str) -> str:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"expected comma-separated positive integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise ValueError(f"expected comma-separated positive integers, got {text!r}")
    return text


@dataclass
class Config:
    dataset: str = flag("", "LeRobot folder (default OUT_DIR/demos, recorded if missing)")
    record_episodes: int = flag(20, "episodes to record when the dataset is missing", range="[1, inf)")
    noise: float = flag(0.1, "expert action noise when recording", range="[0, inf)")
    env: str = flag("FetchReach-v4", "gymnasium-robotics id", check=registered_env)
    demos: int = flag(1, "demonstrations DAgger starts from (0: none)", range="[0, inf)")
    rounds: int = flag(10, "DAgger rounds", range="[0, inf)")
    frames_per_round: int = flag(10, "steps collected and labelled per round", range="[1, inf)")
    beta: str = flag("0", "comma-separated beta_i (expert's share; the last repeats)", check=_betas)
    train_steps: int = flag(400, "gradient steps per DAgger round (warm start)", range="[1, inf)")
    bc_demos: str = flag("1,2,4,8,12", "comma-separated demo counts for the BC curve", check=_counts)
    bc_steps: int = flag(1000, "gradient steps of each BC fit (from scratch)", range="[1, inf)")
    batch_size: int = flag(128, "frames per gradient step", range="[1, inf)")
    lr: float = flag(1e-3, "Adam learning rate", range="(0, inf)")
    hidden: int = flag(256, "width of the actor's two hidden layers", range="[1, inf)")
    eval_episodes: int = flag(100, "evaluation episodes per point", range="[0, inf)")
    max_steps: int = flag(50, "steps per evaluation episode", range="[1, inf)")
    target: float = flag(0.95, "success rate whose label cost is reported", range="[0, 1]")
    seed: int = flag(0, "random seed", range="[0, inf)")
    device: str = flag("cpu", "torch device", check=valid_device, shapes_run=False)
    backend: str = flag("direct", BACKEND_HELP + "; collects DAgger's rounds", check=valid_backend, shapes_run=False)
    workers: int = flag(1, WORKERS_HELP, range="[1, inf)")
    out_dir: str = flag("outputs/dagger-fetchreach", "CSV log, checkpoint, PNG, recorded demos")
    resume: bool = flag(False, "continue the run in --out-dir (finished BC fits and DAgger are kept; same settings)")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def plot_success(curves: dict, path: Path, *, target: float, title: str) -> Path:
    """Success vs expert labels, one marked line per method, log-scaled labels, the target as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, (x, y) in curves.items():
        ax.plot(x, y, marker="o", label=label)
    ax.axhline(target, color="grey", linestyle="--", linewidth=1, label=f"{target:.0%}")
    ax.set_xscale("log")
    ticks = sorted({int(v) for x, _ in curves.values() for v in x})
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    ax.set_xticks(ticks, [str(t) for t in ticks], fontsize=7, rotation=90 if len(ticks) > 8 else 0)
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel("expert labels (log scale)")
    ax.set_ylabel("success rate")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


def to_target(labels, success, episodes: int, target: float):
    """The fewest labels whose success reaches ``target``, compared in whole successes over ``episodes`` (a float32
    0.95 is 95%: :func:`rlblocks.imitation.dagger.labels_to_reach`); None if never or when nothing was evaluated."""
    from rlblocks.imitation.dagger import labels_to_reach

    return labels_to_reach(labels, success, episodes, target) if episodes > 0 else None


def main(argv=None, prog: str = "dagger-fetchreach", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    check_workers(cfg.backend, cfg.workers)
    bc_counts, betas = _ints(cfg.bc_demos), [float(b) for b in cfg.beta.split(",")]
    out = Path(cfg.out_dir)
    logs = ["dagger-fetchreach"]
    run = RunDir(out, recipe=recipe_name(prog), cfg=cfg,
                 outputs=[*logs, "success_vs_labels.png", *([] if cfg.dataset else ["demos"])])
    need = max([cfg.demos, *bc_counts])
    root = ensure_dataset(cfg.dataset, out, episodes=max(cfg.record_episodes, need), noise=cfg.noise,
                          env_id=cfg.env, seed=cfg.seed, run=run)
    seed_everything(cfg.seed)

    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from rlblocks.envs.goal_env import make_goal_env
    from rlblocks.imitation import (
        GOAL_ENV_KEY_MAP,
        bc_actor,
        dagger,
        fetch_reach_expert,
        load_lerobot,
        pointmaze_expert,
        success_of,
        train_bc,
    )

    available = len(load_lerobot(root, key_map=GOAL_ENV_KEY_MAP).meta.episodes)
    if need > available:
        raise SystemExit(f"--demos/--bc-demos ask for {need} episodes; {root} holds {available}")
    # Checkpoints after each BC fit and after DAgger (whose rounds run inside one library call); each phase seeds
    # torch and the env itself, so a resumed run redoes an unfinished phase exactly.
    bc = {"demos": [], "labels": [], "success": []}
    dg = None
    if cfg.resume:
        meta = load_checkpoint(run.checkpoint, modules={}, optimizers={})
        bc, dg = meta["extra"]["bc"], meta["extra"]["dagger"]
        run.truncate_csv(logs, meta["extra"]["csv_rows"])
    log = RunLog(out, "dagger-fetchreach", step="labels")

    def checkpoint() -> None:
        save_checkpoint(run.checkpoint, modules={}, optimizers={}, frames=len(bc["demos"]),
                        extra={"bc": bc, "dagger": dg, "csv_rows": run.csv_rows(logs)})

    env = make_goal_env(cfg.env, seed=cfg.seed + 1, device=cfg.device)
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    start = time.perf_counter()

    # BC: one fresh actor per demo count, trained on the first n demonstrations
    for n in tqdm(bc_counts[len(bc["demos"]):], desc=f"{prog} [bc]", unit="fit"):
        torch.manual_seed(cfg.seed)
        buffer = load_lerobot(root, key_map=GOAL_ENV_KEY_MAP, episodes=range(n), device=cfg.device)
        actor = bc_actor(obs_dim, act_dim, cfg.hidden, cfg.device)
        train_bc(actor, buffer, steps=cfg.bc_steps, lr=cfg.lr, batch_size=cfg.batch_size, progress=False)
        env.set_seed(cfg.seed + 1)  # every fit is scored on the same evaluation episodes
        score = success_of(env, actor, cfg.eval_episodes, cfg.max_steps)
        bc["demos"].append(n)
        bc["labels"].append(len(buffer))
        bc["success"].append(score["success_rate"])
        log.log(len(buffer), {"bc/success_rate": score["success_rate"]})
        checkpoint()

    # DAgger: from cfg.demos demonstrations, rounds of expert-labelled learner rollouts
    torch.manual_seed(cfg.seed)
    env.set_seed(cfg.seed + 1)
    if dg is None:  # (None: not finished before a resume)
        if cfg.demos:
            first = len(load_lerobot(root, key_map=GOAL_ENV_KEY_MAP, episodes=range(cfg.demos)))
            capacity = first + cfg.rounds * cfg.frames_per_round
            buffer = load_lerobot(root, key_map=GOAL_ENV_KEY_MAP, episodes=range(cfg.demos), capacity=capacity,
                                  device=cfg.device)
        else:
            buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.rounds * cfg.frames_per_round, device=cfg.device))
        expert = fetch_reach_expert() if "Fetch" in cfg.env else pointmaze_expert(env)
        actor = bc_actor(obs_dim, act_dim, cfg.hidden, cfg.device)
        m = dagger(env, actor, expert.to(cfg.device), buffer, rounds=cfg.rounds, beta=betas,
                   frames_per_round=cfg.frames_per_round, train_steps=cfg.train_steps, lr=cfg.lr,
                   batch_size=cfg.batch_size, eval_episodes=max(cfg.eval_episodes, 1), eval_max_steps=cfg.max_steps,
                   backend=cfg.backend, workers=cfg.workers, seed=cfg.seed + 1,
                   make_env=functools.partial(make_goal_env, cfg.env, device=cfg.device))
        dg = {"round": m["round"].tolist(), "labels": m["labels"].tolist(), "success": m["success_rate"].tolist()}
        for labels, success in zip(dg["labels"], dg["success"], strict=True):
            log.log(labels, {"dagger/success_rate": success})
        checkpoint()
    env.close()
    seconds = time.perf_counter() - start

    summary = {"bc": bc, "dagger": dg, "seconds": seconds,
               "bc_labels_to_target": to_target(bc["labels"], bc["success"], cfg.eval_episodes, cfg.target),
               "dagger_labels_to_target": to_target(dg["labels"], dg["success"], cfg.eval_episodes, cfg.target)}
    curves = {"BC (growing demo sets)": (bc["labels"], bc["success"]),
              f"DAgger ({cfg.demos} demo(s) + {cfg.frames_per_round} labels/round)": (dg["labels"], dg["success"])}
    png = plot_success(curves, out / "success_vs_labels.png", target=cfg.target,
                       title=f"{cfg.env}: success over {cfg.eval_episodes} episodes")
    summary["png"] = str(png)
    print(f"{prog} ({seconds:.0f} s): labels -> success")
    print("  BC     " + ", ".join(f"{n}: {s:.2f}" for n, s in zip(bc["labels"], bc["success"], strict=True)))
    print("  DAgger " + ", ".join(f"{n}: {s:.2f}" for n, s in zip(dg["labels"], dg["success"], strict=True)))
    bc_to, dg_to = (summary[k] if summary[k] is not None else "not reached"
                    for k in ("bc_labels_to_target", "dagger_labels_to_target"))
    print(f"  labels to {cfg.target:.0%}: BC {bc_to}, DAgger {dg_to}")
    print(f"{prog}: metrics {log.path}, plot {png}, checkpoint {run.checkpoint}")
    return summary


if __name__ == "__main__":
    main()
