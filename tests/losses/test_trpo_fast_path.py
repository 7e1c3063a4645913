"""The trust-region step on plain tensors (``GaussianMLPProblem``) against the general, autograd one.

The recipes' actor (an MLP, a state-independent log-std, ``IndependentNormal``) takes the fast path; its gradient,
closed-form Fisher-vector product, CG direction and accepted step must equal those of ``NaturalGradientProblem``
(double backward through ``torch.distributions``) up to float rounding, for every KL convention, and anything else
must fall back to the general problem.
"""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator

from rlblocks.losses import NPGLoss, TRPOLoss
from rlblocks.losses.natural_gradient import fisher_vector_product
from rlblocks.losses.trust_region import GaussianMLPProblem, NaturalGradientProblem

OBS, ACT = 4, 3


def gaussian_actor(activation=nn.Tanh, act_dim=ACT, scale_lb=1e-4, dtype=torch.float64):
    torch.manual_seed(0)
    net = nn.Sequential(MLP(in_features=OBS, out_features=act_dim, num_cells=[16, 16], activation_class=activation),
                        AddStateIndependentNormalScale(act_dim, scale_lb=scale_lb)).to(dtype)
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=IndependentNormal,
                              distribution_kwargs={"validate_args": False}, return_log_prob=True)


def critic(dtype=torch.float64):
    return ValueOperator(MLP(in_features=OBS, out_features=1, num_cells=[8]).to(dtype), in_keys=["observation"])


def batch(actor, n=96, dtype=torch.float64, shape=None):
    g = torch.Generator().manual_seed(1)
    td = TensorDict({"observation": torch.randn(n, OBS, generator=g, dtype=dtype)}, [n])
    with torch.no_grad():
        actor(td)
        for p in actor.parameters():  # the data came from an older policy: ratios away from one
            p.add_(0.1 * torch.randn(p.shape, generator=g, dtype=dtype))
    td["advantage"] = torch.randn(n, 1, generator=g, dtype=dtype)
    td["value_target"] = torch.randn(n, 1, generator=g, dtype=dtype)
    return td if shape is None else td.reshape(*shape)


CONVENTIONS = [{}, {"kl_direction": "new_old", "kl_action_reduction": "mean", "damped_step_size": True}]


@pytest.mark.parametrize("kw", CONVENTIONS)
@pytest.mark.parametrize("activation", [nn.Tanh, nn.ReLU])
def test_direction_and_fisher_product_equal_the_autograd_ones(kw, activation):
    actor = gaussian_actor(activation)
    td = batch(actor)
    loss = TRPOLoss(actor, critic(), cg_iters=15, normalize_advantage=True, functional=False, **kw)
    fast = GaussianMLPProblem.build(loss, td)
    assert fast is not None
    slow = NaturalGradientProblem(loss, td.clone(False), 16)
    v = torch.randn(sum(p.numel() for p in actor.parameters()), dtype=torch.float64)
    want = fisher_vector_product(slow.mean_kl, slow.snapshot.params)(v)
    torch.testing.assert_close(fast.fisher_vector_product(v), want, rtol=1e-10, atol=1e-12)
    for name, a, b in zip(["surrogate", "g", "s", "sFs"], fast.direction()[:4], slow.direction()[:4], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12, msg=name)
    step = 0.5 * fast.direction()[2]
    got = fast.evaluate(step)
    fast.snapshot.restore()
    for a, b in zip(got, slow.evaluate(step), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("cls, kw", [(TRPOLoss, CONVENTIONS[0]), (TRPOLoss, CONVENTIONS[1]), (NPGLoss, {})])
def test_step_equals_the_general_step(cls, kw):
    results = []
    for fast in (True, False):
        actor = gaussian_actor()
        td = batch(actor, shape=(8, 12))  # a [envs, time] batch, as OnPolicyUpdate may pass it
        loss = cls(actor, critic(), normalize_advantage=True, functional=False, **kw)
        loss.gaussian_fast_path = fast
        assert GaussianMLPProblem.build(loss, td) is not None
        before = [p.detach().clone() for p in actor.parameters()]
        info = loss.step(td)
        after = [p.detach().clone() for p in actor.parameters()]
        assert max(float((p - q).abs().max()) for p, q in zip(after, before, strict=True)) > 1e-3  # it moved
        results.append((info, after))
    (fast_info, fast_params), (slow_info, slow_params) = results
    assert bool(fast_info["accepted"]) and bool(slow_info["accepted"])
    for p, q in zip(fast_params, slow_params, strict=True):
        torch.testing.assert_close(p, q, rtol=1e-9, atol=1e-12)
    for key in slow_info.keys():
        torch.testing.assert_close(fast_info[key].double(), slow_info[key].double(), rtol=1e-8, atol=1e-12, msg=key)


def test_a_scale_held_at_its_lower_bound_gets_no_gradient_or_curvature():
    actor = gaussian_actor(scale_lb=0.5)  # exp(0) = 1 > 0.5 for two dims; clamp the third
    with torch.no_grad():
        actor.module[0].module[1].state_independent_scale[2] = -3.0
    td = batch(actor)
    with torch.no_grad():
        actor.module[0].module[1].state_independent_scale[2] = -3.0  # batch() moved it
    loss = TRPOLoss(actor, critic(), functional=False)
    fast = GaussianMLPProblem.build(loss, td)
    slow = NaturalGradientProblem(loss, td.clone(False), 16)
    g = fast.direction()[1]
    assert g[-1] == 0 and g[-2] != 0
    torch.testing.assert_close(g, slow.direction()[1], rtol=1e-9, atol=1e-12)
    v = torch.ones_like(g)
    want = fisher_vector_product(slow.mean_kl, slow.snapshot.params)(v)
    torch.testing.assert_close(fast.fisher_vector_product(v), want, rtol=1e-10, atol=1e-12)


def test_nan_advantage_on_the_fast_path_restores_the_actor_bit_for_bit():
    actor = gaussian_actor()
    td = batch(actor)
    td["advantage"][3] = float("nan")
    loss = TRPOLoss(actor, critic(), functional=False)
    assert GaussianMLPProblem.build(loss, td) is not None
    state = {k: v.clone() for k, v in actor.state_dict().items()}
    info = loss.step(td)
    assert not bool(info["accepted"])
    for k, v in actor.state_dict().items():
        assert torch.equal(v, state[k]), k


def test_fisher_product_names_the_expected_length():
    actor = gaussian_actor()
    fast = GaussianMLPProblem.build(TRPOLoss(actor, critic(), functional=False), batch(actor))
    with pytest.raises(ValueError, match="flat vector of .* elements"):
        fast.fisher_vector_product(torch.zeros(3, dtype=torch.float64))


def test_other_losses_actors_and_data_take_the_general_problem(builders):
    actor = gaussian_actor()
    td = batch(actor)
    assert GaussianMLPProblem.build(TRPOLoss(actor, critic(), functional=True), td) is None  # parameters elsewhere
    masked = td.clone()
    masked["collector", "mask"] = torch.ones(td.shape[0], dtype=torch.bool)  # TorchRL's reduction reads it
    loss = TRPOLoss(actor, critic(), functional=False)
    assert GaussianMLPProblem.build(loss, td) is not None
    assert GaussianMLPProblem.build(loss, masked) is None
    state_dependent = builders["actor"]("normal", obs_dim=OBS)  # NormalParamExtractor: scale from the network
    assert GaussianMLPProblem.build(TRPOLoss(state_dependent, critic(torch.float32), functional=False),
                                    builders["batch"](state_dependent, obs_dim=OBS)) is None
