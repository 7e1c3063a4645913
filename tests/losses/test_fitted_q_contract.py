"""FittedQLoss as a drop-in for TorchRL's DQNLoss: for each constructor option, value estimator and calling
convention, ours and DQNLoss give the same loss, gradients and written priorities on the same batch; n-step
(MultiStep) data is discounted by gamma^n; what DQNLoss does and we refuse raises."""

import copy

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import (
    Categorical,
    LazyTensorStorage,
    MultiCategorical,
    MultiOneHot,
    OneHot,
    TensorDictPrioritizedReplayBuffer,
)
from torchrl.data.postprocs import MultiStep
from torchrl.modules import MLP, QValueActor, QValueModule
from torchrl.objectives import DQNLoss, SoftUpdate
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value import TD0Estimator

from rlblocks.losses.fitted_q import FittedQLoss, q_learning_target

OBS = 3


def make_actor(spec, seed=0):
    torch.manual_seed(seed)
    net = MLP(in_features=OBS, out_features=int(spec.shape[-1]) if spec.shape else spec.space.n, num_cells=[8])
    if isinstance(spec, MultiOneHot):  # QValueActor cannot pass the head sizes on: build its two parts
        return TensorDictSequential(
            TensorDictModule(net, in_keys=["observation"], out_keys=["action_value"]),
            QValueModule(action_space="mult_one_hot", var_nums=[int(n) for n in spec.nvec], spec=spec))
    return QValueActor(net, in_keys=["observation"], spec=spec)


def make_seq(spec, b=3, t=6, seed=1, p_done=0.25):
    """``[b, t]`` trajectories (time last), some of them ending (terminated or truncated) inside the window."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    obs = torch.randn(b, t + 1, OBS, generator=g)
    done = torch.rand(b, t, 1, generator=g) < p_done
    return TensorDict({
        "observation": obs[:, :-1], "action": spec.rand((b, t)),
        ("next", "observation"): obs[:, 1:], ("next", "reward"): torch.randn(b, t, 1, generator=g),
        ("next", "done"): done, ("next", "terminated"): done & (torch.rand(b, t, 1, generator=g) < 0.5),
        ("collector", "mask"): torch.ones(b, t, dtype=torch.bool),
    }, [b, t], names=[None, "time"])


def perturb_(params, seed=3):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in params.values(True, True):
            p.add_(0.5 * torch.randn(p.shape, generator=g))


def pair(spec, estimator=None, est_kwargs=None, perturb=True, **kwargs):
    """Ours and DQNLoss on copies of one actor, same options, same estimator, online weights moved off the target."""
    actor = make_actor(spec)
    if isinstance(spec, MultiOneHot):
        kwargs["action_space"] = spec
    ours, theirs = FittedQLoss(actor, **kwargs), DQNLoss(copy.deepcopy(actor), **kwargs)
    for loss in (ours, theirs):
        loss.make_value_estimator(estimator, **(est_kwargs or {"gamma": 0.9}))
        if loss.delay_value:
            SoftUpdate(loss, tau=0.1)
        if perturb:
            perturb_(loss.value_network_params)
    return ours, theirs


def assert_same(ours, theirs, data):
    """Equal loss, gradient and written priority on the same batch."""
    a_in, b_in = data.clone(), data.clone()
    a, b = ours(a_in), theirs(b_in)
    torch.testing.assert_close(a["loss"], b["loss"])
    torch.testing.assert_close(a_in["td_error"], b_in["td_error"])
    a["loss"].sum().backward()
    b["loss"].sum().backward()
    for (name, pa), (_, pb) in zip(sorted(ours.named_parameters()), sorted(theirs.named_parameters()), strict=True):
        if pa.grad is not None or pb.grad is not None:
            torch.testing.assert_close(pa.grad, pb.grad, msg=name)
    return a, b


@pytest.mark.parametrize("spec", [OneHot(4), Categorical(4), MultiOneHot([2, 3])],
                         ids=["one_hot", "categorical", "mult_one_hot"])
@pytest.mark.parametrize("delay_value,double_dqn", [(False, False), (True, False), (True, True)])
@pytest.mark.parametrize("loss_function", ["l1", "l2", "smooth_l1"])
def test_constructor_options_equal_dqn_loss(spec, delay_value, double_dqn, loss_function):
    ours, theirs = pair(spec, loss_function=loss_function, delay_value=delay_value, double_dqn=double_dqn)
    assert_same(ours, theirs, make_seq(spec))


@pytest.mark.parametrize("action_space", ["categorical", Categorical(4)], ids=["string", "spec"])
def test_a_plain_module_with_an_action_space_equals_dqn_loss(action_space):
    # (DQNLoss itself refuses a spec here: "Using specs in action_space is deprecated"; we accept both)
    torch.manual_seed(0)
    net = nn.Linear(OBS, 4)
    ours = FittedQLoss(net, action_space=action_space, delay_value=False)
    theirs = DQNLoss(copy.deepcopy(net), action_space="categorical", delay_value=False)
    assert ours.action_space == theirs.action_space == "categorical"
    assert_same(ours, theirs, make_seq(Categorical(4)))


@pytest.mark.parametrize("estimator,est_kwargs", [
    (ValueEstimators.TD0, {"gamma": 0.8}), (ValueEstimators.TD1, {"gamma": 0.8}),
    (ValueEstimators.TDLambda, {"gamma": 0.8, "lmbda": 0.7}), ("tdlambda", {"gamma": 0.95, "lmbda": 0.5}),
])
@pytest.mark.parametrize("double_dqn", [False, True])
def test_value_estimators_equal_dqn_loss(estimator, est_kwargs, double_dqn):
    ours, theirs = pair(OneHot(4), estimator, est_kwargs, double_dqn=double_dqn)
    assert_same(ours, theirs, make_seq(OneHot(4)))
    assert type(ours.value_estimator) is type(theirs.value_estimator)


def test_td1_target_is_the_discounted_return_to_the_end_of_the_window():
    # one trajectory, no done: y_t = sum_{k>=t} gamma^(k-t) r_k + gamma^(T-t) max_a Q(s_T, a), here with Q's own
    # weights (delay_value=False) computed in a loop
    spec, gamma = Categorical(4), 0.7
    loss = FittedQLoss(make_actor(spec), delay_value=False, reduction="none")
    loss.make_value_estimator(ValueEstimators.TD1, gamma=gamma)
    data = make_seq(spec, b=1, t=5, p_done=0.0)
    out = loss(data)
    with torch.no_grad():
        q = loss.value_network(data.clone())["action_value"]
        last = loss.value_network(data["next"][:, -1:].clone())["action_value"].amax(-1)[0, 0]
    r = data["next", "reward"][0, :, 0]
    y, ys = last, []
    for k in reversed(range(5)):
        y = r[k] + gamma * y
        ys.append(y)
    y = torch.stack(ys[::-1])
    q_sa = q[0].gather(-1, data["action"][0].unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(out["loss"][0], (q_sa - y) ** 2)


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("double_dqn", [False, True])
def test_multistep_data_is_discounted_by_gamma_to_the_n(n, double_dqn):
    gamma = 0.7
    ours, theirs = pair(OneHot(4), est_kwargs={"gamma": gamma}, double_dqn=double_dqn)
    data = MultiStep(gamma=gamma, n_steps=n)(make_seq(OneHot(4), b=4, t=8, p_done=0.1))
    steps = data["steps_to_next_obs"]
    assert (steps == n).any() and (steps < n).any()  # inside and at the end of the window
    a, _ = assert_same(ours, theirs, data)
    if not double_dqn:  # the target another way: our pure function with a per-sample gamma^steps
        with torch.no_grad(), ours.target_value_network_params.to_module(ours.value_network):
            q_next = ours.value_network(data["next"].clone())["action_value"]
        y = q_learning_target(data["next", "reward"], q_next, data["next", "terminated"], gamma ** steps.float())
        torch.testing.assert_close(a["target_value"], y.mean())
    # the data tells the two discounts apart: with steps_to_next_obs ignored (a one-step gamma, FittedQLoss's old
    # bug) the loss is off
    blind = copy.deepcopy(ours)
    blind.set_keys(steps_to_next_obs="absent")
    assert (blind(data.clone())["loss"] - a["loss"]).abs() > 1e-3


def test_set_keys_reach_the_estimator_and_renamed_steps_are_read():
    spec, gamma = OneHot(4), 0.9
    ours, theirs = pair(spec, est_kwargs={"gamma": gamma})
    data = MultiStep(gamma=gamma, n_steps=2)(make_seq(spec, b=2, t=5, p_done=0.0))
    ref = theirs(data.clone())["loss"]
    data.rename_key_("steps_to_next_obs", "n_steps")
    data.rename_key_(("next", "reward"), ("next", "rew"))
    ours.set_keys(steps_to_next_obs="n_steps", reward="rew", value_target="vt")
    est = ours.value_estimator.tensor_keys
    assert (est.steps_to_next_obs, est.reward, est.value_target) == ("n_steps", "rew", "vt")
    torch.testing.assert_close(ours(data)["loss"], ref)


def test_tensor_keys_have_dqn_loss_names_and_defaults():
    ours, theirs = pair(OneHot(4))
    for name, default in vars(theirs.tensor_keys).items():
        assert getattr(ours.tensor_keys, name) == default
    assert ours.out_keys == theirs.out_keys == ["loss"]
    assert set(ours.in_keys) == set(theirs.in_keys)


@pytest.mark.parametrize("spec", [OneHot(4), Categorical(4)], ids=["one_hot", "categorical"])
def test_keyword_tensor_call_returns_the_loss(spec):
    ours, theirs = pair(spec, perturb=False)
    data = make_seq(spec, b=5, t=1)[:, 0]
    kwargs = {"observation": data["observation"], "next_observation": data["next", "observation"],
              "action": data["action"], "next_reward": data["next", "reward"], "next_done": data["next", "done"],
              "next_terminated": data["next", "terminated"]}
    value = ours(**kwargs)
    assert isinstance(value, torch.Tensor) and value.shape == ()
    torch.testing.assert_close(value, ours(data.clone())["loss"])
    torch.testing.assert_close(value, theirs(**kwargs))


@pytest.mark.parametrize("use_prioritized_weights", ["auto", True, False])
@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_prioritized_weights_equal_dqn_loss(use_prioritized_weights, reduction):
    ours, theirs = pair(Categorical(4), use_prioritized_weights=use_prioritized_weights, reduction=reduction)
    data = make_seq(Categorical(4))
    data["priority_weight"] = torch.linspace(0.1, 3.0, data.numel()).reshape(data.shape)
    a, _ = assert_same(ours, theirs, data)
    unweighted = ours(data.exclude("priority_weight"))["loss"]
    assert (a["loss"] == unweighted) == (use_prioritized_weights is False)


def test_written_priorities_drive_a_prioritized_buffer_as_dqn_losses_do():
    spec = Categorical(4)
    ours, theirs = pair(spec)
    buffers = [TensorDictPrioritizedReplayBuffer(alpha=0.7, beta=0.9, storage=LazyTensorStorage(64))
               for _ in range(2)]
    data = make_seq(spec, b=8, t=8).reshape(-1)
    weights = []
    for rb, loss in zip(buffers, (ours, theirs), strict=True):
        rb.extend(data.clone())
        torch.manual_seed(5), np.random.seed(5)
        sample = rb.sample(16)
        assert "td_error" not in sample.keys()
        loss(sample)
        rb.update_tensordict_priority(sample)
        torch.manual_seed(6), np.random.seed(6)
        weights.append(rb.sample(256)["priority_weight"])
    torch.testing.assert_close(weights[0], weights[1])
    assert weights[0].std() > 1e-3  # the update did change the priorities


def test_reduction_none_and_none():
    ours, theirs = pair(Categorical(4), reduction="none")
    data = make_seq(Categorical(4))
    assert ours(data.clone())["loss"].shape == data.shape
    default = FittedQLoss(make_actor(Categorical(4)), reduction=None)
    assert default.reduction == "mean"


def test_state_dict_of_a_dqn_loss_loads():
    ours, theirs = pair(OneHot(4))
    data = make_seq(OneHot(4))
    theirs(data.clone())
    fresh = FittedQLoss(make_actor(OneHot(4), seed=7))
    fresh.make_value_estimator(gamma=0.9)
    SoftUpdate(fresh, tau=0.1)
    fresh.load_state_dict(theirs.state_dict())
    torch.testing.assert_close(fresh(data.clone())["loss"], theirs(data.clone())["loss"])


def test_constructor_gamma_is_the_default_estimator_gamma():
    spec = OneHot(4)
    ours = FittedQLoss(make_actor(spec), gamma=0.5)
    theirs = DQNLoss(make_actor(spec))
    theirs.make_value_estimator(gamma=0.5)
    SoftUpdate(ours, tau=0.1), SoftUpdate(theirs, tau=0.1)
    torch.testing.assert_close(ours(make_seq(spec))["loss"], theirs(make_seq(spec))["loss"])
    assert ours.value_estimator.gamma == 0.5
    ours.make_value_estimator(ValueEstimators.TD1)  # the constructor's gamma carries over
    assert ours.value_estimator.gamma == 0.5
    with pytest.raises(ValueError, match="give it in one place"):
        ours.make_value_estimator(gamma=0.9)
    with pytest.raises(ValueError, match="give it in one place"):
        ours.make_value_estimator(TD0Estimator(gamma=0.9, value_network=None))
    with pytest.raises(ValueError, match="gamma must lie"):
        FittedQLoss(make_actor(spec), gamma=-0.1)


def test_what_dqn_loss_does_and_we_refuse_raises():
    with pytest.raises(NotImplementedError, match="Supported value types"):
        FittedQLoss(make_actor(OneHot(4))).make_value_estimator(ValueEstimators.GAE)
    with pytest.raises(RuntimeError, match=r"set_keys\(<key>='some_key'\)"):
        FittedQLoss(make_actor(OneHot(4)), priority_key="prio")
    with pytest.raises(ValueError, match="refuses multi_categorical"):
        FittedQLoss(make_actor(OneHot(4)), action_space=MultiCategorical([2, 2]))
    no_space = TensorDictModule(nn.Linear(OBS, 4), in_keys=["observation"], out_keys=["action_value"])
    with pytest.raises(ValueError, match="pass action_space='one_hot' or 'categorical'"):
        FittedQLoss(no_space)
    assert FittedQLoss(no_space, action_space="one_hot").action_space == "one_hot"
    with pytest.raises(ValueError, match="refuses binary"):
        FittedQLoss(no_space, action_space="binary")
    with pytest.raises(ValueError, match="needs its head sizes"):
        FittedQLoss(no_space, action_space="mult_one_hot")
    with pytest.raises(TypeError, match="plain nn.Module value_network needs action_space='one_hot'"):
        FittedQLoss(nn.Linear(OBS, 5), action_space=MultiOneHot([2, 3]))
    with pytest.raises(ValueError, match="use_prioritized_weights"):
        FittedQLoss(make_actor(OneHot(4)), use_prioritized_weights="yes")
