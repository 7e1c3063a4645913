"""dagger-pointmaze: success vs expert labels of BC, DAgger and two ablations where BC's errors compound.

Every episode starts in the maze cell ``--start-cell`` and has its goal in ``--goal-cell`` (both jittered within
their cell by the env), eleven cells apart along a path with six turns; the scripted shortest-path expert
(``pointmaze_expert``) always succeeds, in about 230 steps. BC (``train_bc``, fresh actor per point, trained to
``max(--bc-steps, --bc-epochs passes)``) learns from ``n`` full demonstrations for each ``n`` in ``--bc-demos``: it
fits a tube around the demonstrated paths, and once its small errors take the ball out of the tube they compound
(Ross, Gordon & Bagnell 2011: ``O(T^2 eps)``). DAgger (``rlblocks.imitation.dagger``) starts from the BC fit on
``--demos`` demonstrations; in round ``i`` the learner (the expert with probability ``--beta``^i) drives for
``--frames-per-round`` steps from a reset, the expert labels the visited states and the actor is trained further
(``--train-steps``, warm start). Two ablations at DAgger's label counts: "expert rounds" runs the same loop with the
expert driving (beta 1: the same resets, labels and training, only the state distribution differs) and "prefix"
is BC on the first ``--prefix`` frames of many demonstrations (the many-resets explanation of DAgger's gain on
FetchReach). All are scored on the same ``--eval-episodes`` episodes (one batched rollout, the same seed), with the
learner's action error on its own visited states against the expert's labels; "labels to target" compares whole
successes with the expert's (``labels_to_reach``).

    rlblocks run dagger-pointmaze            # the defaults show the claim; ~25 min on a shared core
"""

from __future__ import annotations

import copy
import functools
import math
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
from rlblocks.recipes.figures import save_figure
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
    goal_cell: str = flag("6,5", "ROW,COL: every goal in that maze cell (empty: a random goal per episode)",
                          check=_goal_cell)
    start_cell: str = flag("1,1", "ROW,COL: every start in that maze cell (needs --goal-cell; empty: starts anywhere "
                           "else)", check=_goal_cell)
    bc_demos: str = flag("1,2,4,8,16,32", "increasing demo counts for the BC curve", check=_counts)
    demos: int = flag(1, "demonstrations DAgger starts from", range="[1, inf)")
    rounds: int = flag(8, "DAgger rounds", range="[0, inf)")
    beta: float = flag(0.0, "beta_i = p^(i+1): the expert's share in round i+1 (0: the learner always acts)",
                       range="[0, 1)")
    frames_per_round: int = flag(200, "learner steps collected and labelled per round", range="[1, inf)")
    prefix: int = flag(20, "frames kept of each demonstration in the prefix ablation", range="[1, inf)")
    ablation_every: int = flag(2, "ablations at DAgger's label counts of every k-th round (0: none)",
                               range="[0, inf)")
    expert_rounds: bool = flag(True, "run the expert-driven ablation (DAgger's loop with beta 1)")
    train_steps: int = flag(1000, "gradient steps per DAgger round (warm start)", range="[1, inf)")
    bc_steps: int = flag(2000, "fewest gradient steps of each BC / round-0 / prefix fit (from scratch)",
                         range="[1, inf)")
    bc_epochs: float = flag(100.0, "a BC fit takes max(--bc-steps, ceil(epochs * frames / batch)) steps, so large "
                            "sets are trained as long per frame as small ones", range="[0, inf)")
    lr_drops: int = flag(1, "lr phases of a BC fit: the steps are split in this many equal phases, each at a third "
                         "of the last's lr (1: constant lr)", range="[1, inf)")
    batch_size: int = flag(256, "frames per gradient step", range="[1, inf)")
    lr: float = flag(1e-3, "Adam learning rate", range="(0, inf)")
    hidden: int = flag(256, "width of the actor's two hidden layers", range="[1, inf)")
    eval_episodes: int = flag(100, "evaluation episodes per point (run as one batch of envs)", range="[1, inf)")
    max_steps: int = flag(300, "steps per episode (demonstrations and evaluation)", range="[1, inf)")
    heldout_demos: int = flag(16, "fresh demonstrations on which each fit's action error on the expert's own states "
                              "is measured (0: none)", range="[0, inf)")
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


def label_axis(ax, labels) -> None:
    """Log-scaled expert-label axis with plain-number ticks at 1, 2, 5 x 10^k over the range of ``labels``."""
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator, ScalarFormatter

    ax.set_xscale("log")
    lo, hi = min(labels), max(labels)
    ticks = [m * 10 ** k for k in range(0, 9) for m in (1, 2, 5) if lo / 1.5 <= m * 10 ** k <= hi * 1.5]
    ax.xaxis.set_major_locator(FixedLocator(ticks))
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_locator(NullLocator())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("expert labels (log scale)")


def plot_success(curves: dict, path: Path, *, target: float, title: str) -> Path:
    """Success vs expert labels, one marked line per method (log-scaled labels), the target as a dashed line, the
    legend below the axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    for label, (x, y) in curves.items():
        ax.plot(x, y, marker="" if label == "expert" else "o", linestyle=":" if label == "expert" else "-",
                label=label)
    ax.axhline(target, color="grey", linestyle="--", linewidth=1, label=f"target {target:.0%}")
    label_axis(ax, [n for x, _ in curves.values() for n in x])
    return save_success_figure(fig, ax, path, title=title)


def save_success_figure(fig, ax, path: Path, *, title: str) -> Path:
    """Finish a success-vs-labels figure (y range, labels, grid, the legend below the axes) and write it to
    ``path`` through a temporary name (renamed into place)."""

    ax.set_ylim(-0.03, 1.03)
    ax.set_ylabel("success rate")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2)
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


def maze_kwargs(env_id: str, cell: str, start: str = "") -> dict:
    """``gymnasium.make`` arguments that put every episode's goal in the maze cell ``cell`` (``"ROW,COL"``: its map
    with a ``"g"`` there; the start is then drawn from the other free cells) and, with ``start``, every start in
    that cell (an ``"r"`` there); ``{}`` for an empty ``cell`` (``start`` needs a ``cell``)."""
    import copy

    import gymnasium as gym
    import gymnasium_robotics

    if not cell.strip():
        if start.strip():
            raise SystemExit(f"--start-cell {start} needs a --goal-cell (the env draws goals from the free cells "
                             "only when no start cell is marked)")
        return {}
    gym.register_envs(gymnasium_robotics)
    maze = copy.deepcopy(gym.spec(env_id).kwargs.get("maze_map"))
    if maze is None:
        raise SystemExit(f"--goal-cell: {env_id} has no maze_map to place a goal in: pass a PointMaze id")
    free = [(r, c) for r, line in enumerate(maze) for c, v in enumerate(line) if v == 0]
    marks = [("--goal-cell", cell, "g")] + ([("--start-cell", start, "r")] if start.strip() else [])
    for name, text, mark in marks:
        row, col = (int(x) for x in text.split(","))
        if (row, col) not in free:
            raise SystemExit(f"{name} {text}: not a free cell of {env_id}'s {len(maze)}x{len(maze[0])} map (free "
                             f"cells: {free})")
        if maze[row][col] != 0:
            raise SystemExit(f"{name} {text}: already the goal cell; pick another start cell")
        maze[row][col] = mark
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


def rollout_score(env, policy, expert, max_steps: int) -> dict:
    """One rollout of ``policy`` over the batched maze ``env`` (each sub-env's first episode): ``success`` (rate at
    the episode's last step) and ``action_mse``, the mean over the states the policy visited (up to each episode's
    done step) of ``|policy(s) - expert(s)|^2``: its error on its own state distribution."""
    with torch.no_grad():
        td = env.rollout(max_steps, policy, break_when_any_done=False)
        done = td.get(("next", "done")).squeeze(-1).clone()
        done[:, -1] = True
        last = done.float().argmax(-1)
        success = td.get(("next", "success")).squeeze(-1).gather(-1, last.unsqueeze(-1)).float().mean().item()
        mask = torch.arange(td.shape[-1], device=last.device) <= last.unsqueeze(-1)
        label = expert(td.select("observation").clone()).get("action")
        err = (label - td.get("action")).pow(2).sum(-1)[mask].mean().item()
    return {"success": success, "action_mse": err}


def fit_steps(frames: int, *, steps: int, epochs: float, batch_size: int) -> int:
    """Gradient steps of a BC fit on ``frames`` frames: ``max(steps, ceil(epochs * frames / batch_size))``."""
    return max(steps, math.ceil(epochs * frames / batch_size))


def train_phases(actor, buffer, steps: int, *, lr: float, phases: int, batch_size: int) -> float:
    """``train_bc`` for ``steps`` steps split into ``phases`` equal phases, the lr divided by 3 from one phase to the
    next (one Adam throughout); returns the mean loss over the last 10% of the steps."""
    optimizer = torch.optim.Adam(actor.parameters(), lr=lr)
    from rlblocks.imitation import train_bc

    metrics = []
    for k in range(phases):
        n = steps // phases + (1 if k < steps % phases else 0)
        if n == 0:
            continue
        for group in optimizer.param_groups:
            group["lr"] = lr / 3 ** k
        metrics.append(train_bc(actor, buffer, steps=n, optimizer=optimizer, batch_size=batch_size,
                                progress=False)["loss"])
    loss = torch.cat(metrics)
    return loss[-max(1, math.ceil(0.1 * loss.numel())):].mean().item()


def main(argv=None, prog: str = "dagger-pointmaze", defaults: dict | None = None) -> dict:
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    check_workers(cfg.backend, cfg.workers)
    bc_counts = [int(x) for x in cfg.bc_demos.split(",") if x.strip()]
    maze = maze_kwargs(cfg.env, cfg.goal_cell, cfg.start_cell)
    out = Path(cfg.out_dir)
    run = RunDir(out, recipe=recipe_name(prog), cfg=cfg, outputs=["metrics.csv", "success_vs_labels.png"],
                 checkpoint=None)
    run.open()
    seed_everything(cfg.seed)

    from rlblocks.envs.goal_env import make_goal_env
    from rlblocks.imitation import dagger, pointmaze_expert
    from rlblocks.imitation.dagger import labels_to_reach

    env = make_goal_env(cfg.env, seed=cfg.seed + 1, device=cfg.device, max_episode_steps=cfg.max_steps, **maze)
    batched = make_batched_maze_env(cfg.env, cfg.eval_episodes, seed=cfg.seed + 2, max_steps=cfg.max_steps, **maze)
    expert = pointmaze_expert(env).to(cfg.device)
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    log = MetricsCSV(out / "metrics.csv", step="labels")
    start = time.perf_counter()
    curves = {name: {"labels": [], "success": [], "onpolicy_mse": [], "heldout_mse": [], "train_loss": [],
                     "demos": []} for name in ("bc", "dagger", "expert_rounds", "prefix")}

    def score(policy) -> dict:
        batched.set_seed(cfg.seed + 2)  # every point is scored on the same episodes
        return rollout_score(batched, policy, expert, cfg.max_steps)

    expert_success = score(expert)["success"]
    log.log(0, {"expert/success_rate": expert_success})

    # the demonstrations: fresh episodes (not the evaluation ones), shared by BC, DAgger and the ablations
    batched.set_seed(cfg.seed + 10_000)
    demos = expert_demos(batched, expert, max(bc_counts + [cfg.demos]), cfg.max_steps)
    heldout = None
    if cfg.heldout_demos:
        batched.set_seed(cfg.seed + 30_000)
        heldout = torch.cat(expert_demos(batched, expert, cfg.heldout_demos, cfg.max_steps)).to(cfg.device)

    def point(name: str, labels: int, actor, loss: float, demos_used: int | None = None) -> None:
        row = {"labels": labels, "train_loss": loss, **{k: v for k, v in score(actor).items()}}
        row["onpolicy_mse"] = row.pop("action_mse")
        if heldout is not None:
            with torch.no_grad():
                row["heldout_mse"] = (actor(heldout.select("observation").clone()).get("action") -
                                      heldout.get("action")).pow(2).sum(-1).mean().item()
        row["demos"] = demos_used
        for key, value in row.items():
            if key in curves[name] and value is not None:
                curves[name][key].append(value)
        log.log(labels, {f"{name}/{'success_rate' if k == 'success' else k}": v for k, v in row.items()
                         if k != "labels" and v is not None})

    def fit(frames: list):
        torch.manual_seed(cfg.seed)
        buffer = as_buffer(frames, 0, cfg.device)
        actor = make_actor(obs_dim, act_dim, cfg.hidden, cfg.device)
        steps = fit_steps(len(buffer), steps=cfg.bc_steps, epochs=cfg.bc_epochs, batch_size=cfg.batch_size)
        loss = train_phases(actor, buffer, steps, lr=cfg.lr, phases=cfg.lr_drops, batch_size=cfg.batch_size)
        return actor, len(buffer), loss

    # BC: one fresh actor per demo count, trained on the first n full demonstrations
    fitted = {}
    for n in tqdm(bc_counts, desc=f"{prog} [bc]", unit="fit"):
        fitted[n] = fit(demos[:n])
        point("bc", fitted[n][1], fitted[n][0], fitted[n][2], n)

    # DAgger: from the BC fit on cfg.demos demonstrations, rounds of expert-labelled rollouts of the mixture;
    # the expert-rounds ablation runs the same loop (same resets, labels, training) with the expert driving
    round0, labels0, loss0 = fitted[cfg.demos] if cfg.demos in fitted else fit(demos[: cfg.demos])  # the same fit
    point("dagger", labels0, round0, loss0)
    every = cfg.ablation_every
    picks = {i for i in range(cfg.rounds) if every and (i + 1) % every == 0}
    make_env = functools.partial(make_goal_env, cfg.env, device=cfg.device, max_episode_steps=cfg.max_steps, **maze)
    loops = [("dagger", lambda i: pow_schedule(cfg.beta, i), set(range(cfg.rounds)))]
    if cfg.expert_rounds and picks:
        loops.append(("expert_rounds", lambda i: 1.0, picks))
    for name, beta_of, scored in loops:
        torch.manual_seed(cfg.seed)
        env.set_seed(cfg.seed + 1)  # both loops reset to the same start states
        actor = copy.deepcopy(round0)
        optimizer = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
        buffer = as_buffer(demos[: cfg.demos], labels0 + cfg.rounds * cfg.frames_per_round, cfg.device)
        for i in tqdm(range(cfg.rounds), desc=f"{prog} [{name}]", unit="round"):
            m = dagger(env, actor, expert, buffer, rounds=1, beta=[beta_of(i)], frames_per_round=cfg.frames_per_round,
                       backend=cfg.backend, workers=cfg.workers, seed=cfg.seed + 1 + i, make_env=make_env,
                       train_steps=cfg.train_steps, optimizer=optimizer, batch_size=cfg.batch_size,
                       initial_train=False, progress=False)
            if i in scored:
                point(name, int(m["labels"][-1]), actor, float(m["bc_loss"][-1]))

    # prefix ablation: BC on the first cfg.prefix frames of as many demonstrations as DAgger's label counts need
    targets = [curves["dagger"]["labels"][i + 1] for i in sorted(picks)]
    if targets:
        need = 2 * math.ceil(max(targets) / cfg.prefix)  # spare ones: an episode can end before the prefix
        batched.set_seed(cfg.seed + 20_000)
        short = [d[: cfg.prefix] for d in expert_demos(batched, expert, need, min(cfg.prefix, cfg.max_steps))]
        for target_labels in tqdm(targets, desc=f"{prog} [prefix]", unit="fit"):
            k, total = 0, 0
            while total < target_labels and k < len(short):
                total, k = total + len(short[k]), k + 1
            actor, labels, loss = fit(short[:k])
            point("prefix", labels, actor, loss, k)
    env.close()
    batched.close()
    seconds = time.perf_counter() - start

    def to_target(curve):
        if not curve["labels"]:
            return None
        return labels_to_reach(curve["labels"], curve["success"], cfg.eval_episodes, cfg.target,
                               reference=expert_success)

    summary = {"expert_success": expert_success, **curves, "seconds": seconds,
               **{f"{k}_labels_to_target": to_target(c) for k, c in curves.items()}}
    names = {"bc": "BC (full demos)", "dagger": f"DAgger ({cfg.demos} demo + {cfg.frames_per_round} labels/round)",
             "expert_rounds": "ablation: DAgger's loop, expert driving",
             "prefix": f"ablation: BC on {cfg.prefix}-frame prefixes"}
    plotted = {names[k]: (c["labels"], c["success"]) for k, c in curves.items() if c["labels"]}
    every_label = [n for c in curves.values() for n in c["labels"]]
    plotted["expert"] = ([min(every_label), max(every_label)], [expert_success] * 2)
    where = f"start cell {cfg.start_cell or 'any'}, goal cell {cfg.goal_cell or 'any'}"
    png = plot_success(plotted, out / "success_vs_labels.png", target=cfg.target * expert_success,
                       title=f"{cfg.env} ({where}), seed {cfg.seed}\nsuccess over {cfg.eval_episodes} episodes")
    summary["png"] = str(png)
    print(f"{prog} ({seconds:.0f} s): expert {expert_success:.2f}; labels -> success (action error on own states)")
    for name, c in curves.items():
        print(f"  {name:14s}" + ", ".join(f"{n}: {s:.2f} ({e:.2f})" for n, s, e in
                                         zip(c["labels"], c["success"], c["onpolicy_mse"], strict=True)))
    print(f"  labels to {cfg.target:.0%} of the expert: " + ", ".join(
        f"{k} {'not reached' if summary[f'{k}_labels_to_target'] is None else summary[f'{k}_labels_to_target']}"
        for k in curves) + f"; saved {png}")
    return summary


if __name__ == "__main__":
    main()
