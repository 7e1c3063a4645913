"""TRPOLoss and NPGLoss: the trust region holds, the surrogate improves, failures restore the actor exactly,
and NPG's step is the explicitly computed natural gradient with the normalised length."""

import copy
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import distributions as D
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, TruncatedNormal

from rlblocks.losses import NPGLoss, TRPOLoss
from rlblocks.losses.trust_region import NaturalGradientProblem

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _state(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _assert_bitwise_equal(module, state):
    for k, v in module.state_dict().items():
        assert torch.equal(v, state[k]), f"{k} changed"


def _surrogate(actor, td):
    with torch.no_grad():
        lp = actor.get_dist(td).log_prob(td["action"])
        return ((lp - td["action_log_prob"]).exp().unsqueeze(-1) * td["advantage"]).mean()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kind", ["categorical", "tanh_normal", "normal"])
def test_trpo_step_keeps_the_kl_within_delta_and_improves_the_surrogate(builders, kind, device):
    actor = builders["actor"](kind, device=device)
    td = builders["batch"](actor, n=256, device=device)
    old_actor = copy.deepcopy(actor)
    loss = TRPOLoss(actor, builders["critic"](device=device), delta=0.01)
    before = _surrogate(actor, td)
    info = loss.step(td)
    assert bool(info["accepted"])
    with torch.no_grad():
        kl = D.kl_divergence(old_actor.get_dist(td), actor.get_dist(td)).mean()
    assert kl <= 0.01 * (1 + 1e-4)
    assert kl > 1e-4  # a real step was taken, not a vanishing one
    torch.testing.assert_close(info["kl"], kl, rtol=1e-3, atol=1e-6)
    after = _surrogate(actor, td)
    assert after > before
    torch.testing.assert_close(info["improvement"], after - before, rtol=1e-3, atol=1e-6)
    assert 1 <= info["cg_iterations"] <= 10 and torch.isfinite(info["cg_residual"])


def test_trpo_restores_the_actor_bit_for_bit_on_a_nan_advantage(builders):
    actor = builders["actor"]("categorical")
    td = builders["batch"](actor)
    td["advantage"][3] = float("nan")
    state = _state(actor)
    info = TRPOLoss(actor, delta=1e-8).step(td)
    assert not bool(info["accepted"])
    _assert_bitwise_equal(actor, state)


class _ScaleOnly(nn.Module):
    """``N(0, exp(log_std)^2)``: one parameter, and it records every value the policy is evaluated at."""

    def __init__(self):
        super().__init__()
        self.log_std = nn.Parameter(torch.zeros(1))
        self.seen = []

    def forward(self, obs):
        self.seen.append(self.log_std.detach().clone())
        return torch.zeros_like(obs), self.log_std.exp().expand_as(obs)


def _scale_problem():
    module = _ScaleOnly()
    actor = ProbabilisticActor(
        TensorDictModule(module, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], distribution_class=IndependentNormal, return_log_prob=True,
        default_interaction_type="random",
    )  # fmt: skip
    td = TensorDict({"observation": torch.zeros(512, 1)}, [512])
    torch.manual_seed(0)
    with torch.no_grad():
        actor(td)
    # A = 1 - a^2 rewards actions near the mean: the gradient shrinks the scale, where the true KL grows
    # exponentially (KL(N(0,1) || N(0,e^-x)) = -x + e^{2x}/2 - 1/2) while its quadratic model is only x^2
    td["advantage"] = 1 - td["action"].pow(2)
    return module, actor, td


def test_trpo_damped_step_size_scales_the_full_step_by_the_damped_curvature(builders):
    """expected_improvement = g^T full_step is linear in the step length, so the two sizings' ratio is
    sqrt(s^T F s / s^T (F + damping I) s) exactly, with s and s^T F s recomputed here from the same direction."""
    actor = builders["actor"]("normal")
    td = builders["batch"](actor, n=256)
    infos, dirs = {}, {}
    for damped in (False, True):
        clone = copy.deepcopy(actor)
        loss = TRPOLoss(clone, damping=0.5, damped_step_size=damped)
        dirs[damped] = NaturalGradientProblem(loss, td.clone(False), loss.kl_samples).direction()
        infos[damped] = loss.step(td)
    _, _, s, shs, _ = dirs[False]
    ratio = infos[True]["expected_improvement"] / infos[False]["expected_improvement"]
    torch.testing.assert_close(ratio, (shs / (shs + 0.5 * s.dot(s))).sqrt(), rtol=1e-4, atol=0)
    assert ratio < 0.99  # the damping mattered on this problem


def test_trpo_kl_direction_checks_and_reports_the_chosen_kl(builders):
    """The reported kl is KL(old || new) or KL(new || old), recomputed here with torch.distributions on the actor's
    distributions before and after the step, and it is within the trust region."""
    torch.manual_seed(0)  # a fixed problem on which the two KLs differ (a rare unseeded actor makes them ~equal)
    actor = builders["actor"]("normal")
    td = builders["batch"](actor, n=256)
    gaps = []
    for direction in ("old_new", "new_old"):
        clone = copy.deepcopy(actor)
        with torch.no_grad():
            old = clone.get_dist(td)
        loss = TRPOLoss(clone, delta=0.02, kl_direction=direction)
        info = loss.step(td)
        assert bool(info["accepted"])
        with torch.no_grad():
            new = clone.get_dist(td)
            forward, reverse = D.kl_divergence(old, new).mean(), D.kl_divergence(new, old).mean()
        want = forward if direction == "old_new" else reverse
        torch.testing.assert_close(info["kl"].to(want.dtype), want, rtol=1e-4, atol=1e-7)
        assert want <= 0.02 + 1e-6
        gaps.append(abs(forward - reverse) / want)
    assert min(gaps) > 1e-3  # the two KLs differ on this problem: the check above tells the directions apart
    with pytest.raises(ValueError, match="kl_direction"):
        TRPOLoss(actor, kl_direction="forward")


def test_trpo_kl_action_reduction_mean_constrains_the_per_dimension_average(builders):
    """With "mean" the reported kl is the per-dimension KL of torch's (non-Independent) Normals averaged over batch
    and action dimensions, recomputed here; it is within delta while the joint KL (up to d = 2 times it) is not. It is
    the "sum" problem with delta and damping scaled by d: the same step."""
    actor = builders["actor"]("normal")
    td = builders["batch"](actor, n=256)
    steps = {}
    for reduction, delta, damping in (("mean", 0.02, 0.1), ("sum", 0.04, 0.2)):
        clone = copy.deepcopy(actor)
        with torch.no_grad():
            old = clone.get_dist(td).base_dist
        info = TRPOLoss(clone, delta=delta, damping=damping, kl_action_reduction=reduction).step(td)
        assert bool(info["accepted"])
        with torch.no_grad():
            new = clone.get_dist(td).base_dist
        per_dim = D.kl_divergence(D.Normal(old.loc, old.scale), D.Normal(new.loc, new.scale))
        assert per_dim.shape == (256, 2)
        want = per_dim.mean() if reduction == "mean" else per_dim.sum(-1).mean()
        torch.testing.assert_close(info["kl"].to(want.dtype), want, rtol=1e-4, atol=1e-7)
        assert want <= delta + 1e-6
        if reduction == "mean":
            assert per_dim.sum(-1).mean() > delta  # the joint KL is outside: the trust region is wider
        steps[reduction] = torch.cat([p.detach().reshape(-1) for p in clone.parameters()])
    torch.testing.assert_close(steps["mean"], steps["sum"], rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="kl_action_reduction"):
        TRPOLoss(actor, kl_action_reduction="max")


@pytest.mark.parametrize("kind", ["categorical", "tanh_normal"])
def test_trpo_kl_action_reduction_counts_action_dimensions_not_categories(builders, kind):
    """A Categorical action is one dimension (mean == sum, whatever the number of categories); a 2-d TanhNormal's
    Monte Carlo KL is divided by 2: the "mean" step with delta equals the "sum" step with 2 delta and 2 damping."""
    actor = builders["actor"](kind)
    td = builders["batch"](actor, n=256)
    d = 1 if kind == "categorical" else 2
    steps = []
    for reduction, scale in (("mean", 1), ("sum", d)):
        clone = copy.deepcopy(actor)
        info = TRPOLoss(clone, delta=0.02 * scale, damping=0.1 * scale, kl_action_reduction=reduction).step(td)
        assert bool(info["accepted"])
        steps.append(torch.cat([p.detach().reshape(-1) for p in clone.parameters()]))
    torch.testing.assert_close(steps[0], steps[1], rtol=1e-4, atol=1e-6)


def test_trpo_restores_the_actor_bit_for_bit_when_no_candidate_meets_the_constraint():
    module, actor, td = _scale_problem()
    state = _state(actor)
    loss = TRPOLoss(actor, delta=10.0, max_backtracks=0)
    module.seen.clear()
    info = loss.step(td)
    assert not bool(info["accepted"]) and info["kl"] > 10.0
    assert any(not torch.equal(v, state["module.0.module.log_std"]) for v in module.seen), "no candidate was tried"
    _assert_bitwise_equal(actor, state)


def test_trpo_backtracks_until_the_exact_kl_holds():
    module, actor, td = _scale_problem()
    info = TRPOLoss(actor, delta=10.0, max_backtracks=10).step(td)
    assert bool(info["accepted"]) and info["backtracks"] >= 1
    x = -module.log_std.item()
    assert x > 0  # the scale shrank
    exact_kl = -x + math.exp(2 * x) / 2 - 0.5
    assert exact_kl <= 10.0
    torch.testing.assert_close(info["kl"].item(), exact_kl, rtol=1e-4, atol=1e-6)
    # the previous, longer candidate broke the constraint
    longer = x / 0.8
    assert -longer + math.exp(2 * longer) / 2 - 0.5 > 10.0


def test_trpo_uses_the_sampled_kl_when_there_is_no_closed_form():
    net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2))

    class LocScale(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, obs):
            out = self.net(obs)
            return out[..., :1], nn.functional.softplus(out[..., 1:]) + 0.1

    actor = ProbabilisticActor(
        TensorDictModule(LocScale(), in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], distribution_class=TruncatedNormal, return_log_prob=True,
        default_interaction_type="random",
    )  # fmt: skip
    td = TensorDict({"observation": torch.randn(128, 3)}, [128])
    with torch.no_grad():
        actor(td)
    td["advantage"] = torch.randn(128, 1)
    state = _state(actor)
    info = TRPOLoss(actor, delta=0.01).step(td)
    assert bool(info["accepted"]) and info["kl"] <= 0.01
    assert any(not torch.equal(v, state[k]) for k, v in actor.state_dict().items())


def test_trpo_forward_trains_only_the_critic_and_logs_the_surrogate(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    td = builders["batch"](actor)
    out = TRPOLoss(actor, critic)(td)
    assert [k for k in out.keys() if k.startswith("loss_")] == ["loss_critic"]
    assert out["loss_critic"].requires_grad and not out["surrogate"].requires_grad
    # on-policy data: every ratio is one, so the surrogate is the mean advantage
    torch.testing.assert_close(out["surrogate"], td["advantage"].mean())
    torch.testing.assert_close(
        out["loss_critic"], (critic(td.clone())["state_value"] - td["value_target"]).pow(2).mean()
    )


def test_trpo_runs_its_value_estimator_when_the_data_has_no_advantage(builders):
    actor, critic = builders["actor"]("categorical"), builders["critic"]()
    T = 40
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(T + 1, 3, generator=g)
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = True
    td = TensorDict({"observation": obs[:-1],
                     "next": {"observation": obs[1:], "reward": torch.randn(T, 1, generator=g), "done": done,
                              "terminated": done.clone()}}, [T])  # fmt: skip
    with torch.no_grad():
        actor(td)
    info = TRPOLoss(actor, critic).step(td)
    assert bool(info["accepted"])


def test_trpo_set_keys_gives_the_same_step_on_renamed_data(builders):
    actor = builders["actor"]("categorical")
    td = builders["batch"](actor)
    twin = copy.deepcopy(actor)
    TRPOLoss(actor).step(td)
    renamed = td.clone().rename_key_("action", "act").rename_key_("action_log_prob", "lp").rename_key_("advantage", "A")
    loss = TRPOLoss(twin)
    loss.set_keys(action="act", sample_log_prob="lp", advantage="A")
    assert bool(loss.step(renamed)["accepted"])
    for p, q in zip(actor.parameters(), twin.parameters(), strict=True):
        torch.testing.assert_close(p, q)


def test_trpo_validation_names_the_fix(builders):
    actor = builders["actor"]("categorical")
    with pytest.raises(ValueError, match="0.01"):
        TRPOLoss(actor, delta=0.0)
    with pytest.raises(ValueError, match="backtrack_ratio"):
        TRPOLoss(actor, backtrack_ratio=1.0)
    with pytest.raises(ValueError, match="max_backtracks"):
        TRPOLoss(actor, max_backtracks=-1)
    with pytest.raises(ValueError, match="cg_iters"):
        NPGLoss(actor, cg_iters=0)
    loss = TRPOLoss(actor)
    assert (loss.delta, loss.damping, loss.cg_iters, loss.backtrack_ratio, loss.max_backtracks) == (
        0.01,
        0.1,
        10,
        0.8,
        10,
    )


@pytest.mark.parametrize("device", DEVICES)
def test_npg_step_is_the_natural_gradient_with_the_normalised_length(builders, device):
    dtype = torch.float64
    actor = builders["actor"]("categorical", act_dim=3, device=device, dtype=dtype)
    td = builders["batch"](actor, n=32, device=device, dtype=dtype)
    params = list(actor.parameters())
    theta0 = torch.cat([p.detach().reshape(-1) for p in params])
    # explicit g = mean(A grad log pi(a|s)) and F = mean_s sum_a pi(a|s) grad log pi grad log pi^T
    logits = actor.get_dist(td).logits
    log_pi = torch.log_softmax(logits, -1)
    n = theta0.numel()

    def grad(y):
        return torch.cat([g.reshape(-1) for g in torch.autograd.grad(y, params, retain_graph=True)])

    g = grad((log_pi.gather(-1, td["action"].unsqueeze(-1)) * td["advantage"]).mean())
    fisher = torch.zeros(n, n, dtype=dtype, device=device)
    for i in range(td.shape[0]):
        for a in range(3):
            score = grad(log_pi[i, a])
            fisher += log_pi[i, a].exp().detach() * torch.outer(score, score) / td.shape[0]
    damping, step_size = 0.1, 0.02
    direction = torch.linalg.solve(fisher + damping * torch.eye(n, dtype=dtype, device=device), g)
    expected = math.sqrt(step_size / g.dot(direction).item()) * direction
    info = NPGLoss(actor, step_size=step_size, damping=damping, cg_iters=10 * n, cg_residual_tol=1e-30).step(td)
    assert bool(info["accepted"])
    step = torch.cat([p.detach().reshape(-1) for p in params]) - theta0
    torch.testing.assert_close(step, expected, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(step @ (fisher + damping * torch.eye(n, dtype=dtype, device=device)) @ step,
                               torch.tensor(step_size, dtype=dtype, device=device))  # fmt: skip


def test_npg_restores_the_actor_bit_for_bit_on_nan(builders):
    actor = builders["actor"]("tanh_normal")
    td = builders["batch"](actor)
    td["advantage"][0] = float("nan")
    state = _state(actor)
    info = NPGLoss(actor).step(td)
    assert not bool(info["accepted"])
    _assert_bitwise_equal(actor, state)


@pytest.mark.parametrize("cls", [TRPOLoss, NPGLoss])
def test_functional_and_stateful_parameters_take_the_same_step(builders, cls):
    actor = builders["actor"]("tanh_normal")
    td = builders["batch"](actor)
    twin = copy.deepcopy(actor)
    a, b = cls(actor, functional=True).step(td), cls(twin, functional=False).step(td)
    assert bool(a["accepted"]) and bool(b["accepted"])
    torch.testing.assert_close(a["kl"], b["kl"])
    for p, q in zip(actor.parameters(), twin.parameters(), strict=True):
        torch.testing.assert_close(p, q)


@pytest.mark.parametrize("cls", [TRPOLoss, NPGLoss])
def test_critic_loss_equals_the_forward_critic_term_and_leaves_the_actor_out(builders, cls):
    actor = builders["actor"]("normal")
    td = builders["batch"](actor)
    loss = cls(actor, builders["critic"](), functional=False)
    full, critic_only = loss(td), loss.critic_loss(td)
    assert set(critic_only.keys()) == {"loss_critic", "explained_variance"}
    torch.testing.assert_close(critic_only["loss_critic"], full["loss_critic"])
    torch.testing.assert_close(critic_only["explained_variance"], full["explained_variance"])
    critic_only["loss_critic"].backward()
    assert all(p.grad is None for p in actor.parameters())
    assert all(p.grad is not None for p in loss.critic_network.parameters())
    with pytest.raises(ValueError, match="no critic"):
        cls(actor).critic_loss(td)
