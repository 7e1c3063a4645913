"""Tabular MaxEnt IRL benchmark (issue 4, section 5) on a 4x7 cliff world, and a comparison with `imitation`.

The world: ``CLIFF`` below (start bottom-left, goal bottom-right, five pits between them along the bottom edge),
slip 0.1. The expert is soft-optimal for the true reward at temperature ``--tau-expert``; the learner runs
:func:`rlblocks.imitation.maxent_irl` with one-hot features at temperature 1 (the expert's temperature is absorbed
into the learned reward's scale). Figures, all computed by rlblocks from each learned policy:

  demos' ratio   the demonstrations' own mean return / J(expert): what matching them exactly would earn
  return ratio   J(learner) / J(expert) under the TRUE reward (soft policy of the learned reward; "hard": the
                 greedy optimal policy of the learned reward, discounted setting only)
  occ. gap       max_{s,a} |rho_E - rho_learner|: normalised discounted occupancy, or expected counts / H
  wall s         the IRL fit alone (median of --repeats), one CPU thread

A. Discounted (gamma 0.9; goal +1 / pit -1 on entering, episodes end there), reward r(s,a): rlblocks only, since
   `imitation`'s MCE IRL is finite-horizon with state-only rewards. Demos: the exact expert occupancy, and
   ``--demos`` episodes sampled through TorchRL (TabularMDPEnv.rollout).
B. Finite horizon ``--horizon`` (gamma 1), state reward r(s) = +1 in the goal, -1 in a pit, per step, no episode
   end (goal and pits absorb): the setting `imitation.algorithms.mce_irl.MCEIRL` solves. Same MDP (exported as
   numpy arrays to a temporary .npz), same expert (its ``mce_partition_fh`` reproduces ours: checked), same demos
   (exact occupancy; ``--demos`` sampled trajectories), same Adam lr and stopping tolerance on the L-inf state
   occupancy gap; `imitation` also at its default lr. `imitation` pins gymnasium ~= 0.29, so it runs in its own
   venv (``--venv``, created on first use with ``pip install imitation`` and a CPU torch when one is given).

C. ``--pointmaze SEEDS`` (e.g. ``0-9``): continuous MaxEnt IRL from scratch on PointMaze U-maze instead, the recipe
   ``maxent-irl-pointmaze`` once per seed (``--jobs`` at a time, each in its own process and out-dir under
   ``--pointmaze-dir``; further recipe flags after ``--``), then a table of what each seed shows: where the learned
   reward peaks against the goal cell, the fresh PPO trained on the learned reward alone against the expert, the
   feature gap first / last against its noise floor, the env frames the IRL loop and the transfer each used (their
   total is the budget a peer gets); and a PNG of all seeds.

Usage: ``python bench/maxent_irl.py [--demos 1000] [--horizon 20] [--repeats 3] [--venv DIR] [--no-imitation]
[--out FILE]``, or ``python bench/maxent_irl.py --pointmaze 0-9 [--jobs 2] [--pointmaze-dir DIR] [--out FILE]
[-- RECIPE FLAGS]``.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule

from rlblocks.envs import TabularMDPEnv, gridworld
from rlblocks.imitation.maxent_irl import empirical_visitation, maxent_irl
from rlblocks.planning import TabularMDP, occupancy, policy_evaluation, value_iteration
from rlblocks.planning.soft import soft_value_iteration

CLIFF = [".......", ".......", ".......", "SXXXXXG"]
F64 = torch.float64
IMITATION_SIDE = r'''
import json, sys, time
import numpy as np
from imitation.algorithms import mce_irl
from imitation.data import types
from imitation.rewards import reward_nets
from seals import base_envs

d = np.load(sys.argv[1]); cfg = json.loads(sys.argv[2])
S, H = d["P"].shape[0], int(d["horizon"])
env = base_envs.TabularModelPOMDP(transition_matrix=d["P"], observation_matrix=np.eye(S), reward_matrix=d["r"],
                                  horizon=H, initial_state_dist=d["mu"])
_, _, pi_e = mce_irl.mce_partition_fh(env, reward=d["r"] / cfg["tau_expert"])
out = {"expert_pi": pi_e}
_, om = mce_irl.mce_occupancy_measures(env, pi=pi_e)
trajs = [types.Trajectory(obs=o, acts=a, infos=None, terminal=True) for o, a in zip(d["demo_obs"], d["demo_acts"])]
for lr_name, lr in (("shared", cfg["lr"]), ("default", 1e-2)):
    for demo_name, demos in (("exact", om), ("sampled", trajs)):
        times = []
        for rep in range(cfg["repeats"]):
            net = reward_nets.BasicRewardNet(env.observation_space, env.action_space, hid_sizes=[], use_action=False,
                                             use_done=False, use_next_state=False).double()
            irl = mce_irl.MCEIRL(demos, env, net, rng=np.random.default_rng(rep), optimizer_kwargs={"lr": lr},
                                 linf_eps=cfg["tol"], grad_l2_eps=0.0, log_interval=None)
            count, step = [0], irl._train_step
            def counted(*a, **k):
                count[0] += 1
                return step(*a, **k)
            irl._train_step = counted
            t = time.perf_counter()
            irl.train(max_iter=cfg["iterations"])
            times.append(time.perf_counter() - t)
        key = f"{lr_name}_{demo_name}"
        out[key + "_pi"], out[key + "_time"], out[key + "_iters"] = irl.policy.pi, np.median(times), count[0]
np.savez(sys.argv[3], **out)
'''


def timed(fn, repeats):
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return out, statistics.median(times)


def onehot(n, a=None):
    eye = torch.eye(n if a is None else n * a, dtype=F64)
    return eye if a is None else eye.reshape(n, a, n * a)


def sample_rollouts(mdp, pi, n, seed):
    g = torch.Generator().manual_seed(seed)
    policy = TensorDictModule(lambda s: torch.multinomial(pi[s], 1, generator=g).squeeze(-1),
                              in_keys=["observation"], out_keys=["action"])
    return TabularMDPEnv(mdp, num_envs=n, seed=seed).rollout(300, policy, break_when_any_done=False,
                                                             break_when_all_done=True)


def sample_finite(mdp, pi_t, n, seed):
    """n trajectories of a time-indexed policy: states [n, H + 1], actions [n, H]."""
    g, H = torch.Generator().manual_seed(seed), pi_t.shape[0]
    s = torch.multinomial(mdp.initial, n, replacement=True, generator=g)
    states, actions = [s], []
    for t in range(H):
        a = torch.multinomial(pi_t[t][s], 1, generator=g).squeeze(-1)
        s = torch.multinomial(mdp.P[s, a], 1, generator=g).squeeze(-1)
        actions.append(a), states.append(s)
    return torch.stack(states, 1), torch.stack(actions, 1)


def setting_discounted(args):
    mdp = gridworld(CLIFF, slip=0.1, gamma=0.9, dtype=F64)
    S, A = mdp.num_states, mdp.num_actions
    expert = soft_value_iteration(mdp, temperature=args.tau_expert, method="policy")["policy"]
    d_e = occupancy(mdp, expert, episodic=True)
    J = lambda pi: (mdp.initial * policy_evaluation(mdp, pi)["value"]).sum().item()  # noqa: E731
    j_e, j_star = J(expert), J(value_iteration(mdp)["policy"])
    demos = sample_rollouts(mdp, expert, args.demos, seed=0)
    rows = []
    for name, data, kw in (("exact occupancy", d_e, {}),
                           (f"{args.demos} sampled episodes", demos, {"first_episode_only": True})):
        def fit(data=data, kw=kw):
            return maxent_irl(mdp, onehot(S, A), data, iterations=args.iterations, tol=args.tol_discounted,
                              demo_kwargs=kw or None)

        res, wall = timed(fit, args.repeats)
        r = torch.where(mdp.terminal[:, None], 0.0, res["reward"])
        hard = value_iteration(TabularMDP(mdp.P, r, 0.9, mdp.initial, terminal=mdp.terminal))["policy"]
        rho = d_e if not kw else empirical_visitation(demos, S, A, gamma=0.9, discounted=True, **kw)
        demo_ratio = (rho * mdp.R).sum().item() / (1 - 0.9) / j_e
        rows.append(["A discounted r(s,a)", name, "rlblocks", f"{demo_ratio:.4f}", f"{J(res['policy']) / j_e:.4f}",
                     f"{J(hard) / j_e:.4f}",
                     f"{(res['visitation'] - d_e).abs().max().item():.2e}", str(len(res["metrics"])), f"{wall:.2f}"])
    return rows, {"J_expert": j_e, "J_optimal": j_star}


def ensure_venv(path: Path) -> Path:
    py = path / "bin" / "python"
    if py.exists() and subprocess.run([py, "-c", "import imitation"], capture_output=True).returncode == 0:
        return py
    subprocess.run([sys.executable, "-m", "venv", str(path)], check=True)
    cpu_torch = sorted(glob.glob("/opt/wheels/torch-*+cpu-*.whl"))  # a local CPU wheel avoids a 5 GB CUDA build
    cmd = [str(py), "-m", "pip", "install", "-q", *cpu_torch[-1:], "imitation"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"`{' '.join(cmd)}` failed:\n{done.stderr[-2000:]}")
    return py


def setting_finite(args):
    H = args.horizon
    grid = gridworld(CLIFF, slip=0.1, gamma=1.0, dtype=F64)
    S, A = grid.num_states, grid.num_actions
    kind = torch.tensor([ord(grid.meta["layout"][i][j]) for i, j in grid.meta["cells"].tolist()])
    r = torch.where(kind == ord("G"), 1.0, torch.where(kind == ord("X"), -1.0, 0.0)).to(F64)
    mdp = TabularMDP(grid.P, r[:, None].expand(S, A), 1.0, grid.initial)  # no terminal: goal and pits absorb
    expert = soft_value_iteration(mdp, temperature=args.tau_expert, horizon=H)["policy"]
    n_e = occupancy(mdp, expert, horizon=H, episodic=True)
    j_e = (n_e * mdp.R).sum().item()
    obs, acts = sample_finite(mdp, expert, args.demos, seed=0)
    demos = list(zip(obs[:, :H], acts, strict=True))

    demo_ratio = {"exact occupancy": 1.0}
    demo_ratio[f"{args.demos} sampled episodes"] = (empirical_visitation(demos, S, A, horizon=H) * mdp.R).sum() / j_e

    def figures(pi, lib, name, wall, iters):
        n = occupancy(mdp, torch.as_tensor(pi, dtype=F64), episodic=True)
        return [f"B finite H={H} r(s)", name, lib, f"{float(demo_ratio[name]):.4f}",
                f"{(n * mdp.R).sum().item() / j_e:.4f}", "",
                f"{(n - n_e).abs().max().item() / H:.2e}", str(iters), f"{wall:.2f}"]

    rows, notes = [], {"J_expert_finite": j_e}
    for name, data in (("exact occupancy", n_e), (f"{args.demos} sampled episodes", demos)):
        def fit(data=data):
            return maxent_irl(mdp, onehot(S), data, horizon=H, episodic=False, iterations=args.iterations, tol=args.tol)

        res, wall = timed(fit, args.repeats)
        rows.append(figures(res["policy"], "rlblocks (Adam lr 1.0)", name, wall, len(res["metrics"])))
    if args.no_imitation:
        return rows, notes
    try:
        py = ensure_venv(Path(args.venv))
    except Exception as e:  # report why, keep the rlblocks figures
        notes["imitation"] = f"not run: {e}"
        return rows, notes
    with tempfile.TemporaryDirectory() as tmp:
        src, npz, res_path = Path(tmp, "side.py"), Path(tmp, "mdp.npz"), Path(tmp, "out.npz")
        src.write_text(IMITATION_SIDE)
        np.savez(npz, P=mdp.P.numpy(), r=r.numpy(), mu=mdp.initial.numpy(), horizon=H,
                 demo_obs=obs.numpy(), demo_acts=acts.numpy())
        cfg = {"tau_expert": args.tau_expert, "lr": 1.0, "tol": args.tol, "iterations": args.iterations,
               "repeats": args.repeats}
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        done = subprocess.run([str(py), str(src), str(npz), json.dumps(cfg), str(res_path)], capture_output=True,
                              text=True, env=env)
        if done.returncode != 0:
            notes["imitation"] = f"side script failed: {done.stderr[-1500:]}"
            return rows, notes
        out = np.load(res_path)
        notes["expert_pi_max_diff_vs_imitation"] = float(np.abs(out["expert_pi"] - expert.numpy()).max())
        version = subprocess.run([str(py), "-c", "import importlib.metadata as m; print(m.version('imitation'))"],
                                 capture_output=True, text=True).stdout.strip()
        for lr_name, label in (("shared", "Adam lr 1.0"), ("default", "Adam lr 0.01, its default")):
            for demo, name in (("exact", "exact occupancy"), ("sampled", f"{args.demos} sampled episodes")):
                key = f"{lr_name}_{demo}"
                rows.append(figures(out[key + "_pi"], f"imitation {version} MCEIRL ({label})", name,
                                    float(out[key + "_time"]), int(out[key + "_iters"])))
    return rows, notes


def pointmaze_runs(seeds: list[int], folder: Path, jobs: int, extra: list[str],
                   recipe: str = "maxent-irl-pointmaze") -> list[dict]:
    """Run the recipe once per seed (``jobs`` processes at a time); returns each run's summary.json."""
    folder.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    pending, running, done = list(seeds), {}, {}
    while pending or running:
        while pending and len(running) < jobs:
            seed = pending.pop(0)
            out = folder / f"seed{seed}"
            cmd = [sys.executable, "-m", "rlblocks.cli", "run", recipe, "--seed", str(seed), "--out-dir", str(out),
                   *extra]
            log = open(folder / f"seed{seed}.log", "w")
            running[seed] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log, out)
        time.sleep(2)
        for seed, (proc, log, out) in list(running.items()):
            if proc.poll() is None:
                continue
            log.close()
            del running[seed]
            if proc.returncode != 0:
                raise RuntimeError(f"seed {seed} failed (exit {proc.returncode}): see {folder / f'seed{seed}.log'}")
            done[seed] = json.loads((out / "summary.json").read_text())
    return [done[s] for s in seeds]


def pointmaze_table(runs: list[dict]) -> str:
    head = ["seed", "reward argmax to goal cell", "within 1 cell", "fresh PPO on learned reward",
            "transfer runs: progress to the demos' learned return (kept)", "expert",
            "transfer / expert", "IRL policy", "gap first", "gap last (mean of 5)", "noise floor",
            "frames IRL + transfer", "wall s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    def pct(r, key):
        return f"{r[key]:.0%}" if key in r else "not run"

    def restarts(r):
        runs = r.get("transfer_restarts")
        if not runs or "progress" not in runs[0]:
            return "not run" if not runs else str(len(runs))
        progress = " / ".join(f"{x['progress']:.2f}" for x in runs)
        return f"{progress} (run {r['transfer_kept']})"

    for r in runs:
        lines.append("| " + " | ".join([
            str(r["seed"]), f"{r['reward_peak_to_goal']:.2f}", "yes" if r["reward_peak_to_goal"] <= 1.0 else "no",
            pct(r, "transfer_success_rate"), restarts(r), pct(r, "expert_success_rate"),
            f"{r['transfer_vs_expert']:.2f}" if "transfer_vs_expert" in r else "not run", pct(r, "irl_success_rate"),
            f"{r['feature_gap_first']:.1f}", f"{r['feature_gap_last']:.1f}",
            f"{r['feature_gap_noise']:.1f}", f"{r['frames']:,} + {r.get('transfer_frames', 0):,}",
            f"{r['seconds']:.0f}"]) + " |")
    peaks = sum(r["reward_peak_to_goal"] <= 1.0 for r in runs)
    ratios = [r["transfer_vs_expert"] for r in runs if "transfer_vs_expert" in r]
    transfers = sum(x >= 0.9 for x in ratios)
    falls = sum(r["feature_gap_last"] < r["feature_gap_first"] for r in runs)
    lines += ["", f"- reward peak within one cell of the goal: {peaks}/{len(runs)} seeds (claim: >= 8/10)",
              f"- fresh PPO on the learned reward >= 90% of the expert's success: {transfers}/{len(ratios)} seeds run"
              + (f"; mean ratio {sum(ratios) / len(ratios):.2f}" if ratios else ""),
              f"- feature gap falls (last 5 below the first): {falls}/{len(runs)} seeds"]
    return "\n".join(lines) + "\n"


def pointmaze_plot(runs: list[dict], folder: Path, path: Path, maze: str = "U-maze") -> Path:
    """All seeds: reward-peak distance to the goal, success (transfer, IRL policy, expert), and the gap curves."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx, cx) = plt.subplots(1, 3, figsize=(15, 4.4))
    seeds = [r["seed"] for r in runs]
    dist = [r["reward_peak_to_goal"] for r in runs]
    colors = ["tab:green" if d <= 1.0 else "tab:red" for d in dist]
    ax.bar([str(s) for s in seeds], dist, color=colors)
    ax.scatter([str(s) for s in seeds], dist, color=colors, marker="X", s=60, zorder=3)  # visible at 0 too
    for s, d in zip(seeds, dist, strict=True):
        ax.annotate(f"{d:.2f}", (str(s), d), textcoords="offset points", xytext=(0, 7), ha="center", fontsize=8)
    ax.axhline(1.0, color="black", ls="--", lw=1, label="one cell")
    ax.set_ylim(0, max(1.2, 1.15 * max(dist)))
    ax.set_xlabel("seed")
    ax.set_title("learned-reward argmax: distance to the goal cell")
    ax.legend()
    width = 0.27
    for k, (key, label) in enumerate((("transfer", "fresh PPO on learned reward"), ("irl", "IRL policy"),
                                      ("expert", "expert"))):
        bx.bar(np.arange(len(runs)) + (k - 1) * width, [r.get(f"{key}_success_rate", 0.0) for r in runs], width,
               label=label)
    bx.axhline(0.9 * float(np.mean([r.get("expert_success_rate", 1.0) for r in runs])), color="black", ls="--", lw=1,
               label="90% of expert")
    bx.set_xticks(np.arange(len(runs)), [str(s) for s in seeds])
    bx.set_ylim(0, 1.25)
    bx.set_xlabel("seed")
    bx.set_title("success rate (deterministic evaluation)")
    bx.legend(fontsize=7, ncols=2)
    for r in runs:
        with open(folder / f"seed{r['seed']}" / "maxent-irl-pointmaze" / "metrics.csv") as f:
            gap = [float(row["feature_gap"]) for row in csv.DictReader(f)]
        line, = cx.plot(np.arange(1, len(gap) + 1), gap, alpha=0.6, lw=1)
        cx.axhline(r["feature_gap_noise"], color=line.get_color(), ls=":", lw=0.8)
    cx.set_yscale("log")
    cx.set_xlabel("IRL iteration")
    cx.set_title("feature gap per seed (dotted: its noise floor)")
    fig.suptitle(f"MaxEnt IRL from scratch on PointMaze {maze}, {len(runs)} seeds")
    fig.tight_layout()
    from rlblocks.recipes.figures import save_figure

    return save_figure(fig, path, dpi=110)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--demos", type=int, default=1000)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--tau-expert", type=float, default=0.02)
    p.add_argument("--iterations", type=int, default=1000)
    p.add_argument("--tol", type=float, default=1e-3, help="finite horizon: L-inf state-count gap to stop at")
    p.add_argument("--tol-discounted", type=float, default=1e-4, help="discounted: L-inf feature gap to stop at")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--venv", default=str(Path(tempfile.gettempdir()) / "rlblocks-imitation-venv"))
    p.add_argument("--no-imitation", action="store_true")
    p.add_argument("--out", default=None, help="also write the markdown table to this file")
    p.add_argument("--pointmaze", default=None, help="seeds (0-9 or 0,3,5): run the PointMaze recipe instead")
    p.add_argument("--jobs", type=int, default=1, help="PointMaze runs at a time (processes)")
    p.add_argument("--pointmaze-dir", default=str(Path(tempfile.gettempdir()) / "maxent-irl-pointmaze-bench"))
    p.add_argument("--pointmaze-recipe", default="maxent-irl-pointmaze",
                   choices=("maxent-irl-pointmaze", "maxent-irl-pointmaze-medium"), help="the recipe (its maze)")
    p.add_argument("recipe_flags", nargs="*", help="after --: flags for every PointMaze run")
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.pointmaze is not None:
        folder = Path(args.pointmaze_dir)
        start, load = time.perf_counter(), os.getloadavg()[0]
        from _results import seeds_of

        runs = pointmaze_runs(seeds_of(args.pointmaze, "--pointmaze"), folder, max(1, args.jobs), args.recipe_flags,
                              args.pointmaze_recipe)
        png = pointmaze_plot(runs, folder, folder / "maxent_irl_pointmaze_seeds.png",
                             "Medium" if args.pointmaze_recipe.endswith("medium") else "U-maze")
        recipe = ("" if args.pointmaze_recipe == "maxent-irl-pointmaze"
                  else f" --pointmaze-recipe {args.pointmaze_recipe}")
        text = (f"Command: `python bench/maxent_irl.py --pointmaze {args.pointmaze} --jobs {args.jobs}{recipe}"
                + (f" -- {' '.join(args.recipe_flags)}" if args.recipe_flags else "") + "`; "
                f"load average (1 min) before / after: {load:.1f} / {os.getloadavg()[0]:.1f} on {os.cpu_count()} "
                f"cores; "
                f"wall {time.perf_counter() - start:.0f} s\n\n"
                + pointmaze_table(runs) + f"- plot: {png}\n")
        print(text)
        if args.out:
            Path(args.out).write_text(text)
        return
    rows_a, notes = setting_discounted(args)
    rows_b, notes_b = setting_finite(args)
    notes.update(notes_b)
    head = ["setting", "demonstrations", "library", "demos' ratio", "return ratio", "hard ratio", "occ. gap (L-inf)",
            "iters", "wall s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row) + " |" for row in rows_a + rows_b]
    text = "\n".join(lines) + "\n\n" + "\n".join(f"- {k}: {v}" for k, v in notes.items()) + (
        f"\n- tau_expert {args.tau_expert}, tol {args.tol} (B) / {args.tol_discounted} (A), max iterations "
        f"{args.iterations}, torch {torch.__version__}, 1 thread\n")
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
