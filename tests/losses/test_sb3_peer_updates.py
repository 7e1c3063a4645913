"""A peer's number on the same input: our losses take stable-baselines3's PPO and sb3-contrib's TRPO updates.

Each test runs the peer for one update on a small task, copies its weights into our modules before the update,
feeds our loss the same rollout (observations, actions, old log-probs, the peer's GAE advantages and returns) and
replays its minibatch permutations, then compares the parameters after the update.

PPO: PPOLoss with SB3's settings (clip 0.2, 0.5 x MSE critic, advantages standardised per minibatch, the joint
gradient norm clipped at 0.5, one Adam with eps 1e-5) gives the same actor and critic.

TRPO: sb3-contrib constrains the KL averaged over the action dimensions (its Gaussian is a per-dimension ``Normal``), in
the direction ``KL(pi_theta || pi_old)``, and sizes the step with the damped curvature. With
``kl_action_reduction="mean"``, ``kl_direction="new_old"`` and ``damped_step_size=True`` our actor step must equal
its ``train()``'s on the same rollout and the same weights; with the paper's joint KL (the default) it must not.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator

from rlblocks.losses import PPOLoss, TRPOLoss

sb3_contrib = pytest.importorskip("sb3_contrib")
stable_baselines3 = pytest.importorskip("stable_baselines3")

OBS, ACT, HIDDEN = 4, 3, 16


class _Tracking(gym.Env):
    """Observations x ~ N(0, I); reward -||a - W x||^2; episodes of 16 steps (only here to give sb3 a rollout)."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ACT,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.w = 0, np.linspace(-0.5, 0.5, ACT * OBS).reshape(ACT, OBS)
        self.x = self.np_random.standard_normal(OBS).astype(np.float32)
        return self.x, {}

    def step(self, action):
        reward = -float(np.sum((action - self.w @ self.x) ** 2))
        self.t += 1
        self.x = self.np_random.standard_normal(OBS).astype(np.float32)
        return self.x, reward, False, self.t >= 16, {}


def _linears(module):
    return [m for m in module.modules() if isinstance(m, torch.nn.Linear)]


def _sb3_layers(policy, part: str):
    """The Linear layers of SB3's actor (``part="policy"``) or critic (``"value"``), input to output."""
    head = policy.action_net if part == "policy" else policy.value_net
    return [*_linears(getattr(policy.mlp_extractor, f"{part}_net")), head]


def _flat_linears(layers, *extra):
    return torch.cat([t.detach().reshape(-1) for m in layers for t in (m.weight, m.bias)] + [t.detach() for t in extra])


def _copy_linears(ours, theirs):
    with torch.no_grad():
        for a, b in zip(ours, theirs, strict=True):
            a.weight.copy_(b.weight), a.bias.copy_(b.bias)


def _sb3_actor_params(policy):
    return _flat_linears(_sb3_layers(policy, "policy"), policy.log_std)


def _our_actor_from(policy):
    body = MLP(in_features=OBS, out_features=ACT, num_cells=[HIDDEN, HIDDEN], activation_class=torch.nn.Tanh)
    net = torch.nn.Sequential(body, AddStateIndependentNormalScale(ACT))
    _copy_linears(_linears(body), _sb3_layers(policy, "policy"))
    with torch.no_grad():
        net[1].state_independent_scale.copy_(policy.log_std)
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=IndependentNormal,
                              return_log_prob=True)


def _our_params(actor):
    body, scale = actor.module[0].module
    return _flat_linears(_linears(body), scale.state_independent_scale)


def _our_critic_from(policy):
    net = MLP(in_features=OBS, out_features=1, num_cells=[HIDDEN, HIDDEN], activation_class=torch.nn.Tanh)
    _copy_linears(_linears(net), _sb3_layers(policy, "value"))
    return ValueOperator(net, in_keys=["observation"])


def _rollout(model):
    buf = model.rollout_buffer
    n = buf.buffer_size * buf.n_envs

    def flat(x):
        return torch.as_tensor(buf.swap_and_flatten(x.copy()), dtype=torch.float32)

    return TensorDict({"observation": flat(buf.observations), "action": flat(buf.actions),
                       "action_log_prob": flat(buf.log_probs).reshape(n),
                       "advantage": flat(buf.advantages).reshape(n, 1),
                       "value_target": flat(buf.returns).reshape(n, 1)}, batch_size=[n])


def _capture(model):
    """Wrap ``model.train``: record the rollout, our modules at the peer's weights, numpy's RNG state and the
    peer's parameters before and after its update."""
    captured, train = {}, model.train

    def capture_then_train():
        captured["td"] = _rollout(model)
        captured["actor"], captured["critic"] = _our_actor_from(model.policy), _our_critic_from(model.policy)
        captured["before"] = _sb3_actor_params(model.policy)
        captured["np_state"] = np.random.get_state()
        train()
        captured["after"] = _sb3_actor_params(model.policy)
        captured["critic_after"] = _flat_linears(_sb3_layers(model.policy, "value"))

    model.train = capture_then_train
    return captured


@pytest.fixture(scope="module")
def sb3_update():
    """One sb3-contrib TRPO update on the same rollout (see ``_capture``)."""
    from stable_baselines3.common.env_util import make_vec_env

    torch.manual_seed(0)
    venv = make_vec_env(_Tracking, n_envs=2, seed=0)
    model = sb3_contrib.TRPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_critic_updates=1, cg_max_steps=15,
                             cg_damping=0.1, line_search_shrinking_factor=0.8, line_search_max_iter=10,
                             target_kl=0.01, normalize_advantage=True, seed=0, device="cpu",
                             policy_kwargs={"net_arch": [HIDDEN, HIDDEN]})
    captured = _capture(model)
    model.learn(total_timesteps=128)
    return captured


def _our_step(update, **kwargs):
    actor = update["actor"]
    state = {k: v.clone() for k, v in actor.state_dict().items()}
    try:
        info = TRPOLoss(actor, delta=0.01, damping=0.1, cg_iters=15, backtrack_ratio=0.8, max_backtracks=9,
                        normalize_advantage=True, functional=False, **kwargs).step(update["td"])
        return info, _our_params(actor)
    finally:
        actor.load_state_dict(state)


def test_sb3_contrib_conventions_give_its_trpo_step_on_the_same_rollout(sb3_update):
    theirs = sb3_update["after"] - sb3_update["before"]
    assert theirs.norm() > 1e-3  # sb3-contrib accepted a step: there is something to compare
    info, after = _our_step(sb3_update, kl_action_reduction="mean", kl_direction="new_old", damped_step_size=True)
    assert bool(info["accepted"])
    ours = after - sb3_update["before"]
    torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-5 * float(theirs.abs().max()))


def test_the_joint_kl_takes_a_smaller_step_than_sb3_contrib(sb3_update):
    """The paper's KL sums the 3 dimensions' KLs: with the same delta, its trust region is 3x narrower."""
    theirs = sb3_update["after"] - sb3_update["before"]
    info, after = _our_step(sb3_update, kl_direction="new_old", damped_step_size=True)
    ours = after - sb3_update["before"]
    assert bool(info["accepted"]) and float(info["kl"]) <= 0.01
    assert (ours - theirs).norm() > 0.05 * theirs.norm()


def test_ppo_loss_with_sb3_settings_gives_sb3_ppo_update_on_the_same_rollout():
    from stable_baselines3.common.env_util import make_vec_env

    torch.manual_seed(0)
    model = stable_baselines3.PPO("MlpPolicy", make_vec_env(_Tracking, n_envs=2, seed=0), n_steps=64, batch_size=32,
                                  n_epochs=4, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
                                  normalize_advantage=True, learning_rate=3e-3, seed=0, device="cpu",
                                  policy_kwargs={"net_arch": [HIDDEN, HIDDEN]})
    update = _capture(model)
    model.learn(total_timesteps=128)
    actor, critic, td = update["actor"], update["critic"], update["td"]
    loss = PPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.0, critic_coeff=0.5, loss_critic_type="l2",
                   normalize_advantage=True, functional=False)
    params = list(loss.parameters())
    optim = torch.optim.Adam(params, lr=3e-3, eps=1e-5)
    np.random.set_state(update["np_state"])
    for _ in range(4):  # sb3 draws one permutation per epoch
        perm = torch.as_tensor(np.random.permutation(td.shape[0]))
        for start in range(0, td.shape[0], 32):
            out = loss(td[perm[start:start + 32]])
            optim.zero_grad()
            sum(v for k, v in out.items() if k.startswith("loss_")).backward()
            torch.nn.utils.clip_grad_norm_(params, 0.5)
            optim.step()
    theirs = update["after"] - update["before"]
    assert theirs.norm() > 1e-3
    torch.testing.assert_close(_our_params(actor) - update["before"], theirs, rtol=0,
                               atol=1e-4 * float(theirs.abs().max()))
    torch.testing.assert_close(_flat_linears(_linears(critic)), update["critic_after"], rtol=0, atol=1e-5)
