"""The peer for issue 16 section 1: `imitation`'s AIRL and GAIL on the PointMaze demonstrations of
``maxent-irl-pointmaze``.

Task (the recipe's): ``PointMaze_UMaze-v3`` on the recipe's U-maze map (start cell 1,1, goal cell 3,3),
``continuing_task=True``, ``reset_target=False``, ``--max-steps`` steps per episode, observation
``concat(observation, desired_goal)`` (float32, 6 dims: the recipe's ``flat_pointmaze``), success = within 0.45 of
the goal at the last step, deterministic actions.

Per seed: (1) the recipe's own recording code (``record_expert``, ``--record-episodes`` episodes, noise
``--noise``) writes the seed's demonstrations as LeRobot v3 (the ones ``maxent-irl-pointmaze --seed S`` records),
read back with ``load_lerobot`` and exported by :func:`export_demos` to an .npz of per-frame ``obs``, ``acts``,
``next_obs``, ``dones`` and ``episode``; (2) a separate venv (``--venv``, created on first use: `imitation` pins
gymnasium 0.29, so gymnasium-robotics 1.2.4 and mujoco < 3 there, see ``PEER_PINS``); (3) in that venv, in a
subprocess (``PEER_SIDE``), `imitation`'s AIRL (``BasicShapedRewardNet``) and GAIL (``BasicRewardNet``), each with
an SB3 PPO generator set like the recipe's PPO (16 episodes of 150 steps per rollout, 5 epochs of 600-minibatches,
Adam 1e-3, gamma 0.99, GAE 0.95, entropy 1e-3, two tanh layers of 64, initial log-std -0.5), for ``--total-frames``
env frames each (default: the recipe's IRL budget, iterations x policy-steps x episodes-per-batch x max-steps of its
``Config``); the demos enter as exact transitions (each episode's last frame dropped: LeRobot stores no successor
for it); (4) reward transfer: a fresh SB3 PPO on AIRL's learned reward alone (``reward_test`` through
``RewardVecEnvWrapper``; the env's reward unused) for ``--transfer-frames`` (default: the recipe's transfer budget),
with ``--transfer-scale-rewards`` through ``VecNormalize(norm_obs=False, norm_reward=True)`` (the recipe's
``--scale-rewards``);
(5) deterministic success over ``--eval-episodes`` episodes: the generator and transfer policies in the peer's env
and, their weights exported, in OURS (the recipe's ``evaluate``, on the seeds the recipe evaluates its policies
and the expert on), and the expert in ours. Also a physics check: the demos' transitions replayed in the peer's
env (state set, action applied), the largest difference of the next (x, y, vx, vy) from the recorded one.

    python bench/irl_peer_pointmaze.py --seeds 0-2 [--total-frames N] [--work-dir DIR] [--venv DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from rlblocks.recipes.figures import save_figure
from rlblocks.recipes.maxent_irl_pointmaze import SUCCESS_RADIUS, Config, maze_map

PEER_PINS = ["imitation==1.0.1", "gymnasium-robotics==1.2.4", "numpy<2"]  # 1.2.4 is the last for gymnasium 0.29
PEER_PACKAGES = ["imitation", "stable-baselines3", "gymnasium", "gymnasium-robotics", "mujoco", "torch", "numpy"]
DEMO_KEYS = ("obs", "acts", "next_obs", "dones", "episode")

PEER_SIDE = r'''
import json, sys, time
from pathlib import Path

import numpy as np
import gymnasium as gym
import gymnasium_robotics  # noqa: F401  (registers PointMaze)
import torch as th
from imitation.algorithms.adversarial.airl import AIRL
from imitation.algorithms.adversarial.gail import GAIL
from imitation.data import types
from imitation.rewards.reward_nets import BasicRewardNet, BasicShapedRewardNet
from imitation.rewards.reward_wrapper import RewardVecEnvWrapper
from imitation.util import logger as imit_logger
from imitation.util.networks import RunningNorm
from imitation.util.util import make_vec_env
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecNormalize

cfg = json.loads(Path(sys.argv[1]).read_text())
out = Path(cfg["out"])
th.set_num_threads(1)
FLAT = "rlblocks/PointMazeFlatPeer-v3"


class FlatGoal(gym.ObservationWrapper):
    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (6,), np.float32)

    def observation(self, obs):
        return np.concatenate([obs["observation"], obs["desired_goal"]]).astype(np.float32)


def flat(**kw):
    return FlatGoal(gym.make("PointMaze_UMaze-v3", **kw))


gym.register(FLAT, entry_point=flat, max_episode_steps=cfg["max_steps"])
env_kw = dict(maze_map=cfg["maze_map"], continuing_task=True, reset_target=False, max_episode_steps=cfg["max_steps"])

d = np.load(cfg["demos"])
obs, acts, nxt, dones, ep = (d[k] for k in ("obs", "acts", "next_obs", "dones", "episode"))
last = np.r_[ep[1:] != ep[:-1], True]  # each episode's last frame: LeRobot keeps no successor for it
assert np.array_equal(nxt[:-1][~last[:-1]], obs[1:][~last[:-1]]), "next_obs must be the following frame"
keep = ~last
demos = types.Transitions(obs=obs[keep], acts=acts[keep], next_obs=nxt[keep], dones=dones[keep],
                          infos=np.array([{}] * int(keep.sum())))
result = {"demo_transitions": int(keep.sum()), "demo_episodes": int(len(np.unique(ep)))}

# physics check: set each demo state in the peer's env, apply the recorded action, compare the next (x, y, vx, vy)
try:
    e = gym.make("PointMaze_UMaze-v3", **env_kw)
    e.reset(seed=0)
    point = e.unwrapped.point_env
    diffs = []
    for i in np.flatnonzero(keep):
        point.set_state(obs[i, :2].astype(np.float64), obs[i, 2:4].astype(np.float64))
        o, *_ = e.step(acts[i])
        diffs.append(np.abs(o["observation"] - nxt[i, :4]).max())
    result["physics_max_abs_diff"] = float(np.max(diffs))
    e.close()
except Exception as exc:  # report, do not stop the run
    result["physics_check_error"] = repr(exc)


def venv_for(seed):
    kw = {k: v for k, v in env_kw.items() if k != "max_episode_steps"}  # make_vec_env passes its own
    return make_vec_env(FLAT, rng=np.random.default_rng(seed), n_envs=cfg["envs"], env_make_kwargs=kw,
                        max_episode_steps=cfg["max_steps"])


def ppo(env, seed):
    return PPO("MlpPolicy", env, n_steps=cfg["max_steps"], batch_size=cfg["minibatch"], n_epochs=cfg["epochs"],
               learning_rate=cfg["lr"], gamma=cfg["gamma"], gae_lambda=0.95, ent_coef=cfg["ent_coef"],
               max_grad_norm=0.5, seed=seed, device="cpu",
               policy_kwargs=dict(net_arch=[cfg["hidden"]] * 2, log_std_init=-0.5, activation_fn=th.nn.Tanh))


def evaluate(policy, seed):
    e = gym.make(FLAT, **env_kw)
    succ = []
    for k in range(cfg["eval_episodes"]):
        o, _ = e.reset(seed=seed + k)
        for _ in range(cfg["max_steps"]):
            a, _ = policy.predict(o, deterministic=True)
            o, _, term, trunc, _ = e.step(a)
            if term or trunc:
                break
        succ.append(bool(np.linalg.norm(o[:2] - o[4:6]) <= cfg["radius"]))
    e.close()
    return float(np.mean(succ))


def weights(model):
    """The deterministic actor: policy_net's Linear layers, then action_net (actions clipped to [-1, 1])."""
    layers = [m for m in model.policy.mlp_extractor.policy_net if isinstance(m, th.nn.Linear)]
    layers.append(model.policy.action_net)
    out = {f"{k}{i}": getattr(m, k).detach().numpy() for i, m in enumerate(layers) for k in ("weight", "bias")}
    out["probe_act"] = model.predict(obs[:64], deterministic=True)[0]  # what the exported actor must reproduce
    return out


seed = cfg["seed"]
arrays = {}
for algo in cfg["algos"]:
    th.manual_seed(seed)
    env = venv_for(seed)
    gen = ppo(env, seed)
    if algo == "airl":
        net = BasicShapedRewardNet(env.observation_space, env.action_space, normalize_input_layer=RunningNorm)
        trainer = AIRL(demonstrations=demos, demo_batch_size=cfg["demo_batch"], n_disc_updates_per_round=16,
                       venv=env, gen_algo=gen, reward_net=net, log_dir=str(out / "log_airl"),
                       custom_logger=imit_logger.configure(str(out / "log_airl"), ["csv"]))
    else:
        net = BasicRewardNet(env.observation_space, env.action_space, normalize_input_layer=RunningNorm)
        trainer = GAIL(demonstrations=demos, demo_batch_size=cfg["demo_batch"], n_disc_updates_per_round=8,
                       venv=env, gen_algo=gen, reward_net=net, log_dir=str(out / "log_gail"),
                       custom_logger=imit_logger.configure(str(out / "log_gail"), ["csv"]))
    t = time.perf_counter()
    trainer.train(cfg["total_frames"])
    result[f"{algo}_seconds"] = time.perf_counter() - t
    result[f"{algo}_frames"] = int(gen.num_timesteps)
    result[f"{algo}_success_peer_env"] = evaluate(gen, cfg["eval_seed"])
    arrays.update({f"{algo}_{k}": v for k, v in weights(gen).items()})
    if algo == "airl" and cfg["transfer_frames"]:
        th.manual_seed(seed + 2)
        reward = trainer.reward_test
        reward.eval()
        wrapped = RewardVecEnvWrapper(venv_for(seed + 2), reward_fn=reward.predict_processed)
        if cfg["transfer_scale_rewards"]:  # rewards / running std of their discounted returns (clipped to +-10)
            wrapped = VecNormalize(wrapped, norm_obs=False, norm_reward=True, gamma=cfg["gamma"])
        fresh = ppo(wrapped, seed + 2)
        t = time.perf_counter()
        fresh.learn(cfg["transfer_frames"])
        result["transfer_seconds"] = time.perf_counter() - t
        result["transfer_frames"] = int(fresh.num_timesteps)
        result["transfer_reward_net"] = type(reward).__name__
        result["transfer_scale_rewards"] = bool(cfg["transfer_scale_rewards"])
        result["transfer_success_peer_env"] = evaluate(fresh, cfg["eval_seed"])
        arrays.update({f"transfer_{k}": v for k, v in weights(fresh).items()})
    print(json.dumps({k: v for k, v in result.items()
                      if k.startswith(algo) or (algo == "airl" and k.startswith("transfer"))}), flush=True)
np.savez(out / "policies.npz", **arrays)
(out / "peer.json").write_text(json.dumps(result, indent=1))
'''


def export_demos(root: str | os.PathLike, path: str | os.PathLike) -> dict:
    """Read the LeRobot dataset at ``root`` with ``load_lerobot`` and write its frames to the .npz ``path``
    (``obs`` [N, 6], ``acts`` [N, 2], ``next_obs`` [N, 6], ``dones`` [N] bool, ``episode`` [N]; frame order kept;
    through a temporary name). Returns the counts. Refuses an existing ``path``."""
    from rlblocks.imitation import GOAL_ENV_KEY_MAP, load_lerobot

    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists: remove it or export to another path")
    buf = load_lerobot(root, key_map=GOAL_ENV_KEY_MAP, progress=False)
    td = buf.storage[: len(buf)]
    arrays = {"obs": td["observation"], "acts": td["action"], "next_obs": td["next", "observation"],
              "dones": td["next", "done"].reshape(-1), "episode": td["episode"].reshape(-1)}
    arrays = {k: v.numpy() for k, v in arrays.items()}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return {"frames": len(td), "episodes": len(np.unique(arrays["episode"]))}


def load_demos(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The arrays :func:`export_demos` wrote (all of ``DEMO_KEYS``; a missing one is an error naming it)."""
    with np.load(path) as d:
        missing = [k for k in DEMO_KEYS if k not in d]
        if missing:
            raise KeyError(f"{path} lacks {missing}: export it with export_demos")
        return {k: d[k] for k in DEMO_KEYS}


def recipe_config(seed: int, args) -> Config:
    return Config(seed=seed, record_episodes=args.record_episodes, noise=args.noise, max_steps=args.max_steps,
                  eval_episodes=args.eval_episodes)


def record_demos_for(cfg: Config, folder: Path) -> Path:
    """The seed's demonstrations (the recipe's ``record_expert``) in ``folder/demos``, recorded once: a folder
    recorded with other settings is refused."""
    from rlblocks.recipes.maxent_irl_pointmaze import record_expert

    root, stamp = folder / "demos", folder / "demos.settings.json"
    settings = {"start": cfg.start, "goal": cfg.goal, "max_steps": cfg.max_steps, "noise": cfg.noise,
                "seed": cfg.seed, "episodes": cfg.record_episodes}
    if root.exists():
        if not stamp.exists() or json.loads(stamp.read_text()) != settings:
            raise SystemExit(f"{root} holds demonstrations recorded with other settings than {settings}: "
                             "pass another --work-dir or remove that folder")
        return root
    folder.mkdir(parents=True, exist_ok=True)
    record_expert(cfg, root)
    stamp.write_text(json.dumps(settings))
    return root


def ensure_venv(path: Path) -> Path:
    """The peer venv's python, after ``pip install`` of ``PEER_PINS`` (and the local CPU torch wheel) on first use."""
    import glob

    py = path / "bin" / "python"
    if py.exists() and subprocess.run([py, "-c", "import imitation, gymnasium_robotics"],
                                      capture_output=True).returncode == 0:
        return py
    subprocess.run([sys.executable, "-m", "venv", str(path)], check=True)
    cpu_torch = sorted(glob.glob("/opt/wheels/torch-*+cpu-*.whl"))  # a local CPU wheel avoids a 5 GB CUDA build
    cmd = [str(py), "-m", "pip", "install", "-q", *cpu_torch[-1:], *PEER_PINS]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"`{' '.join(cmd)}` failed:\n{done.stderr[-2000:]}")
    return py


def peer_versions(py: Path) -> dict:
    code = ("import importlib.metadata as m, json, sys; print(json.dumps({p: m.version(p) for p in sys.argv[1:]}))")
    return json.loads(subprocess.run([str(py), "-c", code, *PEER_PACKAGES], capture_output=True, text=True,
                                     check=True).stdout)


def actor_from(arrays: dict, prefix: str):
    """The peer's deterministic SB3 actor (tanh MLP, mean action clipped to [-1, 1]) as a TensorDictModule."""
    from tensordict.nn import TensorDictModule

    n = sum(1 for k in arrays if k.startswith(f"{prefix}_weight"))
    layers = []
    for i in range(n):
        lin = torch.nn.Linear(*arrays[f"{prefix}_weight{i}"].shape[::-1])
        lin.weight.data.copy_(torch.from_numpy(arrays[f"{prefix}_weight{i}"]))
        lin.bias.data.copy_(torch.from_numpy(arrays[f"{prefix}_bias{i}"]))
        layers += [lin, torch.nn.Tanh()] if i < n - 1 else [lin]

    class Clipped(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = torch.nn.Sequential(*layers)

        def forward(self, obs):
            return self.net(obs).clamp(-1.0, 1.0)

    return TensorDictModule(Clipped(), in_keys=["observation"], out_keys=["action"])


def run_seed(seed: int, args, py: Path) -> dict:
    from rlblocks.imitation import pointmaze_expert
    from rlblocks.recipes.maxent_irl_pointmaze import evaluate, make_env

    cfg = recipe_config(seed, args)
    folder = Path(args.work_dir) / f"seed{seed}"
    start = time.perf_counter()
    root = record_demos_for(cfg, folder)
    npz = folder / "demos.npz"
    if npz.exists():
        npz.unlink()  # this driver's own export of the folder above, redone from it each run
    counts = export_demos(root, npz)
    demos = load_demos(npz)
    ends = np.r_[demos["episode"][1:] != demos["episode"][:-1], True]
    demo_success = float((np.linalg.norm(demos["next_obs"][ends, :2] - demos["next_obs"][ends, 4:6], axis=-1)
                          <= SUCCESS_RADIUS).mean())
    run_dir = folder / f"peer-{args.total_frames}"
    run_dir.mkdir(parents=True, exist_ok=True)
    side = run_dir / "peer_side.py"
    side.write_text(PEER_SIDE)
    peer_cfg = {"out": str(run_dir), "demos": str(npz), "seed": seed, "max_steps": cfg.max_steps,
                "maze_map": maze_map(cfg.start, cfg.goal), "envs": cfg.episodes_per_batch,
                "minibatch": cfg.minibatch_size, "epochs": cfg.epochs, "lr": cfg.lr, "gamma": cfg.gamma,
                "ent_coef": cfg.entropy_coeff, "hidden": cfg.hidden, "demo_batch": args.demo_batch,
                "total_frames": args.total_frames, "transfer_frames": args.transfer_frames,
                "transfer_scale_rewards": args.transfer_scale_rewards,
                "eval_episodes": cfg.eval_episodes, "eval_seed": cfg.seed + 1, "radius": SUCCESS_RADIUS,
                "algos": args.algos}
    (run_dir / "config.json").write_text(json.dumps(peer_cfg, indent=1))
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    with open(run_dir / "peer.log", "w") as log:
        done = subprocess.run([str(py), str(side), str(run_dir / "config.json")], stdout=log, stderr=subprocess.STDOUT,
                              env=env, cwd=run_dir)
    if done.returncode != 0:
        tail = (run_dir / "peer.log").read_text()[-3000:]
        raise RuntimeError(f"the peer side failed for seed {seed} (exit {done.returncode}); "
                           f"log {run_dir / 'peer.log'}:\n{tail}")
    peer = json.loads((run_dir / "peer.json").read_text())
    with np.load(run_dir / "policies.npz") as d:
        arrays = dict(d)
    row = {"seed": seed, **counts, "demo_success": demo_success, **peer}
    eval_env = make_env(cfg, cfg.seed + 1)
    expert = pointmaze_expert(eval_env)
    eval_env.close()
    row["expert_success"] = evaluate(cfg, expert, cfg.seed + 1)["success_rate"]
    for name in [*args.algos, *(["transfer"] if "airl" in args.algos and args.transfer_frames else [])]:
        actor = actor_from(arrays, name)
        with torch.no_grad():  # the exported actor against SB3's own predict() on the first demo frames
            act = actor.module(torch.from_numpy(demos["obs"][:64])).numpy()
        row[f"{name}_export_max_action_diff"] = float(np.abs(act - arrays[f"{name}_probe_act"]).max())
        row[f"{name}_success"] = evaluate(cfg, actor, cfg.seed + 1)["success_rate"]
    row["seconds"] = time.perf_counter() - start
    return row


def table(rows: list[dict]) -> str:
    head = ["seed", "expert", "AIRL gen", "GAIL gen", "AIRL reward transfer", "(peer env: AIRL / GAIL / transfer)",
            "frames AIRL / GAIL / transfer", "physics diff", "wall s (AIRL / GAIL / transfer / all)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def pct(r, k):
        return f"{r[k]:.0%}" if k in r else "-"

    def num(r, k, f="{:.0f}"):
        return f.format(r[k]) if k in r else "-"

    for r in rows:
        lines.append("| " + " | ".join([
            str(r["seed"]), pct(r, "expert_success"), pct(r, "airl_success"), pct(r, "gail_success"),
            pct(r, "transfer_success"),
            " / ".join(pct(r, f"{k}_success_peer_env") for k in ("airl", "gail", "transfer")),
            " / ".join(num(r, f"{k}_frames") for k in ("airl", "gail", "transfer")),
            num(r, "physics_max_abs_diff", "{:.1e}"),
            " / ".join(num(r, f"{k}_seconds") for k in ("airl", "gail", "transfer")) + f" / {r['seconds']:.0f}",
        ]) + " |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [("expert", "expert", "grey"), ("airl", "AIRL generator", "tab:blue"),
             ("gail", "GAIL generator", "tab:orange"), ("transfer", "fresh PPO on AIRL reward", "tab:green")]
    fig, ax = plt.subplots(figsize=(2 + 1.6 * len(rows), 4))
    w = 0.8 / len(names)
    for k, (key, label, color) in enumerate(names):
        xs = [i + (k - 1.5) * w for i in range(len(rows))]
        ax.bar(xs, [r.get(f"{key}_success", np.nan) for r in rows], w, label=label, color=color)
    ax.set_xticks(range(len(rows)), [f"seed {r['seed']}" for r in rows])
    ax.set_ylim(0, 1.25)
    ax.set_ylabel(f"success ({rows[0].get('eval_episodes', '')} deterministic episodes)".replace(" ( ", " ("))
    frames = rows[0].get("airl_frames", 0)
    ax.set_title(f"imitation's AIRL / GAIL on PointMaze U-maze, {frames} frames each (our env, our seeds)")
    ax.legend(fontsize=8, loc="upper center", ncol=len(names))
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def main(argv=None):
    d = Config()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0", help="seeds, e.g. 0-2 or 0,3,5 (run one at a time)")
    p.add_argument("--total-frames", type=int,
                   default=d.iterations * d.policy_steps * d.episodes_per_batch * d.max_steps,
                   help="env frames for AIRL and for GAIL each (default: the recipe's IRL budget)")
    p.add_argument("--transfer-frames", type=int, default=d.transfer_batches * d.episodes_per_batch * d.max_steps,
                   help="frames of the fresh PPO on AIRL's reward (default: the recipe's transfer budget; 0: skip)")
    p.add_argument("--transfer-scale-rewards", action="store_true",
                   help="fresh PPO's rewards through SB3's VecNormalize(norm_obs=False, norm_reward=True, gamma): "
                        "divided by the running std of their discounted returns, as the recipe's --scale-rewards")
    p.add_argument("--algos", default="airl,gail", help="comma-separated: airl, gail")
    p.add_argument("--record-episodes", type=int, default=d.record_episodes)
    p.add_argument("--noise", type=float, default=d.noise)
    p.add_argument("--max-steps", type=int, default=d.max_steps)
    p.add_argument("--eval-episodes", type=int, default=max(20, d.eval_episodes))
    p.add_argument("--demo-batch", type=int, default=1024, help="demo transitions per discriminator batch")
    p.add_argument("--work-dir", default=str(Path(tempfile.gettempdir()) / "irl-peer-pointmaze"))
    p.add_argument("--venv", default=str(Path(tempfile.gettempdir()) / "rlblocks-irl-peer-venv"))
    p.add_argument("--out", default=None, help="JSON of all rows (and the table beside it as .md)")
    p.add_argument("--png", default=None, help="bar chart of the success rates (default: WORK_DIR/irl_peer.png)")
    args = p.parse_args(argv)
    args.algos = [a for a in args.algos.split(",") if a]
    if not args.algos or set(args.algos) - {"airl", "gail"}:
        raise SystemExit(f"--algos takes airl and/or gail, got {args.algos}")
    if args.eval_episodes < 1 or args.total_frames < d.episodes_per_batch * args.max_steps:
        raise SystemExit(f"--eval-episodes >= 1 and --total-frames >= one rollout ({d.episodes_per_batch} x "
                         f"{args.max_steps}) are needed")
    torch.set_num_threads(1)
    print(f"budget: {args.total_frames} frames for AIRL and GAIL each (recipe's Config: {d.iterations} iterations x "
          f"{d.policy_steps} policy steps x {d.episodes_per_batch} episodes x {d.max_steps} steps), transfer "
          f"{args.transfer_frames}", flush=True)
    py = ensure_venv(Path(args.venv))
    versions = peer_versions(py)
    print(f"peer venv {args.venv}: {versions}", flush=True)
    load, start, rows = os.getloadavg()[0], time.perf_counter(), []
    from _results import seeds_of

    for seed in seeds_of(args.seeds, "--seeds"):
        rows.append({**run_seed(seed, args, py), "eval_episodes": args.eval_episodes})
        print(table(rows[-1:]), flush=True)
        if args.out:  # after each seed, so a cut run keeps what finished
            out = Path(args.out)
            tmp = out.with_name(out.name + ".tmp")
            tmp.write_text(json.dumps({"args": {k: v for k, v in vars(args).items()}, "versions": versions,
                                       "config": dataclasses.asdict(d), "rows": rows}, indent=1))
            os.replace(tmp, out)
    png = plot(rows, Path(args.png) if args.png else Path(args.work_dir) / "irl_peer.png")
    text = (f"load average (1 min) before / after: {load:.1f} / {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; "
            f"wall {time.perf_counter() - start:.0f} s; peer {versions}\n\n" + table(rows) + f"\n- plot: {png}\n")
    print(text)
    if args.out:
        Path(args.out).with_suffix(".md").write_text(text)
    return rows


if __name__ == "__main__":
    main()
