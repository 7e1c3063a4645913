"""FusedPPOUpdate takes the steps of OnPolicyUpdate: PPO (actor and critic) and TRPO's critic phase after its actor
step, on the same batch from the same seed, to float rounding; and it refuses what it does not cover, naming the
fix."""

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from rlblocks.losses import OnPolicyUpdate, PPOLoss, TRPOLoss
from rlblocks.losses.fused_ppo_update import FusedPPOUpdate, fused_update_supports
from rlblocks.modules.actor_critic import orthogonal_init_


def _actor_critic(obs_dim=3, act_dim=1, hidden=16, activation=nn.Tanh, seed=0):
    """The recipes' networks (rlblocks.modules.mlp_actor_critic's "normal" policy), small."""
    torch.manual_seed(seed)
    body = MLP(in_features=obs_dim, out_features=act_dim, num_cells=[hidden, hidden], activation_class=activation)
    module = TensorDictModule(nn.Sequential(body, AddStateIndependentNormalScale(act_dim)), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    actor = ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=IndependentNormal,
                               distribution_kwargs={"validate_args": False}, return_log_prob=True,
                               default_interaction_type="random")
    critic = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[hidden, hidden],
                               activation_class=activation), in_keys=["observation"])
    orthogonal_init_(actor, 0.5), orthogonal_init_(critic, 1.0)  # a larger head: ratios leave the clip range
    return actor, critic


def _batch(actor, obs_dim=3, envs=4, steps=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    done = torch.rand(envs, steps, 1, generator=g) < 0.05
    td = TensorDict({"observation": torch.randn(envs, steps, obs_dim, generator=g),
                     "next": {"observation": torch.randn(envs, steps, obs_dim, generator=g),
                              "reward": torch.randn(envs, steps, 1, generator=g),
                              "done": done, "terminated": done.clone()}}, [envs, steps])
    with torch.no_grad():
        actor(td)
    return td


def _params(module):
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


def _ppo_twins(actor, critic, **kwargs):
    twins = []
    for _ in range(2):
        loss = PPOLoss(copy.deepcopy(actor), copy.deepcopy(critic), critic_coeff=0.5, loss_critic_type="l2",
                       normalize_advantage=True, functional=False, **kwargs)
        loss.make_value_estimator(ValueEstimators.GAE, gamma=0.9, lmbda=0.95)
        twins.append((loss, torch.optim.Adam(loss.parameters(), lr=3e-3, eps=1e-5, fused=True)))
    return twins


@pytest.mark.parametrize("obs_dim, act_dim, activation, entropy_coeff, clip",
                         [(3, 1, nn.Tanh, 0.0, 0.2), (5, 3, nn.Tanh, 0.01, 0.1), (4, 2, nn.ReLU, 0.0, (0.1, 0.3))])
def test_fused_ppo_update_takes_the_steps_of_on_policy_update(obs_dim, act_dim, activation, entropy_coeff, clip):
    actor, critic = _actor_critic(obs_dim, act_dim, activation=activation)
    batch = _batch(actor, obs_dim)
    (plain_loss, plain_opt), (fused_loss, fused_opt) = _ppo_twins(actor, critic, entropy_coeff=entropy_coeff,
                                                                  clip_epsilon=clip)
    plain = OnPolicyUpdate(plain_loss, plain_opt, epochs=3, minibatch_size=16, max_grad_norm=0.5)
    fused = FusedPPOUpdate(fused_loss, fused_opt, epochs=3, minibatch_size=16, max_grad_norm=0.5)
    for seed in (1, 2):  # two batches: the optimizer's state carries over
        torch.manual_seed(seed)
        want = plain(batch.clone())
        torch.manual_seed(seed)
        got = fused(batch.clone())
        torch.testing.assert_close(_params(fused_loss), _params(plain_loss), rtol=0, atol=1e-5)
    assert (_params(fused_loss) - _params(PPOLoss(actor, critic))).abs().max() > 1e-2  # it moved
    assert set(got) == set(want)
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=1e-4, abs=1e-5), key
    assert 0 < want["clip_fraction"] < 1  # the clipped branch of the gradient was exercised
    for name, p in fused_loss.named_parameters():  # the gradients stay in the parameters' .grad, as after backward
        assert p.grad is not None, name


def test_fused_trpo_critic_phase_takes_the_steps_of_on_policy_update():
    actor, critic = _actor_critic()
    batch = _batch(actor, seed=3)
    runs = []
    for _ in range(2):
        loss = TRPOLoss(copy.deepcopy(actor), copy.deepcopy(critic), critic_coeff=1.0, loss_critic_type="l2",
                        normalize_advantage=True, functional=False)
        loss.make_value_estimator(ValueEstimators.GAE, gamma=0.9, lmbda=0.95)
        runs.append((loss, torch.optim.Adam(loss.critic_network.parameters(), lr=3e-3, eps=1e-5, fused=True)))
    torch.manual_seed(1)
    want = OnPolicyUpdate(*runs[0], epochs=3, minibatch_size=32, max_grad_norm=None)(batch.clone())
    torch.manual_seed(1)
    got = FusedPPOUpdate(*runs[1], epochs=3, minibatch_size=32, max_grad_norm=None)(batch.clone())
    for part in ("actor_network", "critic_network"):
        torch.testing.assert_close(_params(getattr(runs[1][0], part)), _params(getattr(runs[0][0], part)),
                                   rtol=0, atol=1e-5)
    assert (_params(runs[1][0].critic_network) - _params(critic)).abs().max() > 1e-2
    assert set(got) == set(want)
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=1e-4, abs=1e-5), key


def test_fused_update_refuses_what_it_does_not_cover_with_the_fix():
    actor, critic = _actor_critic()
    torchrl_loss = ClipPPOLoss(actor, critic, functional=False)
    assert not fused_update_supports(torchrl_loss)
    with pytest.raises(TypeError, match="OnPolicyUpdate"):
        FusedPPOUpdate(torchrl_loss, torch.optim.Adam(torchrl_loss.parameters()))
    for kwargs, fix in [({"functional": True}, "functional=False"), ({"loss_critic_type": "smooth_l1"}, "l2"),
                        ({"clip_value": 0.2}, "clip_value")]:
        loss = PPOLoss(actor, critic, **{"functional": False, **kwargs})
        assert not fused_update_supports(loss)
        with pytest.raises(TypeError, match=fix):
            FusedPPOUpdate(loss, torch.optim.Adam(loss.parameters()))
    net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2), NormalParamExtractor())  # a state-dependent std
    other = ProbabilisticActor(TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
                               in_keys=["loc", "scale"], distribution_class=IndependentNormal, return_log_prob=True)
    loss = PPOLoss(other, critic, functional=False, loss_critic_type="l2")
    with pytest.raises(TypeError, match="AddStateIndependentNormalScale"):
        FusedPPOUpdate(loss, torch.optim.Adam(loss.parameters()))
    loss = PPOLoss(actor, critic, functional=False, loss_critic_type="l2")
    assert fused_update_supports(loss)
    with pytest.raises(ValueError, match="exactly the parameters"):
        FusedPPOUpdate(loss, torch.optim.Adam(critic.parameters()))
    with pytest.raises(ValueError, match="minibatch_size"):
        FusedPPOUpdate(loss, torch.optim.Adam(loss.parameters()), minibatch_size=None)


def test_fused_update_rejects_a_non_finite_advantage_before_any_step():
    actor, critic = _actor_critic()
    loss = PPOLoss(actor, critic, functional=False, loss_critic_type="l2")
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.9, lmbda=0.95)
    update = FusedPPOUpdate(loss, torch.optim.Adam(loss.parameters()), epochs=1, minibatch_size=16)
    batch = _batch(actor)
    batch["next", "reward"][0, 3] = float("nan")
    before = _params(loss)
    with pytest.raises(ValueError, match="NaN or infinite"):
        update(batch)
    assert torch.equal(_params(loss), before)
    with pytest.raises(ValueError, match="smaller minibatch_size"):
        FusedPPOUpdate(loss, torch.optim.Adam(loss.parameters()), minibatch_size=1000)(_batch(actor))


def test_make_on_policy_update_picks_fused_where_it_applies_and_names_the_fix_otherwise():
    from rlblocks.losses.fused_ppo_update import make_on_policy_update

    actor, critic = _actor_critic()
    loss = PPOLoss(actor, critic, functional=False, loss_critic_type="l2")
    optim = torch.optim.Adam(loss.parameters())
    assert isinstance(make_on_policy_update(loss, optim), FusedPPOUpdate)
    assert type(make_on_policy_update(loss, optim, update="plain")) is OnPolicyUpdate
    compiled = make_on_policy_update(loss, optim, compile=True)  # auto: --compile goes with the plain update
    assert type(compiled) is OnPolicyUpdate and compiled.minibatch_loss is not loss
    with pytest.raises(ValueError, match="--update plain"):
        make_on_policy_update(loss, optim, update="fused", compile=True)
    torchrl_loss = ClipPPOLoss(actor, critic, functional=False)
    assert type(make_on_policy_update(torchrl_loss, optim)) is OnPolicyUpdate
    with pytest.raises(ValueError, match="--update fused: .*OnPolicyUpdate"):
        make_on_policy_update(torchrl_loss, optim, update="fused")
    with pytest.raises(ValueError, match="update must be one of"):
        make_on_policy_update(loss, optim, update="fast")
    odd_critic = ValueOperator(nn.Sequential(nn.Linear(3, 8), nn.SiLU(), nn.Linear(8, 1)), in_keys=["observation"])
    odd = PPOLoss(actor, odd_critic, functional=False, loss_critic_type="l2")
    odd_optim = torch.optim.Adam(odd.parameters())
    assert not fused_update_supports(odd)
    assert type(make_on_policy_update(odd, odd_optim)) is OnPolicyUpdate
    with pytest.raises(ValueError, match="critic must be an MLP.*SiLU.*--update plain"):
        make_on_policy_update(odd, odd_optim, update="fused")


def test_gaussian_sampler_plain_tensor_path_equals_its_module_path():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from rlblocks.modules import GaussianSampler

    actor, _ = _actor_critic(obs_dim=4, act_dim=2)
    with torch.no_grad():
        actor.module[0].module[1].state_independent_scale.copy_(torch.tensor([0.4, -12.0]))  # one scale clamped
    fast, slow = GaussianSampler(actor), GaussianSampler(actor)
    assert fast.mlp is not None
    slow.mlp = None  # the TensorDictModule path
    td = TensorDict({"observation": torch.randn(6, 4)}, [6])
    for kind in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        with torch.no_grad(), set_exploration_type(kind):
            torch.manual_seed(3)
            a = fast(td.clone())
            torch.manual_seed(3)
            b = slow(td.clone())
        for key in ("loc", "scale", "action", "action_log_prob"):
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert a["scale"][:, 1].eq(1e-4).all()  # AddStateIndependentNormalScale's scale_lb
