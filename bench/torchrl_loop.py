"""TorchRL's own PPO loop against ``rlblocks run ppo-pendulum`` on Pendulum-v1 (issue 18): frames/s, final return,
and where each batch's time goes (collection / update).

TorchRL's loop is its PPO tutorial's, on TorchRL 0.15 (``SyncDataCollector`` is now ``torchrl.collectors.Collector``):
``GymEnv("Pendulum-v1", num_envs=8)`` (a Gymnasium vector env under TorchRL's wrapper), ``Collector``, then per
batch and per epoch ``GAE`` over the batch, a ``ReplayBuffer(LazyTensorStorage, SamplerWithoutReplacement)`` refilled
with it, and 64-sample minibatches through ``ClipPPOLoss``, backward, ``clip_grad_norm_``, Adam. Same network (the
recipe's :func:`rlblocks.modules.mlp_actor_critic`: TorchRL ``MLP`` 64 x 64 tanh, ``ProbabilisticActor`` over a
state-independent-std ``IndependentNormal``, ``ValueOperator``; SB3's orthogonal init), the same frames and the
ppo-pendulum preset's hyper-parameters: 1024 frames per batch over 8 envs, 10 epochs of 64-sample minibatches,
gamma 0.9, GAE lambda 0.95, clip 0.2, no entropy bonus, 0.5 x MSE critic, advantages standardised per minibatch,
gradient norm <= 0.5, Adam lr 1e-3 eps 1e-5.

Ours is ``rlblocks run ppo-pendulum --seed S`` (its defaults: the fused update). Both are evaluated by the same
function (:func:`rlblocks.recipes.training.evaluate`, TorchRL's ``Evaluator``: deterministic episodes). Every run
is a fresh subprocess on one torch thread; per seed the two run back to back, the first of them alternating.
Frames/s counts from building the collector to the last update (as the recipe's ``frames_per_second``).

Usage: ``python bench/torchrl_loop.py [--seeds 0 1 2] [--frames 100000] [--quick] [--device cpu|cuda]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics
import sys
import tempfile
import time

PRESET = {"env": "Pendulum-v1", "num_envs": 8, "frames_per_batch": 1024, "epochs": 10, "minibatch_size": 64,
          "gamma": 0.9, "gae_lambda": 0.95, "clip_epsilon": 0.2, "critic_coeff": 0.5, "max_grad_norm": 0.5,
          "lr": 1e-3, "adam_eps": 1e-5, "hidden": 64}
EVAL_EPISODES = 10
KINDS = ("rlblocks", "torchrl")


def run_torchrl(seed: int, frames: int, eval_episodes: int, device: str = "cpu") -> dict:
    """TorchRL's tutorial PPO loop with the ppo-pendulum preset; returns seconds, frames/s, time split, return."""
    import torch
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
    from torchrl.envs import GymEnv
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from rlblocks.modules.actor_critic import mlp_actor_critic, orthogonal_init_
    from rlblocks.recipes.training import evaluate

    p = PRESET
    torch.manual_seed(seed)
    env = GymEnv(p["env"], num_envs=p["num_envs"], device=device)
    env.set_seed(seed)
    actor, critic = mlp_actor_critic(env, p["hidden"], "normal")
    orthogonal_init_(actor, 0.01), orthogonal_init_(critic, 1.0)
    actor, critic = actor.to(device), critic.to(device)
    with torch.no_grad():
        actor(env.reset()), critic(env.reset())
    advantage = GAE(gamma=p["gamma"], lmbda=p["gae_lambda"], value_network=critic, average_gae=False)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=p["clip_epsilon"], entropy_bonus=False,
                       critic_coeff=p["critic_coeff"], loss_critic_type="l2", normalize_advantage=True)
    optim = torch.optim.Adam(loss.parameters(), lr=p["lr"], eps=p["adam_eps"])
    buffer = ReplayBuffer(storage=LazyTensorStorage(p["frames_per_batch"], device=device),
                          sampler=SamplerWithoutReplacement(), batch_size=p["minibatch_size"])
    start, start_cpu = time.perf_counter(), time.process_time()
    collector = Collector(env, actor, frames_per_batch=p["frames_per_batch"], total_frames=frames, device=device,
                          auto_register_policy_transforms=False)
    collect = update = 0.0
    done_frames = 0
    batches = iter(collector)
    while True:
        t0 = time.perf_counter()
        data = next(batches, None)
        t1 = time.perf_counter()
        collect += t1 - t0
        if data is None:
            break
        for _ in range(p["epochs"]):
            with torch.no_grad():
                advantage(data)
            buffer.extend(data.reshape(-1))
            for _ in range(p["frames_per_batch"] // p["minibatch_size"]):
                out = loss(buffer.sample())
                (out["loss_objective"] + out["loss_critic"]).backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), p["max_grad_norm"])
                optim.step()
                optim.zero_grad()
        collector.update_policy_weights_()
        done_frames += data.numel()
        update += time.perf_counter() - t1
    collector.shutdown()
    seconds, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    eval_env = GymEnv(p["env"], device=device)
    eval_env.set_seed(seed + 10_000)
    ret = evaluate(eval_env, actor, eval_episodes) if eval_episodes else math.nan
    batches_n = done_frames // p["frames_per_batch"]
    return {"seconds": seconds, "cpu": cpu, "frames": done_frames, "frames_per_s": done_frames / seconds,
            "collect_ms": 1e3 * collect / max(batches_n, 1), "update_ms": 1e3 * update / max(batches_n, 1),
            "return": ret}


def run_rlblocks(seed: int, frames: int, eval_episodes: int, device: str = "cpu") -> dict:
    """``rlblocks run ppo-pendulum`` with this seed and frames; the time split from its metrics.csv."""
    from rlblocks.recipes import ppo

    with tempfile.TemporaryDirectory(prefix="rlblocks-torchrl-loop-") as out:
        summary = ppo.main(["--seed", str(seed), "--total-frames", str(frames), "--eval-episodes", str(eval_episodes),
                            "--device", device, "--checkpoint-every", str(10**9), "--out-dir", out],
                           prog="rlblocks run ppo-pendulum")
        with open(os.path.join(out, "ppo", "metrics.csv")) as f:
            rows = [r for r in csv.DictReader(f) if r.get("time/collect")]
    collect = statistics.mean(float(r["time/collect"]) for r in rows)
    update = statistics.mean(float(r["time/update"]) + float(r.get("time/sync") or 0.0) for r in rows)
    return {"seconds": summary["seconds"], "cpu": summary["cpu_seconds"], "frames": summary["frames"],
            "frames_per_s": summary["frames_per_second"], "collect_ms": 1e3 * collect, "update_ms": 1e3 * update,
            "return": summary.get("eval_return", math.nan)}


def child(spec: dict) -> None:
    import warnings

    import torch

    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    run = run_rlblocks if spec["kind"] == "rlblocks" else run_torchrl
    from _results import child_result

    child_result(run(spec["seed"], spec["frames"], spec["eval"], spec["device"]))


def launch(spec: dict) -> dict:
    """One run in a fresh one-thread process (``_results.run_child``)."""
    from _results import run_child

    return run_child(__file__, spec)


def mean_sd(xs: list[float], digits: int = 1) -> str:
    sd = statistics.stdev(xs) if len(xs) > 1 else 0.0
    return f"{statistics.mean(xs):.{digits}f} +- {sd:.{digits}f}"


def geomean(xs: list[float]) -> float:
    return math.exp(statistics.mean(math.log(x) for x in xs))


def report(results: dict[str, list[dict]], seeds: list[int], frames: int, loads: list[float], episodes: int) -> str:
    ours, peer = results["rlblocks"], results["torchrl"]
    ratios = [o["frames_per_s"] / t["frames_per_s"] for o, t in zip(ours, peer, strict=True)]
    cpu_ratios = [t["cpu"] / o["cpu"] for o, t in zip(ours, peer, strict=True)]
    geo, cpu_geo = geomean(ratios), geomean(cpu_ratios)
    lines = [f"Pendulum-v1, {frames} frames per run, seeds {seeds}, 8 envs, one torch thread, {episodes} "
             "deterministic evaluation episodes. Time split: wall ms per 1024-frame batch (update includes the "
             "weight sync).", "",
             "| loop | return (mean +- std) | frames/s wall (mean +- std) | CPU s per run | collect ms / batch | "
             "update ms / batch | ours / TorchRL frames/s, wall (per seed) | same, CPU |",
             "|---|---|---|---|---|---|---|---|"]
    for kind, label in (("rlblocks", "`rlblocks run ppo-pendulum` (fused update)"),
                        ("torchrl", "TorchRL: Collector + GAE + ClipPPOLoss + ReplayBuffer")):
        rs = results[kind]
        cell = (f"{geo:.2f}x ({', '.join(f'{r:.2f}' for r in ratios)}) | {cpu_geo:.2f}x"
                if kind == "rlblocks" else "1 | 1")
        cpu, collect, update = (statistics.mean(r[key] for r in rs) for key in ("cpu", "collect_ms", "update_ms"))
        lines.append(f"| {label} | {mean_sd([r['return'] for r in rs])} | {mean_sd([r['frames_per_s'] for r in rs], 0)}"
                     f" | {cpu:.1f} | {collect:.0f} | {update:.0f} | {cell} |")
    lines += ["", f"Load average (1 min) before / after each run: min {min(loads):.1f}, median "
              f"{statistics.median(loads):.1f}, max {max(loads):.1f} on {os.cpu_count()} cores.",
              f"Target (>= 4x TorchRL's frames/s at equal returns): {'met' if geo >= 4 else 'short'} ({geo:.2f}x)."]
    return "\n".join(lines)


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--quick", action="store_true", help="4096 frames, one seed, 2 evaluation episodes")
    parser.add_argument("--device", default="cpu", help="torch device of both loops (cpu or cuda)")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(json.loads(args.child))
        return ""
    if args.quick:
        args.frames, args.seeds = 4096, args.seeds[:1]
    if args.frames < PRESET["frames_per_batch"]:
        parser.error(f"--frames must be at least one batch ({PRESET['frames_per_batch']})")
    args.frames -= args.frames % PRESET["frames_per_batch"]  # whole batches, as the recipe runs
    episodes = 2 if args.quick else EVAL_EPISODES
    results: dict[str, list[dict]] = {k: [] for k in KINDS}
    loads = [os.getloadavg()[0]]
    for i, seed in enumerate(args.seeds):
        for kind in (KINDS if i % 2 == 0 else KINDS[::-1]):
            res = launch({"kind": kind, "seed": seed, "frames": args.frames, "eval": episodes, "device": args.device})
            results[kind].append(res)
            loads.append(os.getloadavg()[0])
            print(f"# seed {seed} {kind}: {json.dumps(res)} (load {loads[-1]:.2f})", file=sys.stderr, flush=True)
    text = report(results, args.seeds, args.frames, loads, episodes)
    print(text)
    return text


if __name__ == "__main__":
    main()
