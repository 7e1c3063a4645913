"""PPOLoss against torchrl.objectives.ClipPPOLoss on the same batch, set_keys through a Collector loop."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import ClipPPOLoss

from rlblocks.losses import PPOLoss

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
SHARED = ["loss_objective", "clip_fraction", "kl_approx", "loss_critic"]


def _pair(builders, kind, device, **kw):
    actor = builders["actor"](kind, device=device)
    critic = builders["critic"](device=device)
    td = builders["batch"](actor, n=128, device=device)
    builders["perturb"](actor, 0.4 if kind == "categorical" else 0.15)  # off-policy data: ratios straddle the clip
    ours = PPOLoss(actor, critic, **kw)
    ref = ClipPPOLoss(actor, critic, **kw)
    return actor, td, ours, ref


def _grads(loss_value, module):
    return torch.autograd.grad(loss_value, list(module.parameters()), retain_graph=True)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kind", ["categorical", "normal"])
@pytest.mark.parametrize("normalize", [False, True])
def test_equals_clip_ppo_loss(builders, kind, device, normalize):
    actor, td, ours, ref = _pair(builders, kind, device, normalize_advantage=normalize, clip_epsilon=0.15)
    a, b = ours(td), ref(td)
    assert 0.05 < b["clip_fraction"] < 0.95, "the test batch must exercise both branches of the clip"
    for key in SHARED + ["entropy", "loss_entropy"]:
        torch.testing.assert_close(a[key], b[key].reshape(a[key].shape), msg=key)
    torch.testing.assert_close(a["explained_variance"], b["explained_variance"])  # TorchRL's shape, [1]
    for ga, gb in zip(_grads(a["loss_objective"], actor), _grads(b["loss_objective"], actor), strict=True):
        torch.testing.assert_close(ga, gb)


def test_equals_clip_ppo_loss_for_a_tanh_normal_actor(builders):
    # TorchRL's MC entropy of a TanhNormal warns (an error here): compare with the entropy bonus off
    actor, td, ours, ref = _pair(builders, "tanh_normal", "cpu", entropy_bonus=False)
    a, b = ours(td), ref(td)
    assert 0.05 < b["clip_fraction"] < 0.95
    for key in SHARED:
        torch.testing.assert_close(a[key], b[key], msg=key)
    assert "loss_entropy" not in a.keys() and "entropy" not in a.keys()  # as TorchRL: no entropy without the bonus


def test_equals_clip_ppo_loss_when_both_run_gae(builders):
    actor = builders["actor"]("categorical")
    critic = builders["critic"]()
    T = 50
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(T + 1, 3, generator=g)
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[[12, 30, T - 1]] = True
    td = TensorDict({"observation": obs[:-1], "done": torch.zeros(T, 1, dtype=torch.bool),
                     "terminated": torch.zeros(T, 1, dtype=torch.bool),
                     "next": {"observation": obs[1:], "reward": torch.randn(T, 1, generator=g), "done": done,
                              "terminated": done.clone()}}, [T])  # fmt: skip
    with torch.no_grad():
        actor(td)
    builders["perturb"](actor, 0.3)
    a, b = PPOLoss(actor, critic)(td), ClipPPOLoss(actor, critic)(td)
    for key in SHARED:
        torch.testing.assert_close(a[key], b[key], msg=key)
    assert "advantage" not in td.keys()  # the losses work on a shallow copy


def test_value_clipping_equals_torchrl(builders):
    actor, td, ours, ref = _pair(builders, "categorical", "cpu", clip_value=0.1, loss_critic_type="l2")
    a, b = ours(td), ref(td)
    assert 0 < b["value_clip_fraction"] < 1
    torch.testing.assert_close(a["loss_critic"], b["loss_critic"])
    torch.testing.assert_close(a["value_clip_fraction"], b["value_clip_fraction"])


def test_outputs_are_detached_diagnostics_and_losses(builders):
    actor, td, ours, _ = _pair(builders, "categorical", "cpu")
    out = ours(td)
    assert set(out.keys()) == set(ours.out_keys)
    for key in ("loss_objective", "loss_entropy", "loss_critic"):
        assert out[key].requires_grad and out[key].shape == ()
    for key in ("clip_fraction", "kl_approx", "entropy", "explained_variance"):
        assert not out[key].requires_grad


def test_constructor_validation_names_the_fix(builders):
    actor = builders["actor"]("categorical")
    with pytest.raises(ValueError, match="0.2"):
        PPOLoss(actor, clip_epsilon=1.5)
    with pytest.raises(ValueError, match="loss_critic_type"):
        PPOLoss(actor, loss_critic_type="huber")
    with pytest.raises(TypeError):
        PPOLoss(actor, None, 0.2)  # hyper-parameters are keyword-only
    with pytest.raises(TypeError, match="ProbabilisticActor"):
        PPOLoss(torch.nn.Linear(2, 2))


def test_missing_keys_raise_and_name_set_keys(builders):
    actor = builders["actor"]("categorical")
    td = builders["batch"](actor).exclude("action_log_prob")
    with pytest.raises(KeyError, match="set_keys"):
        PPOLoss(actor)(td)
    with pytest.raises(KeyError, match="critic"):
        PPOLoss(actor)(builders["batch"](actor).exclude("advantage"))


def test_set_keys_renames_every_entry_on_static_data(builders):
    actor = builders["actor"]("categorical")
    critic = builders["critic"]()
    td = builders["batch"](actor)
    plain = PPOLoss(actor, critic)(td)
    renamed = td.rename_key_("action", "act").rename_key_("action_log_prob", "lp").rename_key_("advantage", "adv")
    renamed = renamed.rename_key_("value_target", "vt")
    loss = PPOLoss(actor, critic)
    with pytest.raises(KeyError):
        loss(renamed)
    loss.set_keys(action="act", sample_log_prob="lp", advantage="adv", value_target="vt")
    for key in SHARED:
        torch.testing.assert_close(loss(renamed)[key], plain[key])


def test_set_keys_end_to_end_through_a_collector_loop():
    from tensordict.nn import TensorDictModule
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv
    from torchrl.modules import ProbabilisticActor, ValueOperator
    from torchrl.objectives.utils import ValueEstimators

    torch.manual_seed(0)
    env = GymEnv("CartPole-v1", categorical_action_encoding=True)
    env.set_seed(0)
    net = TensorDictModule(torch.nn.Linear(4, 2), in_keys=["observation"], out_keys=["logits"])
    actor = ProbabilisticActor(net, in_keys=["logits"], distribution_class=torch.distributions.Categorical,
                               return_log_prob=True, log_prob_key="behaviour_lp", spec=env.action_spec)  # fmt: skip
    critic = ValueOperator(torch.nn.Linear(4, 1), in_keys=["observation"], out_keys=["v"])
    loss = PPOLoss(actor, critic)
    assert loss.tensor_keys.sample_log_prob == "behaviour_lp"  # read from the actor, as TorchRL does
    loss.set_keys(value="v", advantage="adv", value_target="vt")
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    before = [p.detach().clone() for p in loss.parameters()]
    collector = Collector(env, actor, frames_per_batch=64, total_frames=192, auto_register_policy_transforms=False)
    for batch in collector:
        with torch.no_grad():
            loss.value_estimator(batch)
        assert {"adv", "vt", "v"} <= set(batch.keys()) and "advantage" not in batch.keys()
        out = loss(batch)
        total = out["loss_objective"] + out["loss_entropy"] + out["loss_critic"]
        assert torch.isfinite(total)
        opt.zero_grad()
        total.backward()
        opt.step()
    collector.shutdown()
    assert all(not torch.equal(p, q) for p, q in zip(loss.parameters(), before, strict=True))


def test_stateful_parameters_give_the_same_losses(builders):
    actor, td, ours, ref = _pair(builders, "categorical", "cpu")
    stateful = PPOLoss(actor, builders["critic"](), functional=False)
    a, b = stateful(td), ref(td)
    for key in ("loss_objective", "clip_fraction", "kl_approx", "entropy"):
        torch.testing.assert_close(a[key], b[key], msg=key)
    assert len(list(stateful.parameters())) == len(list(ours.parameters()))
