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
``(states, actions)`` pairs, or a visitation tensor ``[S, A]`` (e.g. :func:`expert_occupancy`); reading them is
:mod:`rlblocks.imitation.demo_visitation`'s job.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor, nn

from ..planning.soft import soft_value_iteration, state_action_visitation
from ..planning.tabular import TabularMDP
from .demo_visitation import _feature_expectations, empirical_visitation, expert_feature_expectations, expert_occupancy

__all__ = ["empirical_visitation", "expert_feature_expectations", "expert_occupancy", "maxent_irl",
           "maxent_irl_objective"]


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
    rho = state_action_visitation(mdp, soft["policy"].detach(), episodic=episodic)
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
