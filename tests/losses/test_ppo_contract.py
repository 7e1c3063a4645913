"""PPOLoss as a drop-in for TorchRL's ClipPPOLoss: each option of TorchRL's constructor, composite (two-head)
actions, keyword-tensor calls, the estimators of make_value_estimator, and the errors ours raises instead."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import (
    NormalParamExtractor,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictSequential,
)
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss, SoftUpdate
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value import VTrace

from rlblocks.losses import PPOLoss

from .conftest import make_composite_actor


def _same_outputs(a, b, keys=None):
    keys = keys or [k for k in b.keys() if k != "composite_entropy"]
    assert set(keys) <= set(a.keys()), set(keys) - set(a.keys())
    for key in keys:
        torch.testing.assert_close(a[key], b[key], msg=key)


def _off_policy(builders, actor, n=128, seed=0):
    td = builders["batch"](actor, n=n, seed=seed)
    builders["perturb"](actor, 0.4)  # the ratios straddle the clip range
    return td


OPTIONS = [
    dict(clip_epsilon=(0.1, 0.3)),
    dict(clip_value=True),
    dict(clip_value=0.05, loss_critic_type="l2"),
    dict(clip_value=torch.tensor(0.05)),
    dict(reduction=None),
    dict(reduction="none"),
    dict(reduction="sum"),
    dict(entropy_coeff=0.05, critic_coeff=0.5, loss_critic_type="l1"),
    dict(critic_coeff=None),
    dict(entropy_bonus=False),
    dict(max_importance_ratio=1.2),
    dict(normalize_advantage=True),
    dict(separate_losses=True),
    dict(log_explained_variance=False),
]


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()))
def test_every_constructor_option_gives_clip_ppo_loss_numbers(builders, options):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _off_policy(builders, actor)
    ours, ref = PPOLoss(actor, critic, **options), ClipPPOLoss(actor, critic, **options)
    a, b = ours(td), ref(td)
    assert 0.05 < float(b["clip_fraction"]) < 0.95
    _same_outputs(a, b)
    assert set(a.keys()) == set(b.keys())  # no extra or missing diagnostic (no entropy without the bonus, ...)
    for key in [k for k in a.keys() if k.startswith("loss_")]:
        expected = td.shape if options.get("reduction") == "none" else torch.Size([])
        assert a[key].shape == expected, key
    ga = torch.autograd.grad(a["loss_objective"].sum(), list(actor.parameters()), retain_graph=True)
    gb = torch.autograd.grad(b["loss_objective"].sum(), list(actor.parameters()), retain_graph=True)
    for x, y in zip(ga, gb, strict=True):
        torch.testing.assert_close(x, y)


def test_clip_value_true_means_clip_epsilon_not_one(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _off_policy(builders, actor)
    td["state_value"] = td["value_target"] + torch.randn(td.shape + (1,), generator=torch.Generator().manual_seed(5))
    on = PPOLoss(actor, critic, clip_epsilon=0.15, clip_value=True, loss_critic_type="l2")
    assert float(on.clip_value) == pytest.approx(0.15)
    at_eps = PPOLoss(actor, critic, clip_epsilon=0.15, clip_value=0.15, loss_critic_type="l2")(td)
    at_one = PPOLoss(actor, critic, clip_epsilon=0.15, clip_value=1.0, loss_critic_type="l2")(td)
    out = on(td)
    torch.testing.assert_close(out["loss_critic"], at_eps["loss_critic"])
    assert not torch.allclose(out["loss_critic"], at_one["loss_critic"])
    for off in (False, None):
        assert "value_clip_fraction" not in PPOLoss(actor, critic, clip_value=off)(td).keys()


def test_asymmetric_clip_epsilon_clips_each_side_and_schedules_its_own_buffers(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _off_policy(builders, actor)
    loss = PPOLoss(actor, critic, clip_epsilon=(0.1, 0.3))
    ratio = (loss.actor_network.get_dist(td).log_prob(td["action"]) - td["action_log_prob"]).exp().unsqueeze(-1)
    adv = td["advantage"]
    expected = -torch.minimum(ratio * adv, ratio.clamp(0.9, 1.3) * adv).mean()  # hand-written DAPO clip-higher
    torch.testing.assert_close(loss(td)["loss_objective"], expected)
    assert {"clip_epsilon_low", "clip_epsilon_high"} <= dict(loss.named_buffers()).keys()
    loss.clip_epsilon_high = 0.5
    assert isinstance(loss.clip_epsilon_high, torch.Tensor) and float(loss.clip_epsilon_high) == 0.5
    with pytest.raises(AttributeError, match="clip_epsilon_low"):
        loss.clip_epsilon = 0.2
    with pytest.raises(AttributeError, match="'clip_epsilon'"):
        PPOLoss(actor, critic).clip_epsilon_low = 0.2
    with pytest.raises(ValueError, match="clip_value=0.2"):
        PPOLoss(actor, critic, clip_epsilon=(0.1, 0.3), clip_value=True)
    with pytest.raises(ValueError, match="length 2"):
        PPOLoss(actor, critic, clip_epsilon=(0.1, 0.2, 0.3))


def test_two_head_composite_policy_equals_clip_ppo_loss(builders):
    actor, critic = make_composite_actor(), builders["critic"]()
    td = _off_policy(builders, actor)
    ours, ref = PPOLoss(actor, critic), ClipPPOLoss(actor, critic)
    heads = [("action", "discrete"), ("action", "continuous")]
    assert ours.tensor_keys.action == heads  # read from the actor's heads, as TorchRL
    a, b = ours(td), ref(td)
    _same_outputs(a, b)
    torch.testing.assert_close(a["composite_entropy"], b["composite_entropy"])
    # the log-ratio is the sum of the heads' log-ratios: check one number by hand
    dist = actor.get_dist(td)
    lw = sum(dist.dists[key].log_prob(td[key]) - td[key[0], key[1] + "_log_prob"] for key in heads)
    torch.testing.assert_close(a["mean_ratio"], lw.exp().mean())
    # per-head entropy coefficients, keyed by each head's log-prob key
    coeff = {("action", "discrete_entropy"): 0.1, ("action", "continuous_entropy"): 0.0}
    mapped = PPOLoss(actor, critic, entropy_coeff=coeff)(td)
    entropy = a["composite_entropy"]["action", "discrete_entropy"]
    torch.testing.assert_close(entropy, dist.dists["action", "discrete"].entropy().unsqueeze(-1))
    torch.testing.assert_close(mapped["loss_entropy"], -0.1 * entropy.mean())


def test_set_keys_accepts_lists_of_keys_and_names_a_missing_head(builders):
    actor, critic = make_composite_actor(), builders["critic"]()
    td = _off_policy(builders, actor)
    plain = PPOLoss(actor, critic)(td)
    loss = PPOLoss(actor, critic)
    loss.set_keys(action=[("action", "discrete"), ("action", "continuous")],
                  sample_log_prob=[("action", "discrete_log_prob"), ("action", "continuous_log_prob")])  # fmt: skip
    assert isinstance(loss.tensor_keys.action, list)
    _same_outputs(loss(td), plain, ["loss_objective", "loss_critic", "kl_approx"])
    with pytest.raises(KeyError, match=r"continuous_log_prob.*set_keys\(sample_log_prob"):
        loss(td.exclude(("action", "continuous_log_prob")))


def test_keyword_tensor_call_equals_the_tensordict_call(builders):
    actor, critic = builders["actor"]("normal"), builders["critic"]()
    td = _trajectory(actor)
    loss = PPOLoss(actor, critic)
    kwargs = {"observation": td["observation"], "action": td["action"], "action_log_prob": td["action_log_prob"],
              "next_observation": td["next", "observation"], "next_reward": td["next", "reward"],
              "next_done": td["next", "done"], "next_terminated": td["next", "terminated"]}  # fmt: skip
    assert {"observation", "action", "action_log_prob", ("next", "reward")} <= set(loss.in_keys)
    values = loss(**kwargs)
    out = loss(td.select("observation", "action", "action_log_prob", "next"))
    assert len(values) == len(loss.out_keys)
    for key, value in zip(loss.out_keys, values, strict=True):
        torch.testing.assert_close(value, out[key], msg=key)
    loss.select_out_keys("loss_objective", "loss_critic")
    objective, critic_loss = loss(**kwargs)
    torch.testing.assert_close(objective, out["loss_objective"])
    torch.testing.assert_close(critic_loss, out["loss_critic"])


def test_public_loss_critic_equals_torchrl(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _off_policy(builders, actor)
    ours = PPOLoss(actor, critic, clip_value=0.05).loss_critic(td.clone())
    ref = ClipPPOLoss(actor, critic, clip_value=0.05).loss_critic(td.clone())
    assert len(ours) == 3
    for x, y in zip(ours, ref, strict=True):
        torch.testing.assert_close(x, y)


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def test_device_places_the_buffers(builders, device):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    loss = PPOLoss(actor, critic, clip_epsilon=(0.1, 0.2), clip_value=0.3, device=device)
    for name, buf in loss.named_buffers():
        if not name.startswith(("actor_network", "critic_network")):
            assert buf.device.type == device, name


def _trajectory(actor, T=40, seed=3):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(T + 1, 3, generator=g)
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[[15, T - 1]] = True
    td = TensorDict({"observation": obs[:-1], "next": {"observation": obs[1:], "reward": torch.randn(T, 1, generator=g),
                     "done": done, "terminated": done.clone()}}, [T])  # fmt: skip
    with torch.no_grad():
        actor(td)
    return td


@pytest.mark.parametrize("estimator", [ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda,
                                       ValueEstimators.GAE, ValueEstimators.VTrace])  # fmt: skip
def test_every_value_estimator_of_torchrl_runs_as_in_clip_ppo_loss(builders, estimator):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _trajectory(actor)
    builders["perturb"](actor, 0.3)
    ours, ref = PPOLoss(actor, critic), ClipPPOLoss(actor, critic)
    ours.make_value_estimator(estimator, gamma=0.9)
    ref.make_value_estimator(estimator, gamma=0.9)
    assert type(ours.value_estimator) is type(ref.value_estimator)
    _same_outputs(ours(td), ref(td), ["loss_objective", "loss_critic", "clip_fraction", "ESS"])
    if estimator is ValueEstimators.VTrace:
        assert isinstance(ours.value_estimator, VTrace)
    assert set(PPOLoss.SUPPORTED_VALUE_ESTIMATORS) == set(ClipPPOLoss.SUPPORTED_VALUE_ESTIMATORS)


def test_delay_actor_clips_against_the_proximal_policy_as_torchrl(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _off_policy(builders, actor)
    ours, ref = PPOLoss(actor, critic, delay_actor=True), ClipPPOLoss(actor, critic, delay_actor=True)
    SoftUpdate(ours, eps=0.5), SoftUpdate(ref, eps=0.5)
    _same_outputs(ours(td), ref(td))


def test_separate_losses_keeps_the_critic_loss_off_a_shared_trunk():
    trunk = TensorDictModule(nn.Sequential(nn.Linear(3, 8), nn.Tanh()), in_keys=["observation"], out_keys=["h"])
    head = TensorDictModule(nn.Sequential(nn.Linear(8, 4), NormalParamExtractor()), in_keys=["h"],
                            out_keys=["loc", "scale"])  # fmt: skip
    actor = ProbabilisticActor(ProbabilisticTensorDictSequential(trunk, head), in_keys=["loc", "scale"],
                               distribution_class=TanhNormal, return_log_prob=True)  # fmt: skip
    critic = TensorDictSequential(trunk, ValueOperator(nn.Linear(8, 1), in_keys=["h"]))
    g = torch.Generator().manual_seed(0)
    td = TensorDict({"observation": torch.randn(32, 3, generator=g)}, [32])
    with torch.no_grad():
        actor(td)
    td["advantage"], td["value_target"] = torch.randn(32, 1, generator=g), torch.randn(32, 1, generator=g)
    for separate in (False, True):
        loss = PPOLoss(actor, critic, separate_losses=separate, entropy_bonus=False)
        loss(td)["loss_critic"].backward()
        trunk_grads = [p.grad for p in loss.critic_network_params.values(True, True)][:2]
        reached = any(gr is not None and gr.abs().sum() > 0 for gr in trunk_grads)
        assert reached is not separate
        loss.zero_grad()
        for p in trunk.parameters():
            p.grad = None


def test_a_flat_advantage_is_refused_with_the_fix(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = builders["batch"](actor)
    td["advantage"] = td["advantage"].squeeze(-1)
    with pytest.raises(ValueError, match=r"outer product[\s\S]*unsqueeze\(-1\)"):
        PPOLoss(actor, critic)(td)


def test_a_nan_advantage_raises_naming_the_key_and_the_value_estimator(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = builders["batch"](actor)
    td["advantage"][5] = float("nan")
    with pytest.raises(ValueError, match=r"'advantage'.*NaN[\s\S]*value estimator"):
        PPOLoss(actor, critic)(td)
    loss = PPOLoss(actor, critic)
    loss.set_keys(advantage="adv")
    with pytest.raises(ValueError, match="'adv'"):
        loss(td.rename_key_("advantage", "adv"))
    # the check is an option: without it the NaN reaches the loss, as in TorchRL
    out = PPOLoss(actor, critic, check_finite=False)(td.rename_key_("adv", "advantage"))
    assert torch.isnan(out["loss_objective"])


def test_a_nan_reward_through_the_value_estimator_raises(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _trajectory(actor)
    td["next", "reward"][7] = float("nan")
    with pytest.raises(ValueError, match="rewards"):
        PPOLoss(actor, critic)(td)
