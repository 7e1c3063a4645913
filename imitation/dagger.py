"""DAgger (Ross, Gordon & Bagnell 2011): roll out a learner/expert mixture, label the visited states with the
expert, aggregate, retrain.

"A Reduction of Imitation Learning and Structured Prediction to No-Regret Online Learning" (AISTATS 2011),
Algorithm 3.1. With ``D`` the aggregate data set and ``pi_hat_1`` the initial learner, round ``i`` runs

    ``pi_i = beta_i pi* + (1 - beta_i) pi_hat_i``      (the expert acts with probability ``beta_i``, per step)
    ``D_i = {(s, pi*(s)) : s visited by pi_i}``,   ``D <- D u D_i``,   ``pi_hat_{i+1} = argmin_pi E_D[l(s, pi)]``

with ``beta_i = p^{i-1}`` or ``beta_i = 1[i = 1]`` in the paper. Training on the learner's own state distribution
turns BC's ``O(eps T^2)`` compounding error into ``O(eps T)`` (their Theorem 3.2 and Section 4).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rlblocks.collectors.dagger import ExpertRelabel, expert_action

from .bc import BCLoss, train_bc

__all__ = ["MixturePolicy", "aggregate", "beta_schedule", "dagger", "evaluate_policy", "labels_to_reach", "reaches"]


def beta_schedule(beta: float | Sequence[float] | Callable[[int], float]) -> Callable[[int], float]:
    """``beta_i`` for rounds ``i = 0, 1, ...``: a float ``p`` gives ``p^i`` (the paper's ``p^{i-1}`` counted from
    1, so round 0 is the expert's; ``p = 0`` is the paper's ``1[i = 1]``), a sequence its ``i``-th entry (the last
    one after its end), a callable itself. With demonstrations in the buffer already, ``[0.0]`` lets the learner
    act from the first round."""
    if callable(beta):
        return beta
    if isinstance(beta, (int, float)):
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must lie in [0, 1]; got {beta}")
        return lambda i: float(beta) ** i
    values = [float(b) for b in beta]
    if not values or any(not 0.0 <= b <= 1.0 for b in values):
        raise ValueError(f"a beta schedule needs values in [0, 1]; got {values}")
    return lambda i: values[min(i, len(values) - 1)]


class MixturePolicy(TensorDictModuleBase):
    """``pi = beta pi* + (1 - beta) pi_hat``: per step and per env, the expert acts with probability ``beta``.

    Writes ``action_key`` and a boolean ``flag_key`` ``[*B, 1]`` (True where the expert acted). Only the module
    that acts somewhere is run (neither is queried at ``beta`` 0 or 1 for the other). ``beta`` is a plain
    attribute, set between rounds.

    Args:
        policy: the learner (a TensorDictModule writing ``action_key``).
        expert: a TensorDictModule or callable on TensorDicts (see :func:`rlblocks.collectors.dagger.expert_action`).
        beta: the expert's probability, in [0, 1].
    """

    def __init__(self, policy: TensorDictModuleBase, expert, beta: float = 0.0, *, action_key: NestedKey = "action",
                 flag_key: NestedKey = "expert_acted"):
        super().__init__()
        self.policy, self.expert, self.beta = policy, expert, float(beta)
        self.action_key, self.flag_key = action_key, flag_key
        self.in_keys = list(dict.fromkeys([*policy.in_keys, *getattr(expert, "in_keys", [])]))
        self.out_keys = [action_key, flag_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta must lie in [0, 1]; got {self.beta}")
        shape, device = tensordict.batch_size, tensordict.device
        coin = torch.rand(shape, device=device) < self.beta if 0.0 < self.beta < 1.0 else \
            torch.full(shape, self.beta >= 1.0, dtype=torch.bool, device=device)
        if not coin.all():
            action = self.policy(tensordict.select(*self.policy.in_keys)).get(self.action_key)
        if coin.any():
            expert = expert_action(self.expert, tensordict, self.action_key)
            action = expert if coin.all() else torch.where(coin.reshape(*shape, *(1,) * (expert.dim() - len(shape))),
                                                           expert.to(action.dtype), action)
        tensordict.set(self.action_key, action)
        tensordict.set(self.flag_key, coin.unsqueeze(-1))
        return tensordict


def aggregate(buffer: ReplayBuffer, frames: TensorDictBase, *, required: Sequence[NestedKey] = ()) -> int:
    """``D <- D u D_i``: write ``frames`` (any batch shape) into ``buffer`` in the buffer's own layout.

    A non-empty buffer (e.g. from ``load_lerobot(..., capacity=...)``) keeps its entries: the frames' other
    entries are dropped, those they lack are zero (``episode`` continues the stored ids from the collector's
    ``traj_ids``). Raises if a ``required`` entry is missing or the buffer would overwrite old data.
    Returns the number of frames written.
    """
    frames = frames.reshape(-1)
    present = set(frames.keys(include_nested=True, leaves_only=True))
    missing = [k for k in required if k not in present]
    if missing:
        raise KeyError(f"the collected frames lack {missing} (have {sorted(map(str, present))}): the env and the "
                       "buffer disagree on keys; rename with load_lerobot(key_map=...) or the env's transforms")
    n, size = frames.shape[0], len(buffer)
    capacity = buffer.storage.max_size
    if size + n > capacity:
        raise ValueError(f"the buffer holds {size} of {capacity} frames and DAgger adds {n}: it would overwrite "
                         "the oldest; give it room (load_lerobot(..., capacity=...) or a larger storage)")
    if size == 0:
        buffer.extend(frames.exclude("collector"))
        return n
    stored = buffer.storage[:size]
    out = stored[:1].expand(n).clone().zero_()
    for key in out.keys(include_nested=True, leaves_only=True):
        if key in present:
            value = frames.get(key)
            if value.shape[1:] != out.get(key).shape[1:]:
                raise ValueError(f"{key!r}: the buffer stores shape {tuple(out.get(key).shape[1:])}, the env writes "
                                 f"{tuple(value.shape[1:])}")
            out.set(key, value.to(device=out.device, dtype=out.get(key).dtype))
    if "episode" in out.keys() and ("collector", "traj_ids") in present:
        traj = frames.get(("collector", "traj_ids")).to(out.device)
        out.set("episode", (traj - traj.min() + stored.get("episode").max() + 1).to(out.get("episode").dtype))
    buffer.extend(out)
    return n


def evaluate_policy(env: EnvBase, policy, *, episodes: int = 10, max_steps: int = 1000,
                    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC) -> TensorDict:
    """Roll ``policy`` out for ``episodes`` episodes; returns ``return``, ``length`` and (when the env writes
    ``("next", "success")``) ``success`` (at the episode's last step, gymnasium-robotics' convention), each
    ``[episodes]``. A batched env runs ``max_steps`` steps per batch and contributes each sub-env's first episode.
    """
    rows = []
    with torch.no_grad(), set_exploration_type(exploration_type):
        while sum(r.shape[0] for r in rows) < episodes:
            td = env.rollout(max_steps, policy, break_when_any_done=env.batch_size.numel() == 1)
            td = td.reshape(-1, td.shape[-1])
            done = td.get(("next", "done")).reshape(td.shape).clone()
            done[:, -1] = True
            last = done.float().argmax(-1)
            mask = torch.arange(td.shape[1], device=done.device) <= last.unsqueeze(-1)
            reward = td.get(("next", "reward")).reshape(td.shape)
            row = TensorDict({"return": (reward * mask).sum(-1), "length": last + 1}, batch_size=[td.shape[0]])
            if ("next", "success") in td.keys(include_nested=True):
                success = td.get(("next", "success")).reshape(td.shape)
                row.set("success", success.gather(-1, last.unsqueeze(-1)).squeeze(-1).bool())
            rows.append(row.cpu())
    return torch.cat(rows)[:episodes]


def reaches(successes: int, episodes: int, target: float, *, reference: float = 1.0) -> bool:
    """Whether ``successes`` of ``episodes`` reach ``target`` (a fraction, e.g. 0.95) of ``reference`` (a success
    rate, e.g. the expert's), compared in whole successes: ``successes >= ceil(target * reference * episodes)``
    with the product rounded to 6 decimals first, so a float32 ``0.95`` (0.949999988) or ``95 / 100`` both count
    19 of 20 as 95% and 18 of 20 as not."""
    if episodes <= 0 or not 0 <= successes <= episodes:
        raise ValueError(f"need 0 <= successes <= episodes and episodes > 0; got {successes} of {episodes}")
    if not (0.0 <= target <= 1.0 and 0.0 <= reference <= 1.0):
        raise ValueError(f"target and reference are fractions in [0, 1]; got {target}, {reference}")
    return int(successes) >= math.ceil(round(float(target) * float(reference) * episodes, 6))


def labels_to_reach(labels: Sequence[int], success_rates: Sequence[float], episodes: int, target: float, *,
                    reference: float = 1.0) -> int | None:
    """The fewest ``labels`` whose success rate (over ``episodes`` episodes) :func:`reaches` ``target`` of
    ``reference``; None if none does. Rates are turned back into counts (``round(rate * episodes)``), so float32
    rates compare exactly."""
    for n, rate in zip(labels, success_rates, strict=True):
        if reaches(round(float(rate) * episodes), episodes, target, reference=reference):
            return int(n)
    return None


def dagger(env: EnvBase, policy: TensorDictModuleBase, expert, buffer: ReplayBuffer, *, rounds: int,
           beta: float | Sequence[float] | Callable[[int], float] = 0.5, frames_per_round: int = 1000,
           train_steps: int | None = None, train_epochs: float | None = None,
           optimizer: torch.optim.Optimizer | None = None, lr: float = 1e-3, batch_size: int = 256,
           loss_module=None, initial_train: bool = True, eval_episodes: int = 0, eval_max_steps: int = 1000,
           eval_env: EnvBase | None = None,
           exploration_type: ExplorationType = ExplorationType.DETERMINISTIC, action_key: NestedKey = "action",
           collector_kwargs: dict | None = None, progress: bool = True, backend: str = "direct", workers: int = 1,
           make_env: Callable[[], EnvBase] | None = None, seed: int | None = None) -> TensorDict:
    """Run DAgger (module docstring) and return per-round metrics.

    Each round builds a collector running :class:`MixturePolicy` with ``beta_i`` for ``frames_per_round`` frames (a
    :class:`torchrl.collectors.Collector` over ``env``, or with ``backend="process"`` / ``"ray"``
    :func:`rlblocks.collectors.make_collector`'s ``workers`` over ``make_env``), relabels them in this process with
    :class:`~rlblocks.collectors.dagger.ExpertRelabel`, :func:`aggregate` s them into ``buffer`` and retrains
    ``policy`` with :func:`train_bc` (warm-started: the same parameters and optimizer throughout).

    Args:
        env: a TorchRL env whose observations the policy and the expert read (e.g.
            :func:`rlblocks.envs.goal_env.make_goal_env`); it is reused and not closed.
        policy: the learner; trained in place.
        expert: a TensorDictModule or callable on TensorDicts writing ``action_key``.
        buffer: the aggregate data set ``D``: empty, or initial demonstrations (e.g.
            ``load_lerobot(root, key_map={"observation.state": "observation"}, capacity=...)``) with room for
            ``rounds * frames_per_round`` more frames.
        rounds: DAgger iterations. beta: see :func:`beta_schedule` (default ``p = 0.5``: ``1, 0.5, 0.25, ...``).
        frames_per_round: frames collected (and labelled) per round.
        train_steps, train_epochs: the training budget per round (see :func:`train_bc`; default 500 steps).
        optimizer, lr, batch_size, loss_module: passed to :func:`train_bc` (default ``BCLoss(policy)``).
        initial_train: with initial data, first train on it alone (the BC baseline, reported as round 0).
        eval_episodes, eval_max_steps: evaluate the learner after each training (:func:`evaluate_policy`).
        eval_env: the env evaluated on (default ``env``; e.g. a batched copy, so evaluation runs in one rollout).
        exploration_type: how the learner acts in the collector (default deterministic, as in the paper).
        collector_kwargs: extra ``Collector`` arguments.
        backend, workers: where the rounds are collected (:func:`rlblocks.collectors.make_collector`; default
            ``"direct"``: this process, over ``env``). make_env: builds one env per worker (needed unless
            ``backend="direct"``). seed: with ``make_env``, round ``i``'s workers are seeded from ``seed + i``.

    Returns:
        a TensorDict ``[R]`` (``R = rounds``, plus the round-0 BC row with initial data and ``initial_train``) of
        ``round``, ``beta`` (NaN for round 0), ``labels`` (expert labels in ``D`` so far, cumulative: the initial
        frames plus every relabelled one), ``new_labels``, ``expert_fraction`` (share of collected steps the
        expert acted), ``bc_loss`` (mean training loss over the round's last 10% of steps), and with
        ``eval_episodes`` also ``eval_return`` and, if the env reports it, ``success_rate``.
    """
    from torchrl.collectors import Collector  # imported here: importing collectors is slow and warns

    from rlblocks.collectors.build import check_backend, make_collector

    if rounds < 0 or frames_per_round <= 0:
        raise ValueError(f"rounds must be >= 0 and frames_per_round > 0; got {rounds}, {frames_per_round}")
    check_backend(backend, workers)
    if backend != "direct" and make_env is None:
        raise ValueError(f"backend {backend!r} builds its envs in the workers: pass make_env (a function returning "
                         "one env), or backend='direct'")
    if train_steps is None and train_epochs is None:
        train_steps = 500
    schedule = beta_schedule(beta)
    loss_module = BCLoss(policy) if loss_module is None else loss_module
    optimizer = torch.optim.Adam(policy.parameters(), lr=lr) if optimizer is None else optimizer
    label_key = loss_module.tensor_keys.action if hasattr(loss_module, "tensor_keys") else action_key
    relabel = ExpertRelabel(expert, action_key=action_key, label_key=label_key)
    mixture = MixturePolicy(policy, expert, action_key=action_key)
    required = list(dict.fromkeys([*policy.in_keys, label_key]))
    initial = len(buffer)
    rows = []

    def finish(row: dict, desc: str) -> None:
        m = train_bc(policy, buffer, steps=train_steps, epochs=train_epochs, optimizer=optimizer,
                     batch_size=batch_size, loss_module=loss_module, progress=progress, desc=desc)
        tail = max(1, math.ceil(0.1 * m.shape[0]))
        row["bc_loss"] = m["loss"][-tail:].mean()
        if eval_episodes > 0:
            ev = evaluate_policy(env if eval_env is None else eval_env, policy, episodes=eval_episodes,
                                 max_steps=eval_max_steps)
            row["eval_return"] = ev["return"].float().mean()
            if "success" in ev.keys():
                row["success_rate"] = ev["success"].float().mean()
        ints = ("round", "labels", "new_labels")
        rows.append(TensorDict({k: torch.as_tensor(v, dtype=torch.int64 if k in ints else torch.float32)
                                for k, v in row.items()}, []))

    if initial > 0 and initial_train:
        finish(dict(round=0, beta=math.nan, labels=initial, new_labels=initial, expert_fraction=1.0), "bc round 0")
    for i in range(rounds):
        mixture.beta = float(schedule(i))
        if backend == "direct":
            collector = Collector(env, mixture, frames_per_batch=frames_per_round, total_frames=frames_per_round,
                                  exploration_type=exploration_type, **(collector_kwargs or {}))
        else:  # the workers get the mixture (learner weights and beta of this round) when the collector is built
            collector = make_collector(make_env, mixture, frames_per_batch=frames_per_round,
                                       total_frames=frames_per_round, backend=backend, workers=workers,
                                       seed=None if seed is None else seed + i, exploration_type=exploration_type,
                                       **(collector_kwargs or {}))
        try:
            batch = relabel(next(iter(collector)))  # in this process: relabel counts the labels
        finally:
            if backend == "direct":
                collector.shutdown(close_env=False)
            else:
                collector.shutdown()
        n = aggregate(buffer, batch, required=required)
        acted = batch.get(mixture.flag_key).float().mean()
        finish(dict(round=i + 1, beta=mixture.beta, labels=initial + relabel.labels, new_labels=n,
                    expert_fraction=acted), f"dagger round {i + 1}")
    return torch.stack(rows) if rows else TensorDict({}, [0])
