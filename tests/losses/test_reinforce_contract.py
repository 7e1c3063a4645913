"""ReinforceLoss as a drop-in for TorchRL's ReinforceLoss: its output keys and defaults, delay_value, clip_value,
separate_losses, reduction, keyword-tensor calls, with our Monte Carlo baseline kept as an addition."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives import ReinforceLoss as TorchRLReinforceLoss
from torchrl.objectives import SoftUpdate
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value import GAE

from rlblocks.losses import ReinforceLoss


def _trajectory(actor, T=30, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(T + 1, 3, generator=g)
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[[11, T - 1]] = True
    td = TensorDict({"observation": obs[:-1], "next": {"observation": obs[1:], "reward": torch.randn(T, 1, generator=g),
                     "done": done, "terminated": done.clone()}}, [T])  # fmt: skip
    with torch.no_grad():
        actor(td)
    return td


def _with_gae(td, critic):
    with torch.no_grad():
        GAE(gamma=0.9, lmbda=0.9, value_network=critic)(td)
    return td


OPTIONS = [dict(), dict(loss_critic_type="l2"), dict(clip_value=0.05), dict(clip_value=torch.tensor(0.05)),
           dict(reduction=None), dict(reduction="none"), dict(reduction="sum"), dict(separate_losses=True),
           dict(functional=False)]  # fmt: skip


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "defaults")
def test_losses_equal_torchrl_reinforce_on_the_same_batch(builders, options):
    actor, critic = builders["actor"]("normal"), builders["critic"]()
    td = _with_gae(_trajectory(actor), critic)
    td["state_value"] = td["state_value"] + 0.2  # the data's old values differ from the critic's: clipping binds
    ours, ref = ReinforceLoss(actor, critic, **options), TorchRLReinforceLoss(actor, critic, **options)
    a, b = ours(td.clone()), ref(td.clone())
    for key in b.keys():
        torch.testing.assert_close(a[key], b[key], msg=key)
    assert {"loss_actor", "loss_value"} == {k for k in a.keys() if k.startswith("loss_")}
    if options.get("reduction") == "none":
        assert a["loss_actor"].shape == td.shape and a["loss_value"].shape == td.shape
    if "clip_value" in options:
        assert 0 < float(a["value_clip_fraction"]) <= 1


def test_the_default_critic_loss_is_smooth_l1(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _with_gae(_trajectory(actor), critic)
    out = ReinforceLoss(actor, critic)(td)
    value = critic(td.clone())["state_value"]
    torch.testing.assert_close(out["loss_value"], nn.functional.smooth_l1_loss(value, td["value_target"]))


@pytest.mark.parametrize("estimator", [ValueEstimators.TD0, ValueEstimators.TDLambda])
def test_delay_value_bootstraps_from_the_target_critic_as_torchrl(builders, estimator):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _trajectory(actor)
    ours = ReinforceLoss(actor, critic, delay_value=True)
    ref = TorchRLReinforceLoss(actor, critic, delay_value=True)
    for loss in (ours, ref):
        loss.make_value_estimator(estimator, gamma=0.9)
        SoftUpdate(loss, eps=0.5)
    assert set(ours.target_critic_network_params.keys(True, True)) == set(ours.critic_network_params.keys(True, True))
    with torch.no_grad():  # move the online critic: the target (bootstrap) must stay where it was
        for p in ours.critic_network_params.values(True, True):
            p.add_(0.5)
    a, b = ours(td.clone()), ref(td.clone())
    torch.testing.assert_close(a["loss_actor"], b["loss_actor"])
    torch.testing.assert_close(a["loss_value"], b["loss_value"])


def test_delay_value_baselines_the_monte_carlo_return_with_the_target_critic(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _trajectory(actor)
    loss = ReinforceLoss(actor, critic, delay_value=True, gamma=0.9)
    SoftUpdate(loss, eps=0.5)
    with torch.no_grad():
        expected = ReinforceLoss(actor, critic, gamma=0.9)(td.clone())["loss_actor"]  # the critic as it is now
        for p in loss.critic_network_params.values(True, True):  # moves the online critic (shared with `critic`)
            p.add_(0.5)
        moved = ReinforceLoss(actor, critic, gamma=0.9)(td.clone())["loss_actor"]
    assert not torch.allclose(moved, expected)
    torch.testing.assert_close(loss(td.clone())["loss_actor"], expected)  # the target critic did not move
    with pytest.raises(ValueError, match="functional=True"):
        ReinforceLoss(actor, critic, delay_value=True, functional=False)
    with pytest.raises(ValueError, match="critic_network"):
        ReinforceLoss(actor, delay_value=True)


def test_clip_value_needs_a_float_and_the_old_value(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    for bad in (True, "0.1", torch.ones(2)):
        with pytest.raises(ValueError, match="float or a scalar tensor"):
            ReinforceLoss(actor, critic, clip_value=bad)
    td = _with_gae(_trajectory(actor), critic).exclude("state_value")
    with pytest.raises(KeyError, match="state_value"):
        ReinforceLoss(actor, critic, clip_value=0.1)(td)


def test_separate_losses_keeps_loss_value_off_a_shared_trunk():
    trunk = TensorDictModule(nn.Sequential(nn.Linear(3, 8), nn.Tanh()), in_keys=["observation"], out_keys=["h"])
    actor = ProbabilisticActor(
        TensorDictSequential(trunk, TensorDictModule(nn.Linear(8, 2), in_keys=["h"], out_keys=["logits"])),
        in_keys=["logits"], distribution_class=torch.distributions.Categorical, return_log_prob=True,
    )  # fmt: skip
    critic = TensorDictSequential(trunk, ValueOperator(nn.Linear(8, 1), in_keys=["h"]))
    td = _trajectory(actor)
    for separate in (False, True):
        loss = ReinforceLoss(actor, critic, separate_losses=separate)
        loss(td.clone())["loss_value"].backward()
        trunk_grads = [p.grad for p in loss.critic_network_params.values(True, True)][:2]
        assert any(g is not None and g.abs().sum() > 0 for g in trunk_grads) is not separate
        loss.zero_grad()


def test_keyword_tensor_call_equals_the_tensordict_call(builders):
    actor, critic = builders["actor"]("normal"), builders["critic"]()
    td = _trajectory(actor)
    loss = ReinforceLoss(actor, critic)
    kwargs = {"observation": td["observation"], "action": td["action"], "next_observation": td["next", "observation"],
              "next_reward": td["next", "reward"], "next_done": td["next", "done"],
              "next_terminated": td["next", "terminated"]}  # fmt: skip
    values = loss(**kwargs)
    out = loss(td.select("observation", "action", "next"))
    assert loss.out_keys[:2] == ["loss_actor", "loss_value"]  # TorchRL's order first, our diagnostics after
    for key, value in zip(loss.out_keys, values, strict=True):
        torch.testing.assert_close(value, out[key], msg=key)
    loss.select_out_keys("loss_actor")
    torch.testing.assert_close(loss(**kwargs), out["loss_actor"])


def test_reduction_none_keeps_one_entry_per_step_and_bad_values_name_the_choices(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _trajectory(actor)
    out = ReinforceLoss(actor, critic, reduction="none")(td)
    mean = ReinforceLoss(actor, critic)(td)
    torch.testing.assert_close(out["loss_actor"].mean(), mean["loss_actor"])
    with pytest.raises(ValueError, match="'sum'"):
        ReinforceLoss(actor, critic, reduction="max")


def test_critic_coeff_zero_keeps_the_baseline_and_drops_loss_value(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _trajectory(actor)
    fixed = ReinforceLoss(actor, critic, critic_coeff=0.0)(td)
    trained = ReinforceLoss(actor, critic)(td)
    assert "loss_value" not in fixed.keys() and "loss_value" in trained.keys()
    torch.testing.assert_close(fixed["loss_actor"], trained["loss_actor"])  # the same baselined advantage
    plain = ReinforceLoss(actor)(td)
    assert not torch.allclose(fixed["loss_actor"], plain["loss_actor"])
