"""Where a Hopper-v5 batch's collection time goes: MuJoCo's own substeps, Gymnasium's ``env.step``, the direct step
(:class:`rlblocks.envs.mujoco_direct.HopperDirect`), and our whole collection (VectorGymCollector, a Gaussian MLP
policy) with either step. CPU time per batch (``time.process_time``, one thread), median over interleaved rounds.

``python bench/env_step.py [--envs 8] [--frames 2048] [--rounds 7] [--update-results bench/RESULTS.md]``

The rows share one random action table and reset envs when an episode ends (as collection does); MuJoCo alone is
the floor no Python around it can go under (``mj_step`` x frames x frame_skip on one copy).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch
from _results import write_block


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--frames", type=int, default=2048, help="frames per batch (a multiple of --envs)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--update-results", default="", help="rewrite this file's block (bench/RESULTS.md)")
    args = ap.parse_args()
    if args.frames % args.envs:
        ap.error(f"--frames {args.frames} must be a multiple of --envs {args.envs}")
    torch.set_num_threads(1)
    import gymnasium as gym
    import mujoco

    from rlblocks.collectors.vector_gym_env import VectorGymCollector, VectorGymEnv
    from rlblocks.envs.mujoco_direct import HopperDirect
    from rlblocks.modules import GaussianSampler, mlp_actor_critic

    n, steps = args.envs, args.frames // args.envs
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, n, 3)).astype(np.float32)
    envs = [gym.make("Hopper-v5", disable_env_checker=True) for _ in range(n)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    raw = envs[0].unwrapped

    def mujoco_alone():
        for _ in range(args.frames * raw.frame_skip):
            mujoco.mj_step(raw.model, raw.data)
        envs[0].reset()

    def gymnasium_step():
        for t in range(steps):
            for i, env in enumerate(envs):
                _, _, terminated, truncated, _ = env.step(actions[t, i])
                if terminated or truncated:
                    env.reset()

    direct = HopperDirect(envs)
    obs, reward = np.empty((n, 11), np.float32), np.empty(n, np.float32)
    terminated, truncated = np.empty(n, bool), np.empty(n, bool)

    def direct_step():
        for t in range(steps):
            direct.step(actions[t], obs, reward, terminated, truncated)
            for i in np.flatnonzero(terminated | truncated):
                envs[i].reset()
                direct.restart([i])

    torch.manual_seed(0)
    probe = VectorGymEnv("Hopper-v5", 1)
    actor, _ = mlp_actor_critic(probe, 64)
    actor(probe.reset())
    collectors = {}
    for name, flag in (("collect_gymnasium", False), ("collect_direct", True)):
        collector = VectorGymCollector(VectorGymEnv("Hopper-v5", n, direct=flag), GaussianSampler(actor),
                                       frames_per_batch=args.frames, total_frames=-1)
        collector.set_seed(0)
        collectors[name] = iter(collector)
    rows = {"mujoco_alone": mujoco_alone, "gymnasium_step": gymnasium_step, "direct_step": direct_step,
            **{name: (lambda it=it: next(it)) for name, it in collectors.items()}}
    times = {name: [] for name in rows}
    for _ in range(args.rounds):
        for name, fn in rows.items():
            start = time.process_time()
            fn()
            times[name].append(time.process_time() - start)
    load = os.getloadavg()[0]
    ms = {name: 1e3 * statistics.median(v) for name, v in times.items()}
    labels = {"mujoco_alone": f"MuJoCo alone: `mj_step` x {args.frames * raw.frame_skip} (frame_skip {raw.frame_skip})",
              "gymnasium_step": f"Gymnasium's `env.step` x {args.frames} ({n} copies, resets)",
              "direct_step": f"`HopperDirect.step` x {steps} ({n} copies, resets)",
              "collect_gymnasium": "our collection (VectorGymCollector + GaussianSampler), `direct=False`",
              "collect_direct": "our collection, `direct=True` (the default for Hopper-v5)"}
    lines = ["| part | CPU ms per batch (median) | / Gymnasium's step |", "|---|---|---|"]
    for name, value in ms.items():
        lines.append(f"| {labels[name]} | {value:.1f} | {value / ms['gymnasium_step']:.2f} |")
    report = "\n".join(lines) + (f"\n\n{args.frames} frames, {n} copies, {args.rounds} interleaved rounds, one thread; "
                                 f"1-minute load average at the end: {load:.2f} on {os.cpu_count()} cores.")
    print(report)
    if args.update_results:
        command = "python bench/env_step.py " + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in
                                                         (("envs", n), ("frames", args.frames),
                                                          ("rounds", args.rounds)))
        write_block(args.update_results, begin="<!-- env_step:begin -->", end="<!-- env_step:end -->",
                    heading="### Hopper-v5 collection: Gymnasium's step and the direct MuJoCo step (issue 18)",
                    command=command, report=report)


if __name__ == "__main__":
    main()
