"""Control benchmark (issue 6, section 4): batched LQR against scipy / python-control, pendulum MPC against mpc.pytorch.

  LQR       a batch of random stabilisable systems (n=10, m=4 by default; generic B, so (A, B) is controllable, and
            A scaled to be often open-loop unstable; C, D positive definite), float64. rlblocks: one batched
            ``lqr(A, B, C, D)`` (doubling). Peers, one system at a time in a Python loop:
            ``scipy.linalg.solve_discrete_are`` + ``K = (D + B^T P B)^{-1} B^T P A``, and python-control's ``dlqr``
            (Slycot's SG02AD when slycot is installed, else the same scipy call). Gains must agree to 1e-8.
  pendulum  mpc.pytorch's "Pendulum Control" example: 16 pendulums from theta ~ U(-pi/2, pi/2), theta_dot ~ U(-1, 1)
            (torch.manual_seed(0)), 100 receding-horizon steps with an MPC horizon of 20, torque in [-2, 2]; the
            example's QuadCost on (cos, sin, th_dot, u), ``1/2 (cos^2 + sin^2 + 0.1 th_dot^2 + 0.001 u^2) - cos``, is
            ``(1 - cos th) + 0.05 th_dot^2 + 0.0005 u^2 - 1/2``: ours uses that without the constant; the model is
            also the simulator (the example's PendulumDx: Pendulum-v1 without the speed clip). The
            peer runs exactly as in the example (lqr_iter=50, eps=1e-2, AUTO_DIFF, float32). rlblocks runs
            ``MPCPolicy`` in float64, once with its defaults (50 iLQR iterations for the first plan, then 5 per step,
            warm-started) and once with up to 50 iterations at every step (the peer's lqr_iter) and its default tol.
            Upright: ``|angle_normalize(theta_T)| < 0.1`` and ``|theta_dot_T| < 0.5`` for every pendulum at the end.

Timing: each round runs every solver once, in rotating order, so that the load of other processes hits all alike;
the table gives medians over rounds (after a warm-up) of wall time and of process CPU time. Under load the CPU
ratios are the steadier ones; with --threads 1 both count one core. Re-run on a quiet machine for final figures.
``--device cuda`` runs rlblocks' solvers on the GPU (the systems and pendulum states are moved there; the peers stay
on the CPU, as they only run there); it stops with an error when no CUDA device is present.
Usage: ``python bench/control.py [--quick] [--batch 1024] [--threads 1] [--device cpu|cuda] [--problems lqr pendulum]
[--update-results bench/RESULTS.md]``.
"""

from __future__ import annotations

import argparse
import functools
import importlib.metadata as md
import math
import os
import platform
import statistics
import sys
import time

import numpy as np
import scipy.linalg
import torch
from tensordict import TensorDict

from rlblocks.envs.control import angle_normalize, pendulum_dynamics
from rlblocks.modules import MPCPolicy
from rlblocks.planning import lqr

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # numpy's BLAS then keeps its own thread count
    threadpool_limits = None

HEADING = "## Control (issue 6)"
BEGIN, END = "<!-- bench/control.py output: begin -->", "<!-- bench/control.py output: end -->"
MPC_EXAMPLE_S = 19.3  # mpc.pytorch's example, as timed on this machine when the issue was filed


def random_systems(batch: int, n: int, m: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    f64 = dict(dtype=torch.float64)
    A = torch.randn(batch, n, n, generator=g, **f64) * (1.3 / n**0.5)  # spectral radius ~1.3: often unstable
    B = torch.randn(batch, n, m, generator=g, **f64)  # generic B: (A, B) controllable, hence stabilisable
    Mc, Md = torch.randn(batch, n, n, generator=g, **f64), torch.randn(batch, m, m, generator=g, **f64)
    C = Mc @ Mc.mT / n + 0.1 * torch.eye(n, **f64)
    D = Md @ Md.mT / m + 0.1 * torch.eye(m, **f64)
    return A, B, C, D


def rounds(fns: dict, repeats: int, warm: dict | None = None) -> tuple[dict, dict]:
    """Run every fn (or its short ``warm`` version) once to warm up, then ``repeats`` rounds in rotating order;
    returns the last results and the per-name lists of (wall, cpu) seconds."""
    out = {k: (warm or fns)[k]() for k in fns}
    times = {k: [] for k in fns}
    names = list(fns)
    for r in range(repeats):
        for k in names[r % len(names):] + names[: r % len(names)]:
            w, c = time.perf_counter(), time.process_time()
            out[k] = fns[k]()
            times[k].append((time.perf_counter() - w, time.process_time() - c))
    return out, times


def med(ts: list, i: int) -> float:
    return statistics.median(t[i] for t in ts)


def synced(fn, device: torch.device):
    """``fn`` followed by a device synchronisation, so that the wall time covers the queued GPU work."""
    if device.type != "cuda":
        return fn

    def run():
        out = fn()
        torch.cuda.synchronize(device)
        return out
    return run


def bench_lqr(args, control) -> list[list]:
    A, B, C, D = random_systems(args.batch, args.n, args.m, args.seed)
    An, Bn, Cn, Dn = (t.numpy() for t in (A, B, C, D))
    Ad, Bd, Cd, Dd = (t.to(args.device) for t in (A, B, C, D))

    def scipy_loop():
        Ks = []
        for a, b, c, d in zip(An, Bn, Cn, Dn, strict=True):
            P = scipy.linalg.solve_discrete_are(a, b, c, d)
            Ks.append(np.linalg.solve(d + b.T @ P @ b, b.T @ P @ a))
        return np.stack(Ks)

    ours = {"rlblocks lqr (default)": "auto"}  # auto: the native doubling kernel on a CPU (float64), torch elsewhere
    if Ad.device.type == "cpu":
        ours["rlblocks lqr, backend='torch'"] = "torch"
    fns = {name: synced(lambda b=b: lqr(Ad, Bd, Cd, Dd, backend=b), args.device) for name, b in ours.items()}
    fns["scipy solve_discrete_are loop"] = scipy_loop
    if control is not None:
        backend = "slycot" if _has("slycot") else "scipy"
        fns[f"python-control dlqr loop ({backend})"] = lambda: np.stack(
            [control.dlqr(a, b, c, d)[0] for a, b, c, d in zip(An, Bn, Cn, Dn, strict=True)])
    out, times = rounds(fns, args.repeats)
    K_ref = out["scipy solve_discrete_are loop"]
    first = next(iter(ours))
    ours_w, ours_c = med(times[first], 0), med(times[first], 1)
    scipy_c = med(times["scipy solve_discrete_are loop"], 1)
    rows = []
    for i, name in enumerate(ours):
        sol = out.pop(name).cpu()
        rho = torch.linalg.eigvals(A - B @ sol["K"]).abs().amax().item()
        w, c = med(times[name], 0), med(times[name], 1)
        kind = ("native doubling kernel" if ours[name] == "auto" and Ad.device.type == "cpu" and Ad.dtype ==
                torch.float64 else "batched torch")
        rows.append([f"LQR {args.batch} x (n={args.n}, m={args.m})" if i == 0 else "",
                     f"{name} ({kind}, {args.device})", w, c, "", "",
                     f"{(sol['K'].numpy() - K_ref).__abs__().max():.1e}",
                     f"{sol['iterations'].max().item()} doubling steps, DARE residual "
                     f"{sol['residual'].max().item():.0e}, closed-loop rho {rho:.3f}"
                     + ("" if i == 0 else f"; scipy / this (CPU) {scipy_c / c:.1f}x, this / default "
                        f"{c / ours_c:.2f}x")])
    for name, K in out.items():
        w, c = med(times[name], 0), med(times[name], 1)
        rows.append(["", name, w, c, w / ours_w, c / ours_c, f"{np.abs(K - K_ref).max():.1e}", "reference"
                     if name.startswith("scipy") else ""])
    return rows


def _import_python_control():
    """python-control's ``control`` package, or None (this script's own directory, first on sys.path, shadows it).
    Imported before threadpoolctl's limit is set: a BLAS loaded later (Slycot's) would escape the limit."""
    here, saved = os.path.dirname(os.path.abspath(__file__)), sys.path[:]
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != here]
    try:
        import control

        _has("slycot")  # imports it
        return control
    except ImportError as err:
        print(f"python-control skipped: {err}", file=sys.stderr)
        return None
    finally:
        sys.path[:] = saved


def _version(dist: str) -> str:
    """The installed version of a distribution (this script's own directory holds a control.py, so an import test
    cannot tell whether python-control is installed)."""
    try:
        return md.version(dist)
    except md.PackageNotFoundError:
        return "(not installed)"


def _has(module: str) -> bool:
    try:
        return __import__(module) is not None
    except ImportError:
        return False


def example_starts(n_batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The example's initial states, drawn exactly as it draws them."""
    torch.manual_seed(0)
    th = torch.rand(n_batch) * math.pi - math.pi / 2
    thdot = torch.rand(n_batch) * 2.0 - 1.0
    return th, thdot


def stage_cost(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    return (1 - torch.cos(x[..., 0])) + 0.05 * x[..., 1] ** 2 + 0.0005 * u[..., 0] ** 2


def run_ours(args, iters: int, steps: int | None = None):
    model = functools.partial(pendulum_dynamics, max_speed=math.inf)  # PendulumDx has no speed clip
    th, thdot = example_starts(args.pend_batch)
    x = torch.stack([th, thdot], -1).double().to(args.device)
    policy = MPCPolicy(model, stage_cost, horizon=args.horizon, action_dim=1, u_min=-2.0, u_max=2.0, iters=iters,
                       first_iters=50, vectorized=True)
    total = torch.zeros(args.pend_batch, dtype=x.dtype, device=x.device)
    for _ in range(args.steps if steps is None else steps):
        u = policy(TensorDict({"observation": x}, batch_size=[args.pend_batch], device=x.device))["action"]
        total += stage_cost(x, u)
        x = model(x, u)
    return x[:, 0].cpu(), x[:, 1].cpu(), total.cpu()


def run_mpc_pytorch(args, steps: int | None = None):
    from mpc import mpc as mpc_mod
    from mpc.env_dx import pendulum

    dx = pendulum.PendulumDx(torch.tensor((10.0, 1.0, 1.0)), simple=True)
    n_batch, T = args.pend_batch, args.horizon
    th, thdot = example_starts(n_batch)
    x = torch.stack((torch.cos(th), torch.sin(th), thdot), dim=1)
    q = torch.tensor((1.0, 1.0, 0.1, 0.001))  # goal_weights and ctrl_penalty of the example
    p = torch.tensor((-1.0, 0.0, 0.0, 0.0))  # -sqrt(goal_weights) * goal_state
    Q, p = torch.diag(q).repeat(T, n_batch, 1, 1), p.repeat(T, n_batch, 1)
    u_init, total = None, torch.zeros(n_batch)
    for _ in range(args.steps if steps is None else steps):
        _, actions, _ = mpc_mod.MPC(
            dx.n_state, dx.n_ctrl, T, u_init=u_init, u_lower=dx.lower, u_upper=dx.upper, lqr_iter=50, verbose=0,
            exit_unconverged=False, detach_unconverged=False, linesearch_decay=dx.linesearch_decay,
            max_linesearch_iter=dx.max_linesearch_iter, grad_method=mpc_mod.GradMethods.AUTO_DIFF, eps=1e-2,
        )(x, mpc_mod.QuadCost(Q, p), dx)
        u_init = torch.cat((actions[1:], torch.zeros(1, n_batch, dx.n_ctrl)), dim=0)
        u_init[-2] = u_init[-3]
        with torch.no_grad():
            theta = torch.atan2(x[:, 1], x[:, 0]).double()
            total += stage_cost(torch.stack([theta, x[:, 2].double()], -1), actions[0].double().clamp(-2, 2))
        x = dx(x, actions[0])
    x = x.detach().double()
    return torch.atan2(x[:, 1], x[:, 0]), x[:, 2], total


def bench_pendulum(args) -> tuple[list[list], str]:
    fns = {f"rlblocks MPCPolicy ({args.device}, defaults: 50 then 5 iters/step)": lambda: run_ours(args, 5),
           f"rlblocks MPCPolicy ({args.device}, up to 50 iters/step)": lambda: run_ours(args, 50)}
    warm = {k: (lambda it=it: run_ours(args, it, steps=2)) for k, it in zip(fns, (5, 50), strict=True)}
    note, peer = "", "mpc.pytorch (the example)"
    if args.peer_mpc:
        fns[peer], warm[peer] = lambda: run_mpc_pytorch(args), lambda: run_mpc_pytorch(args, steps=2)
    try:
        out, times = rounds(fns, args.mpc_repeats, warm)
    except Exception as err:  # a peer that fails to import or run is reported; the figure stands in
        if peer not in fns:
            raise
        note = f"mpc.pytorch failed ({type(err).__name__}: {err}); ratios use the issue's {MPC_EXAMPLE_S} s (wall)."
        del fns[peer], warm[peer]
        out, times = rounds(fns, args.mpc_repeats, warm)
    # without the peer, the wall-clock figure (for the full 100 steps only) stands in; no CPU figure
    ref_w, ref_c = ((med(times[peer], 0), med(times[peer], 1)) if peer in times
                    else (MPC_EXAMPLE_S if args.steps == 100 else None, None))
    rows = []
    for name, (th, thdot, total) in out.items():
        w, c = med(times[name], 0), med(times[name], 1)
        ang, vel = angle_normalize(th).abs(), thdot.abs()
        up = int(((ang < 0.1) & (vel < 0.5)).sum())
        judged = args.steps >= 100
        rows.append([f"pendulum {args.pend_batch} x {args.steps} steps, H={args.horizon}", name, w, c,
                     w / ref_w if name != peer and ref_w else "", c / ref_c if name != peer and ref_c else "",
                     f"{up}/{args.pend_batch} upright" if judged else "n/a (short run)",
                     f"max abs angle {ang.max().item():.1e}, max abs vel {vel.max().item():.1e}, mean cost "
                     f"{total.mean().item():.2f}"])
    if peer not in times and ref_w:
        rows.append(["", f"mpc.pytorch (issue's figure, {MPC_EXAMPLE_S} s)", MPC_EXAMPLE_S, "", "", "", "16/16", ""])
    return rows, note


def fmt(x) -> str:
    if isinstance(x, float):
        return f"{x:.3g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.1e}"
    return str(x)


def table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(fmt(c) for c in r) + " |" for r in rows])


def environment(args) -> str:
    cpu = platform.processor()
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    vers = [f"{pkg} {_version(pkg)}" for pkg in ("torch", "numpy", "scipy", "control", "slycot", "mpc")]
    up = float("nan")
    if os.path.exists("/proc/uptime"):
        with open("/proc/uptime") as f:
            up = float(f.read().split()[0]) / 3600
    gpu = (f"; rlblocks on {torch.cuda.get_device_name(args.device)} (the peers on the CPU)"
           if args.device.type == "cuda" else "; everything on the CPU")
    return (f"CPU: {cpu}, {os.cpu_count()} logical cores{gpu}; torch threads {torch.get_num_threads()} (numpy BLAS "
            f"{args.threads if threadpool_limits else 'default'}); Python {platform.python_version()}; "
            f"{', '.join(vers)}. Uptime {up:.1f} h; load average (1 min) before / after: {{load}}. Medians of "
            f"{args.repeats} (LQR) and {args.mpc_repeats} (pendulum) interleaved rounds after a warm-up.")


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1024, help="LQR systems")
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--m", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=7, help="LQR rounds")
    ap.add_argument("--mpc-repeats", type=int, default=3, help="pendulum rounds (mpc.pytorch takes ~20-100 s each)")
    ap.add_argument("--steps", type=int, default=100, help="pendulum receding-horizon steps")
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--pend-batch", type=int, default=16)
    ap.add_argument("--no-peer-mpc", dest="peer_mpc", action="store_false", help="skip mpc.pytorch")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (and numpy BLAS, through threadpoolctl)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", help="where rlblocks runs: cpu or cuda[:index] (peers stay on the CPU)")
    ap.add_argument("--problems", nargs="+", choices=("lqr", "pendulum"), default=["lqr", "pendulum"])
    ap.add_argument("--quick", action="store_true", help="smoke run: 128 systems, 10 pendulum steps, 1 round")
    ap.add_argument("--out", help="write the markdown report to this file")
    ap.add_argument("--update-results", help=f"replace the '{HEADING}' block of this markdown file")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # bench/: the benchmarks' shared helpers
    from _results import parse_device

    args.device = parse_device(ap, args.device)
    if args.quick:
        args.batch, args.repeats, args.mpc_repeats, args.steps = min(args.batch, 128), 2, 1, 10
    control = _import_python_control()
    if args.peer_mpc and _has("mpc"):
        import mpc.mpc  # noqa: F401  (before the thread limits, like python-control)
    torch.set_num_threads(args.threads)
    limit = threadpool_limits(args.threads) if threadpool_limits else None
    load0 = os.getloadavg()[0]
    lqr_rows = bench_lqr(args, control) if "lqr" in args.problems else None
    pend_rows, note = bench_pendulum(args) if "pendulum" in args.problems else (None, "")
    if limit is not None:
        limit.restore_original_limits()
    env = environment(args).replace("{load}", f"{load0:.2f} / {os.getloadavg()[0]:.2f}")
    cols = ["problem", "solver", "wall s", "CPU s"]
    lqr_h = [*cols, "peer / ours wall", "peer / ours CPU", "max abs K - K_scipy", "notes"]
    pend_h = [*cols, "ours / peer wall", "ours / peer CPU", "upright", "final state, closed-loop cost"]
    report = "\n\n".join(x for x in [
        env,
        lqr_rows and "LQR, infinite horizon (target: peer / ours >= 30 for scipy, max abs K error <= 1e-8):",
        lqr_rows and table(lqr_h, lqr_rows),
        pend_rows and "Pendulum swing-up, mpc.pytorch's example (target: all upright, ours / peer <= 0.2):",
        pend_rows and table(pend_h, pend_rows),
        note,
        f"Load average {load0:.1f} on {os.cpu_count()} logical cores when this started: other processes shared the "
        "machine, so these figures are indicative; re-run the exact command on a quiet machine for the final ones.",
    ] if x)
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

    cmd = "python bench/control.py " + " ".join(sys.argv[1:] if argv is None else argv)
    write_block(path, begin=BEGIN, end=END, heading=HEADING, command=cmd, report=report)


if __name__ == "__main__":
    main()
