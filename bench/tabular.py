"""Tabular planning benchmark (issue 2, section 4): rlblocks value/policy iteration against pymdptoolbox.

Both libraries solve the same MDPs to the same accuracy: pymdptoolbox's ValueIteration stops when
``span(V_{k+1} - V_k) < epsilon (1 - gamma) / gamma`` and ours runs ``value_iteration(stop="span",
tol=epsilon (1 - gamma) / gamma)``, so the sweep counts must agree (checked, and printed). Policy iteration
uses exact (linear-solve) evaluation in both. Every timing is a median over ``--repeats`` rounds after one
warm-up, with the solvers interleaved in each round (in rotating order) so that machine noise hits all alike.

  solve      the algorithm alone: pymdptoolbox ``.run()``; ours ``value_iteration(mdp)`` on a built TabularMDP
  end-to-end pymdptoolbox ``ValueIteration(P, R, ...)`` + ``.run()`` (its constructor checks P and, for VI,
             computes an iteration bound with a loop over states); ours ``TabularMDP(P, R, gamma)`` (checks P)
             + the solve, from the same arrays
  s/sweep    seconds per pass over P, from the same interleaved solves: ours solve / sweeps (from V = 0 the first
             sweep reads no P, and the returned Q(V) is one more pass), pymdptoolbox run time / sweeps
  floor      bytes of P read per sweep / copy bandwidth, the bandwidth being 2 * bytes / time of the faster of
             a torch ``copy_`` and a numpy ``copyto`` of a large buffer (read + write) on this machine

``--device cuda`` runs rlblocks on the GPU (pymdptoolbox stays on the CPU, the only place it runs); it stops with
an error when no CUDA device is present.

Usage: ``python bench/tabular.py [--quick] [--sizes 500 2000 5000] [--threads N] [--device cpu|cuda] [--out FILE]
[--update-results bench/RESULTS.md]``.
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import os
import platform
import statistics
import sys
import time
import warnings

import mdptoolbox.mdp as mdpt
import numpy as np
import scipy.sparse as sps
import torch

from rlblocks.envs import gridworld, random_mdp
from rlblocks.planning import TabularMDP, policy_evaluation, policy_iteration, value_iteration

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # numpy's BLAS then uses its own default thread count
    threadpool_limits = None

HEADING = "## Tabular planning (issue 2)"
BEGIN, END = "<!-- bench/tabular.py output: begin -->", "<!-- bench/tabular.py output: end -->"
now = time.perf_counter


def snake_maze(corridors: int, length: int) -> list[str]:
    """Corridors of ``length`` cells joined end to end by one gap (alternately right/left): a slow-mixing
    gridworld whose shortest path from S to G visits every cell, so value iteration needs hundreds of sweeps."""
    rows = []
    for i in range(corridors):
        rows.append("." * length)
        if i < corridors - 1:
            gap = length - 1 if i % 2 == 0 else 0
            rows.append("".join("." if j == gap else "#" for j in range(length)))
    rows[0] = "S" + rows[0][1:]
    last = rows[-1]
    rows[-1] = last[:-1] + "G" if corridors % 2 == 1 else "G" + last[1:]
    return rows


def copy_bandwidth(nbytes: int, repeats: int) -> dict[str, float]:
    x = torch.ones(nbytes // 8, dtype=torch.float64)
    y = torch.empty_like(x)
    xn, yn = x.numpy(), y.numpy()
    out = {}
    for name, fn in (("torch copy_", lambda: y.copy_(x)), ("numpy copyto", lambda: np.copyto(yn, xn))):
        fn()
        ts = []
        for _ in range(repeats):
            t = now()
            fn()
            ts.append(now() - t)
        out[name] = 2 * nbytes / statistics.median(ts)
    return out


def p_bytes(mdp: TabularMDP) -> int:
    """Bytes of P that one Bellman sweep reads: the dense tensor, or the CSR values + indices."""
    return mdp.sweep_nbytes


def interleaved(fns: dict, repeats: int) -> dict:
    """Run each ``fn() -> (setup_s, solve_s, result)`` once to warm up, then ``repeats`` rounds in rotating
    order; return per name the median setup and solve seconds and the last result."""
    names, rec = list(fns), {k: ([], []) for k in fns}
    res = {k: fns[k]()[2] for k in names}
    for r in range(repeats):
        for k in names[r % len(names):] + names[: r % len(names)]:
            setup, solve, res[k] = fns[k]()
            rec[k][0].append(setup)
            rec[k][1].append(solve)
    return {k: (statistics.median(rec[k][0]), statistics.median(rec[k][1]), res[k]) for k in names}


def to_pymdp(mdp: TabularMDP):
    """P as pymdptoolbox wants it: ``[A, S, S]`` numpy (dense) or a list of A scipy CSR matrices."""
    S, A = mdp.num_states, mdp.num_actions
    if not mdp.is_sparse:
        return mdp.P.permute(1, 0, 2).contiguous().numpy()
    idx, val = mdp.P.indices().numpy(), mdp.P.values().numpy()
    return [sps.csr_matrix((val[idx[1] == a], (idx[0][idx[1] == a], idx[2][idx[1] == a])), shape=(S, S))
            for a in range(A)]


def sync(device: torch.device | None) -> None:
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)


def timed_ours(build, solve, device: torch.device | None = None):
    """Setup and solve seconds of ours; on CUDA each phase ends with a synchronisation (queued work included)."""
    def fn():
        t0 = now()
        mdp = build()
        sync(device)
        t1 = now()
        out = solve(mdp)
        sync(device)
        return t1 - t0, now() - t1, out.cpu()
    return fn


def timed_pymdp(cls, P, R, gamma, **kw):
    def fn():
        t0 = now()
        m = cls(P, R, gamma, **kw)
        t1 = now()
        m.run()
        return t1 - t0, now() - t1, m
    return fn


def bench_case(name: str, mdp: TabularMDP, args, bw: float, do_pi: bool) -> tuple[list, list]:
    """VI and PI rows for one float64 MDP: pymdptoolbox, ours float64 and ours float32."""
    print(f"[bench/tabular] {name}, S={mdp.num_states}", file=sys.stderr, flush=True)
    g, eps = float(mdp.gamma), args.epsilon
    tol = eps * (1 - g) / g
    P, R = to_pymdp(mdp), mdp.R.numpy()
    dev = args.device
    raw = {"float64": (mdp.P.to(dev), mdp.R.to(dev)),
           "float32": (mdp.P.to(torch.float32).to(dev), mdp.R.to(torch.float32).to(dev))}
    builds = {dt: (lambda r=r: TabularMDP(*r, g)) for dt, r in raw.items()}
    pi_rows, vstar = [], None
    if do_pi:
        fns = {"pymdptoolbox": timed_pymdp(mdpt.PolicyIteration, P, R, g)}
        fns.update({dt: timed_ours(b, policy_iteration, dev) for dt, b in builds.items()})
        res = interleaved(fns, args.repeats)
        ref = res["pymdptoolbox"]
        v_ref, a_ref = torch.tensor(ref[2].V, dtype=torch.float64), torch.tensor(ref[2].policy)
        dense = TabularMDP(mdp.P.to_dense(), mdp.R, g) if mdp.is_sparse else mdp  # an LU solve, not BiCGSTAB
        vstar = policy_evaluation(dense, a_ref)["value"]  # V* = the exact value of pymdptoolbox's PI policy
        for key, (setup, solve, out) in res.items():
            if key == "pymdptoolbox":
                dt, iters, v, a = "float64", int(out.iter) - 1, v_ref, a_ref
            else:
                dt, iters, v, a = key, int(out["iterations"]), out["value"].double(), out["action"]
            pi_rows.append([name, mdp.num_states, "PI", "pymdptoolbox" if key == "pymdptoolbox" else "rlblocks", dt,
                            iters, solve, setup + solve, ref[1] / solve, (ref[0] + ref[1]) / (setup + solve),
                            (v - v_ref).abs().max().item(), f"{(a == a_ref).double().mean().item():.1%}"])
    if vstar is None:
        vstar = policy_iteration(mdp)["value"]
    fns = {"pymdptoolbox": timed_pymdp(mdpt.ValueIteration, P, R, g, epsilon=eps)}
    fns.update({dt: timed_ours(b, lambda m: value_iteration(m, tol=tol, stop="span"), dev) for dt, b in builds.items()})
    res = interleaved(fns, args.repeats)
    ref = res["pymdptoolbox"]
    v_ref = torch.tensor(ref[2].V, dtype=torch.float64)
    vi_rows = []
    for key, (setup, solve, out) in res.items():
        if key == "pymdptoolbox":
            dt, iters, v, sweep = "float64", int(out.iter), v_ref, solve / out.iter
            floor = P.nbytes / bw if isinstance(P, np.ndarray) else sum(
                m.data.nbytes + m.indices.nbytes + m.indptr.nbytes for m in P) / bw
            flag = " (max_iter)" if out.iter == out.max_iter else ""
        else:
            dt, iters, v = key, int(out["iterations"]), out["value"].double()
            sweep, floor, flag = solve / iters, p_bytes(builds[key]()) / bw, ""
        vi_rows.append([name, mdp.num_states, "VI", "pymdptoolbox" if key == "pymdptoolbox" else "rlblocks", dt,
                        f"{iters}{flag}", solve, setup + solve, ref[1] / solve, (ref[0] + ref[1]) / (setup + solve),
                        sweep, floor, sweep / floor, (v - v_ref).abs().max().item(), (v - vstar).abs().max().item()])
    return vi_rows, pi_rows


def bench_large_sparse(side: int, args, bw: float) -> list:
    rows = []
    print(f"[bench/tabular] sparse open grid {side}x{side}", file=sys.stderr, flush=True)
    for dt in (torch.float64, torch.float32):
        t0 = now()
        mdp = gridworld(height=side, width=side, gamma=args.gamma, sparse=True, dtype=dt)
        if args.device.type != "cpu":
            mdp = mdp.to(args.device)
        sync(args.device)
        build = now() - t0
        g = float(mdp.gamma)
        tol = args.epsilon * (1 - g) / g
        solve_fn = timed_ours(lambda m=mdp: m, lambda m, tol=tol: value_iteration(m, tol=tol, stop="span"), args.device)
        res = interleaved({"vi": solve_fn}, args.repeats)
        _, solve, out = res["vi"]
        sweep = solve / int(out["iterations"])
        rows.append([f"open grid {side}x{side}, sparse", mdp.num_states, str(dt).removeprefix("torch."), build,
                     int(out["iterations"]), solve, sweep, p_bytes(mdp) / bw, sweep / p_bytes(mdp) * bw])
    return rows


def fmt(x) -> str:
    if isinstance(x, float):
        return f"{x:.3g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.1e}"
    return str(x)


def table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(fmt(c) for c in r) + " |" for r in rows])


def environment(args, bws: dict) -> str:
    cpu = platform.processor()
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    vers = ", ".join(f"{p} {md.version(p)}" for p in ("torch", "numpy", "scipy", "pymdptoolbox"))
    bw = ", ".join(f"{k} {v / 1e9:.1f} GB/s" for k, v in bws.items())
    where = (f"rlblocks on {torch.cuda.get_device_name(args.device)}, pymdptoolbox on the CPU"
             if args.device.type == "cuda" else "everything on the CPU")
    return (f"CPU: {cpu}, {os.cpu_count()} logical cores ({where}); torch threads {torch.get_num_threads()}, numpy "
            "BLAS threads "
            f"{args.threads if threadpool_limits else 'default'}; Python {platform.python_version()}; {vers}.\n"
            f"Copy bandwidth ({args.bw_mib} MiB buffer, 2 x bytes / median time): {bw}; the floor uses the max.\n"
            f"gamma {args.gamma}, epsilon {args.epsilon} (tol = epsilon (1 - gamma) / gamma), median of "
            f"{args.repeats} interleaved repeats after a warm-up. Load average before/after: {{load}}.")


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[500, 2000, 5000], help="dense random MDP sizes S")
    ap.add_argument("--actions", type=int, default=8)
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--epsilon", type=float, default=0.01, help="pymdptoolbox's epsilon")
    ap.add_argument("--maze", type=int, nargs=2, default=[20, 80], metavar=("CORRIDORS", "LENGTH"))
    ap.add_argument("--sparse-side", type=int, default=317, help="side of the large sparse open grid (S = side^2)")
    ap.add_argument("--pi-max-size", type=int, default=5000, help="skip policy iteration above this S")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--bw-mib", type=int, default=2048)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", help="where rlblocks runs: cpu or cuda[:index] (pymdptoolbox: the CPU)")
    ap.add_argument("--quick", action="store_true", help="a fast smoke run (small sizes, 2 repeats)")
    ap.add_argument("--out", help="write the markdown report to this file")
    ap.add_argument("--update-results", help=f"replace the '{HEADING}' section of this markdown file")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # bench/: the benchmarks' shared helpers
    from _results import parse_device

    args.device = parse_device(ap, args.device)
    warnings.filterwarnings("ignore", category=sps.SparseEfficiencyWarning)  # pymdptoolbox's own checks
    if args.quick:
        args.sizes, args.maze, args.sparse_side, args.repeats, args.bw_mib = [300, 1000], [6, 30], 100, 2, 256
    torch.set_num_threads(args.threads)
    limit = threadpool_limits(args.threads) if threadpool_limits else None
    load0 = os.getloadavg()
    bws = copy_bandwidth(args.bw_mib << 20, max(args.repeats, 3))
    bw = max(bws.values())
    vi_rows, pi_rows = [], []
    for S in args.sizes:
        mdp = random_mdp(S, args.actions, gamma=args.gamma, seed=args.seed, dtype=torch.float64)
        vi, pi = bench_case(f"random dense A={args.actions}", mdp, args, bw, S <= args.pi_max_size)
        vi_rows += vi
        pi_rows += pi
        del mdp
    for sparse in (False, True):
        maze = gridworld(snake_maze(*args.maze), gamma=args.gamma, sparse=sparse, dtype=torch.float64)
        vi, pi = bench_case(f"snake maze {args.maze[0]}x{args.maze[1]} {'sparse' if sparse else 'dense'}",
                            maze, args, bw, True)
        vi_rows += vi
        pi_rows += pi
    big = bench_large_sparse(args.sparse_side, args, bw)
    if limit is not None:
        limit.restore_original_limits()
    env = environment(args, bws).replace("{load}", f"{load0[0]:.2f} / {os.getloadavg()[0]:.2f}")
    report = "\n\n".join([
        env,
        "Value iteration (speed-up = pymdptoolbox time / ours; > 1 means rlblocks is faster):",
        table(["MDP", "S", "alg", "solver", "dtype", "sweeps", "solve s", "end-to-end s", "speed-up solve",
               "speed-up e2e", "s/sweep", "floor s/sweep", "sweep/floor", "max abs dV vs pymdp",
               "max abs V - V*"], vi_rows),
        "Policy iteration, exact evaluation (improvement steps; pymdptoolbox's `iter` counts evaluations, so it "
        "is shown minus one):",
        table(["MDP", "S", "alg", "solver", "dtype", "improvements", "solve s", "end-to-end s", "speed-up solve",
               "speed-up e2e", "max abs dV vs pymdp", "policy = pymdp"], pi_rows),
        "Large sparse gridworld, rlblocks value iteration only (pymdptoolbox's iteration bound alone takes S x A "
        "sparse column slices):",
        table(["MDP", "S", "dtype", "build s", "sweeps", "solve s", "s/sweep", "floor s/sweep", "sweep/floor"], big),
    ])
    print(report)
    if args.out:
        with open(args.out, "w") as f:
            f.write(report + "\n")
    if args.update_results:
        update_results(args.update_results, report, argv)
    return report


def update_results(path: str, report: str, argv) -> None:
    """Replace this bench's block (between its markers) in ``path``; see ``_results.write_block``."""
    from _results import write_block

    args = list(sys.argv[1:] if argv is None else argv)
    if "--out" in args:  # a scratch copy is not part of the command that reproduces the table
        del args[args.index("--out"): args.index("--out") + 2]
    cmd = "python bench/tabular.py " + " ".join(args)
    write_block(path, begin=BEGIN, end=END, heading=HEADING, command=cmd, report=report)


if __name__ == "__main__":
    main()
