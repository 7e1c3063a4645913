"""Sample-based MaxEnt IRL on continuous tasks: demonstrations from a replay buffer, policy samples from a Collector.

The expert is modelled as MaxEnt-optimal for an unknown reward ``r_theta(s, a)`` (Ziebart et al. 2008, "Maximum
Entropy Inverse Reinforcement Learning"): ``p_theta(tau) ∝ p_dyn(tau) exp(sum_t gamma^t r_theta(s_t, a_t))``.
The log-likelihood of the demonstrations ascends along

    dL/dtheta = E_E[sum_t gamma^t d r_theta(s_t, a_t)/dtheta] - E_{p_theta}[sum_t gamma^t d r_theta(s_t, a_t)/dtheta]
              = mu_E - mu_theta      (linear reward r_theta = theta^T phi(s, a); mu = E[sum_t gamma^t phi(s_t, a_t)])

In continuous spaces the second expectation is estimated from samples of a policy trained on the current reward,
as in guided cost learning (Finn, Levine & Abbeel 2016, "Guided Cost Learning", eq. 3: importance weights
``exp(R_theta(tau)) / q(tau)``, uniform when the policy is the reward's MaxEnt policy). :func:`maxent_irl_continuous`
alternates the two steps (Finn et al.'s Algorithm 1 with a model-free policy optimiser instead of guided policy
search):

1. inner loop, ``policy_steps`` times: collect a batch of whole episodes with the Collector, whose env carries a
   :class:`rlblocks.collectors.learned_reward.LearnedReward` transform writing ``r_theta`` as the reward, and
   improve the policy on it (e.g. ``OnPolicyUpdate`` around ``PPOLoss``, both in :mod:`rlblocks.losses`; its
   entropy bonus makes the policy approximately the MaxEnt-optimal one);
2. outer step: ``theta <- theta + lr (mu_E - mu_pi)`` with ``mu_E`` from the demonstrations and ``mu_pi`` from the
   last batch: either Adam on the loss :func:`maxent_irl_loss` (``reward_rule="adam"``), or the plain projected
   gradient step :func:`~rlblocks.imitation.maxent_irl_features.projected_ascent_step` of the L2- / norm-ball-
   regularised MaxEnt dual (``reward_rule="gradient"``), whose steps shrink with the gap instead of moving
   noise-level weights by ``lr`` each time.

The reward step may read the last ``replay`` batches (policy samples of several recent policies, as guided cost
learning keeps its background samples), weighted by their own samplers' ``exp(R_theta - log q)`` with
``importance_weights``.

The alternation is a two-player game (reward ascends the likelihood, policy ascends the reward) whose last iterate
need not settle. ``keep_best=policy`` returns the iterate (policy and reward together) with the smallest feature
gap ``||mu_E - mu_pi||``, a criterion computed from demonstrations and samples alone (the true reward is never
read), as in apprenticeship learning's selection among iterates (Abbeel & Ng 2004, section 3), among the iterates
whose reward scores the demonstrations above the first batch (the untrained policy's episodes), ``demo_margin =
mean R_theta(demos) - mean R_theta(first batch) > 0``: a reward that ranks the expert below an untrained policy has
not explained the demonstrations, whatever the gap of the policy it trained (on PointMaze Medium the smallest gap
fell on such an iterate after the reward had turned against the goal; no iterate passing: the smallest gap of
all, with a warning); ``average_last=k``
returns the mean of the last ``k`` reward iterates instead (the game's average strategy).

The pure math (episode sums, feature maps, the loss) lives in :mod:`rlblocks.imitation.maxent_irl_features`.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from .maxent_irl_features import (
    discounted_episode_sums,
    episode_index,
    feature_gap_noise_floor,
    maxent_irl_loss,
    projected_ascent_step,
)

__all__ = ["as_episode_rows", "discounted_returns", "feature_expectations", "maxent_irl_continuous"]


def as_episode_rows(data, *, done_key: NestedKey = ("next", "done"), episode_key: NestedKey = "episode"
                    ) -> tuple[TensorDictBase, Tensor]:
    """Demonstrations or collector data as time-ordered rows ``[R, T]`` and their episode ends ``done [R, T]``.

    ``data`` is a TensorDict ``[N]`` (frames in time order, e.g. a LeRobot buffer's ``rb[:]``) or ``[R, T]`` (a
    Collector batch with ``reset_at_each_iter=True``: every row starts at a reset; leading dims beyond two, e.g.
    ``[workers, R, T]``, are merged into the rows), or a TorchRL replay buffer (its
    storage in order). An episode ends after ``done_key`` or where ``episode_key`` (if present) changes.
    """
    if hasattr(data, "storage") and hasattr(data, "__len__") and not isinstance(data, TensorDictBase):
        data = data.storage[: len(data)]
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"demonstrations must be a TensorDict or a TorchRL replay buffer; got {type(data).__name__}")
    if data.batch_dims == 0:
        raise ValueError(f"data needs batch [N], [R, T] or [..., R, T]; got {tuple(data.batch_size)}")
    if data.batch_dims > 2:  # e.g. [workers, envs, T] from a multi-worker collector: rows are rows
        data = data.reshape(-1, data.shape[-1])
    rows = data.unsqueeze(0) if data.batch_dims == 1 else data
    done = rows.get(done_key, None)
    if done is None:
        raise KeyError(f"the data has no {done_key!r}: episodes cannot be told apart (set done_key=)")
    done = done.reshape(*rows.batch_size, -1)[..., 0].bool()
    ep = rows.get(episode_key, None) if episode_key is not None else None
    if ep is not None:
        ep = ep.reshape(*rows.batch_size, -1)[..., 0]
        done = done.clone()
        done[:, :-1] |= ep[:, 1:] != ep[:, :-1]
    return rows, done


def _episodes(rows: TensorDictBase, done: Tensor, keys: tuple, done_key: NestedKey) -> TensorDictBase:
    """The entries ``keys`` of ``rows [R, T]`` that are present, with the episode ends ``done`` at ``done_key``."""
    out = rows.select(*(k for k in keys if k in rows.keys(True)))
    out.set(done_key, done)
    return out


def _call(fn: Callable, rows: TensorDictBase, obs_key: NestedKey, act_key: NestedKey) -> Tensor:
    action = rows.get(act_key, None)
    return fn(rows.get(obs_key)) if action is None else fn(rows.get(obs_key), action)


def feature_expectations(data, features: Callable, *, gamma: float, observation_key: NestedKey = "observation",
                         action_key: NestedKey = "action", done_key: NestedKey = ("next", "done")) -> Tensor:
    """``mu = (1/n) sum_episodes sum_t gamma^t phi(s_t, a_t)`` over the episodes of ``data``: ``[F]``.

    ``features(observation, action) -> [..., F]``; ``data`` as in :func:`as_episode_rows`.
    """
    rows, done = as_episode_rows(data, done_key=done_key)
    phi = _call(features, rows, observation_key, action_key)
    return discounted_episode_sums(phi, done, gamma).mean(0)


def discounted_returns(data, reward_fn: Callable, *, gamma: float, observation_key: NestedKey = "observation",
                       action_key: NestedKey = "action", done_key: NestedKey = ("next", "done")) -> Tensor:
    """``R_theta(tau) = sum_t gamma^t r_theta(s_t, a_t)`` for each episode of ``data``: ``[n]``, differentiable."""
    rows, done = as_episode_rows(data, done_key=done_key)
    r = _call(reward_fn, rows, observation_key, action_key)
    r = r.squeeze(-1) if r.dim() == 3 and r.shape[-1] == 1 else r
    if r.shape != done.shape:
        raise ValueError(f"reward_fn must return [..., ] or [..., 1] per step; got {tuple(r.shape)}")
    return discounted_episode_sums(r.unsqueeze(-1), done, gamma).squeeze(-1)


def _episode_stat(rows: TensorDictBase, done: Tensor, key: NestedKey, how: str) -> float:
    x = rows.get(key).reshape(*done.shape, -1)[..., 0]
    if how == "sum":
        return float(discounted_episode_sums(x.unsqueeze(-1).float(), done, 1.0).mean())
    episode, _, n = episode_index(done)
    end = done.clone()
    end[:, -1] = True
    last = torch.zeros(n, dtype=torch.float32, device=x.device)
    return float(last.index_put_((episode[end],), x[end].float()).mean())


def _gradient_step(params: list[Tensor], loss: Tensor, *, lr: float, weight_decay: float,
                   max_norm: float | None) -> None:
    """``projected_ascent_step`` on the parameters flattened into one vector, ascending ``-loss``."""
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    grad = torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1)
                      for p, g in zip(params, grads, strict=True)])
    new = projected_ascent_step(flat, -grad, lr=lr, weight_decay=weight_decay, max_norm=max_norm)
    with torch.no_grad():
        for p, v in zip(params, new.split([p.numel() for p in params]), strict=True):
            p.copy_(v.view_as(p))


def maxent_irl_continuous(collector, reward_model: nn.Module, demonstrations, policy_update: Callable, *,
                          gamma: float = 0.99, iterations: int = 50, policy_steps: int = 1,
                          reward_optimizer: torch.optim.Optimizer | None = None, lr: float = 0.05,
                          weight_decay: float = 0.0, reward_rule: str = "adam", max_norm: float | None = None,
                          keep_best: nn.Module | None = None, features: Callable | None = None,
                          importance_weights: bool = False, observation_key: NestedKey = "observation",
                          action_key: NestedKey = "action", done_key: NestedKey = ("next", "done"),
                          log_prob_key: NestedKey = "action_log_prob", true_reward_key: NestedKey | None = None,
                          success_key: NestedKey | None = ("next", "success"), replay: int = 1,
                          average_last: int = 0,
                          callback: Callable[[int, Mapping], None] | None = None) -> TensorDict:
    """Run the alternation of the module docstring and return its per-iteration metrics.

    Args:
        collector: a TorchRL Collector built with ``reset_at_each_iter=True`` (each batch row starts an episode)
            over an env whose reward is ``reward_model`` (a :class:`~rlblocks.collectors.learned_reward.LearnedReward`
            transform); it must yield ``iterations * policy_steps`` batches.
        reward_model: ``r_theta(observation, action) -> [...]`` (e.g. :class:`LinearReward`), trained in place.
        demonstrations: the expert's episodes (a TensorDict or a replay buffer, e.g. from ``load_lerobot``).
        policy_update: ``update(batch) -> {name: value}``, one policy-optimisation step (e.g.
            ``rlblocks.losses.OnPolicyUpdate``).
        gamma: the discount of the feature expectations (use the policy optimiser's).
        iterations: reward updates (outer loop). policy_steps: collected batches and policy updates per iteration.
        reward_optimizer: for ``reward_rule="adam"``; default Adam(lr, weight_decay) over ``reward_model``'s
            parameters.
        reward_rule: ``"adam"`` (default) or ``"gradient"``: :func:`projected_ascent_step` on all of the reward's
            parameters as one vector, ``theta <- Proj_B(theta + lr (g - weight_decay theta))``, ``B = max_norm``.
        max_norm: the radius of the ball of the ``"gradient"`` rule (default None: no projection).
        keep_best: the policy module: at the end, it and ``reward_model`` are restored to the iterate with the
            smallest ``feature_gap`` among those with ``demo_margin > 0`` (flagged ``is_best`` in the metrics; the
            policy as it collected that batch).
        features: ``phi(observation, action)`` for the reported gap (default ``reward_model.features``).
        importance_weights: weight the policy's episodes by ``exp(R_theta - log q)``, ``log q`` the sum of
            ``log_prob_key`` (guided cost learning); default False (uniform: the gradient is ``mu_E - mu_pi``).
        true_reward_key: where the batch keeps the env's own reward (``LearnedReward(..., original_key=...)``).
        success_key: a success flag read at each episode's last step, when the batch has it.
        replay: the reward step reads the episodes of the last ``replay`` iterations' batches (a replay of policy
            samples, as guided cost learning keeps its background samples; default 1: the last batch only). Older
            episodes keep the ``log_prob_key`` of the policy that drew them, so with ``importance_weights`` each is
            weighted by its own sampler's ``exp(R_theta - log q)``.
        average_last: at the end, set the reward to the mean of its last ``average_last`` iterates' parameters
            (iterate averaging, as the game's average strategy converges where the last iterate may cycle:
            Syed & Schapire 2008; default 0: keep the last). Not with ``keep_best``.
        callback: called as ``callback(i, metrics)`` after each iteration (progress bars, loggers).

    Returns:
        TensorDict ``[iterations]``: ``feature_gap`` (``||mu_E - mu_pi||_2`` before the reward step),
        ``feature_gap_inf`` (L-inf), ``reward_norm`` (L2 of the reward's parameters after it), ``irl_loss``,
        ``policy_learned_return`` / ``expert_learned_return`` (mean discounted ``R_theta``), and when available
        ``demo_margin`` (the demonstrations' mean ``R_theta`` less the first batch's, under the reward that
        trained the iteration's policy), ``true_return`` (mean undiscounted return of the env's reward),
        ``success_rate`` and the policy update's
        scalars (prefixed ``policy/``). With features: ``feature_gap_noise``, the gap a policy equal to the expert
        would show with as many episodes (:func:`~rlblocks.imitation.maxent_irl_features.feature_gap_noise_floor`).
    """
    if iterations < 1 or policy_steps < 1:
        raise ValueError(f"iterations and policy_steps must be >= 1; got {iterations}, {policy_steps}")
    if getattr(collector, "reset_at_each_iter", True) is False:
        raise ValueError("the collector must reset at each batch (Collector(..., reset_at_each_iter=True)): feature "
                         "expectations count time from each episode's start")
    if reward_rule not in ("adam", "gradient"):
        raise ValueError(f"reward_rule must be 'adam' or 'gradient'; got {reward_rule!r}")
    if replay < 1 or average_last < 0:
        raise ValueError(f"replay must be >= 1 and average_last >= 0; got {replay}, {average_last}")
    if average_last and keep_best is not None:
        raise ValueError("average_last and keep_best each choose the returned reward: pass one of them")
    if reward_rule == "gradient" and reward_optimizer is not None:
        raise ValueError("reward_rule='gradient' takes its own step: drop reward_optimizer= (or use 'adam')")
    features = getattr(reward_model, "features", None) if features is None else features
    if keep_best is not None and features is None:
        raise ValueError("keep_best selects by the feature gap: pass features= (the reward model has none)")
    keys = dict(observation_key=observation_key, action_key=action_key, done_key=done_key)
    params = [p for p in reward_model.parameters() if p.requires_grad]
    if reward_optimizer is None and reward_rule == "adam":
        reward_optimizer = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    best = fallback = (float("inf"), -1, None, None)  # (gap, iteration, policy state, reward state)
    first_rows = None  # the untrained policy's episodes: the first batch
    expert_rows, expert_done = as_episode_rows(demonstrations, done_key=done_key)
    expert_rows = _episodes(expert_rows, expert_done, (observation_key, action_key), done_key)
    mu_e, expert_sums = None, None
    if features is not None:
        expert_sums = discounted_episode_sums(_call(features, expert_rows, observation_key, action_key),
                                              expert_done, gamma)
        mu_e = expert_sums.mean(0)
    batches, history, recent, iterates = iter(collector), [], [], []
    for i in range(iterations):
        policy_metrics = {}
        for step in range(policy_steps):
            try:
                batch = next(batches)
            except StopIteration:
                raise RuntimeError(f"the collector stopped after {i} iterations: give it total_frames >= "
                                   f"iterations * policy_steps * frames_per_batch (or -1)") from None
            rows, done = as_episode_rows(batch, done_key=done_key)
            if first_rows is None:
                first_rows = _episodes(rows, done, (observation_key, action_key), done_key)
            stats = {}
            if true_reward_key is not None and true_reward_key in rows.keys(True):
                stats["true_return"] = _episode_stat(rows, done, true_reward_key, "sum")
            if success_key is not None and success_key in rows.keys(True):
                stats["success_rate"] = _episode_stat(rows, done, success_key, "last")
            if keep_best is not None and step == policy_steps - 1:  # the policy that collected the gap's batch
                policy_state = copy.deepcopy(keep_best.state_dict())
            policy_metrics = {f"policy/{k}": v for k, v in policy_update(batch).items()}
            collector.update_policy_weights_()
        # outer step on the last batch (collected by the policy before its last update), and `replay - 1` older ones
        policy_rows = _episodes(rows, done, (observation_key, action_key, log_prob_key), done_key)
        recent = [*recent, policy_rows][-replay:]
        r_e = discounted_returns(expert_rows, reward_model, gamma=gamma, **keys)
        r_pi = torch.cat([discounted_returns(b, reward_model, gamma=gamma, **keys) for b in recent])
        with torch.no_grad():
            margin = float(r_e.mean() - discounted_returns(first_rows, reward_model, gamma=gamma, **keys).mean())
        log_q = None
        if importance_weights:
            log_q = torch.cat([discounted_episode_sums(b.get(log_prob_key).reshape(*b.batch_size, -1).sum(-1,
                               keepdim=True), b.get(done_key), 1.0).squeeze(-1) for b in recent])
        loss = maxent_irl_loss(r_e, r_pi, log_q)
        reward_state = copy.deepcopy(reward_model.state_dict()) if keep_best is not None else None
        if reward_rule == "adam":
            reward_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            reward_optimizer.step()
        else:
            _gradient_step(params, loss, lr=lr, weight_decay=weight_decay, max_norm=max_norm)
        m = {"irl_loss": float(loss.detach()), "policy_learned_return": float(r_pi.detach().mean()),
             "expert_learned_return": float(r_e.detach().mean()), "demo_margin": margin, **stats, **policy_metrics}
        if mu_e is not None:
            with torch.no_grad():
                gap = mu_e - feature_expectations(policy_rows, features, gamma=gamma, **keys)
            m.update(feature_gap=float(gap.norm()), feature_gap_inf=float(gap.abs().max()),
                     feature_gap_noise=feature_gap_noise_floor(expert_sums, episode_index(done)[2]))
            if keep_best is not None and m["feature_gap"] < fallback[0]:
                fallback = (m["feature_gap"], i, policy_state, reward_state)
            if keep_best is not None and margin > 0 and m["feature_gap"] < best[0]:
                best = (m["feature_gap"], i, policy_state, reward_state)
        m["reward_norm"] = float(torch.sqrt(sum((p.detach() ** 2).sum() for p in params)))
        if average_last:
            iterates = [*iterates, [p.detach().clone() for p in params]][-average_last:]
        history.append(m)
        if callback is not None:
            callback(i, m)
    if average_last:
        with torch.no_grad():
            for j, p in enumerate(params):
                p.copy_(torch.stack([it[j] for it in iterates]).mean(0))
    if keep_best is not None:
        if best[2] is None:
            warnings.warn("keep_best: no iterate's reward scores the demonstrations above the first batch "
                          "(demo_margin <= 0 throughout): keeping the smallest feature gap of all", stacklevel=2)
            best = fallback
        keep_best.load_state_dict(best[2])
        reward_model.load_state_dict(best[3])
        collector.update_policy_weights_()
        for i, m in enumerate(history):
            m["is_best"] = float(i == best[1])
    names = sorted({k for m in history for k in m})
    return TensorDict({k: torch.tensor([m.get(k, float("nan")) for m in history]) for k in names},
                      batch_size=[len(history)])
