"""Policy optimization benchmark (issue 3, section 4): the rlblocks on-policy recipe against stable-baselines3 PPO
and sb3-contrib TRPO, and our PPOLoss against TorchRL's ClipPPOLoss in the identical loop.

Every run is a fresh subprocess on one torch thread (``OMP_NUM_THREADS=1``, ``torch.set_num_threads(1)``). Per
seed, all configurations run back to back in a rotating order, so that the load of a shared machine hits them
alike; ratios are taken per seed (ours / peer) and summarised by their geometric mean.

Same hyper-parameters and networks on both sides (stable-baselines3's ``MlpPolicy``: separate actor and critic
MLPs [64, 64] with tanh and orthogonal initialisation (gain sqrt 2, policy head 0.01, value head 1), a Gaussian
policy with a state-independent log-std initialised at 0 whose samples are clipped to the action bounds, one Adam
with eps 1e-5 for both):

  PPO   batch 1024 (Pendulum) / 2048 (Hopper), 10 epochs of 64-sample minibatches, clip 0.2, GAE lambda 0.95,
        value loss 0.5 x MSE, no entropy bonus, advantages standardised per minibatch, gradient norm <= 0.5
  TRPO  same batches, KL radius 0.01, 15 CG iterations, damping 0.1, backtracking 0.8 x 10, advantages
        standardised; critic: 10 epochs of 128-sample minibatches of MSE, no gradient clipping. The radius bounds
        our joint KL of the policy (the paper's) but sb3-contrib's KL averaged over the action dimensions, a
        region d times wider for d dimensions (3 on Hopper, 1 on Pendulum); the configuration "sb3-contrib's KL
        (mean over action dims), step size and direction" takes sb3-contrib's update exactly
        (bench/trpo_peer_update.py checks it on the same rollouts)
  gamma 0.9 and learning rate 1e-3 on Pendulum-v1 (the rl-zoo settings); 0.99 and 3e-4 (PPO) / 1e-3 (TRPO) on
  Hopper-v5 (the libraries' defaults)

Our rows run the recipes' default ``--update auto`` (the fused minibatch steps of
``rlblocks.losses.fused_ppo_update``; with ``--compile true`` or TorchRL's loss, ``OnPolicyUpdate``); the
``--update plain`` rows run ``OnPolicyUpdate`` over the same loss, for the ratio of the two in one run.

``envs`` is the number of env copies stepped together: ours always runs ``--envs`` of them in one process
(``rlblocks.collectors.VectorGymEnv`` under TorchRL's ``Collector``); the peer runs once with one env
(its usual set-up, the reference of the issue's speed figures) and once with ``--envs`` (``DummyVecEnv``, the
same data layout as ours). Both sample ``batch / envs`` steps per env per update.

Measured: the return (mean of 10 deterministic evaluation episodes after training, then mean +- std over seeds),
wall-clock and CPU seconds per 10k frames of the training call (ours: the recipe's loop from building the
collector to the last update; peers: ``model.learn``).

Usage: ``python bench/policy_gradient.py [--quick] [--frames N] [--seeds 0 1 2] [--tasks pendulum hopper]
[--envs 8] [--update-results bench/RESULTS.md]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import statistics
import sys
import time

HEADING = "## Policy optimization (issue 3)"


def markers(block: str = "output") -> tuple[str, str]:
    """The RESULTS.md markers of a block of this bench ("output": the main table)."""
    return f"<!-- bench/policy_gradient.py {block}: begin -->", f"<!-- bench/policy_gradient.py {block}: end -->"


TASKS = {
    "pendulum": {"env": "Pendulum-v1", "frames": 100_000, "batch": 1024, "gamma": 0.9,
                 "lr": {"ppo": 1e-3, "trpo": 1e-3}},
    "hopper": {"env": "Hopper-v5", "frames": 200_000, "batch": 2048, "gamma": 0.99,
               "lr": {"ppo": 3e-4, "trpo": 1e-3}},
}
# (label, library, algorithm, envs: "ours" = --envs, or a number, extra recipe flags)
CONFIGS = [
    ("rlblocks PPOLoss", "ours", "ppo", "ours", []),
    ("rlblocks PPOLoss, --update plain", "ours", "ppo", "ours", ["--update", "plain"]),
    ("rlblocks PPOLoss, --compile true", "ours", "ppo", "ours", ["--compile", "true"]),
    ("rlblocks loop + TorchRL ClipPPOLoss", "ours", "torchrl-ppo", "ours", []),
    ("stable-baselines3 PPO", "sb3", "ppo", 1, []),
    ("stable-baselines3 PPO", "sb3", "ppo", "ours", []),
    ("rlblocks TRPOLoss", "ours", "trpo", "ours", []),
    ("rlblocks TRPOLoss, --update plain", "ours", "trpo", "ours", ["--update", "plain"]),
    ("rlblocks TRPOLoss, --compile true", "ours", "trpo", "ours", ["--compile", "true"]),
    ("rlblocks TRPOLoss, --damped-step-size true", "ours", "trpo", "ours", ["--damped-step-size", "true"]),
    ("rlblocks TRPOLoss, sb3-contrib's step size and KL direction", "ours", "trpo", "ours",
     ["--damped-step-size", "true", "--kl-direction", "new_old"]),
    ("rlblocks TRPOLoss, sb3-contrib's KL (mean over action dims), step size and direction", "ours", "trpo", "ours",
     ["--damped-step-size", "true", "--kl-direction", "new_old", "--kl-action-reduction", "mean"]),
    ("sb3-contrib TRPO", "sb3", "trpo", 1, []),
    ("sb3-contrib TRPO", "sb3", "trpo", "ours", []),
]
PEERS = {"ppo": "stable-baselines3 PPO", "torchrl-ppo": "stable-baselines3 PPO", "trpo": "sb3-contrib TRPO"}
EVAL_EPISODES = 10


def run_ours(task: dict, algo: str, seed: int, frames: int, envs: int, eval_episodes: int, extra=(),
             device: str = "cpu") -> dict:
    from rlblocks.recipes import ppo, trpo

    main = (trpo if algo in trpo.LOSSES else ppo).main
    tag = "".join(f"-{str(x).strip('-')}" for x in extra)
    args = ["--env", task["env"], "--loss", algo, "--total-frames", frames, "--frames-per-batch", task["batch"],
            "--num-envs", envs, "--gamma", task["gamma"], "--lr", task["lr"]["trpo" if algo == "trpo" else "ppo"],
            "--gae-lambda", 0.95, "--adam-eps", 1e-5, "--critic-loss", "l2", "--normalize-advantage", "true",
            "--policy", "normal", "--hidden", 64, "--ortho-init", "true", "--seed", seed,
            "--eval-episodes", eval_episodes, "--checkpoint-every", 10**9, "--overwrite", "true", "--device", device,
            "--out-dir", f"/tmp/rlblocks-bench/{task['env']}-{algo}{tag}-{seed}"]
    if algo == "trpo":
        args += ["--minibatch-size", 128, "--epochs", 10, "--delta", 0.01, "--cg-iters", 15, "--critic-coeff", 1.0,
                 "--max-grad-norm", 0]
    else:
        args += ["--minibatch-size", 64, "--epochs", 10, "--clip-epsilon", 0.2, "--entropy-coeff", 0.0,
                 "--critic-coeff", 0.5, "--max-grad-norm", 0.5]
    out = main([str(a) for a in [*args, *extra]])
    return {"wall": out["seconds"], "cpu": out["cpu_seconds"], "return": out.get("eval_return", math.nan)}


def run_sb3(task: dict, algo: str, seed: int, frames: int, envs: int, eval_episodes: int, extra=(),
            device: str = "cpu") -> dict:
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    venv = make_vec_env(task["env"], n_envs=envs, seed=seed)
    common = dict(n_steps=task["batch"] // envs, gamma=task["gamma"], gae_lambda=0.95, normalize_advantage=True,
                  learning_rate=task["lr"][algo], seed=seed, device=device, verbose=0)
    if algo == "ppo":
        model = PPO("MlpPolicy", venv, batch_size=64, n_epochs=10, clip_range=0.2, ent_coef=0.0, vf_coef=0.5,
                    max_grad_norm=0.5, **common)
    else:
        from sb3_contrib import TRPO

        model = TRPO("MlpPolicy", venv, batch_size=128, n_critic_updates=10, cg_max_steps=15, cg_damping=0.1,
                     line_search_shrinking_factor=0.8, line_search_max_iter=10, target_kl=0.01, **common)
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=frames)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    ret = math.nan
    if eval_episodes:
        eval_env = gym.make(task["env"])
        eval_env.reset(seed=seed + 10_000)
        ret = float(evaluate_policy(model, eval_env, n_eval_episodes=eval_episodes, deterministic=True)[0])
    return {"wall": wall, "cpu": cpu, "return": ret}


def child(spec: dict) -> None:
    """One run in this (fresh) process: one thread, warnings off, a JSON line on stdout."""
    import warnings

    import torch

    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    run = run_ours if spec["library"] == "ours" else run_sb3
    result = run(TASKS[spec["task"]], spec["algo"], spec["seed"], spec["frames"], spec["envs"], spec["eval"],
                 spec["extra"], spec.get("device", "cpu"))
    from _results import child_result

    child_result(result)


def launch(spec: dict) -> dict:
    """One run in a fresh one-thread process (``_results.run_child``)."""
    from _results import run_child

    return run_child(__file__, spec)


def fmt(xs: list[float], digits: int = 1) -> str:
    xs = [x for x in xs if math.isfinite(x)]
    if not xs:
        return "n/a"
    sd = statistics.stdev(xs) if len(xs) > 1 else 0.0
    return f"{statistics.mean(xs):.{digits}f} +- {sd:.{digits}f}"


def geomean(xs: list[float]) -> float:
    return math.exp(statistics.mean(math.log(x) for x in xs))


def ratio(runs: list[dict] | None, ref: list[dict] | None, metric: str) -> str:
    """Geometric mean over seeds of the paired ratio runs / ref (the two ran back to back)."""
    if not runs or not ref:
        return "n/a"
    return f"{geomean([r[metric] / q[metric] for r, q in zip(runs, ref, strict=True)]):.2f}"


def report(results: dict, args) -> str:
    lines = []
    for task in args.tasks:
        frames = args.frames or TASKS[task]["frames"]
        per10k = 1e4 / frames
        lines += [f"### {TASKS[task]['env']}, {frames} frames, seeds {args.seeds}, {args.envs} envs for ours", "",
                  "| algorithm | implementation | envs | return (mean +- std) | wall s / 10k frames | "
                  "CPU s / 10k frames | wall / peer (1 env) | wall / peer (same envs) | CPU / peer (1 env) | "
                  "CPU / peer (same envs) |", "|---|---|---|---|---|---|---|---|---|---|"]
        for label, _, algo, envs, _ in CONFIGS:
            runs = results.get((task, label, envs))
            if runs is None:
                continue
            peer1, peer_n = (results.get((task, PEERS[algo], e)) for e in (1, "ours"))
            wall, cpu = fmt([r["wall"] * per10k for r in runs], 2), fmt([r["cpu"] * per10k for r in runs], 2)
            cells = [ratio(runs, peer, m) for m in ("wall", "cpu") for peer in (peer1, peer_n)]
            n = args.envs if envs == "ours" else envs
            lines.append(f"| {'TRPO' if algo == 'trpo' else 'PPO'} | {label} | {n} | {fmt([r['return'] for r in runs])}"
                         f" | {wall} | {cpu} | " + " | ".join(cells) + " |")
        ours = results.get((task, "rlblocks PPOLoss", "ours"))
        clip = results.get((task, "rlblocks loop + TorchRL ClipPPOLoss", "ours"))
        if ours and clip:
            lines += ["", "rlblocks PPOLoss / TorchRL ClipPPOLoss in the identical loop: "
                      f"wall {ratio(ours, clip, 'wall')}, CPU {ratio(ours, clip, 'cpu')}."]
        for name in ("PPOLoss", "TRPOLoss"):
            fused, plain = (results.get((task, f"rlblocks {name}{tag}", "ours")) for tag in ("", ", --update plain"))
            if fused and plain:
                lines += ["", f"rlblocks {name}, fused update (the default) / --update plain: "
                          f"wall {ratio(fused, plain, 'wall')}, CPU {ratio(fused, plain, 'cpu')}."]
        lines.append("")
    return "\n".join(lines)


def report_saved(args) -> str:
    """The report of runs saved with ``--runs-file``: per task, the seeds that have a run of every saved
    configuration (a seed missing one is left out, and named)."""
    runs = [json.loads(line) for path in args.report_from for line in open(path) if line.strip()]
    if args.labels:
        runs = [r for r in runs if any(s in r["label"] for s in args.labels)]
    if args.frames:
        runs = [r for r in runs if r["frames"] == args.frames]
    tasks = [t for t in args.tasks if any(r["task"] == t for r in runs)]
    if not tasks:
        raise SystemExit(f"no saved runs of tasks {args.tasks} in {args.report_from}")
    results, notes, all_seeds, loads = {}, [], set(), []
    for task in tasks:
        mine = [r for r in runs if r["task"] == task]
        by_key = {}
        for r in mine:
            by_key.setdefault((task, r["label"], r["envs"]), {})[r["seed"]] = r
        seeds = sorted(set.intersection(*(set(v) for v in by_key.values())))
        left = sorted({r["seed"] for r in mine} - set(seeds))
        if left:
            notes.append(f"{TASKS[task]['env']}: seeds {left} left out (a configuration is missing).")
        for key, per_seed in by_key.items():
            results[key] = [per_seed[s] for s in seeds]
        all_seeds |= set(seeds)
        loads += [r["load"] for r in mine if r["seed"] in seeds]
        args.envs = mine[0]["n_envs"] if mine[0]["envs"] == "ours" else args.envs
    args.tasks, args.seeds = tasks, sorted(all_seeds)
    text = report(results, args)
    text += (f"\nOne torch thread per run; load average (1 min) after each run: min {min(loads):.1f}, median "
             f"{statistics.median(loads):.1f}, max {max(loads):.1f} on {os.cpu_count()} cores.\n")
    return text + "".join(f"\n{n}" for n in notes)


def update_results(path: str, text: str, argv, block: str = "output") -> None:
    """Replace this bench's block ``block`` (between its markers) in ``path``; see ``_results.write_block``."""
    from _results import write_block

    begin, end = markers(block)
    cmd = "python bench/policy_gradient.py " + shlex.join(argv)
    write_block(path, begin=begin, end=end, heading=HEADING, command=cmd, report=text)


def main(argv=None) -> str:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny budgets (4096 frames, one seed, 2 eval episodes)")
    parser.add_argument("--frames", type=int, default=None, help="frames per run (default: per task, see TASKS)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--tasks", nargs="+", default=["pendulum"], choices=sorted(TASKS))
    parser.add_argument("--envs", type=int, default=8, help="env copies stepped together (ours; the peer's 2nd run)")
    parser.add_argument("--skip", nargs="*", default=[], help="labels of CONFIGS to leave out (substring match)")
    parser.add_argument("--update-results", default=None, help="rewrite this file's policy-optimization block")
    parser.add_argument("--block", default="output", help="the name of the RESULTS.md block to rewrite")
    parser.add_argument("--runs-file", default=None, help="append every finished run to this JSON-lines file")
    parser.add_argument("--report-from", nargs="+", default=None, metavar="FILE",
                        help="run nothing: report the runs saved by --runs-file in these files (the seeds that "
                             "have every configuration of the task)")
    parser.add_argument("--labels", nargs="+", default=None, metavar="SUBSTRING",
                        help="with --report-from: only the configurations whose label contains one of these")
    parser.add_argument("--device", default="cpu", help="torch device of both sides' networks (cpu, cuda); the envs "
                        "step on the CPU")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(json.loads(args.child))
        return ""
    if args.quick:
        args.frames, args.seeds = args.frames or 4096, args.seeds[:1]
    from _results import parse_device

    device = parse_device(parser, args.device)
    if args.report_from:
        text = report_saved(args)
        print(text)
        if args.update_results:
            update_results(args.update_results, text, argv, args.block)
        return text
    load = [os.getloadavg()[0]]
    results: dict = {}
    configs = [c for c in CONFIGS if not any(s in f"{c[0]} envs={c[3]}" for s in args.skip)]
    for task in args.tasks:
        frames = args.frames or TASKS[task]["frames"]
        for i, seed in enumerate(args.seeds):
            order = configs[i % len(configs):] + configs[: i % len(configs)]  # rotate who goes first
            for label, lib, algo, envs, extra in order:
                n = args.envs if envs == "ours" else envs
                spec = {"task": task, "library": lib, "algo": algo, "seed": seed, "frames": frames, "envs": n,
                        "device": str(device),
                        "eval": 2 if args.quick else EVAL_EPISODES, "extra": extra}
                res = launch(spec)
                results.setdefault((task, label, envs), [None] * len(args.seeds))[i] = res
                load.append(os.getloadavg()[0])
                print(f"# {task} seed {seed} {label} envs={n}: {json.dumps(res)}", file=sys.stderr, flush=True)
                if args.runs_file:
                    with open(args.runs_file, "a") as f:
                        f.write(json.dumps({"task": task, "label": label, "envs": envs, "n_envs": n, "seed": seed,
                                            "frames": frames, "load": load[-1], **res}) + "\n")
    text = report(results, args)
    text += (f"\nOne torch thread per run, networks on {device}; load average (1 min) over the runs: "
             f"min {min(load):.1f}, median {statistics.median(load):.1f}, max {max(load):.1f} on {os.cpu_count()} "
             "cores.\n")
    print(text)
    if args.update_results:
        update_results(args.update_results, text, argv, args.block)
    return text


if __name__ == "__main__":
    main()
