"""Where the on-policy loop's time goes, change by change (issue 3, section 4): CPU microseconds per frame of
collection and of the update, from the TorchRL-default set-up the recipe started with to the current one, with
stable-baselines3's own collection and update measured in the same process for reference.

Every variant is timed ``--repeats`` times in a rotating order (one torch thread) and the median is printed;
process CPU time, so that the load of a shared machine inflates all alike rather than at random.

  collection  ``Collector`` batches of 1024 frames on Pendulum-v1 (per frame, policy + env + collector)
  update      one learning step on a 1024-frame batch: GAE + 10 epochs of 64-sample minibatches (PPO), or the
              trust-region step + 10 epochs of 128-sample critic minibatches (TRPO)

  breakdown   ``--breakdown-only``: one batch's parts (Gymnasium's own steps, collection, GAE, minibatch steps of
              ``OnPolicyUpdate`` and of ``FusedPPOUpdate``) beside stable-baselines3's update

Usage: ``python bench/policy_gradient_ablation.py [--repeats 5] [--breakdown-only]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings

import torch


def collection_variants():
    import gymnasium as gym
    from torchrl.envs import (
        ClipTransform,
        Compose,
        DoubleToFloat,
        GymEnv,
        GymWrapper,
        RewardSum,
        StepCounter,
        TransformedEnv,
    )

    from rlblocks.collectors.vector_gym_env import VectorGymEnv

    def transformed(base, *transforms):
        env = TransformedEnv(base, Compose(*transforms))
        env.train()
        return env

    def gym_env(n=1):  # TorchRL's own wrapper, over one env or a SyncVectorEnv
        if n == 1:
            return GymEnv("Pendulum-v1")
        mode = gym.vector.AutoresetMode.DISABLED
        return GymWrapper(gym.vector.SyncVectorEnv([lambda: gym.make("Pendulum-v1")] * n, autoreset_mode=mode))

    def clip():
        return ClipTransform(in_keys_inv=["action"], low=-2.0, high=2.0)

    return [
        ("GymEnv + DoubleToFloat, StepCounter, RewardSum; TanhNormal (before)",
         lambda: transformed(gym_env(), DoubleToFloat(), StepCounter(), RewardSum()), "tanh-normal"),
        ("GymEnv + ClipTransform(inv), RewardSum; TanhNormal", lambda: transformed(gym_env(), clip(), RewardSum()),
         "tanh-normal"),
        ("GymEnv + ClipTransform(inv), RewardSum; Normal, state-indep. std",
         lambda: transformed(gym_env(), clip(), RewardSum()), "normal"),
        ("GymWrapper(SyncVectorEnv x 8) + ClipTransform(inv), RewardSum; Normal",
         lambda: transformed(gym_env(8), clip(), RewardSum()), "normal"),
        ("VectorGymEnv x 8 (clip, return, cast in NumPy); Normal", lambda: VectorGymEnv("Pendulum-v1", 8), "normal"),
        ("VectorGymEnv x 8; Normal through GaussianSampler (= now)", lambda: VectorGymEnv("Pendulum-v1", 8),
         "sampler"),
        ("VectorGymEnv x 16; Normal through GaussianSampler", lambda: VectorGymEnv("Pendulum-v1", 16), "sampler"),
    ]


def time_collection(make, policy, batches: int = 3) -> float:
    from torchrl.collectors import Collector

    from rlblocks.modules import collection_policy, mlp_actor_critic
    from rlblocks.recipes.training import make_env

    single = make_env("Pendulum-v1")
    actor, _ = mlp_actor_critic(single, 64, "normal" if policy == "sampler" else policy)
    with torch.no_grad():
        actor(single.reset())
    collector = Collector(make(), collection_policy(actor) if policy == "sampler" else actor, frames_per_batch=1024,
                          total_frames=-1, device="cpu")
    it = iter(collector)
    next(it)
    t = time.process_time()
    for _ in range(batches):
        next(it)
    out = (time.process_time() - t) / (batches * 1024) * 1e6
    collector.shutdown()
    return out


def update_variant(algo: str, policy: str, functional: bool, fast_optim: bool, lean_minibatches: bool,
                   critic_only: bool = True, fused: bool = False, parts: dict | None = None):
    """A closure running one update on a fixed collected batch with the given switches (``parts``: filled with the
    loss and the batch, for the per-part timings)."""
    from torchrl.collectors import Collector

    from rlblocks.losses import OnPolicyUpdate
    from rlblocks.modules import mlp_actor_critic
    from rlblocks.recipes import ppo, trpo
    from rlblocks.recipes._config import parse_config
    from rlblocks.recipes.training import make_adam, make_env

    flags = ["--loss", algo, "--policy", policy, "--critic-coeff", "0.5" if algo == "ppo" else "1.0",
             "--critic-loss", "l2", "--normalize-advantage", "true", "--adam-eps", "1e-5", "--gamma", "0.9"]
    if algo == "trpo":
        flags += ["--minibatch-size", "128", "--cg-iters", "15", "--max-grad-norm", "0"]
    cfg = parse_config((trpo if algo == "trpo" else ppo).Config, flags, prog="ablation", description="")
    torch.manual_seed(0)
    single = make_env(cfg.env)
    actor, critic = mlp_actor_critic(single, cfg.hidden, policy)
    with torch.no_grad():
        actor(single.reset()), critic(single.reset())
    from torchrl.objectives import ValueEstimators

    from rlblocks.losses import PPOLoss, TRPOLoss

    common = dict(loss_critic_type="l2", normalize_advantage=True, functional=functional)
    if algo == "ppo":
        loss = PPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.0, critic_coeff=0.5, **common)
    else:
        loss = TRPOLoss(actor, critic, delta=0.01, cg_iters=15, critic_coeff=1.0, **common)
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.gae_lambda)
    natural = algo == "trpo"
    params = list(critic.parameters() if natural else loss.parameters())
    adam = make_adam(params, lr=cfg.lr, eps=cfg.adam_eps) if fast_optim else None  # fused
    optim = adam or torch.optim.Adam(params, lr=cfg.lr, eps=1e-5)
    collector = Collector(make_env(cfg.env, num_envs=8), actor, frames_per_batch=1024, total_frames=-1)
    batch = next(iter(collector))
    collector.shutdown()

    def before(batch):  # the recipe's update before: whole-batch indexing per minibatch, default Adam and clip
        with torch.no_grad():
            loss.value_estimator(batch)
        flat = batch.reshape(-1)
        if natural:
            loss.step(flat)
        forward = loss.critic_loss if (natural and critic_only) else loss
        for _ in range(cfg.epochs):
            perm = torch.randperm(flat.numel())
            for i in range(0, flat.numel() - cfg.minibatch_size + 1, cfg.minibatch_size):
                out = forward(flat[perm[i : i + cfg.minibatch_size]])
                optim.zero_grad(set_to_none=True)
                sum(v for k, v in out.items() if k.startswith("loss_")).backward()
                if cfg.max_grad_norm > 0:
                    torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm, foreach=fast_optim or None)
                optim.step()

    if parts is not None:
        parts.update(loss=loss, batch=batch)
    if fused:
        from rlblocks.losses.fused_ppo_update import FusedPPOUpdate

        update = FusedPPOUpdate(loss, optim, epochs=cfg.epochs, minibatch_size=cfg.minibatch_size,
                                max_grad_norm=cfg.max_grad_norm)
        return lambda: update(batch.clone())
    if lean_minibatches:
        update = OnPolicyUpdate(loss, optim, epochs=cfg.epochs, minibatch_size=cfg.minibatch_size,
                                max_grad_norm=cfg.max_grad_norm)
        return lambda: update(batch.clone())
    return lambda: before(batch.clone())


def sb3_update(algo: str):
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("Pendulum-v1", n_envs=1, seed=0)
    if algo == "ppo":
        model = PPO("MlpPolicy", venv, n_steps=1024, batch_size=64, n_epochs=10, gamma=0.9, learning_rate=1e-3,
                    device="cpu", seed=0)
    else:
        from sb3_contrib import TRPO

        model = TRPO("MlpPolicy", venv, n_steps=1024, gamma=0.9, learning_rate=1e-3, device="cpu", seed=0)
    model.learn(1024)  # fills the rollout buffer; train() then reruns the same update on it
    return model.train


def sb3_collection(n_envs: int, batches: int = 3) -> float:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    model = PPO("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0), n_steps=1024 // n_envs,
                device="cpu", seed=0)
    model.train = lambda: None  # collection only
    model.learn(1024)
    t = time.process_time()
    model.learn(batches * 1024, reset_num_timesteps=False)
    return (time.process_time() - t) / (batches * 1024) * 1e6


def median_rotating(fns: dict, repeats: int) -> dict:
    times = {k: [] for k in fns}
    keys = list(fns)
    for r in range(repeats):
        for k in keys[r % len(keys):] + keys[: r % len(keys)]:
            t = time.process_time()
            fns[k]()
            times[k].append(time.process_time() - t)
    return {k: statistics.median(v) for k, v in times.items()}


def gymnasium_steps(frames: int = 1024, n: int = 8) -> float:
    """CPU seconds of ``frames`` raw Gymnasium Pendulum-v1 steps over ``n`` copies (the floor of collection)."""
    import gymnasium as gym
    import numpy as np

    envs = [gym.make("Pendulum-v1", disable_env_checker=True) for _ in range(n)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    action = np.zeros(1, dtype=np.float32)
    t = time.process_time()
    for _ in range(frames // n):
        for env in envs:
            env.step(action)
    return time.process_time() - t


def breakdown(repeats: int) -> list[str]:
    """Where one 1024-frame PPO / TRPO batch's CPU time goes: Gymnasium's own steps, the collection, GAE, the
    minibatch steps (plain: OnPolicyUpdate; fused: FusedPPOUpdate), and stable-baselines3's update beside."""
    from rlblocks.collectors.vector_gym_env import VectorGymEnv

    rows = {}
    for algo in ("ppo", "trpo"):
        parts: dict = {}
        plain = update_variant(algo, "normal", False, True, True, True, False, parts)
        fused = update_variant(algo, "normal", False, True, True, True, True)
        loss, batch = parts["loss"], parts["batch"]

        def gae(loss=loss, batch=batch):
            with torch.no_grad():
                loss.value_estimator(batch.clone())

        fns = {f"{algo} GAE": gae, f"{algo} update, plain": plain, f"{algo} update, fused": fused,
               f"{algo} SB3 update": sb3_update(algo)}
        rows.update(median_rotating(fns, repeats))
    seconds = {"gymnasium": gymnasium_steps,  # each returns the CPU seconds of one batch's part (no set-up)
               "collection": lambda: time_collection(lambda: VectorGymEnv("Pendulum-v1", 8), "sampler") * 1024e-6,
               "sb3 collection": lambda: sb3_collection(8) * 1024e-6}
    for key, fn in seconds.items():
        rows[key] = statistics.median(fn() for _ in range(max(1, repeats // 2)))
    ms = {k: v * 1e3 for k, v in rows.items()}
    lines = ["| per 1024-frame batch (Pendulum-v1, 8 envs), CPU ms | PPO plain | PPO fused | TRPO plain | TRPO fused |",
             "|---|---|---|---|---|",
             f"| Gymnasium's own 1024 steps (the floor of collection) | {ms['gymnasium']:.0f} | | | |",
             f"| collection (Collector, VectorGymEnv x 8, GaussianSampler; gymnasium included) | {ms['collection']:.0f}"
             " | = | = | = |"]
    for part in ("GAE", "steps"):
        cells = []
        for algo in ("ppo", "trpo"):
            for kind in ("plain", "fused"):
                total = ms[f"{algo} update, {kind}"]
                cells.append(f"{ms[f'{algo} GAE']:.1f}" if part == "GAE" else f"{total - ms[f'{algo} GAE']:.0f}")
        label = "GAE (TorchRL's, once per batch)" if part == "GAE" else (
            "minibatch steps (+ TRPO's actor step), update minus GAE")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    totals = [ms["collection"] + ms[f"{a} update, {k}"] for a in ("ppo", "trpo") for k in ("plain", "fused")]
    lines.append("| collection + update | " + " | ".join(f"{t:.0f}" for t in totals) + " |")
    sb3 = ms["sb3 collection"]
    lines.append(f"| SB3 collection (DummyVecEnv x 8) | {sb3:.0f} | = | = | = |")
    lines.append(f"| SB3 / sb3-contrib update | {ms['ppo SB3 update']:.0f} | = | {ms['trpo SB3 update']:.0f} | = |")
    lines.append(f"| SB3 / sb3-contrib collection + update | {sb3 + ms['ppo SB3 update']:.0f} | = | "
                 f"{sb3 + ms['trpo SB3 update']:.0f} | = |")
    return lines


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--breakdown-only", action="store_true",
                        help="only the per-part table of one batch (collection, GAE, minibatch steps)")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    if args.breakdown_only:
        lines = [f"Load average before: {os.getloadavg()[0]:.1f}", "", *breakdown(args.repeats), "",
                 f"Load average after: {os.getloadavg()[0]:.1f}"]
        print("\n".join(lines))
        return "\n".join(lines)
    lines = [f"Load average before: {os.getloadavg()[0]:.1f}", "", "| collection variant | CPU us / frame |",
             "|---|---|"]
    coll = {name: (lambda m=make, p=pol: time_collection(m, p)) for name, make, pol in collection_variants()}
    coll["stable-baselines3 PPO, 1 env"] = lambda: sb3_collection(1)
    coll["stable-baselines3 PPO, 8 envs (DummyVecEnv)"] = lambda: sb3_collection(8)
    coll["stable-baselines3 PPO, 16 envs (DummyVecEnv)"] = lambda: sb3_collection(16)
    res = {k: [] for k in coll}
    for _ in range(max(1, args.repeats // 2)):
        for k in coll:
            res[k].append(coll[k]())
    lines += [f"| {k} | {statistics.median(v):.0f} |" for k, v in res.items()]
    lines += ["", "| update variant (one 1024-frame batch) | CPU ms | vs SB3 |", "|---|---|---|"]
    for algo in ("ppo", "trpo"):
        steps = [
            ("before: TanhNormal, functional params, Adam for-loop, whole-batch indexing", "tanh-normal", True,
             False, False, False),
            ("+ Normal with state-independent std (SB3's policy)", "normal", True, False, False, False),
            ("+ functional=False (no parameter swapping per call)", "normal", False, False, False, False),
            ("+ fused Adam, foreach gradient clipping", "normal", False, True, False, False),
        ]
        if algo == "trpo":
            steps.append(("+ critic_loss (no actor pass per critic minibatch)", "normal", False, True, False, True))
        steps.append(("+ select keys, one gather per epoch (epoch_minibatches) = --update plain", "normal", False,
                      True, True, True))
        steps.append(("+ FusedPPOUpdate: plain tensors, hand-written gradients, one flat gradient buffer, the fused "
                      "Adam kernel called directly = --update fused (now)", "normal", False, True, True, True, True))
        fns = {name: update_variant(algo, *switches) for name, *switches in steps}
        fns["SB3"] = sb3_update(algo)
        med = median_rotating(fns, args.repeats)
        for name, _ in fns.items():
            lines.append(f"| {algo.upper()} {name} | {med[name] * 1e3:.0f} | {med[name] / med['SB3']:.2f} |")
    lines += ["", f"Load average after: {os.getloadavg()[0]:.1f}"]
    text = "\n".join(lines)
    print(text)
    return text


if __name__ == "__main__":
    main()
