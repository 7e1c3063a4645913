"""PPOLoss's lean per-minibatch path (issue 14, update speed): coefficients read as floats see every change of the
buffers, the diagnostics equal TorchRL's log-space formulas on far off-policy data, the finiteness check has no
false alarm on finite data, masked data still takes TorchRL's masked reduction, and the negated clipped surrogate
is minus the objective, bit for bit."""

import copy
import math
import pickle

import pytest
import torch
from torchrl.objectives import ClipPPOLoss

from rlblocks.losses import PPOLoss
from rlblocks.losses.functional import clipped_surrogate

KEYS = ["loss_objective", "loss_entropy", "loss_critic", "clip_fraction", "entropy", "ESS", "kl_approx", "max_ratio",
        "mean_ratio"]


def _off_policy(builders, kind="normal", n=64, shift=0.4, seed=0):
    torch.manual_seed(seed)
    actor, critic = builders["actor"](kind), builders["critic"]()
    td = builders["batch"](actor, n=n, seed=seed)
    builders["perturb"](actor, shift)
    return actor, critic, td


def _same(a, b, keys=KEYS):
    for key in keys:
        torch.testing.assert_close(a[key], b[key], msg=key)


def _assign(loss):
    loss.clip_epsilon, loss.entropy_coeff = 0.05, 0.3  # TorchRL's scheduling: an in-place copy into the buffer


def _fill(loss):
    with torch.no_grad():
        loss.clip_epsilon.fill_(0.05)
        loss.entropy_coeff.fill_(0.3)


def _through_data(loss):  # .data writes bump no version counter
    loss.clip_epsilon.data.fill_(0.05)
    loss.entropy_coeff.data.fill_(0.3)


def _load(loss):
    state = loss.state_dict()
    state["clip_epsilon"], state["entropy_coeff"] = torch.tensor(0.05), torch.tensor(0.3)
    loss.load_state_dict(state)


def _replace(loss):
    loss.register_buffer("clip_epsilon", torch.tensor(0.05))
    loss.register_buffer("entropy_coeff", torch.tensor(0.3))


@pytest.mark.parametrize("change", [_assign, _fill, _through_data, _load, _replace], ids=lambda f: f.__name__[1:])
def test_coefficients_changed_after_a_call_are_the_ones_used(builders, change):
    actor, critic, td = _off_policy(builders)
    loss = PPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01)
    before = loss(td)  # reads (and keeps) the coefficients
    assert 0.1 < before["clip_fraction"] < 0.9
    expected = PPOLoss(actor, critic, clip_epsilon=0.05, entropy_coeff=0.3)(td)
    assert not torch.allclose(before["clip_fraction"], expected["clip_fraction"])
    assert not torch.allclose(before["loss_entropy"], expected["loss_entropy"])
    change(loss)
    _same(loss(td), expected)


def test_a_copy_of_a_loss_reads_its_own_coefficients(builders):
    actor, critic, td = _off_policy(builders)
    loss = PPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01)
    before = loss(td)
    copied = copy.deepcopy(loss)
    _fill(copied)  # an in-place change of the copy's buffers: the original keeps its own
    _same(copied(td), PPOLoss(actor, critic, clip_epsilon=0.05, entropy_coeff=0.3)(td))
    _same(loss(td), before)
    restored = pickle.loads(pickle.dumps(loss))
    _fill(restored)
    _same(restored(td), PPOLoss(actor, critic, clip_epsilon=0.05, entropy_coeff=0.3)(td))


def test_asymmetric_clip_read_as_floats_equals_clip_ppo_loss_after_scheduling(builders):
    actor, critic, td = _off_policy(builders)
    ours, ref = PPOLoss(actor, critic, clip_epsilon=(0.1, 0.3)), ClipPPOLoss(actor, critic, clip_epsilon=(0.1, 0.3))
    _same(ours(td), ref(td))
    ours.clip_epsilon_high = ref.clip_epsilon_high = 0.02
    _same(ours(td), ref(td))


@pytest.mark.parametrize("batch", [(256,), (8, 32)], ids=["flat", "two_dims"])
def test_diagnostics_equal_the_log_space_formulas_on_far_off_policy_data(builders, batch):
    torch.manual_seed(0)
    actor, critic = builders["actor"]("normal"), builders["critic"]()
    td = builders["batch"](actor, n=math.prod(batch), seed=3).reshape(batch)
    g = torch.Generator().manual_seed(0)
    shift = 8 * torch.randn(batch, generator=g)
    shift.view(-1)[0] = 60.0  # a ratio of 1e26: its square overflows float32
    td["action_log_prob"] = td["action_log_prob"] - shift  # log-weights = shift
    out = PPOLoss(actor, critic)(td)
    with torch.no_grad():
        lw = (actor.get_dist(td).log_prob(td["action"]) - td["action_log_prob"]).double()
    ess = (2 * lw.logsumexp(0) - (2 * lw).logsumexp(0)).exp() / batch[0]  # TorchRL's, in float64
    assert out["ESS"].shape == ess.shape
    torch.testing.assert_close(out["ESS"].double(), ess, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(out["kl_approx"].double(), (-lw).mean(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["max_ratio"].double(), lw.max().exp(), rtol=1e-5, atol=0)
    torch.testing.assert_close(out["mean_ratio"].double(), lw.exp().mean(), rtol=1e-5, atol=0)
    _same(out, ClipPPOLoss(actor, critic)(td), ["ESS", "kl_approx", "max_ratio", "mean_ratio", "clip_fraction"])


@pytest.mark.parametrize("normalize", [False, True])
def test_finite_advantages_whose_sum_overflows_pass_the_check_and_a_nan_still_raises(builders, normalize):
    actor, critic, td = _off_policy(builders)
    loss = PPOLoss(actor, critic, normalize_advantage=normalize)
    td["advantage"] = torch.full_like(td["advantage"], 3e38)  # finite; their sum is inf in float32
    assert torch.isinf(td["advantage"].sum())
    loss(td)  # no ValueError
    td["advantage"][5] = float("nan")
    with pytest.raises(ValueError, match="'advantage' has NaN or infinite entries: check the value estimator"):
        loss(td)


def test_masked_data_takes_torchrls_masked_reduction(builders):
    actor, critic, td = _off_policy(builders, "categorical")
    td["shifted_valid"] = torch.arange(td.shape[0]) % 3 != 0
    ours, ref = PPOLoss(actor, critic, normalize_advantage=True), ClipPPOLoss(actor, critic, normalize_advantage=True)
    a, b = ours(td), ref(td)
    _same(a, b)
    unmasked = ours(td.exclude("shifted_valid"))
    assert not torch.allclose(a["loss_objective"], unmasked["loss_objective"])


def test_negated_clipped_surrogate_is_minus_the_objective_in_value_and_gradient():
    g = torch.Generator().manual_seed(0)
    log_ratio = (0.4 * torch.randn(200, 1, generator=g)).requires_grad_()
    advantage = torch.randn(200, 1, generator=g)
    objective, clipped = clipped_surrogate(log_ratio.exp(), advantage, (0.1, 0.3))
    (grad,) = torch.autograd.grad(-objective.sum(), log_ratio)
    loss, clipped_too = clipped_surrogate(log_ratio.exp(), advantage, (0.1, 0.3), negate=True)
    (grad_too,) = torch.autograd.grad(loss.sum(), log_ratio)
    assert 0.1 < clipped.float().mean() < 0.9 and torch.equal(clipped, clipped_too)
    assert torch.equal(loss, -objective) and torch.equal(grad_too, grad)


def test_a_subclass_overriding_torchrls_hooks_gets_them_called(builders):
    calls = []

    class Hooked(PPOLoss):
        def _log_weight(self, *args, **kwargs):
            calls.append("_log_weight")
            return super()._log_weight(*args, **kwargs)

        def _standardize_advantage(self, *args, **kwargs):
            calls.append("_standardize_advantage")
            return super()._standardize_advantage(*args, **kwargs)

        def _weighted_loss_entropy(self, entropy):
            calls.append("_weighted_loss_entropy")
            return 2 * super()._weighted_loss_entropy(entropy)

        def _reduce_loss(self, *args, **kwargs):
            calls.append("_reduce_loss")
            return super()._reduce_loss(*args, **kwargs)

    actor, critic, td = _off_policy(builders)
    out = Hooked(actor, critic, normalize_advantage=True)(td)
    assert sorted(set(calls)) == ["_log_weight", "_reduce_loss", "_standardize_advantage", "_weighted_loss_entropy"]
    plain = PPOLoss(actor, critic, normalize_advantage=True)(td)
    _same(out, plain, [k for k in KEYS if k != "loss_entropy"])
    torch.testing.assert_close(out["loss_entropy"], 2 * plain["loss_entropy"])
