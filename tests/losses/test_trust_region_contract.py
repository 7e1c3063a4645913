"""TRPOLoss and NPGLoss on PPOLoss's base: a two-head (composite) policy through step(), device=, keyword-tensor
calls, TorchRL's value estimators, and the flat-advantage error."""

import pytest
import torch
from tensordict import TensorDict
from torch import distributions as D
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value import GAE, TD0Estimator, VTrace

from rlblocks.losses import NPGLoss, TRPOLoss

from .conftest import make_composite_actor

HEADS = [("action", "discrete"), ("action", "continuous")]


def _joint(actor, td):
    """Surrogate and per-state KL written by hand from the two heads (the KL of the factorised policy is the sum)."""
    with torch.no_grad():
        dist = actor.get_dist(td)
        lw = sum(dist.dists[k].log_prob(td[k]) - td[k[0], k[1] + "_log_prob"] for k in HEADS)
        return (lw.exp().unsqueeze(-1) * td["advantage"]).mean(), dist


def _kl(old, new):
    return sum(D.kl_divergence(old.dists[k], new.dists[k]) for k in HEADS).mean()


def test_trpo_step_on_a_two_head_policy_keeps_the_joint_kl_and_improves(builders):
    actor = make_composite_actor()
    td = builders["batch"](actor, n=256)
    loss = TRPOLoss(actor, builders["critic"](), delta=0.01)
    assert loss.tensor_keys.action == HEADS
    before, old = _joint(actor, td)
    info = loss.step(td)
    after, new = _joint(actor, td)
    assert bool(info["accepted"])
    kl = _kl(old, new)
    assert 1e-4 < kl <= 0.01 * (1 + 1e-4)
    torch.testing.assert_close(info["kl"], kl, rtol=1e-3, atol=1e-6)
    torch.testing.assert_close(info["improvement"], after - before, rtol=1e-3, atol=1e-6)
    assert after > before
    with pytest.raises(ValueError, match="kl_action_reduction='sum'"):
        TRPOLoss(actor, kl_action_reduction="mean").step(td)


def test_npg_step_on_a_two_head_policy_reports_the_joint_kl(builders):
    actor = make_composite_actor()
    td = builders["batch"](actor, n=256)
    before, old = _joint(actor, td)
    info = NPGLoss(actor, step_size=0.01).step(td)
    after, new = _joint(actor, td)
    assert bool(info["accepted"])
    torch.testing.assert_close(info["kl"], _kl(old, new), rtol=1e-3, atol=1e-6)
    torch.testing.assert_close(info["improvement"], after - before, rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("cls", [TRPOLoss, NPGLoss])
def test_forward_on_a_two_head_policy_and_by_keyword_tensors(builders, cls):
    actor, critic = make_composite_actor(), builders["critic"]()
    td = builders["batch"](actor, n=64)
    loss = cls(actor, critic, device="cpu")
    out = loss(td)
    torch.testing.assert_close(out["surrogate"], _joint(actor, td)[0])
    plain_actor = builders["actor"]("categorical")
    td = builders["batch"](plain_actor, n=64)
    loss = cls(plain_actor, critic)
    kwargs = {"observation": td["observation"], "action": td["action"], "action_log_prob": td["action_log_prob"],
              "advantage": td["advantage"], "value_target": td["value_target"]}  # fmt: skip
    loss.in_keys = list(kwargs)  # the advantage and target come with the call here, not from an estimator
    values = loss(**kwargs)
    full = loss(TensorDict(kwargs, td.batch_size))
    for key, value in zip(loss.out_keys, values, strict=True):
        torch.testing.assert_close(value, full[key], msg=key)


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


@pytest.mark.parametrize("estimator", [ValueEstimators.TD0, ValueEstimators.GAE, ValueEstimators.VTrace])
def test_torchrl_estimators_compute_the_advantage_of_step(builders, estimator):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = _trajectory(actor)
    loss = TRPOLoss(actor, critic)
    assert loss.make_value_estimator(estimator, gamma=0.9) is loss
    assert isinstance(loss.value_estimator, {ValueEstimators.TD0: TD0Estimator, ValueEstimators.GAE: GAE,
                                             ValueEstimators.VTrace: VTrace}[estimator])  # fmt: skip
    out = loss(td)
    assert "advantage" not in td.keys()  # computed on a copy
    if estimator is not ValueEstimators.VTrace:  # (TorchRL's VTrace re-runs the sampling actor: not reproducible)
        expected = td.clone()
        with torch.no_grad():
            loss.value_estimator(expected)
        torch.testing.assert_close(out["surrogate"], expected["advantage"].mean())  # ratio 1 on fresh data
    assert torch.isfinite(out["surrogate"]) and bool(loss.step(td)["accepted"])
    with pytest.raises(ValueError, match="needs a critic"):
        TRPOLoss(actor).make_value_estimator(estimator)


def test_a_flat_advantage_is_refused_by_step_and_forward(builders):
    actor = builders["actor"]("categorical")
    td = builders["batch"](actor)
    td["advantage"] = td["advantage"].squeeze(-1)
    for call in (TRPOLoss(actor).step, TRPOLoss(actor), NPGLoss(actor).step):
        with pytest.raises(ValueError, match=r"unsqueeze\(-1\)"):
            call(td)


@pytest.mark.parametrize("cls", [TRPOLoss, NPGLoss])
def test_critic_coeff_zero_drops_the_critic_loss(builders, cls):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = builders["batch"](actor)
    loss = cls(actor, critic, critic_coeff=0.0)
    assert "loss_critic" not in loss(td).keys() and "loss_critic" not in loss.out_keys
    with pytest.raises(ValueError, match="critic_coeff > 0"):
        loss.critic_loss(td)
    torch.testing.assert_close(cls(actor, critic, critic_coeff=0.5)(td)["loss_critic"],
                               0.5 * cls(actor, critic)(td)["loss_critic"])  # fmt: skip
