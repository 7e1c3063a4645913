"""The shared on-policy update: one-gather minibatches equal the per-minibatch indexing loop, and
``OnPolicyUpdate`` takes exactly the steps of the loops written out by hand (PPO, TRPO's critic after its actor
step, REINFORCE on the whole batch), so every recipe that uses it learns as before."""

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from rlblocks.losses import PPOLoss, ReinforceLoss, TRPOLoss
from rlblocks.losses.on_policy_update import OnPolicyUpdate, epoch_minibatches, loss_data_keys


def test_epoch_minibatches_equal_the_per_minibatch_indexing_loop():
    n, mb, epochs = 50, 8, 3
    data = TensorDict({"a": torch.arange(n).float().unsqueeze(-1), "b": torch.randn(n, 2), "c": torch.zeros(n)}, [n])
    got = list(epoch_minibatches(data, mb, epochs=epochs, keys=["a", "b", "missing"],
                                 generator=torch.Generator().manual_seed(3)))
    g = torch.Generator().manual_seed(3)
    expected = []
    for _ in range(epochs):
        perm = torch.randperm(n, generator=g)
        expected += [data[perm[i : i + mb]] for i in range(0, n - mb + 1, mb)]
    assert len(got) == len(expected) == epochs * (n // mb)
    for x, y in zip(got, expected, strict=True):
        assert set(x.keys()) == {"a", "b"}
        torch.testing.assert_close(x["a"], y["a"])
        torch.testing.assert_close(x["b"], y["b"])
    for e in range(epochs):  # without replacement within an epoch
        seen = torch.cat([x["a"] for x in got[e * (n // mb) : (e + 1) * (n // mb)]]).flatten()
        assert seen.unique().numel() == seen.numel()


def test_epoch_minibatches_reject_bad_inputs():
    data = TensorDict({"a": torch.zeros(4, 5)}, [4, 5])
    with pytest.raises(ValueError, match="flat"):
        next(epoch_minibatches(data, 2))
    with pytest.raises(ValueError, match="minibatch_size"):
        next(epoch_minibatches(data.reshape(-1), 21))


def _actor_critic():
    net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2))

    module = TensorDictModule(nn.Sequential(net, NormalParamExtractor()), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    actor = ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=IndependentNormal,
                               return_log_prob=True)
    return actor, ValueOperator(nn.Linear(3, 1), in_keys=["observation"])


@pytest.mark.parametrize("cls", [PPOLoss, ClipPPOLoss, TRPOLoss])
def test_loss_data_keys_are_the_root_keys_the_loss_reads(cls):
    loss = cls(*_actor_critic())
    keys = loss_data_keys(loss)
    assert {"observation", "action", "action_log_prob", "advantage", "value_target", "state_value"} <= set(keys)
    assert not any(isinstance(k, tuple) and k[0] == "next" for k in keys)
    loss.set_keys(advantage="adv")
    assert "adv" in loss_data_keys(loss) and "advantage" not in loss_data_keys(loss)


def _batch(actor, envs: int = 4, steps: int = 16, seed: int = 0) -> TensorDict:
    """A [envs, steps] batch with the keys a policy-gradient loss reads, actions sampled from ``actor``."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(envs, steps, 3, generator=g)
    done = torch.rand(envs, steps, 1, generator=g) < 0.1
    td = TensorDict({"observation": obs,
                     "next": {"observation": torch.randn(envs, steps, 3, generator=g),
                              "reward": torch.randn(envs, steps, 1, generator=g),
                              "done": done, "terminated": done.clone()}}, [envs, steps])
    with torch.no_grad():
        actor(td)
    return td


def _hand_loop(loss, optim, batch, *, epochs, mb, max_norm, forward=None):
    """The recipe's update written out: GAE once, per epoch one permutation, minibatches, clip, step."""
    forward = forward or loss
    with torch.no_grad():
        loss.value_estimator(batch)
    flat = batch.reshape(-1)
    params = [p for g in optim.param_groups for p in g["params"]]
    for _ in range(epochs):
        perm = torch.randperm(flat.shape[0])
        for i in range(0, flat.shape[0] - mb + 1, mb):
            out = forward(flat[perm[i : i + mb]])
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
            optim.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(params, max_norm)
            optim.step()


def _params(module):
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


@pytest.mark.parametrize("cls", [PPOLoss, ClipPPOLoss])
def test_update_takes_the_steps_of_the_hand_written_ppo_loop(cls):
    torch.manual_seed(0)
    actor, critic = _actor_critic()
    batch = _batch(actor)
    twins = []
    for _ in range(2):
        a, c = copy.deepcopy(actor), copy.deepcopy(critic)
        loss = cls(a, c, functional=False)
        loss.make_value_estimator(ValueEstimators.GAE, gamma=0.9, lmbda=0.95)
        twins.append((loss, torch.optim.Adam(loss.parameters(), lr=1e-2)))
    torch.manual_seed(1)
    metrics = OnPolicyUpdate(twins[0][0], twins[0][1], epochs=3, minibatch_size=16, max_grad_norm=0.5)(batch.clone())
    torch.manual_seed(1)
    _hand_loop(twins[1][0], twins[1][1], batch.clone(), epochs=3, mb=16, max_norm=0.5)
    torch.testing.assert_close(_params(twins[0][0]), _params(twins[1][0]), rtol=0, atol=1e-6)
    assert (_params(twins[0][0]) - _params(cls(actor, critic, functional=False))).abs().max() > 1e-3  # it moved
    assert {"loss_objective", "loss_critic"} <= set(metrics)


def test_update_of_a_trust_region_loss_is_its_step_then_critic_minibatches():
    torch.manual_seed(0)
    actor, critic = _actor_critic()
    batch = _batch(actor, seed=2)
    runs = []
    for _ in range(2):
        loss = TRPOLoss(copy.deepcopy(actor), copy.deepcopy(critic), functional=False)
        loss.make_value_estimator(ValueEstimators.GAE, gamma=0.9, lmbda=0.95)
        runs.append((loss, torch.optim.Adam(loss.critic_network.parameters(), lr=1e-2)))
    torch.manual_seed(1)
    metrics = OnPolicyUpdate(*runs[0], epochs=2, minibatch_size=16, max_grad_norm=0.5)(batch.clone())
    torch.manual_seed(1)
    loss, optim = runs[1]
    data = batch.clone()
    with torch.no_grad():
        loss.value_estimator(data)
    info = loss.step(data.reshape(-1))
    data.pop("advantage"), data.pop("value_target")  # the hand loop recomputes them: the same values
    _hand_loop(loss, optim, data, epochs=2, mb=16, max_norm=0.5, forward=loss.critic_loss)
    torch.testing.assert_close(_params(runs[0][0].actor_network), _params(loss.actor_network), rtol=0, atol=1e-6)
    torch.testing.assert_close(_params(runs[0][0].critic_network), _params(loss.critic_network), rtol=0, atol=1e-6)
    assert metrics["kl"] == pytest.approx(float(info["kl"]), rel=1e-5)
    assert (_params(loss.actor_network) - _params(actor)).abs().max() > 1e-4  # the actor step was taken


def test_update_without_minibatches_is_one_step_on_the_whole_time_ordered_batch():
    torch.manual_seed(0)
    actor, critic = _actor_critic()
    batch = _batch(actor, seed=3)
    a = ReinforceLoss(copy.deepcopy(actor), copy.deepcopy(critic), gamma=0.9, functional=False)
    b = ReinforceLoss(copy.deepcopy(actor), copy.deepcopy(critic), gamma=0.9, functional=False)
    opt_a, opt_b = torch.optim.SGD(a.parameters(), lr=0.1), torch.optim.SGD(b.parameters(), lr=0.1)
    OnPolicyUpdate(a, opt_a, epochs=1, minibatch_size=None, max_grad_norm=None)(batch.clone())
    out = b(batch.clone())
    opt_b.zero_grad()
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    opt_b.step()
    torch.testing.assert_close(_params(a), _params(b), rtol=0, atol=1e-7)


def test_update_rejects_bad_settings_with_the_fix():
    actor, critic = _actor_critic()
    loss = PPOLoss(actor, critic)
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.9, lmbda=0.95)
    optim = torch.optim.Adam(loss.parameters())
    with pytest.raises(ValueError, match="epochs"):
        OnPolicyUpdate(loss, optim, epochs=0)
    with pytest.raises(ValueError, match="minibatch_size"):
        OnPolicyUpdate(loss, optim, minibatch_size=0)
    with pytest.raises(ValueError, match="smaller minibatch_size"):
        OnPolicyUpdate(loss, optim, minibatch_size=1000)(_batch(actor))
