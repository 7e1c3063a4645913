"""Run a bandit agent against a bandit env and record cumulative regret.

For a batch ``[*B]`` of instances and ``mu*_t = max_a mu_{a,t}`` (Lattimore & Szepesvari 2020, ch. 4):

* expected (pseudo-)regret ``R_t = sum_{s <= t} (mu*_s - mu_{a_s,s})`` (non-decreasing, the quantity of the bounds);
* realized regret ``sum_{s <= t} (mu*_s - r_s)`` (the same plus zero-mean noise).

``run_bandit`` has two paths that give the same actions from the same seeds: a tight tensor loop over
``agent.select`` / ``env.pull`` / ``agent.observe`` (the default, no TensorDict or Collector overhead) and
``use_collector=True``, which drives the agent as the policy of a ``torchrl.collectors.Collector`` (one env step per
batch, ``agent.update(batch)`` after each) and reads the regret from ``("next", "optimal_mean")`` and
``("next", "chosen_mean")``. By hand, that path is::

    from torchrl.collectors import Collector
    env, agent = BanditEnv.with_gap(10, 0.1, (64,), seed=0), UCB1(10, (64,))
    collector = Collector(env, agent, frames_per_batch=64, total_frames=64 * 1000,
                          auto_register_policy_transforms=False)
    for batch in collector:  # [64, 1]: one round of every instance
        agent.update(batch)  # reads "action" and ("next", "reward")
        regret += (batch["next", "optimal_mean"] - batch["next", "chosen_mean"]).sum((-2, -1))

A Collector calls its policy once while it is built (a dry run), which advances a stochastic agent's generator;
``run_bandit`` restores the generator's state after it so that both paths draw the same numbers.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

__all__ = ["run_bandit"]


def _check(env, agent, steps: int, record_every: int) -> None:
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be an int >= 1; got {steps!r}")
    if not isinstance(record_every, int) or not 1 <= record_every <= steps:
        raise ValueError(f"record_every must be an int in [1, steps={steps}]; got {record_every!r}")
    if tuple(agent.batch_size) != tuple(env.batch_size) or agent.num_arms != env.num_arms:
        raise ValueError(f"agent (batch_size {tuple(agent.batch_size)}, {agent.num_arms} arms) does not match env "
                         f"(batch_size {tuple(env.batch_size)}, {env.num_arms} arms): build it with "
                         f"num_arms=env.num_arms, batch_size=env.batch_size")
    if agent.uses_context != (env.context is not None):
        raise ValueError(f"{type(agent).__name__} {'needs' if agent.uses_context else 'ignores'} a context but "
                         f"{type(env).__name__} {'has none' if env.context is None else 'provides one'}")


@torch.no_grad()
def run_bandit(env, agent, steps: int, *, record_every: int = 1, learn: bool = True, use_collector: bool = False,
               progress: bool | None = None, num_threads: int | None = None) -> TensorDict:
    """Play ``steps`` rounds of ``agent`` on ``env`` (reset first; the agent is not reset) and record the regret.

    Args:
        env: a ``BanditEnv`` or ``ContextualBanditEnv`` (anything with ``pull``, ``context``, ``batch_size``).
        agent: a ``BanditAgent`` built with ``batch_size=env.batch_size`` and ``num_arms=env.num_arms``.
        steps: rounds ``T``.
        record_every: record the running sums after every ``record_every`` rounds (``N = steps // record_every``
            records; a 1e6-step run with ``record_every=1000`` keeps 1000).
        learn: call ``agent.observe`` (``agent.update`` on the Collector path) after each round; False evaluates a
            frozen agent.
        use_collector: drive the agent through ``torchrl.collectors.Collector`` instead of the tensor loop.
        progress: a tqdm bar; ``None`` shows one when ``steps >= 100_000``.
        num_threads: torch's intra-op threads during the loop (restored after). A step is a few dozen small ops, which
            threads only slow down; on a busy CPU by 10x or more, so pass ``num_threads=1`` there.

    Returns:
        A TensorDict of batch ``[*B, N]`` with ``step`` (rounds played at the record), ``regret`` (cumulative expected
        regret), ``realized_regret`` and ``reward`` (cumulative reward), all float except ``step`` (int64).
    """
    _check(env, agent, steps, record_every)
    threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    try:
        return _run(env, agent, steps, record_every, learn, use_collector, progress)
    finally:
        torch.set_num_threads(threads)


def _run(env, agent, steps, record_every, learn, use_collector, progress) -> TensorDict:
    b, dev = tuple(env.batch_size), env.device
    n_rec = steps // record_every
    records = torch.zeros((n_rec, 3, *b), dtype=torch.float64, device=dev)  # running sums of mu*_t, mu_{a_t,t}, r_t
    sums = torch.zeros((3, *b), dtype=torch.float64, device=dev)
    bar = tqdm(total=steps, desc=f"{type(agent).__name__}", disable=not (steps >= 100_000 if progress is None
                                                                         else progress))
    if use_collector:
        _collector_loop(env, agent, steps, record_every, learn, records, sums, bar)
    else:
        _tensor_loop(env, agent, steps, record_every, learn, records, sums, bar)
    bar.close()
    step = torch.arange(1, n_rec + 1, device=dev) * record_every
    optimal, chosen, reward = records.movedim(0, -1).unbind(0)  # each [*B, N]
    out = {"regret": optimal - chosen, "realized_regret": optimal - reward, "reward": reward}
    out["step"] = step.expand(*b, n_rec)
    return TensorDict(out, batch_size=(*b, n_rec), device=dev)


def _tensor_loop(env, agent, steps, record_every, learn, records, sums, bar) -> None:
    """The fast path: per round one ``select``, one ``pull``, one ``observe`` and one copy of (mu*, mu_a, r) into a
    block of rounds; a block ends when full or at a recorded round, and is added to the float64 running sums with
    one sum over its rounds."""
    env.reset()
    select, pull, observe = agent.select, env.pull, agent.observe
    rows = max(1, min(steps, 256, (1 << 22) // (3 * max(1, math.prod(env.batch_size)))))  # at most 4M numbers
    block = views = None
    tick = max(1, min(10_000, steps // 100))
    j = 0
    for t in range(steps):
        context = env.context
        action = select(context)
        reward, chosen, optimal = pull(action)
        if learn:
            observe(action, reward, context)
        if block is None:  # in the dtype of what the env returns
            dtype = torch.promote_types(torch.promote_types(optimal.dtype, chosen.dtype), reward.dtype)
            block = torch.empty((rows, 3, *env.batch_size), dtype=dtype, device=sums.device)
            views = block.unbind(0)
        torch.stack((optimal, chosen, reward), out=views[j])
        j += 1
        recorded = (t + 1) % record_every == 0
        if j == rows or recorded or t + 1 == steps:
            sums.add_(block[:j].sum(0, dtype=sums.dtype))
            if recorded:
                records[(t + 1) // record_every - 1] = sums
            j = 0
        if (t + 1) % tick == 0:
            bar.update(tick)


def _collector_loop(env, agent, steps, record_every, learn, records, sums, bar) -> None:
    from torchrl.collectors import Collector  # imported here: TorchRL's collectors warn on import

    frames = math.prod(env.batch_size)
    state = agent.generator.get_state()
    collector = Collector(env, agent, frames_per_batch=frames, total_frames=frames * steps,
                          auto_register_policy_transforms=False)  # a bandit agent needs no InitTracker
    agent.generator.set_state(state)  # the Collector calls the policy once at construction: discard its draws
    try:
        for t, batch in enumerate(collector):  # batch [*B, 1]: one round
            if learn:
                agent.update(batch)
            nxt = batch["next"]
            optimal, chosen, reward = (nxt[k][..., 0, 0] for k in ("optimal_mean", "chosen_mean", "reward"))
            sums.add_(torch.stack((optimal, chosen, reward)))
            if (t + 1) % record_every == 0:
                records[(t + 1) // record_every - 1] = sums
            bar.update(1)
    finally:
        collector.shutdown()
