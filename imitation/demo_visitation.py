"""Expert visitation from demonstrations, for tabular inverse RL (:mod:`rlblocks.imitation.maxent_irl`).

``rho_E(s, a)``: the normalised discounted occupancy or the expected discounted counts of the expert's state-action
pairs, estimated from demonstrations (a TensorDict with ``observation`` as a state index or one-hot, ``action`` and
``("next", "done")``, batch ``[N]`` or ``[E, T]``; a TorchRL replay buffer holding one; a list of such trajectories
or of ``(states, actions)`` pairs), or computed exactly for a known policy; and the feature expectations
``f_E = sum_{s,a} rho_E(s,a) phi(s,a)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torch import Tensor

from ..planning.soft import state_action_visitation
from ..planning.tabular import TabularMDP

__all__ = ["empirical_visitation", "expert_feature_expectations", "expert_occupancy"]


def _index(x: Tensor, n: int, what: str) -> Tensor:
    x = torch.as_tensor(x)
    if (x.dtype.is_floating_point or x.dtype == torch.bool) and x.dim() >= 1 and x.shape[-1] == n:
        x = x.argmax(-1)  # one-hot
    elif x.dim() >= 1 and x.shape[-1] == 1:
        x = x.squeeze(-1)
    x = x.long()
    if x.numel() and (x.min() < 0 or x.max() >= n):
        raise ValueError(f"{what} indices must lie in [0, {n}); got min {int(x.min())}, max {int(x.max())}")
    return x


def _rows(demos, keys) -> list[tuple[Tensor, Tensor, Tensor, Tensor]]:
    """``(states, actions, next_done, valid)`` rows, each a 1-D run of consecutive steps."""
    obs_key, act_key, done_key, mask_key = keys
    if isinstance(demos, TensorDictBase):
        if demos.batch_dims == 0 or demos.batch_dims > 2:
            raise ValueError(f"a demonstration TensorDict needs batch [N] or [E, T]; got {tuple(demos.batch_size)}")
        td = (demos.reshape(1, -1) if demos.batch_dims == 1 else demos).cpu()
        n = td.batch_size
        s, a = td.get(obs_key), td.get(act_key)
        done = td.get(done_key, None)
        done = torch.zeros(n, dtype=torch.bool) if done is None else done.reshape(*n, -1)[..., 0].bool()
        valid = torch.ones(n, dtype=torch.bool)
        stale = td.get("done", None)  # TorchRL's root "done": the step starts from an ended, not-reset episode
        if stale is not None:
            valid = valid & ~stale.reshape(*n, -1)[..., 0].bool()
        if mask_key is not None:
            valid = valid & td.get(mask_key).reshape(*n, -1)[..., 0].bool()
        return [(s[i], a[i], done[i], valid[i]) for i in range(n[0])]
    if hasattr(demos, "storage") and hasattr(demos, "__len__"):  # a TorchRL ReplayBuffer: its rows in storage order
        return _rows(demos.storage[: len(demos)], keys)
    if isinstance(demos, Sequence) and len(demos) > 0:
        rows = []
        for traj in demos:
            if isinstance(traj, TensorDictBase):
                rows += _rows(traj, keys)
            else:
                s, a = (torch.as_tensor(x) for x in traj)
                done = torch.zeros(len(a), dtype=torch.bool)
                rows.append((s, a, done, torch.ones_like(done)))
        return rows
    raise TypeError(
        "demonstrations must be a TensorDict, a TorchRL ReplayBuffer, a non-empty list of trajectories "
        f"(TensorDicts or (states, actions) pairs) or a visitation tensor; got {type(demos).__name__}"
    )


def empirical_visitation(
    demonstrations,
    num_states: int,
    num_actions: int,
    *,
    gamma: float = 1.0,
    discounted: bool = False,
    horizon: int | None = None,
    observation_key="observation",
    action_key="action",
    done_key=("next", "done"),
    mask_key=None,
    first_episode_only: bool = False,
) -> Tensor:
    """The expert visitation ``rho_E [S, A]`` estimated from demonstrations, averaged over episodes.

    Each step ``t`` of an episode adds ``w_t = gamma^t`` (counts, matching the finite-horizon visitation) or
    ``(1 - gamma) gamma^t`` (``discounted=True``, matching the normalised occupancy) to its ``(s_t, a_t)``;
    steps with ``t >= horizon`` are dropped. Episodes end after a step whose ``done_key`` is set; a run's trailing
    steps without one count as an episode cut short (for discounted estimates make them long: the bias is
    ``gamma^length``). Steps starting from an already ended state (TorchRL's root ``"done"`` set, as
    a reset never cleared) and steps with ``mask_key`` false are skipped. ``first_episode_only`` keeps only each
    run's first episode: pass it for ``env.rollout(..., break_when_all_done=True)``, whose finished rows repeat
    their last step (``("next", "done")`` set) until every row is done.
    """
    rows = _rows(demonstrations, (observation_key, action_key, done_key, mask_key))
    dtype = torch.float64
    out = torch.zeros(num_states * num_actions, dtype=dtype)
    episodes = 0
    for s, a, done, valid in rows:
        valid = valid.cpu()
        s, a = _index(s.cpu(), num_states, "state")[valid], _index(a.cpu(), num_actions, "action")[valid]
        done = done.cpu()[valid]
        if s.numel() == 0:
            continue
        end = done.clone()
        end[-1] = True
        ep = torch.cumsum(end.long(), 0) - end.long()  # episode of each step
        first = torch.zeros(int(ep[-1]) + 1, dtype=torch.long).scatter_reduce(
            0, ep, torch.arange(len(ep)), "amin", include_self=False
        )
        t = torch.arange(len(ep)) - first[ep]
        w = torch.as_tensor(gamma, dtype=dtype) ** t.to(dtype) * ((1 - gamma) if discounted else 1.0)
        keep = t < horizon if horizon is not None else torch.ones_like(t, dtype=torch.bool)
        if first_episode_only:
            keep = keep & (ep == 0)
        out.index_add_(0, (s * num_actions + a)[keep], w[keep])
        episodes += 1 if first_episode_only else int(ep[-1]) + 1
    if episodes == 0:
        raise ValueError("the demonstrations hold no valid step (check observation_key / action_key / mask_key)")
    return (out / episodes).reshape(num_states, num_actions)


def _feature_expectations(visitation: Tensor, features: Tensor) -> Tensor:
    if features.dim() == 2:  # state features [S, F]
        return visitation.sum(-1) @ features
    return torch.einsum("sa,saf->f", visitation, features)


def expert_feature_expectations(
    demonstrations, features: Tensor, *, num_actions: int | None = None, **kwargs
) -> Tensor:
    """``f_E = sum_{s,a} rho_E(s,a) phi(s,a)`` from demonstrations; ``features`` is ``[S, F]`` (state) or
    ``[S, A, F]``; ``num_actions`` is needed with state features; ``kwargs`` go to :func:`empirical_visitation`."""
    S = features.shape[0]
    A = features.shape[1] if features.dim() == 3 else num_actions
    if A is None:
        raise ValueError("state features [S, F] do not tell the number of actions: pass num_actions=")
    rho = empirical_visitation(demonstrations, S, A, **kwargs).to(features)
    return _feature_expectations(rho, features)


def expert_occupancy(mdp: TabularMDP, policy: Tensor, *, horizon: int | None = None, episodic: bool = True) -> Tensor:
    """The exact expert visitation of a known ``policy`` (for tests and oracles): the normalised discounted
    occupancy, or the expected discounted counts over ``horizon`` steps (see
    :func:`rlblocks.planning.state_action_visitation`)."""
    return state_action_visitation(mdp, policy, horizon=horizon, episodic=episodic)
