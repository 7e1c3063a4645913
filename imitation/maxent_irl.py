"""Tabular maximum (causal) entropy inverse reinforcement learning.

The expert is modelled as Boltzmann-rational for an unknown reward ``r_theta(s,a) = theta^T phi(s,a)`` (or a small
network of ``phi``, as in Wulfmeier et al. 2015, "Maximum entropy deep IRL"): it follows the soft-optimal policy
``pi_theta = softmax(Q_theta / tau)`` of :func:`rlblocks.planning.soft_value_iteration`. What is implemented is
the *maximum causal entropy* model (Ziebart 2010, PhD thesis, ch. 9-10; Ziebart, Bagnell & Dey 2013): the
backup takes ``E_{s'} V(s')``, for finite horizons and, with discounting, for the infinite horizon (Ziebart
et al. 2008's original Algorithm 1 backs up ``log E exp V(s')``; the two agree on deterministic dynamics).

Its log-likelihood of the expert's actions, ``sum_t gamma^t log pi_theta(a_t|s_t)`` in expectation over the
expert's trajectories, telescopes (``log pi = (Q - V) / tau`` and ``Q = r + gamma P V``) into the dual objective

    L(theta) = (1 / tau) [ <rho_E, r_theta> - c <mu, V_theta> ]        (c = 1 - gamma discounted, 1 finite)

where ``rho_E`` is the expert's state-action visitation: the normalised discounted occupancy ``d_E`` or the
expected discounted counts ``N_E`` over the horizon (exactly equal when ``rho_E`` is exact; an unbiased
estimate from sampled demonstrations). Since ``d(c <mu, V_theta>) / d r = rho_theta`` (the learner's visitation),

    dL / d r(s,a) = (rho_E(s,a) - rho_theta(s,a)) / tau,      dL / d theta = (f_E - f_theta) / tau,

with feature expectations ``f = sum_{s,a} rho(s,a) phi(s,a)``: the gradient is the feature-expectation gap, and a
neural reward backpropagates ``dL/dr`` through the network. L is concave in a linear ``theta``; at its maximum the
learner matches the expert's feature expectations (Abbeel & Ng 2004's condition) with maximal causal entropy.
A ``rho_E`` estimated from sampled demonstrations generally breaks the flow constraint
``rho(s') = mu(s') + gamma sum_{s,a} P(s'|s,a) rho(s,a)``, so expressive features cannot be matched exactly: the
feature gap then levels off at the sampling error and ``iterations`` ends the fit.

Demonstrations: a TensorDict (``observation`` state index or one-hot, ``action``, ``("next", "done")``) with
batch ``[N]`` or ``[E, T]``, a TorchRL replay buffer holding one, a list of such trajectories or of
``(states, actions)`` pairs, or a visitation tensor ``[S, A]`` (e.g. the exact ``rlblocks.planning.occupancy``
of a known expert). :func:`empirical_visitation` reads them into ``rho_E`` (the normalised discounted occupancy or
the expected discounted counts of the expert's state-action pairs, averaged over episodes) and
:func:`expert_feature_expectations` into ``f_E = sum_{s,a} rho_E(s,a) phi(s,a)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from ..planning.evaluation import occupancy
from ..planning.soft import soft_value_iteration
from ..planning.tabular_mdp import TabularMDP

__all__ = ["empirical_visitation", "expert_feature_expectations", "maxent_irl", "maxent_irl_objective"]


# ---------------------------------------------------------------- the expert's visitation from demonstrations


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


# ---------------------------------------------------------------- the objective and the fit


def maxent_irl_objective(
    mdp: TabularMDP,
    reward: Tensor,
    expert_visitation: Tensor,
    *,
    horizon: int | None = None,
    temperature: float = 1.0,
    episodic: bool = True,
    v0: Tensor | None = None,
) -> TensorDict:
    """The causal MaxEnt log-likelihood ``L`` of the module docstring and its gradient in the reward.

    ``reward`` broadcasts to ``[*B, S, A]``; differentiable (autograd runs through the soft backups), so
    ``torch.autograd.grad(out["log_likelihood"], theta)`` must equal ``phi^T grad_reward``.

    ``v0`` warm-starts the discounted solver (on a finite horizon it is the terminal value ``V_T``: leave it None).
    Returns a TensorDict with ``log_likelihood``, ``grad_reward`` (``(rho_E - rho_theta) / tau``, detached),
    ``visitation`` (``rho_theta``), ``policy``, ``value`` (the soft values).
    """
    solver = {} if horizon is not None else {"method": "value" if mdp.is_sparse else "policy", "tol": 1e-10}
    soft = soft_value_iteration(mdp, temperature=temperature, horizon=horizon, reward=reward, episodic=episodic,
                                v0=v0, **solver)
    rho = occupancy(mdp, soft["policy"].detach(), episodic=episodic)
    rho_e = expert_visitation.to(rho)
    v0_ = soft["value"] if horizon is None else soft["value"].select(len(mdp.batch_shape), 0)
    c = (1 - mdp.gamma) if horizon is None else torch.ones_like(mdp.gamma)
    r = reward.to(rho).expand(mdp.shape)
    ll = ((rho_e * r).sum((-1, -2)) - c * (mdp.initial * v0_).sum(-1)) / temperature
    return TensorDict({"log_likelihood": ll, "grad_reward": (rho_e - rho) / temperature, "visitation": rho,
                       "policy": soft["policy"], "value": soft["value"]}, batch_size=mdp.batch_shape)


def maxent_irl(
    mdp: TabularMDP,
    features: Tensor,
    demonstrations,
    *,
    reward_model: str | nn.Module = "linear",
    horizon: int | None = None,
    temperature: float = 1.0,
    episodic: bool = True,
    iterations: int = 500,
    optimizer: str = "adam",
    lr: float | None = None,
    tol: float = 1e-4,
    demo_kwargs: dict | None = None,
) -> TensorDict:
    """Fit ``r_theta`` by ascent on the causal MaxEnt log-likelihood (see the module docstring).

    Args:
        mdp: an unbatched TabularMDP; its transition model, ``gamma`` and ``initial`` are used, its ``R`` never.
        features: ``phi``: ``[S, F]`` for a state reward ``r(s)``, or ``[S, A, F]`` for ``r(s,a)``.
        demonstrations: the expert's data (see the module docstring) or its visitation ``[S, A]``.
        reward_model: ``"linear"`` (``theta`` starts at zero) or an ``nn.Module`` mapping ``[..., F]`` to
            ``[..., 1]`` or ``[...]`` (trained in place).
        horizon: None: discounted (infinite horizon, gamma < 1); else the finite horizon ``T``.
        temperature: the learner's ``tau``; a Boltzmann expert's temperature is absorbed into the reward's scale.
        iterations: the most gradient steps; stops earlier once ``feature_gap < tol`` (linear model) or
            ``occupancy_gap < tol`` (network: matching its input features says little about what it computes).
        optimizer: ``"adam"`` (default) or ``"sgd"`` (plain gradient ascent on ``L``). Default ``lr``: Adam 1.0 for
            the linear model (an Adam step moves each weight by about lr, and tabular weights must reach the scale
            of the reward over the expert's temperature: for a near-greedy expert that is tens), 0.03 for a
            network; SGD 10 discounted, 1 finite horizon (the visitations' scales are ``1`` and ``T``).
        demo_kwargs: keys and flags for :func:`empirical_visitation`.

    Returns:
        TensorDict: ``reward [S, A]``, ``policy`` (``[S, A]``, or ``[T, S, A]``), ``value``, ``visitation``,
        ``expert_visitation``, ``theta`` (linear model) and ``metrics``, a TensorDict over iterations with
        ``loss`` (``-L``), ``grad_norm`` (L2 over the parameters), ``feature_gap`` (``max_f |f_E - f_theta|``)
        and ``occupancy_gap`` (``max_{s,a} |rho_E - rho_theta|``, counts divided by ``T`` on a finite horizon).
    """
    if mdp.batch_shape:
        raise ValueError(f"maxent_irl takes one MDP; got batch_shape {tuple(mdp.batch_shape)}: loop over the batch")
    S, A = mdp.num_states, mdp.num_actions
    features = features.to(device=mdp.device, dtype=mdp.dtype)
    if features.dim() not in (2, 3) or features.shape[0] != S or (features.dim() == 3 and features.shape[1] != A):
        raise ValueError(f"features must be [S, F] or [S, A, F] with S={S}, A={A}; got {tuple(features.shape)}")
    if isinstance(demonstrations, Tensor):
        rho_e = demonstrations.to(device=mdp.device, dtype=mdp.dtype)
        if tuple(rho_e.shape) != (S, A):
            raise ValueError(f"a visitation tensor must be [S, A] = {(S, A)}; got {tuple(rho_e.shape)}")
    else:
        rho_e = empirical_visitation(demonstrations, S, A, gamma=float(mdp.gamma), discounted=horizon is None,
                                     horizon=horizon, **(demo_kwargs or {})).to(device=mdp.device, dtype=mdp.dtype)
    if reward_model == "linear":
        theta = torch.zeros(features.shape[-1], dtype=mdp.dtype, device=mdp.device, requires_grad=True)
        params, model = [theta], (lambda phi: phi @ theta)
    elif isinstance(reward_model, nn.Module):
        theta, params = None, list(reward_model.parameters())
        def model(phi):
            out = reward_model(phi.to(params[0].dtype)).to(mdp.dtype)
            return out.squeeze(-1) if out.shape[-1:] == (1,) and out.dim() == phi.dim() else out
    else:
        raise ValueError(f"reward_model must be 'linear' or an nn.Module; got {reward_model!r}")
    if optimizer not in ("adam", "sgd"):
        raise ValueError(f"optimizer must be 'adam' or 'sgd'; got {optimizer!r}")
    if lr is None:
        lr = (1.0 if theta is not None else 0.03) if optimizer == "adam" else (10.0 if horizon is None else 1.0)
    opt = torch.optim.Adam(params, lr=lr) if optimizer == "adam" else torch.optim.SGD(params, lr=lr)
    scale = 1.0 if horizon is None else 1.0 / horizon
    f_e = _feature_expectations(rho_e, features)

    def reward_sa():
        r = model(features)
        return r.unsqueeze(-1).expand(S, A) if features.dim() == 2 else r

    history, v = [], None
    for _ in range(iterations):
        r = reward_sa()
        with torch.no_grad():
            out = maxent_irl_objective(mdp, r.detach(), rho_e, horizon=horizon, temperature=temperature,
                                       episodic=episodic, v0=v)
        v = out["value"] if horizon is None else None
        opt.zero_grad()
        r.backward(-out["grad_reward"])  # descend on -L
        grad_norm = torch.sqrt(sum((p.grad.double() ** 2).sum() for p in params))
        f_gap = (f_e - _feature_expectations(out["visitation"], features)).abs().max()
        history.append(torch.stack([-out["log_likelihood"], grad_norm.to(mdp.dtype), f_gap,
                                    (rho_e - out["visitation"]).abs().max() * scale]))
        if (f_gap if theta is not None else history[-1][-1]) < tol:
            break
        opt.step()
    metrics = torch.stack(history)
    with torch.no_grad():
        r = reward_sa().detach()
        out = maxent_irl_objective(mdp, r, rho_e, horizon=horizon, temperature=temperature, episodic=episodic, v0=v)
    result = {
        "reward": r, "policy": out["policy"], "value": out["value"], "visitation": out["visitation"],
        "expert_visitation": rho_e,
        "metrics": TensorDict({k: metrics[:, i] for i, k in enumerate(["loss", "grad_norm", "feature_gap",
                                                                       "occupancy_gap"])}, batch_size=[len(metrics)]),
    }
    if theta is not None:
        result["theta"] = theta.detach().clone()
    return TensorDict(result, batch_size=[])
