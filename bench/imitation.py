"""Imitation benchmark (issue 4, section 5): BC and DAgger on FetchReach-v4, and tabular MaxEnt IRL on the cliff world.

Targets: BC on FetchReach demonstrations reaches >= 95% success over 100 episodes (with how many demos?); DAgger
reaches >= 95% with at most a third of the expert labels BC needs for the same success.

* Demonstrations: ``--dataset`` (a LeRobot folder, e.g. ``tests/data/lerobot/reach``), else a fresh recording of
  ``--record`` episodes of the scripted FetchReach expert with N(0, 0.1^2) action noise (the ``record`` recipe;
  the reach dataset's own recipe). Every expert frame is one expert label (50 per episode).
* BC: for each count n in ``--bc-demos`` and each seed, a fresh actor (the recipes' MLP, 2 x 256 ReLU, tanh) is
  cloned by ``train_bc`` (``--bc-steps`` Adam steps, batch 128) on n demonstrations drawn at random (per seed)
  from the dataset. Ablation "BC, first K frames": the same, on only the first ``--frames-per-round`` frames of
  each demonstration (the reaching part; the rest of an episode sits at the goal).
* DAgger (``rlblocks.imitation.dagger``, beta_i = 0: the learner always acts): from ``--dagger-demos``
  demonstrations (seed's draw), rounds of ``--frames-per-round`` learner steps from a reset, labelled by the
  expert, aggregated, ``--train-steps`` warm-started steps per round (one optimizer throughout).
* Every point is scored on the same ``--eval-episodes`` goals (a fresh env with one fixed seed), success = the
  gripper within 5 cm of the goal at the episode's last step. "labels to 95%": the fewest labels whose success,
  averaged over seeds, is >= 95%.
* MaxEnt IRL: ``bench/maxent_irl.py`` (settings A and B, rlblocks only unless ``--imitation``), summarised.

Usage: ``python bench/imitation.py [--quick] [--dataset DIR] [--seeds 2] [--no-irl] [--update-results FILE]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

from rlblocks.envs.goal_env import make_goal_env
from rlblocks.imitation import GOAL_ENV_KEY_MAP as KEY_MAP
from rlblocks.imitation import bc_actor as make_actor
from rlblocks.imitation import dagger, fetch_reach_expert, load_lerobot, record_demos, success_of, train_bc

HEADING = "## Imitation (issue 4)"
BEGIN, END = "<!-- bench/imitation.py output: begin -->", "<!-- bench/imitation.py output: end -->"
ENV, EVAL_SEED = "FetchReach-v4", 12345


def evaluate(actor, episodes: int) -> float:
    env = make_goal_env(ENV, seed=EVAL_SEED)  # the same goals for every point
    out = success_of(env, actor, episodes, 50)["success_rate"]
    env.close()
    return out


def draw(n_available: int, n: int, seed: int) -> list[int]:
    return torch.randperm(n_available, generator=torch.Generator().manual_seed(seed))[:n].sort().values.tolist()


def bc_curve(args, root: Path, n_available: int, first_frames: int | None) -> dict:
    """{(n demos, seed): (labels, success)} for BC on full demonstrations or on their first frames."""
    out = {}
    for n in args.bc_demos:
        for seed in range(args.seeds):
            data = load_lerobot(root, key_map=KEY_MAP, episodes=draw(n_available, n, seed))[:]
            if first_frames is not None:
                data = data[data["frame"].reshape(-1) < first_frames]
            torch.manual_seed(seed)
            actor = make_actor(13, 4, 256)
            train_bc(actor, data, steps=args.bc_steps, lr=1e-3, batch_size=128, progress=False)
            out[n, seed] = (data.shape[0], evaluate(actor, args.eval_episodes))
            print(f"  BC{'' if first_frames is None else f' first {first_frames}'} n={n} seed={seed}: "
                  f"labels {out[n, seed][0]}, success {out[n, seed][1]:.2f}", flush=True)
    return out


def dagger_curve(args, root: Path, n_available: int) -> dict:
    """{(round, seed): (labels, success)}: round 0 is BC on the initial demos, then one DAgger round at a time."""
    out = {}
    for seed in range(args.seeds):
        torch.manual_seed(seed)
        episodes = draw(n_available, args.dagger_demos, seed)
        first = len(load_lerobot(root, key_map=KEY_MAP, episodes=episodes))
        buffer = load_lerobot(root, key_map=KEY_MAP, episodes=episodes,
                              capacity=first + args.rounds * args.frames_per_round)
        actor, env = make_actor(13, 4, 256), make_goal_env(ENV, seed=seed)
        optim = torch.optim.Adam(actor.parameters(), lr=1e-3)
        common = dict(beta=[0.0], frames_per_round=args.frames_per_round, optimizer=optim, batch_size=128,
                      progress=False)
        m = dagger(env, actor, fetch_reach_expert(), buffer, rounds=0, train_steps=args.bc_steps, **common)
        out[0, seed] = (int(m["labels"][-1]), evaluate(actor, args.eval_episodes))
        for r in range(1, args.rounds + 1):  # one round per call, evaluated on the shared goals in between
            m = dagger(env, actor, fetch_reach_expert(), buffer, rounds=1, train_steps=args.train_steps,
                       initial_train=False, **common)
            out[r, seed] = (int(m["labels"][-1]), evaluate(actor, args.eval_episodes))
            print(f"  DAgger seed={seed} round {r}: labels {out[r, seed][0]}, success {out[r, seed][1]:.2f}",
                  flush=True)
        env.close()
    return out


def average(curve: dict, seeds: int) -> list[tuple]:
    """[(key, mean labels, mean success, min success)] over seeds, in key order."""
    rows = []
    for key in sorted({k for k, _ in curve}):
        pts = [curve[key, s] for s in range(seeds)]
        rows.append((key, sum(p[0] for p in pts) / seeds, sum(p[1] for p in pts) / seeds, min(p[1] for p in pts)))
    return rows


def to_target(rows, target=0.95):
    # rounded: a mean of float32 rates (19/20 = 0.949999988) must count as 95%
    return next((labels for _, labels, mean, _ in rows if round(mean, 6) >= target), None)


def irl_summary(args) -> str:
    spec = importlib.util.spec_from_file_location("bench_maxent_irl", Path(__file__).with_name("maxent_irl.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ns = argparse.Namespace(demos=200 if args.quick else 1000, horizon=20, tau_expert=0.02,
                            iterations=200 if args.quick else 1000, tol=1e-3, tol_discounted=1e-4, repeats=1,
                            venv=str(Path(tempfile.gettempdir()) / "rlblocks-imitation-venv"),
                            no_imitation=not args.imitation)
    rows, notes = mod.setting_discounted(ns)
    rows_b, notes_b = mod.setting_finite(ns)
    notes.update(notes_b)
    head = ["setting", "demonstrations", "library", "demos' ratio", "return ratio", "hard ratio", "occ. gap (L-inf)",
            "iters", "wall s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row) + " |" for row in rows + rows_b]
    lines += [""] + [f"- {k}: {v}" for k, v in notes.items()]
    return "\n".join(lines)


def report(args, bc, bc_trunc, dg, n_available, seconds) -> str:
    bc_rows, dg_rows = average(bc, args.seeds), average(dg, args.seeds)
    trunc_rows = average(bc_trunc, args.seeds) if bc_trunc else []
    lines = ["| method | demos | rounds | expert labels | success (mean over seeds) | min over seeds |",
             "|---|---|---|---|---|---|"]
    lines += [f"| BC | {n} | | {lab:.0f} | {m:.3f} | {lo:.2f} |" for n, lab, m, lo in bc_rows]
    lines += [f"| BC, first {args.frames_per_round} frames | {n} | | {lab:.0f} | {m:.3f} | {lo:.2f} |"
              for n, lab, m, lo in trunc_rows]
    lines += [f"| DAgger | {args.dagger_demos} | {r} | {lab:.0f} | {m:.3f} | {lo:.2f} |" for r, lab, m, lo in dg_rows]
    bc_need, dg_need = to_target(bc_rows), to_target(dg_rows)
    trunc_need = to_target(trunc_rows) if trunc_rows else None
    best_bc = max(bc_rows, key=lambda r: r[2])
    met_bc = round(best_bc[2], 6) >= 0.95
    met_dg = bc_need is not None and dg_need is not None and dg_need <= bc_need / 3
    source = args.dataset or f"a fresh recording (noise {args.noise})"
    lines += ["", f"- BC target (>= 95% over {args.eval_episodes} episodes): {'MET' if met_bc else 'SHORT'}; best "
              f"{best_bc[2]:.3f} with {best_bc[0]} demos; labels to 95%: {bc_need}",
              f"- DAgger target (>= 95% with <= 1/3 of BC's labels): {'MET' if met_dg else 'SHORT'}; labels to 95%: "
              f"{dg_need}" + (f" = {dg_need / bc_need:.2f} of BC's {bc_need:.0f}" if bc_need and dg_need else ""),
              f"- ablation: BC on the first {args.frames_per_round} frames of each demo needs {trunc_need} labels"
              if trunc_rows else "- ablation not run (--quick)",
              f"- {args.seeds} seed(s); {n_available} demos in {source}; BC "
              f"{args.bc_steps} steps, DAgger {args.train_steps} steps/round; torch {torch.__version__}, 1 thread; "
              f"{seconds / 60:.1f} min, load average {os.getloadavg()[0]:.1f}"]
    return "\n".join(lines)


def update_results(path: str, text: str) -> None:
    """Replace this script's block in ``path`` (or append the section); other sections are left alone."""
    old = Path(path).read_text() if Path(path).exists() else "# Benchmark results\n"
    cmd = "python bench/imitation.py " + " ".join(sys.argv[1:])
    block = f"{BEGIN}\nCommand: `{cmd.strip()}`\n\n{text}\n{END}"
    if BEGIN in old and END in old:
        new = old[: old.index(BEGIN)] + block + old[old.index(END) + len(END):]
    else:
        new = old.rstrip("\n") + f"\n\n{HEADING}\n\n{block}\n"
    Path(path).write_text(new)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer points, 1 seed, 30 episodes, no ablation")
    p.add_argument("--dataset", default="", help="LeRobot FetchReach folder (default: record one)")
    p.add_argument("--record", type=int, default=20, help="episodes to record without --dataset")
    p.add_argument("--noise", type=float, default=0.1, help="expert action noise when recording")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--bc-demos", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2, 4, 6, 8, 10, 12, 20])
    p.add_argument("--bc-steps", type=int, default=1000)
    p.add_argument("--dagger-demos", type=int, default=1)
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--frames-per-round", type=int, default=10)
    p.add_argument("--train-steps", type=int, default=400)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--no-irl", action="store_true")
    p.add_argument("--imitation", action="store_true", help="also run imitation's MCE IRL (own venv)")
    p.add_argument("--out", default=None)
    p.add_argument("--update-results", default=None, help="rewrite this script's section of RESULTS.md")
    args = p.parse_args()
    if args.quick:
        args.seeds, args.bc_demos, args.rounds, args.eval_episodes = 1, [2, 6], 6, 30
    torch.set_num_threads(1)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.dataset) if args.dataset else record_demos(Path(tmp) / "reach", episodes=args.record,
                                                                          noise=args.noise)
        n_available = len(load_lerobot(root).meta.episodes)
        if max(args.bc_demos + [args.dagger_demos]) > n_available:
            raise SystemExit(f"{root} holds {n_available} episodes; lower --bc-demos / --dagger-demos")
        print("BC on growing demonstration sets", flush=True)
        bc = bc_curve(args, root, n_available, None)
        trunc = {}
        if not args.quick:
            print(f"BC on the first {args.frames_per_round} frames of each demonstration", flush=True)
            counts = [n for n in (5, 8, 10, 12, 20) if n <= n_available]
            args_t = argparse.Namespace(**{**vars(args), "bc_demos": counts})
            trunc = bc_curve(args_t, root, n_available, args.frames_per_round)
        print("DAgger", flush=True)
        dg = dagger_curve(args, root, n_available)
    text = "### BC and DAgger on FetchReach-v4\n\n" + report(args, bc, trunc, dg, n_available,
                                                             time.perf_counter() - start)
    if not args.no_irl:
        text += "\n\n### Tabular MaxEnt IRL on the 4x7 cliff world (bench/maxent_irl.py)\n\n" + irl_summary(args)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if args.update_results:
        update_results(args.update_results, text)


if __name__ == "__main__":
    main()
