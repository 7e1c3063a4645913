"""Run an episodic tabular learner against a TabularMDP and measure its regret.

Episode ``k`` (of ``K``) starts at ``s_1 ~ mu`` and lasts exactly ``H`` steps (the learner's horizon) under the
policy ``pi_k = learner.plan()``; terminal states, if any, are absorbing with zero reward, so stepping on is the
finite-horizon semantics. Two regrets are recorded per run and episode (Osband, Russo & Van Roy 2013, eq. 1):

* ``regret`` (expected, the paper's ``Delta_k``): ``sum_s mu(s) [V*_1(s) - V^{pi_k}_1(s)]``, exact by backward
  induction on the true MDP (:func:`~rlblocks.planning.extended_vi.evaluate_finite_horizon`);
* ``realised_regret``: ``V*_1(s_1) - sum_h r_h``, whose expectation given ``pi_k`` is the former.

Cumulative regret after ``k`` episodes is the cumulative sum over episodes. Two samplers give the same trajectories:

* ``backend="env"``: a :class:`~rlblocks.envs.TabularMDPEnv` (a TorchRL env) with ``num_envs = B``, reset each episode
  and stepped ``H`` times through ``env.step`` (TorchRL's TensorDict path);
* ``backend="direct"``: :class:`DirectSampler`, which draws by inversion from the same cumulative tables
  (:func:`~rlblocks.envs.tabular_mdp_env.cdf_table`) with a ``torch.Generator`` seeded like the env's, consuming one
  uniform per run at each reset and each step as the env does, so for the same ``seed`` it reproduces the env's
  states draw for draw (a test checks it) at a fraction of the per-step cost.

Actions are drawn by inversion from ``pi_k[b, h, s]`` with a second generator (seed ``seed + 1``; ``H x B``
uniforms per episode, row ``h`` for step ``h``), also for deterministic policies (the draw then returns the chosen
action), so both backends and every learner consume the same random numbers.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torch import Tensor

from .extended_vi import backward_induction, evaluate_finite_horizon
from .optimism import EpisodicLearner
from .tabular_mdp import TabularMDP

__all__ = ["DirectSampler", "run_episodic"]


class DirectSampler:
    """Draw transitions of ``B`` runs straight from a TabularMDP, as :class:`~rlblocks.envs.TabularMDPEnv` does.

    Args:
        mdp: an unbatched MDP (shared by all runs) or one batched ``[B]`` (run ``b`` samples MDP ``b``); dense P.
        num_runs: ``B``.
        seed: seed of the generator (the env's ``seed``).
    """

    def __init__(self, mdp: TabularMDP, num_runs: int, *, seed: int) -> None:
        # imported here: rlblocks.envs imports this package (a cycle at import time)
        from ..envs.tabular_mdp_env import cdf_table, sample_from_table

        self._sample = sample_from_table
        if mdp.is_sparse:
            raise ValueError("DirectSampler needs a dense P; use backend='env' for a sparse MDP")
        n_mdps = math.prod(mdp.batch_shape)
        if mdp.batch_shape and tuple(mdp.batch_shape) != (num_runs,):
            raise ValueError(f"a batched MDP must have batch_shape [num_runs={num_runs}]; got {tuple(mdp.batch_shape)}")
        S, A = mdp.num_states, mdp.num_actions
        self.num_states, self.num_actions, self.device = S, A, mdp.device
        self._index = torch.arange(num_runs, device=mdp.device) % n_mdps
        self._init_cdf, self._init_succ = cdf_table(mdp.initial.reshape(n_mdps, S))
        self._cdf, self._succ = cdf_table(mdp.P.reshape(n_mdps * S * A, S))
        self._reward = mdp.R.reshape(-1)
        self.generator = torch.Generator(device=mdp.device).manual_seed(int(seed))
        self.state = torch.zeros(num_runs, dtype=torch.long, device=mdp.device)

    def _uniform(self) -> Tensor:
        return torch.rand(self._index.numel(), generator=self.generator, device=self.device, dtype=self._cdf.dtype)

    def reset(self) -> Tensor:
        self.state = self._sample(self._init_cdf, self._init_succ, self._index, self._uniform())
        return self.state

    def step(self, action: Tensor) -> tuple[Tensor, Tensor]:
        """``(next_state [B], reward [B])``."""
        rows = (self._index * self.num_states + self.state) * self.num_actions + action
        self.state = self._sample(self._cdf, self._succ, rows, self._uniform())
        return self.state, self._reward[rows]


class _EnvSampler:
    """The same interface over a TorchRL :class:`~rlblocks.envs.TabularMDPEnv`."""

    def __init__(self, mdp: TabularMDP, num_runs: int, *, seed: int) -> None:
        from ..envs.tabular_mdp_env import TabularMDPEnv

        self.env = TabularMDPEnv(mdp, num_envs=None if mdp.batch_shape else num_runs, seed=seed)
        if tuple(self.env.batch_size) != (num_runs,):
            raise ValueError(f"a batched MDP must have batch_shape [num_runs={num_runs}]; got {tuple(mdp.batch_shape)}")
        self.device = self.env.device
        self.td = None

    def reset(self) -> Tensor:
        self.td = self.env.reset()
        return self.td["observation"]

    def step(self, action: Tensor) -> tuple[Tensor, Tensor]:
        self.td["action"] = action
        nxt = self.env.step(self.td)["next"]
        self.td = nxt.exclude("reward")
        return nxt["observation"], nxt["reward"].squeeze(-1)


def run_episodic(
    learner: EpisodicLearner,
    mdp: TabularMDP,
    episodes: int,
    *,
    seed: int = 0,
    backend: str = "direct",
    progress: bool = False,
    description: str = "",
) -> TensorDict:
    """Run ``episodes`` episodes of ``learner`` (batched over its ``num_runs`` runs) on ``mdp``.

    Returns a TensorDict with batch ``[B]``: ``regret [B, K]`` (expected), ``realised_regret [B, K]``,
    ``return [B, K]`` and ``optimal_value [B]`` = ``sum_s mu(s) V*_1(s)``, on the CPU (computed on the learner's
    device). ``progress`` shows a tqdm bar over episodes.
    """
    if backend not in ("direct", "env"):
        raise ValueError(f"backend must be 'direct' or 'env'; got {backend!r}")
    if int(episodes) != episodes or episodes < 1:
        raise ValueError(f"episodes must be a positive integer; got {episodes!r}")
    if (mdp.num_states, mdp.num_actions) != (learner.num_states, learner.num_actions):
        raise ValueError(f"learner is for S={learner.num_states}, A={learner.num_actions}; the MDP has "
                         f"S={mdp.num_states}, A={mdp.num_actions}")
    B, H, A = learner.num_runs, learner.horizon, mdp.num_actions
    sampler = (DirectSampler if backend == "direct" else _EnvSampler)(mdp, B, seed=seed)
    dev, dtype = learner.device, learner.dtype
    P = mdp.P.to(dev, dtype).expand(B, *mdp.P.shape[-3:])
    R = mdp.R.to(dev, dtype).expand(B, *mdp.R.shape[-2:])
    mu = mdp.initial.to(dev, dtype).expand(B, mdp.num_states)
    v_star = backward_induction(P, R, H)["value"][:, 0]  # [B, S]
    action_gen = torch.Generator(device=dev).manual_seed(int(seed) + 1)
    rows = torch.arange(B, device=dev)
    out = {k: torch.zeros(B, episodes, dtype=dtype, device=dev) for k in ("regret", "realised_regret", "return")}
    iterator = range(episodes)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc=description or type(learner).__name__, leave=False)
    for k in iterator:
        pi = learner.plan().to(dtype)
        cdf = pi.cumsum(-1)
        u = torch.rand(H, B, 1, generator=action_gen, device=dev, dtype=dtype)
        s = s1 = sampler.reset().to(dev)
        states, actions, rewards = [s], [], []
        for h in range(H):
            a = (cdf[rows, h, s] <= u[h]).sum(-1).clamp_max(A - 1)
            s, r = sampler.step(a.to(sampler.device))
            s = s.to(dev)
            states.append(s)
            actions.append(a)
            rewards.append(r)
        traj_s = torch.stack(states, -1)
        r = torch.stack(rewards, -1).to(dev, dtype)
        learner.observe(traj_s[:, :-1], torch.stack(actions, -1), r, traj_s[:, 1:])
        ret = r.sum(-1)
        v_pi = evaluate_finite_horizon(P, R, pi)[:, 0]
        out["regret"][:, k] = ((v_star - v_pi) * mu).sum(-1)
        out["realised_regret"][:, k] = v_star[rows, s1] - ret
        out["return"][:, k] = ret
    out["optimal_value"] = (v_star * mu).sum(-1)
    return TensorDict(out, batch_size=[B]).cpu()
