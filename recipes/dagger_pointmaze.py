"""dagger-pointmaze: where BC's errors compound (PointMaze Medium), success vs expert labels for BC, DAgger and
the short-prefix ablation.

A ball must reach a random goal from a random start in the Medium maze; the scripted shortest-path expert
(``pointmaze_expert``) succeeds almost always in about 100 steps. BC (``train_bc``, fresh actor per point) learns
from ``n`` full expert demonstrations for each ``n`` in ``--bc-demos``. DAgger (Ross, Gordon & Bagnell 2011;
``rlblocks.imitation.dagger``) starts from ``--demos`` demonstrations; in round ``i`` the learner (the expert
with probability ``--beta``^i) drives for ``--frames-per-round`` steps from a reset, the expert labels the
visited states and the actor is retrained (warm start). The ablation is BC on the first ``--prefix`` frames of
many demonstrations, at DAgger's label counts: DAgger's many resets but the expert's state distribution, so if it
matches DAgger the gain came from resets, not from correcting compounding errors. All are scored on the same
``--eval-episodes`` start/goal pairs (one batched rollout); "labels to target" compares whole successes with the
expert's (``labels_to_reach``).

    rlblocks run dagger-pointmaze --bc-demos 4,16,64 --demos 4 --rounds 10 --beta 0.7
"""

from __future__ import annotations

import functools
import math
import os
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
from rlblocks.recipes.checkpoint import seed_everything
from rlblocks.recipes.metrics import MetricsCSV
from rlblocks.recipes.run_dir import RunDir, recipe_name


def _counts(text: str) -> str:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"expected comma-separated positive integers, got {text!r}") from None
    if not values or min(values) < 1 or values != sorted(set(values)):
        raise ValueError(f"expected increasing comma-separated positive integers, got {text!r}")
    return text


def _goal_cell(text: str) -> str:
    """``--goal-cell``: empty, or ``ROW,COL`` (two integers)."""
    if text.strip():
        parts = text.split(",")
        if len(parts) != 2 or not all(p.strip().lstrip("-").isdigit() for p in parts):
            raise ValueError(f"must be ROW,COL (two integers, e.g. 6,6) or empty; got {text!r}")
    return text


@dataclass
class Config:
    env: str = flag("PointMaze_Medium-v3", "gymnasium-robotics maze id", check=registered_env)
    goal_cell: str = flag("", "ROW,COL: every goal in that maze cell, starts anywhere else (empty: a random goal "
                          "per episode)", check=_goal_cell)
    bc_demos: str = flag("4,16,64", "increasing demo counts for the BC curve", check=_counts)
    demos: int = flag(4, "demonstrations DAgger starts from", range="[1, inf)")
    rounds: int = flag(10, "DAgger rounds", range="[0, inf)")
    beta: float = flag(0.7, "beta_i = p^(i+1): the expert's share in round i+1 (0: the learner always acts)",
                       range="[0, 1)")
    frames_per_round: int = flag(200, "learner steps collected and labelled per round", range="[1, inf)")
    prefix: int = flag(20, "frames kept of each demonstration in the ablation", range="[1, inf)")
    ablation_every: int = flag(5, "ablation at DAgger's label counts of every k-th round (0: none)", range="[0, inf)")
    train_steps: int = flag(1000, "gradient steps per DAgger round (warm start)", range="[1, inf)")
    bc_steps: int = flag(1000, "gradient steps of each BC / ablation fit (from scratch)", range="[1, inf)")
    batch_size: int = flag(256, "frames per gradient step", range="[1, inf)")
    lr: float = flag(1e-3, "Adam learning rate", range="(0, inf)")
    hidden: int = flag(256, "width of the actor's two hidden layers", range="[1, inf)")
    eval_episodes: int = flag(50, "evaluation episodes per point (run as one batch of envs)", range="[1, inf)")
    max_steps: int = flag(400, "steps per episode (demonstrations and evaluation)", range="[1, inf)")
    target: float = flag(0.95, "fraction of the expert's success whose label cost is reported", range="[0, 1]")
    seed: int = flag(0, "random seed", range="[0, inf)")
    device: str = flag("cpu", "torch device of the actor", check=valid_device, shapes_run=False)
    backend: str = flag("direct", BACKEND_HELP + "; collects DAgger's rounds", check=valid_backend, shapes_run=False)
    workers: int = flag(1, WORKERS_HELP, range="[1, inf)")
    out_dir: str = flag("outputs/dagger-pointmaze", "CSV log and PNG")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def make_actor(obs_dim: int, act_dim: int, hidden: int, device: str = "cpu"):
    """A deterministic MLP actor ``observation -> action`` in ``[-1, 1]`` (two ReLU layers, tanh output)."""
    from tensordict.nn import TensorDictModule
    from torchrl.modules import MLP

    net = torch.nn.Sequential(MLP(in_features=obs_dim, out_features=act_dim, num_cells=[hidden, hidden],
                                  activation_class=torch.nn.ReLU), torch.nn.Tanh())
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"]).to(device)


def plot_success(curves: dict, path: Path, *, target: float, title: str) -> Path:
    """Success vs expert labels, one marked line per method (log-scaled labels), the target as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for label, (x, y) in curves.items():
        ax.plot(x, y, marker="" if label == "expert" else "o", linestyle=":" if label == "expert" else "-",
                label=label)
    ax.axhline(target, color="grey", linestyle="--", linewidth=1, label=f"target {target:.0%}")
    ax.set_xscale("log")
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel("expert labels (log scale)")
    ax.set_ylabel("success rate")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower right")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.tight_layout()
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def maze_kwargs(env_id: str, cell: str) -> dict:
    """``gymnasium.make`` arguments that put every episode's goal in the maze cell ``ROW,COL`` (its map with a ``"g"``
    there: the start is then drawn from the other free cells); ``{}`` for an empty ``cell``."""
    import copy

    import gymnasium as gym
    import gymnasium_robotics

    if not cell.strip():
        return {}
    gym.register_envs(gymnasium_robotics)
    maze = copy.deepcopy(gym.spec(env_id).kwargs.get("maze_map"))
    if maze is None:
        raise SystemExit(f"--goal-cell: {env_id} has no maze_map to place a goal in: pass a PointMaze id")
    row, col = (int(x) for x in cell.split(","))
    if not (0 <= row < len(maze) and 0 <= col < len(maze[0])) or maze[row][col] != 0:
        free = [(r, c) for r, line in enumerate(maze) for c, v in enumerate(line) if v == 0]
        raise SystemExit(f"--goal-cell {cell}: not a free cell of {env_id}'s {len(maze)}x{len(maze[0])} map (free "
                         f"cells: {free})")
    maze[row][col] = "g"
    return {"maze_map": maze}


def make_batched_maze_env(env_id: str, num_envs: int, *, seed: int, max_steps: int, **gym_kwargs):
    """``num_envs`` copies of a maze goal env in one gymnasium ``SyncVectorEnv`` (autoreset off) behind TorchRL's
    ``GymWrapper``, with the transforms of :func:`rlblocks.envs.goal_env.make_goal_env`: batch ``[num_envs]``;
    ``gym_kwargs`` go to ``gymnasium.make`` (e.g. ``maze_map``)."""
    import gymnasium as gym
    import gymnasium_robotics
    from torchrl.data import Binary, Composite
    from torchrl.envs import Compose, DoubleToFloat, GymWrapper, TransformedEnv

    from rlblocks.envs.goal_env import GoalFlatten, SuccessReader

    class BatchedSuccess(SuccessReader):
        @property
        def info_spec(self) -> Composite:
            return Composite({self.key: Binary(n=1, shape=(num_envs, 1), dtype=torch.bool)}, shape=(num_envs,))

    gym.register_envs(gymnasium_robotics)
    fns = [lambda: gym.make(env_id, continuing_task=False, max_episode_steps=max_steps, **gym_kwargs)] * num_envs
    venv = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    base = GymWrapper(venv)
    base.set_info_dict_reader(BatchedSuccess("success"))
    env = TransformedEnv(base, Compose(GoalFlatten(), DoubleToFloat()))
    env.set_seed(seed)
    return env


def expert_demos(env, expert, count: int, max_steps: int) -> list:
    """``count`` expert episodes from the batched ``env`` (each sub-env's first episode, up to its done step), as
    TensorDicts ``[T_i]`` of ``observation`` and ``action``."""
    from tensordict import TensorDict

    episodes = []
    with torch.no_grad():
        while len(episodes) < count:
            td = env.rollout(max_steps, expert, break_when_any_done=False)
            done = td.get(("next", "done")).squeeze(-1).clone()
            done[:, -1] = True
            last = done.float().argmax(-1)
            for row, t in zip(td, last.tolist(), strict=True):
                episodes.append(TensorDict({"observation": row["observation"][: t + 1],
                                            "action": row["action"][: t + 1]}, batch_size=[t + 1]))
    return episodes[:count]


def as_buffer(frames: list, capacity: int, device: str):
    """A replay buffer holding the concatenated ``frames``, with room for ``capacity`` frames in all."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    data = torch.cat(frames)
    buffer = ReplayBuffer(storage=LazyTensorStorage(max(capacity, data.shape[0]), device=device))
    buffer.extend(data.to(device))
    return buffer


def pow_schedule(p: float, i: int) -> float:
    """beta_i = p^(i+1): the expert's share of round i+1's steps."""
    return p ** (i + 1)


def main(argv=None, prog: str = "dagger-pointmaze", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    check_workers(cfg.backend, cfg.workers)
    bc_counts = [int(x) for x in cfg.bc_demos.split(",") if x.strip()]
    out = Path(cfg.out_dir)
    run = RunDir(out, recipe=recipe_name(prog), cfg=cfg, outputs=["metrics.csv", "success_vs_labels.png"],
                 checkpoint=None)
    run.open()
    seed_everything(cfg.seed)

    from rlblocks.envs.goal_env import make_goal_env
    from rlblocks.imitation import dagger, pointmaze_expert, train_bc
    from rlblocks.imitation.dagger import evaluate_policy, labels_to_reach

    maze = maze_kwargs(cfg.env, cfg.goal_cell)
    env = make_goal_env(cfg.env, seed=cfg.seed + 1, device=cfg.device, max_episode_steps=cfg.max_steps, **maze)
    batched = make_batched_maze_env(cfg.env, cfg.eval_episodes, seed=cfg.seed + 2, max_steps=cfg.max_steps, **maze)
    expert = pointmaze_expert(env).to(cfg.device)
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    log = MetricsCSV(out / "metrics.csv", step="labels")
    start = time.perf_counter()

    def score(policy) -> float:
        batched.set_seed(cfg.seed + 2)  # every point is scored on the same start/goal pairs
        ev = evaluate_policy(batched, policy, episodes=cfg.eval_episodes, max_steps=cfg.max_steps)
        return ev["success"].float().mean().item()

    def fit(frames: list) -> tuple[int, float]:
        torch.manual_seed(cfg.seed)
        buffer = as_buffer(frames, 0, cfg.device)
        actor = make_actor(obs_dim, act_dim, cfg.hidden, cfg.device)
        train_bc(actor, buffer, steps=cfg.bc_steps, lr=cfg.lr, batch_size=cfg.batch_size, progress=False)
        return len(buffer), score(actor)

    expert_success = score(expert)
    log.log(0, {"expert/success_rate": expert_success})

    # the demonstrations: fresh start/goal pairs (not the evaluation ones), shared by BC, DAgger and the ablation
    batched.set_seed(cfg.seed + 10_000)
    demos = expert_demos(batched, expert, max(bc_counts + [cfg.demos]), cfg.max_steps)

    # BC: one fresh actor per demo count, trained on the first n full demonstrations
    bc = {"demos": [], "labels": [], "success": []}
    for n in tqdm(bc_counts, desc=f"{prog} [bc]", unit="fit"):
        labels, success = fit(demos[:n])
        bc["demos"].append(n), bc["labels"].append(labels), bc["success"].append(success)
        log.log(labels, {"bc/success_rate": success, "bc/demos": n})

    # DAgger: from cfg.demos demonstrations, rounds of expert-labelled rollouts of the learner/expert mixture
    torch.manual_seed(cfg.seed)
    env.set_seed(cfg.seed + 1)
    buffer = as_buffer(demos[: cfg.demos], sum(len(d) for d in demos[: cfg.demos]) +
                       cfg.rounds * cfg.frames_per_round, cfg.device)
    actor = make_actor(obs_dim, act_dim, cfg.hidden, cfg.device)
    m = dagger(env, actor, expert, buffer, rounds=cfg.rounds, beta=functools.partial(pow_schedule, cfg.beta),
               frames_per_round=cfg.frames_per_round, backend=cfg.backend, workers=cfg.workers, seed=cfg.seed + 1,
               make_env=functools.partial(make_goal_env, cfg.env, device=cfg.device, max_episode_steps=cfg.max_steps,
                                          **maze),
               train_steps=cfg.train_steps, lr=cfg.lr, batch_size=cfg.batch_size, eval_episodes=cfg.eval_episodes,
               eval_max_steps=cfg.max_steps, eval_env=batched, progress=False)
    dg = {"labels": m["labels"].tolist(), "success": m["success_rate"].tolist()}
    for labels, success in zip(dg["labels"], dg["success"], strict=True):
        log.log(labels, {"dagger/success_rate": success})

    # ablation: BC on the first cfg.prefix frames of as many demonstrations as DAgger's label counts need
    ab = {"demos": [], "labels": [], "success": []}
    picks = dg["labels"][cfg.ablation_every::cfg.ablation_every] if cfg.ablation_every else []
    if picks:
        need = 2 * math.ceil(max(picks) / cfg.prefix)  # spare ones: an episode can end before the prefix
        batched.set_seed(cfg.seed + 20_000)
        short = [d[: cfg.prefix] for d in expert_demos(batched, expert, need, min(cfg.prefix, cfg.max_steps))]
        for target_labels in tqdm(picks, desc=f"{prog} [ablation]", unit="fit"):
            k, total = 0, 0
            while total < target_labels and k < len(short):
                total, k = total + len(short[k]), k + 1
            labels, success = fit(short[:k])
            ab["demos"].append(k), ab["labels"].append(labels), ab["success"].append(success)
            log.log(labels, {"prefix/success_rate": success, "prefix/demos": k})
    env.close()
    batched.close()
    seconds = time.perf_counter() - start

    def to_target(curve):
        return labels_to_reach(curve["labels"], curve["success"], cfg.eval_episodes, cfg.target,
                               reference=expert_success)

    summary = {"expert_success": expert_success, "bc": bc, "dagger": dg, "prefix": ab, "seconds": seconds,
               "bc_labels_to_target": to_target(bc), "dagger_labels_to_target": to_target(dg),
               "prefix_labels_to_target": to_target(ab) if ab["labels"] else None}
    curves = {"BC (full demos)": (bc["labels"], bc["success"]),
              f"DAgger ({cfg.demos} demo + {cfg.frames_per_round} labels/round)": (dg["labels"], dg["success"])}
    if ab["labels"]:
        curves[f"BC on {cfg.prefix}-frame prefixes (ablation)"] = (ab["labels"], ab["success"])
    curves["expert"] = ([min(bc["labels"] + dg["labels"]), max(bc["labels"] + dg["labels"])], [expert_success] * 2)
    png = plot_success(curves, out / "success_vs_labels.png", target=cfg.target * expert_success,
                       title=f"{cfg.env}: success over {cfg.eval_episodes} episodes")
    summary["png"] = str(png)
    print(f"{prog} ({seconds:.0f} s): expert {expert_success:.2f}; labels -> success")
    for name, c in (("BC", bc), ("DAgger", dg), ("prefix", ab)):
        print(f"  {name:7s}" + ", ".join(f"{n}: {s:.2f}" for n, s in zip(c["labels"], c["success"], strict=True)))
    reached = {k: summary[f"{k}_labels_to_target"] for k in ("bc", "dagger", "prefix")}
    print(f"  labels to {cfg.target:.0%} of the expert: " + ", ".join(
        f"{k} {'not reached' if v is None else v}" for k, v in reached.items()) + f"; saved {png}")
    return summary


if __name__ == "__main__":
    main()
