"""BCLoss against hand-computed likelihoods and regressions; train_bc recovers a linear expert."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import distributions as D
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import ProbabilisticActor, TanhNormal

from rlblocks.imitation.bc import BCLoss, bc_nll, train_bc


def gaussian_actor(obs_dim, act_dim, dist=D.Normal, in_key="observation", **dist_kwargs):
    net = TensorDictModule(nn.Sequential(nn.Linear(obs_dim, 2 * act_dim), NormalParamExtractor()),
                           in_keys=[in_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=dist, distribution_kwargs=dist_kwargs)


def test_nll_of_normal_equals_hand_log_prob():
    torch.manual_seed(0)
    actor = gaussian_actor(3, 2)
    td = TensorDict({"observation": torch.randn(7, 3), "action": torch.randn(7, 2)}, [7])
    out = BCLoss(actor)(td)
    params = actor.module[0](td.clone())
    mu, s, a = params["loc"], params["scale"], td["action"]
    log_prob = (-0.5 * ((a - mu) / s) ** 2 - s.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
    torch.testing.assert_close(out["loss_bc"], -log_prob.mean())
    torch.testing.assert_close(out["nll"], -log_prob.mean().detach())
    assert out["loss_bc"].requires_grad and not out["nll"].requires_grad
    none = BCLoss(actor, reduction="none")(td)["loss_bc"]
    torch.testing.assert_close(none, -log_prob)


@pytest.mark.parametrize("shape", ["flat", "column"])
def test_nll_of_categorical_equals_hand_log_softmax(shape):
    torch.manual_seed(1)
    net = TensorDictModule(nn.Linear(4, 5), in_keys=["observation"], out_keys=["logits"])
    actor = ProbabilisticActor(net, in_keys=["logits"], distribution_class=D.Categorical)
    idx = torch.randint(5, (9,))
    td = TensorDict({"observation": torch.randn(9, 4), "action": idx if shape == "flat" else idx[:, None]}, [9])
    out = BCLoss(actor)(td)
    logits = net(td.clone())["logits"]
    hand = -torch.log_softmax(logits, -1).gather(-1, idx[:, None]).squeeze(-1).mean()
    torch.testing.assert_close(out["loss_bc"], hand)
    torch.testing.assert_close(out["accuracy"], (logits.argmax(-1) == idx).float().mean())


def test_tanh_normal_at_the_bounds_is_finite_and_clamped():
    torch.manual_seed(2)
    actor = gaussian_actor(3, 2, dist=TanhNormal, low=-1.0, high=1.0)
    td = TensorDict({"observation": torch.randn(6, 3), "action": torch.tensor([[1.0, -1.0]]).expand(6, 2)}, [6])
    loss = BCLoss(actor, action_eps=1e-3)(td)["loss_bc"]
    assert torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in actor.parameters()]
    assert all(torch.isfinite(g).all() for g in grads)
    dist = actor.get_dist(td)
    inside = torch.tensor([[1 - 1e-3, -1 + 1e-3]]).expand(6, 2)
    torch.testing.assert_close(bc_nll(dist, td["action"], td.batch_size, eps=1e-3), -dist.log_prob(inside))


def test_mse_for_deterministic_actor_and_set_keys_on_nested_observation():
    torch.manual_seed(3)
    lin = nn.Linear(3, 2)
    actor = TensorDictModule(lin, in_keys=[("observation", "state")], out_keys=["action"])
    td = TensorDict({"observation": {"state": torch.randn(8, 3)}, "expert_action": torch.randn(8, 2)}, [8])
    loss = BCLoss(actor)
    loss.set_keys(action="expert_action")
    out = loss(td)
    hand = (lin(td["observation", "state"]) - td["expert_action"]).pow(2).sum(-1).mean()
    torch.testing.assert_close(out["loss_bc"], hand)
    torch.testing.assert_close(out["mse"], hand.detach())
    assert "action" not in td.keys()  # the actor ran on a copy
    assert ("observation", "state") in loss.in_keys and "expert_action" in loss.in_keys
    l1 = BCLoss(actor, loss_type="l1")
    l1.set_keys(action="expert_action")
    torch.testing.assert_close(l1(td)["loss_bc"], (lin(td["observation", "state"]) - td["expert_action"]).abs()
                               .sum(-1).mean())


def test_bad_arguments_name_the_fix():
    det = TensorDictModule(nn.Linear(2, 2), in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match="probabilistic actor"):
        BCLoss(det, loss_type="nll")
    with pytest.raises(ValueError, match="loss_type"):
        BCLoss(det, loss_type="huber")
    td = TensorDict({"observation": torch.randn(4, 2)}, [4])
    with pytest.raises(KeyError, match="set_keys"):
        BCLoss(det)(td)
    with pytest.raises(ValueError, match="exactly one"):
        train_bc(det, td, steps=1, epochs=1)


def _linear_expert_data(n=512, seed=4):
    g = torch.Generator().manual_seed(seed)
    W = torch.tensor([[0.5, -1.0, 0.25], [0.0, 0.75, -0.5]])
    obs = torch.randn(n, 3, generator=g)
    return W, TensorDict({"observation": obs, "action": obs @ W.T}, [n])


def test_bc_recovers_a_linear_expert_deterministic():
    torch.manual_seed(5)
    W, data = _linear_expert_data()
    rb = ReplayBuffer(storage=LazyTensorStorage(len(data)))
    rb.extend(data)
    lin = nn.Linear(3, 2)
    actor = TensorDictModule(lin, in_keys=["observation"], out_keys=["action"])
    m = train_bc(actor, rb, steps=300, lr=0.05, batch_size=64, progress=False)
    assert m.batch_size == torch.Size([300]) and {"loss", "loss_bc", "mse", "grad_norm"} <= set(m.keys())
    assert m["loss"][-20:].mean() < 1e-3 < m["loss"][:5].mean()
    torch.testing.assert_close(lin.weight.detach(), W, atol=2e-2, rtol=0)


def test_bc_recovers_a_linear_expert_gaussian_nll():
    torch.manual_seed(6)
    W, data = _linear_expert_data()
    actor = gaussian_actor(3, 2)
    m = train_bc(actor, data, epochs=40, lr=0.02, batch_size=64, progress=False)  # a TensorDict works too
    assert m.shape[0] == 320 and m["nll"][-20:].mean() < m["nll"][:5].mean() - 1.0
    with torch.no_grad():
        mean = actor.get_dist(data).mean
    assert (mean - data["action"]).pow(2).sum(-1).mean() < 1e-2
