"""FittedQLoss: a hand-computed target, equality with TorchRL's DQNLoss on the same batch, the target network's
delay under HardUpdate / SoftUpdate, keys and errors."""

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Categorical, OneHot
from torchrl.modules import MLP, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate

from rlblocks.losses.fitted_q import FittedQLoss, double_q_learning_target, q_learning_target, select_action_value


def make_actor(spec, obs_dim=4, seed=0):
    torch.manual_seed(seed)
    return QValueActor(MLP(in_features=obs_dim, out_features=spec.space.n, num_cells=[16]), in_keys=["observation"],
                       spec=spec)


def make_batch(spec, n=32, obs_dim=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    done = torch.rand(n, 1, generator=g) < 0.4
    return TensorDict({
        "observation": torch.randn(n, obs_dim, generator=g), "action": spec.rand((n,)),
        ("next", "observation"): torch.randn(n, obs_dim, generator=g),
        ("next", "reward"): torch.randn(n, 1, generator=g),
        ("next", "done"): done, ("next", "terminated"): done & (torch.rand(n, 1, generator=g) < 0.5),
    }, [n])


def perturb_(module, scale=0.5, seed=3):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


def test_hand_computed_target_and_loss():
    # Q(s) = W s with W = [[1, 0], [0, 2]]: Q(s=(1, 1)) = (1, 2), Q(s'=(3, -1)) = (3, -2), Q(s'=(0, 1)) = (0, 2)
    lin = nn.Linear(2, 2, bias=False)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 2.0]]))
    actor = QValueActor(lin, in_keys=["observation"], spec=Categorical(2))
    td = TensorDict({
        "observation": torch.tensor([[1.0, 1.0], [1.0, 1.0]]), "action": torch.tensor([0, 1]),
        ("next", "observation"): torch.tensor([[3.0, -1.0], [0.0, 1.0]]),
        ("next", "reward"): torch.tensor([[1.0], [-1.0]]),
        ("next", "done"): torch.tensor([[False], [True]]), ("next", "terminated"): torch.tensor([[False], [True]]),
    }, [2])
    loss = FittedQLoss(actor, gamma=0.5, delay_value=False)
    out = loss(td)
    # y_0 = 1 + 0.5 * max(3, -2) = 2.5 against Q(s, 0) = 1; y_1 = -1 (terminal) against Q(s, 1) = 2
    assert out["target_value"].item() == pytest.approx((2.5 - 1.0) / 2)
    assert out["q_value"].item() == pytest.approx(1.5)
    assert out["loss"].item() == pytest.approx(((1 - 2.5) ** 2 + (2 + 1) ** 2) / 2)
    assert out["td_error"].item() == pytest.approx((1.5 + 3.0) / 2)
    torch.testing.assert_close(td["td_error"], torch.tensor([[2.25], [9.0]]))
    out["loss"].backward()
    # d/dW of mean (Q(s,a) - y)^2 with y fixed: only the taken rows, 2 (Q - y) s / 2
    torch.testing.assert_close(lin.weight.grad, torch.tensor([[-1.5, -1.5], [3.0, 3.0]]))


def test_functional_targets():
    r, term = torch.tensor([1.0, 2.0]), torch.tensor([False, True])
    q_next = torch.tensor([[0.0, 4.0], [5.0, 1.0]])
    torch.testing.assert_close(q_learning_target(r, q_next, term, 0.5), torch.tensor([[3.0], [2.0]]))
    online = torch.tensor([[1.0, 0.0], [0.0, 1.0]])  # picks a'=0 then a'=1
    torch.testing.assert_close(double_q_learning_target(r, q_next, online, term, 0.5), torch.tensor([[1.0], [2.0]]))
    torch.testing.assert_close(select_action_value(q_next, torch.tensor([1, 0]), "categorical"),
                               torch.tensor([4.0, 5.0]))
    torch.testing.assert_close(select_action_value(q_next, torch.tensor([[0, 1], [1, 0]]), "one_hot"),
                               torch.tensor([4.0, 5.0]))
    with pytest.raises(ValueError, match="reward must be shaped"):
        q_learning_target(torch.zeros(3), q_next, term, 0.5)


@pytest.mark.parametrize("spec", [OneHot(3), Categorical(3)], ids=["one_hot", "categorical"])
@pytest.mark.parametrize("loss_function", ["l2", "smooth_l1"])
@pytest.mark.parametrize("double", [False, True])
@pytest.mark.parametrize("reduction", ["mean", "none"])
def test_equals_torchrl_dqn_loss(spec, loss_function, double, reduction):
    actor = make_actor(spec)
    ours = FittedQLoss(actor, gamma=0.9, loss_function=loss_function, double_dqn=double, reduction=reduction)
    theirs = DQNLoss(copy.deepcopy(actor), loss_function=loss_function, delay_value=True, double_dqn=double,
                     reduction=reduction)
    theirs.make_value_estimator(gamma=0.9)
    up_ours, up_theirs = HardUpdate(ours, value_network_update_interval=5), HardUpdate(theirs,
                                                                                        value_network_update_interval=5)
    # move the online weights away from the target ones, identically for both losses
    perturb_(ours.value_network_params)
    perturb_(theirs.value_network_params)
    batch = make_batch(spec)
    a, b = ours(batch.clone()), theirs(batch.clone())
    torch.testing.assert_close(a["loss"], b["loss"])
    a["loss"].sum().backward()
    b["loss"].sum().backward()
    for (_, pa), (_, pb) in zip(sorted(ours.named_parameters()), sorted(theirs.named_parameters()), strict=True):
        torch.testing.assert_close(pa.grad, pb.grad)
    for _ in range(5):
        up_ours.step(), up_theirs.step()
    torch.testing.assert_close(ours(batch.clone())["loss"], theirs(batch.clone())["loss"])


def test_the_target_network_is_used_until_it_is_updated():
    spec = OneHot(2)
    loss = FittedQLoss(make_actor(spec), gamma=0.99)
    updater = HardUpdate(loss, value_network_update_interval=3)
    batch = make_batch(spec)
    y0 = loss(batch.clone())["target_value"]
    perturb_(loss.value_network_params)  # e.g. an optimiser step
    out = loss(batch.clone())
    assert out["target_value"] == y0  # the target still uses theta^-
    updater.step(), updater.step()
    assert loss(batch.clone())["target_value"] == y0  # HardUpdate copies only every third step
    updater.step()
    y1 = loss(batch.clone())["target_value"]
    assert y1 != y0
    # now the target network equals the online one: same as bootstrapping from the current weights
    fresh = FittedQLoss(copy.deepcopy(loss.value_network), gamma=0.99, delay_value=False)
    with torch.no_grad():
        fresh.value_network_params.update_(loss.value_network_params.data)
    torch.testing.assert_close(fresh(batch.clone())["target_value"], y1)


def test_soft_update_moves_the_target_by_tau():
    spec = Categorical(2)
    loss = FittedQLoss(make_actor(spec), gamma=0.99)
    updater = SoftUpdate(loss, tau=0.25)
    before = loss.target_value_network_params.clone()
    perturb_(loss.value_network_params)
    updater.step()
    expected = before.apply(lambda t, s: 0.75 * t + 0.25 * s, loss.value_network_params.data)
    for key, value in expected.items(True, True):
        torch.testing.assert_close(loss.target_value_network_params.get(key), value)


def test_without_delay_the_target_follows_the_weights_without_gradient():
    spec = Categorical(2)
    loss = FittedQLoss(make_actor(spec), gamma=0.99, delay_value=False)
    batch = make_batch(spec)
    y0 = loss(batch.clone())["target_value"]
    perturb_(loss.value_network_params)
    assert loss(batch.clone())["target_value"] != y0
    with pytest.raises(RuntimeError, match="Did not find any target parameters"):
        HardUpdate(loss)


def test_truncation_bootstraps_and_termination_does_not():
    spec = Categorical(2)
    loss = FittedQLoss(make_actor(spec), gamma=0.5, delay_value=False, reduction="none")
    batch = make_batch(spec, n=4)
    batch["next", "done"] = torch.ones(4, 1, dtype=torch.bool)
    batch["next", "terminated"] = torch.tensor([[True], [False], [True], [False]])
    with torch.no_grad():
        q_next = loss.value_network(batch["next"].clone())["action_value"].amax(-1)
    loss(batch)
    q_sa = select_action_value(loss.value_network(batch.clone())["action_value"], batch["action"], "categorical")
    r = batch["next", "reward"].squeeze(-1)
    y = torch.where(batch["next", "terminated"].squeeze(-1), r, r + 0.5 * q_next)
    torch.testing.assert_close(batch["td_error"].squeeze(-1), (q_sa - y).detach() ** 2)


def test_set_keys_and_in_keys():
    spec = Categorical(2)
    loss = FittedQLoss(make_actor(spec), delay_value=False)
    assert set(loss.in_keys) == {"action", ("next", "reward"), ("next", "done"), ("next", "terminated"),
                                 "observation", ("next", "observation")}
    loss.set_keys(action="act", reward="rew")
    assert "act" in loss.in_keys and ("next", "rew") in loss.in_keys
    batch = make_batch(spec)
    batch.rename_key_("action", "act")
    batch.rename_key_(("next", "reward"), ("next", "rew"))
    assert torch.isfinite(loss(batch)["loss"])
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(state_value="v")


def test_priority_weights_give_the_weighted_mean():
    spec = Categorical(2)
    loss = FittedQLoss(make_actor(spec), delay_value=False, reduction="none")
    batch = make_batch(spec, n=8)
    per_sample = loss(batch.clone())["loss"]
    w = torch.linspace(0.5, 2.0, 8)
    batch["priority_weight"] = w
    loss.reduction = "mean"
    # importance-weighted mean, as TorchRL's losses reduce with prioritized-replay weights
    torch.testing.assert_close(loss(batch)["loss"], (w * per_sample).sum() / w.sum())


def test_argument_errors():
    actor = make_actor(Categorical(2))
    with pytest.raises(ValueError, match="loss_function"):
        FittedQLoss(actor, loss_function="huber")
    with pytest.raises(ValueError, match="delay_value=True"):
        FittedQLoss(actor, double_dqn=True, delay_value=False)
    with pytest.raises(ValueError, match="gamma"):
        FittedQLoss(actor, gamma=1.5)
    with pytest.raises(TypeError, match="needs action_space=.*TensorDict module"):
        FittedQLoss(nn.Linear(4, 2))
    with pytest.raises(ValueError, match="'one_hot', 'categorical'"):
        FittedQLoss(actor, action_space="ternary")
