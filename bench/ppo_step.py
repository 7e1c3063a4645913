"""CPU time of one PPO minibatch step (forward + backward), rlblocks' ``PPOLoss`` against TorchRL's ``ClipPPOLoss``
(and, with ``--baseline``, against the ``PPOLoss`` of another checkout of rlblocks, imported in the same process).

The recipe's settings (``recipes/ppo.py``): 64-sample minibatches of Pendulum-sized data (3-dim
observation, 1-dim action), 64x64 tanh MLP actor (state-independent-std Normal) and critic, clip 0.2, critic coeff
0.5 with the l2 loss, entropy coeff 0, ``normalize_advantage=True``, ``functional=False``. All losses run the same
module objects (no optimiser step moves them; separate copies alone differ by a few per cent: memory placement).
A repeat times ``--steps`` steps of one loss (process CPU time, one torch thread); the losses rotate through the
repeats so that a machine's load reaches all alike. Printed: the median per step, and the median over rounds of each
loss's ratio to the first one (the baseline, with ``--baseline``).

``--whole-step`` times the whole update instead (GAE once per 1024-frame batch, then per minibatch: forward,
backward, gradient clip, Adam), ``OnPolicyUpdate`` against ``FusedPPOUpdate`` (``rlblocks.losses.fused_ppo_update``,
the recipes' ``--update fused``), per step. ``--count plain|fused --repeats K`` under
``valgrind --tool=callgrind --instr-atstart=no`` counts the instructions of K such updates alone.

Usage: ``python bench/ppo_step.py [--repeats 15] [--steps 200] [--baseline /path/to/old/rlblocks] [--whole-step]
[--count plain|fused]``.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import statistics
import sys
import time
import warnings

import torch

MINIBATCH, FRAMES, OBS, ACT, HIDDEN = 64, 1024, 3, 1, 64


def load_package_copy(path: str, alias: str = "rlblocks_baseline"):
    """Import the rlblocks checkout at ``path`` (its root is the package) under the name ``alias``."""
    init = os.path.join(path, "__init__.py")
    if not os.path.isfile(init):
        raise SystemExit(f"--baseline {path!r} has no __init__.py: pass the root of an rlblocks checkout")
    spec = importlib.util.spec_from_file_location(alias, init, submodule_search_locations=[path])
    module = importlib.util.module_from_spec(spec)
    sys.modules[alias] = module
    spec.loader.exec_module(module)
    return importlib.import_module(f"{alias}.losses")


def make_modules():
    from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
    from torchrl.data import Bounded
    from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator

    body = MLP(in_features=OBS, out_features=ACT, num_cells=[HIDDEN, HIDDEN], activation_class=torch.nn.Tanh)
    module = TensorDictModule(torch.nn.Sequential(body, AddStateIndependentNormalScale(ACT)), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    actor = ProbabilisticActor(module, in_keys=["loc", "scale"], spec=Bounded(-2.0, 2.0, (ACT,)),
                               distribution_class=IndependentNormal, distribution_kwargs={"validate_args": False},
                               return_log_prob=True)
    critic = ValueOperator(MLP(in_features=OBS, out_features=1, num_cells=[HIDDEN, HIDDEN],
                               activation_class=torch.nn.Tanh), in_keys=["observation"])
    return actor, critic


def make_data(actor) -> list:
    """``FRAMES // MINIBATCH`` minibatches (views of one flat batch, as ``epoch_minibatches`` yields them) holding
    what the loss reads after GAE; the stored log-probs are perturbed so that some ratios leave the clip range."""
    from tensordict import TensorDict

    td = TensorDict({"observation": torch.randn(FRAMES, OBS)}, [FRAMES])
    with torch.no_grad():
        actor(td)
    td["action_log_prob"] = td["action_log_prob"] + 0.2 * torch.randn(FRAMES)
    td["advantage"] = torch.randn(FRAMES, 1)
    td["state_value"] = torch.randn(FRAMES, 1)
    td["value_target"] = td["state_value"] + td["advantage"]
    td = td.select("observation", "action", "action_log_prob", "advantage", "state_value", "value_target")
    return [td[i : i + MINIBATCH] for i in range(0, FRAMES, MINIBATCH)]


def make_losses(baseline_losses=None, baseline_name: str = "baseline") -> tuple[dict, list]:
    from torchrl.objectives import ClipPPOLoss

    from rlblocks.losses import PPOLoss

    kwargs = dict(clip_epsilon=0.2, entropy_coeff=0.0, critic_coeff=0.5, loss_critic_type="l2",
                  normalize_advantage=True, functional=False)
    torch.manual_seed(0)
    actor, critic = make_modules()
    classes = {"rlblocks PPOLoss (this checkout)": PPOLoss, "torchrl ClipPPOLoss": ClipPPOLoss}
    if baseline_losses is not None:
        classes = {f"rlblocks PPOLoss ({baseline_name})": baseline_losses.PPOLoss, **classes}
    losses = {name: cls(actor, critic, **kwargs) for name, cls in classes.items()}  # the same modules: no optimiser
    return losses, make_data(actor)


def run_steps(loss, minibatches, steps: int) -> None:
    params = list(loss.parameters())
    for i in range(steps):
        out = loss(minibatches[i % len(minibatches)])
        for p in params:
            p.grad = None
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()


def make_updates() -> tuple[dict, object]:
    """``OnPolicyUpdate`` and ``FusedPPOUpdate`` over twin ``PPOLoss``es (the same initial modules, fused Adam each)
    and a ``[8, 128]`` batch with what GAE reads: the recipe's update of one 1024-frame batch, both ways."""
    import copy

    from tensordict import TensorDict
    from torchrl.objectives import ValueEstimators

    from rlblocks.losses import OnPolicyUpdate, PPOLoss
    from rlblocks.losses.fused_ppo_update import FusedPPOUpdate
    from rlblocks.recipes.training import make_adam

    torch.manual_seed(0)
    actor, critic = make_modules()
    envs, steps = 8, FRAMES // 8
    g = torch.Generator().manual_seed(0)
    done = torch.rand(envs, steps, 1, generator=g) < 0.005
    batch = TensorDict({"observation": torch.randn(envs, steps, OBS, generator=g),
                        "next": {"observation": torch.randn(envs, steps, OBS, generator=g),
                                 "reward": torch.randn(envs, steps, 1, generator=g), "done": done,
                                 "terminated": torch.zeros_like(done)}}, [envs, steps])
    with torch.no_grad():
        actor(batch)
    updates = {}
    for name, cls in (("OnPolicyUpdate (--update plain)", OnPolicyUpdate), ("FusedPPOUpdate (--update fused)",
                                                                            FusedPPOUpdate)):
        loss = PPOLoss(copy.deepcopy(actor), copy.deepcopy(critic), clip_epsilon=0.2, entropy_coeff=0.0,
                       critic_coeff=0.5, loss_critic_type="l2", normalize_advantage=True, functional=False)
        loss.make_value_estimator(ValueEstimators.GAE, gamma=0.9, lmbda=0.95)
        updates[name] = cls(loss, make_adam(loss.parameters(), lr=1e-3, eps=1e-5), epochs=10,
                            minibatch_size=MINIBATCH, max_grad_norm=0.5)
    return updates, batch


def whole_steps(repeats: int) -> str:
    """CPU time per minibatch step of the whole update (GAE once, then forward, backward, clip, Adam per step),
    ``OnPolicyUpdate`` against ``FusedPPOUpdate``, rotated rounds; the median of the per-round ratios."""
    updates, batch = make_updates()
    names = list(updates)
    for update in updates.values():
        update(batch.clone())  # warm-up (creates the optimizers' state)
    per_step = FRAMES // MINIBATCH * 10
    times = {name: [] for name in names}
    load_before = os.getloadavg()[0]
    for r in range(repeats):
        for name in names[r % 2:] + names[: r % 2]:
            data = batch.clone()
            t = time.process_time()
            updates[name](data)
            times[name].append((time.process_time() - t) / per_step * 1e6)
    ref = times[names[0]]
    lines = [f"Load average before: {load_before:.1f}, after: {os.getloadavg()[0]:.1f}; {repeats} rounds of one "
             f"{FRAMES}-frame update ({per_step} steps of {MINIBATCH}), 1 thread", "",
             "| update (GAE + 10 epochs; per step: forward, backward, clip, Adam) | CPU us / step (median) | min | "
             f"vs {names[0]} (median of per-round ratios) |", "|---|---|---|---|"]
    for name in names:
        ratio = statistics.median(t / q for t, q in zip(times[name], ref, strict=True))
        lines.append(f"| {name} | {statistics.median(times[name]):.0f} | {min(times[name]):.0f} | {ratio:.3f} |")
    return "\n".join(lines)


def count_instructions(which: str, updates: int) -> str:
    """Run ``updates`` whole updates of one kind (``plain`` / ``fused``) with callgrind's instrumentation switched on
    around them only (``callgrind_control -i on/off``; run under ``valgrind --tool=callgrind --instr-atstart=no``):
    callgrind's "Collected" total / ``updates`` is the instruction count of one update, start-up excluded."""
    import subprocess

    updates_by_kind, batch = make_updates()
    update = next(u for name, u in updates_by_kind.items() if name.startswith(
        "OnPolicyUpdate" if which == "plain" else "FusedPPOUpdate"))
    update(batch.clone()), update(batch.clone())  # warm-up
    data = [batch.clone() for _ in range(updates)]
    subprocess.run(["callgrind_control", "-i", "on", str(os.getpid())], capture_output=True, check=False)
    for d in data:
        update(d)
    subprocess.run(["callgrind_control", "-i", "off", str(os.getpid())], capture_output=True, check=False)
    return f"{updates} {which} updates counted: divide callgrind's 'Collected' by {updates}"


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15, help="timed rounds per loss (median printed)")
    parser.add_argument("--steps", type=int, default=200, help="minibatch steps per round")
    parser.add_argument("--baseline", default=None, help="root of another rlblocks checkout to time beside this one")
    parser.add_argument("--whole-step", action="store_true",
                        help="time the whole update per minibatch step instead: OnPolicyUpdate vs FusedPPOUpdate")
    parser.add_argument("--count", choices=("plain", "fused"), default=None,
                        help="under valgrind --tool=callgrind --instr-atstart=no: instrument only --repeats whole "
                             "updates of this kind")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.steps < 1:
        parser.error("--repeats and --steps must be >= 1")
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    if args.count:
        text = count_instructions(args.count, args.repeats)
        print(text)
        return text
    if args.whole_step:
        text = whole_steps(args.repeats)
        print(text)
        return text
    baseline = load_package_copy(args.baseline) if args.baseline else None
    losses, minibatches = make_losses(baseline, f"baseline {args.baseline}")
    for loss in losses.values():
        run_steps(loss, minibatches, 20)  # warm-up
    times = {name: [] for name in losses}
    names = list(losses)
    load_before = os.getloadavg()[0]
    for r in range(args.repeats):
        for name in names[r % len(names):] + names[: r % len(names)]:
            t = time.process_time()
            run_steps(losses[name], minibatches, args.steps)
            times[name].append((time.process_time() - t) / args.steps * 1e6)
    med = {name: statistics.median(v) for name, v in times.items()}
    ref = times[names[0]]  # the ratio to the first loss within each round, then its median: drifts of load cancel
    ratio = {name: statistics.median(t / r for t, r in zip(v, ref, strict=True)) for name, v in times.items()}
    lines = [f"Load average before: {load_before:.1f}, after: {os.getloadavg()[0]:.1f}; {args.repeats} rounds x "
             f"{args.steps} steps, 1 thread", "", f"| loss (forward + backward, {MINIBATCH} samples) | CPU us / step "
             f"(median) | min | vs {names[0]} (median of per-round ratios) |", "|---|---|---|---|"]
    lines += [f"| {name} | {med[name]:.0f} | {min(times[name]):.0f} | {ratio[name]:.3f} |" for name in names]
    text = "\n".join(lines)
    print(text)
    return text


if __name__ == "__main__":
    main()
