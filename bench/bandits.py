"""Bandit benchmarks (issue 5, section 4): decisions per second against mabwiser, and regret at T = 1e6.

    python bench/bandits.py            # 1000 instances x 10,000 steps; regret at T = 1e6 over 50 runs
    python bench/bandits.py --quick    # 1000 instances x 600 steps; regret at T = 1e5 over 10 runs
    python bench/bandits.py --skip-regret --update-results bench/RESULTS.md   # rewrite the throughput block only

Throughput. rlblocks runs a batch of 1000 independent instances through ``run_bandit`` (the tensor fast path), so
one step makes 1000 decisions (UCB1 and Thompson: the agents' fused C++ kernels on ``BanditEnv(fused=True)``;
LinUCB: its ``torch.compile``d kernels on ``ContextualBanditEnv(fused=True)``; the "tensor" / "cheng" / "eager" rows:
tensor ops only); mabwiser (a peer, ``pip install mabwiser``) makes one decision per
``predict`` + ``partial_fit``. The two are measured in alternating chunks in the same process (``--rounds`` pairs),
so that load from other processes hits both alike; the table gives the median rate of each and the median, min and
max of the per-round ratio. Torch runs on one thread (``torch.set_num_threads(1)``) and numpy's BLAS too
(``threadpoolctl``, when installed), as mabwiser runs. The load average (``os.getloadavg``) before and after is part
of the report: on a shared machine both libraries slow down, not always alike.

Regret. K = 10 Bernoulli arms, one of mean ``best_mean`` and nine of ``best_mean - 0.1`` (the best arm at a random
index per run), ``--runs`` independent runs batched as instances; mean expected regret ``sum_t (mu* - mu_{a_t})``
with its standard error. Targets at T = 1e6: Thompson <= 340, UCB1 <= 2300.

``--update-results FILE`` replaces, in FILE, the block between this bench's throughput markers and (unless
``--skip-regret``) the one between its regret markers; everything else in FILE is left as it is.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import time

import numpy as np
import torch

from rlblocks.collectors.bandits import run_bandit
from rlblocks.envs.bandits import BanditEnv, ContextualBanditEnv
from rlblocks.modules.bandits import UCB1, LinUCB, ThompsonSampling

K, DIM, GAP = 10, 10, 0.1
TARGETS = {"UCB1": 2300.0, "UCB1 tensor": 2300.0, "Thompson": 340.0, "Thompson cheng": 340.0}
RATIO_TARGET = 1000.0
HEADING = "## Bandits (issue 5)"
MARKERS = {part: (f"<!-- bench/bandits.py {part}: begin -->", f"<!-- bench/bandits.py {part}: end -->")
           for part in ("throughput", "regret")}


def _ours(name: str, instances: int, seed: int):
    if name.startswith("LinUCB"):  # "LinUCB": compiled kernels on the fused env; "LinUCB eager": tensor ops only
        agent = LinUCB(K, DIM, (instances,), seed=seed, compile=name == "LinUCB")
        return ContextualBanditEnv.random(K, DIM, (instances,), seed=seed, fused=name == "LinUCB"), agent
    return _env(name, instances, seed), _agent(name, instances, seed)


def _fused(name: str) -> bool:
    return name in ("UCB1", "Thompson")


def _env(name: str, instances: int, seed: int, best_mean: float = 0.5) -> BanditEnv:
    """The fused agents run on ``BanditEnv(fused=True)`` (C++ pulls), the tensor ones on the tensor env."""
    return BanditEnv.with_gap(K, GAP, (instances,), best_mean=best_mean, seed=seed, fused=_fused(name))


def _agent(name: str, instances: int, seed: int):
    """"UCB1" (``fused=True``: C++ choice and update), "UCB1 tensor" (tensor ops); "Thompson" (the fused C++
    sampler and update, ``sampler="fused"``), "Thompson cheng" (tensor ops)."""
    if name.startswith("UCB1"):
        return UCB1(K, (instances,), seed=seed, fused=_fused(name))
    return ThompsonSampling(K, (instances,), seed=seed, sampler="cheng" if name == "Thompson cheng" else "fused")


def _mabwiser(name: str, seed: int):
    from mabwiser.mab import MAB, LearningPolicy

    name = name.split()[0]
    policy = {"UCB1": LearningPolicy.UCB1(alpha=1.0), "Thompson": LearningPolicy.ThompsonSampling(),
              "LinUCB": LearningPolicy.LinUCB(alpha=1.0)}[name]
    rng = np.random.default_rng(seed)
    means = np.full(K, 0.5 - GAP)
    means[rng.integers(K)] = 0.5
    theta = rng.standard_normal((K, DIM))
    theta /= np.linalg.norm(theta, axis=1, keepdims=True)
    mab = MAB(list(range(K)), policy, seed=seed)

    def context():
        x = rng.standard_normal((1, DIM))
        return x / np.linalg.norm(x)

    if name == "LinUCB":
        xs = np.concatenate([context() for _ in range(K)])
        mab.fit(list(range(K)), (xs * theta).sum(1) + 0.1 * rng.standard_normal(K), contexts=xs)
    else:
        mab.fit(list(range(K)), (rng.random(K) < means).astype(float))

    def decide(n: int) -> float:
        start = time.perf_counter()
        for _ in range(n):
            if name == "LinUCB":
                x = context()
                arm = mab.predict(x)
                mab.partial_fit([arm], [float(x[0] @ theta[arm]) + 0.1 * rng.standard_normal()], contexts=x)
            else:
                arm = mab.predict()
                mab.partial_fit([arm], [float(rng.random() < means[arm])])
        return n / (time.perf_counter() - start)

    return decide


def throughput(name: str, instances: int, steps: int, rounds: int, peer_decisions: int) -> dict:
    env, agent = _ours(name, instances, seed=0)
    peer = _mabwiser(name, seed=0)
    run_bandit(env, agent, 20, progress=False)  # warm-up (and compilation, for the compiled agents)
    peer(5)
    ours, theirs = [], []
    for _ in range(rounds):
        chunk = steps // rounds
        start = time.perf_counter()
        run_bandit(env, agent, chunk, record_every=chunk, progress=False)
        ours.append(instances * chunk / (time.perf_counter() - start))
        theirs.append(peer(peer_decisions))
    ratios = [a / b for a, b in zip(ours, theirs, strict=True)]
    return {"ours": statistics.median(ours), "theirs": statistics.median(theirs), "ratio": statistics.median(ratios),
            "lo": min(ratios), "hi": max(ratios)}


def regret(name: str, horizon: int, runs: int, best_mean: float, seed: int = 0) -> tuple[torch.Tensor, float]:
    """The final regret of each of ``runs`` runs (one batch; env and agent seeded with ``seed``), and the wall s."""
    env = _env(name, runs, seed, best_mean)
    agent = _agent(name, runs, seed)
    start = time.perf_counter()
    final = run_bandit(env, agent, horizon, record_every=horizon, progress=True)["regret"][:, -1]
    return final, time.perf_counter() - start


def _regret_row(name: str, best: float, seed: str, final: torch.Tensor, horizon: int, secs: float | None) -> str:
    mean, se = final.mean().item(), final.std().item() / final.numel() ** 0.5
    q = torch.quantile(final.double(), torch.tensor([0.5, 0.95], dtype=torch.float64)).tolist()
    target = f"<= {TARGETS[name]:,.0f}: {'met' if mean <= TARGETS[name] else 'MISSED'}" \
        if horizon == 1_000_000 else "n/a (T != 1e6)"
    wall = "" if secs is None else f"{secs:,.0f}"
    return (f"| {name} | {best} vs {best - GAP:.1f} | {seed} | {mean:,.1f} +- {se:.1f} | {q[0]:,.1f} | {q[1]:,.1f} | "
            f"{final.max().item():,.1f} | {target} | {wall} |")


def _one_blas_thread():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # numpy's BLAS keeps its default threads
        return contextlib.nullcontext()
    return threadpool_limits(1)


def main(argv=None) -> dict[str, str]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small sizes, a smoke run of the benchmark")
    parser.add_argument("--instances", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=None, help="steps of the throughput run (10,000; quick 600)")
    parser.add_argument("--rounds", type=int, default=None, help="alternating chunks ours/mabwiser (10; quick 3)")
    parser.add_argument("--horizon", type=int, default=None, help="T of the regret runs (1e6; quick 1e5)")
    parser.add_argument("--runs", type=int, default=None, help="regret runs (50; quick 10)")
    parser.add_argument("--best-means", type=float, nargs="+", default=[0.5], help="best arm means to test")
    parser.add_argument("--skip-regret", action="store_true")
    parser.add_argument("--skip-throughput", action="store_true")
    parser.add_argument("--agents", nargs="+",
                        default=["UCB1", "UCB1 tensor", "Thompson", "Thompson cheng", "LinUCB", "LinUCB eager"],
                        help="throughput agents ('UCB1': fused=True on BanditEnv(fused=True), 'UCB1 tensor': both "
                             "tensor ops; 'Thompson': sampler='fused' on the fused env, 'Thompson cheng': the tensor "
                             "sampler and env; 'LinUCB': compile=True on the fused env, 'LinUCB eager': "
                             "compile=False on the tensor env)")
    parser.add_argument("--regret-agents", nargs="+", default=["UCB1", "Thompson"], help="regret agents")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0],
                        help="seeds of the regret batches (env and agent); each seed is a batch of --runs runs")
    parser.add_argument("--update-results", default=None, metavar="FILE",
                        help="rewrite this bench's blocks (between its markers) in FILE, e.g. bench/RESULTS.md")
    args = parser.parse_args(argv)
    steps = args.steps or (600 if args.quick else 10_000)
    rounds = args.rounds or (3 if args.quick else 10)
    horizon = args.horizon or (100_000 if args.quick else 1_000_000)
    runs = args.runs or (10 if args.quick else 50)
    torch.set_num_threads(1)
    reports = {}

    rows = []
    peer_decisions = {"UCB1": 300, "UCB1 tensor": 300, "Thompson": 300, "Thompson cheng": 300, "LinUCB": 60,
                      "LinUCB eager": 60}
    load = os.getloadavg()[0]
    with _one_blas_thread():
        for name in () if args.skip_throughput else args.agents:
            peer_n = peer_decisions[name]
            r = throughput(name, args.instances, steps, rounds, peer_n // (3 if args.quick else 1))
            verdict = "met" if r["ratio"] >= RATIO_TARGET else f"short by {RATIO_TARGET / r['ratio']:.2f}x"
            rows.append(f"| {name} | {r['ours']:,.0f} | {1e6 / r['ours']:.3f} | {r['theirs']:,.0f} | "
                        f"{1e6 / r['theirs']:.0f} | {r['ratio']:,.0f}x ({r['lo']:,.0f}-{r['hi']:,.0f}) | "
                        f">= {RATIO_TARGET:,.0f}x: {verdict} |")
            print(rows[-1], flush=True)
    if rows:
        reports["throughput"] = "\n".join([
            f"Decisions per second, K = {K} (LinUCB d = {DIM}), {args.instances} instances x {steps:,} steps, "
            f"torch {torch.__version__}, 1 torch thread (and 1 BLAS thread for mabwiser), {rounds} interleaved "
            f"rounds, load average {load:.1f} -> {os.getloadavg()[0]:.1f} (`os.getloadavg`, 1 min).",
            "",
            "| agent | rlblocks decisions/s | us/decision | mabwiser decisions/s | us/decision | ratio median "
            "(min-max) | target |",
            "|---|---|---|---|---|---|---|",
            *rows,
        ])
    if not args.skip_regret:
        rows = []
        for best in args.best_means:
            for name in args.regret_agents:
                finals = []
                for seed in args.seeds:
                    final, secs = regret(name, horizon, runs, best, seed)
                    finals.append(final)
                    rows.append(_regret_row(name, best, f"{seed}", final, horizon, secs))
                    print(rows[-1], flush=True)
                if len(finals) > 1:
                    rows.append(_regret_row(name, best, f"all {len(finals)} ({len(finals) * runs} runs)",
                                            torch.cat(finals), horizon, None))
                    print(rows[-1], flush=True)
        reports["regret"] = "\n".join([
            f"Expected regret at T = {horizon:,}, K = {K} Bernoulli arms, gap {GAP}; each seed is a batch of {runs} "
            "runs (mean +- s.e., median, 95th percentile and max of the runs). UCB1 and Thompson: the fused C++ "
            "kernels (`fused=True`, `sampler='fused'`) on `BanditEnv(fused=True)`; UCB1 tensor / Thompson cheng: "
            "tensor ops on the tensor env (the same laws, other random streams).",
            "",
            "| agent | means (best vs others) | seed | regret | median | p95 | max | target (mean of a batch) | "
            "wall s |",
            "|---|---|---|---|---|---|---|---|---|",
            *rows,
        ])
    for report in reports.values():
        print(f"\n{report}")
    if args.update_results:
        update_results(args.update_results, reports, sys.argv[1:] if argv is None else argv)
    return reports


def update_results(path: str, reports: dict[str, str], argv) -> None:
    """Replace the blocks of ``reports`` (between their markers) in ``path``; see ``_results.write_block``."""
    from _results import write_block

    cmd = " ".join(["python bench/bandits.py", *argv])
    for part in reversed(list(reports)):  # a missing block goes right under the heading: keep the report's order
        begin, end = MARKERS[part]
        write_block(path, begin=begin, end=end, heading=HEADING, command=cmd, report=reports[part])


if __name__ == "__main__":
    main()
