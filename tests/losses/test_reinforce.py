"""ReinforceLoss: its gradient estimate converges to the exact policy gradient of a tabular MDP; hand-computed
losses; TorchRL's TD(1) estimator gives the same advantage on complete episodes; set_keys renaming."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives.utils import ValueEstimators

from rlblocks.envs import random_mdp
from rlblocks.losses import ReinforceLoss
from rlblocks.planning import occupancy, policy_evaluation, q_values

S, A, GAMMA = 3, 2, 0.6


def _tabular_actor(theta: torch.Tensor) -> ProbabilisticActor:
    """Softmax policy pi(a|s) = softmax(theta[s]) on one-hot observations."""
    linear = nn.Linear(S, A, bias=False).double()
    with torch.no_grad():
        linear.weight.copy_(theta.T)
    return ProbabilisticActor(
        TensorDictModule(linear, in_keys=["observation"], out_keys=["logits"]),
        in_keys=["logits"], distribution_class=torch.distributions.Categorical, return_log_prob=True,
    )  # fmt: skip


def _exact_policy_gradient(mdp, theta):
    """grad_theta J with J = mu^T (I - gamma P^pi)^{-1} r^pi, by autograd; cross-checked against the policy
    gradient theorem grad J = 1/(1-gamma) sum_{s,a} d(s,a) Q(s,a) grad log pi(a|s) = 1/(1-gamma) d * A^pi."""
    th = theta.clone().requires_grad_()
    pi = torch.softmax(th, -1)
    j = (mdp.initial * policy_evaluation(mdp, pi)["value"]).sum()
    (grad,) = torch.autograd.grad(j, th)
    pi = pi.detach()
    v = policy_evaluation(mdp, pi)["value"]
    theorem = occupancy(mdp, pi) * (q_values(mdp, v) - v.unsqueeze(-1)) / (1 - GAMMA)
    torch.testing.assert_close(grad, theorem)
    return grad


def _episodes(mdp, pi, num: int, gen: torch.Generator, max_len: int = 120) -> TensorDict:
    """``num`` episodes under geometric termination (stop with probability 1 - gamma after each step), so the
    undiscounted reward-to-go estimates the discounted Q^pi; flattened episode after episode, with the
    episode index of every step."""

    def draw(probs):  # inverse-CDF sampling of one index per row
        u = torch.rand(probs.shape[:-1] + (1,), generator=gen, dtype=probs.dtype)
        return (probs.cumsum(-1) < u).sum(-1).clamp_max(probs.shape[-1] - 1)

    s = draw(mdp.initial.expand(num, S))
    alive = torch.ones(num, dtype=torch.bool)
    cols = {"s": [], "a": [], "r": [], "done": [], "alive": []}
    for t in range(max_len):
        a = draw(pi[s])
        cont = torch.rand(num, generator=gen, dtype=torch.float64) < GAMMA
        done = ~cont if t < max_len - 1 else torch.ones_like(cont)
        for k, x in zip(cols, (s, a, mdp.R[s, a], done, alive.clone()), strict=True):
            cols[k].append(x)
        s = draw(mdp.P[s, a])
        alive = alive & ~done
        if not alive.any():
            break
    stacked = {k: torch.stack(v, 1) for k, v in cols.items()}  # [num, T]
    keep = stacked.pop("alive")
    stacked["episode"] = torch.arange(num).unsqueeze(-1).expand_as(keep)
    flat = {k: v[keep] for k, v in stacked.items()}  # row-major: episodes stay contiguous
    n = flat["s"].numel()
    td = TensorDict(
        {"observation": nn.functional.one_hot(flat["s"], S).double(), "action": flat["a"],
         "next": {"reward": flat["r"].unsqueeze(-1), "done": flat["done"].unsqueeze(-1)}}, [n],
    )  # fmt: skip
    return td, flat["episode"]


def _estimate(baseline: bool, batches: int, episodes: int):
    """The exact policy gradient and the mean and standard error of ``batches`` REINFORCE estimates."""
    mdp = random_mdp(S, A, gamma=GAMMA, seed=0, dtype=torch.float64)
    theta = torch.randn(S, A, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    exact = _exact_policy_gradient(mdp, theta)
    actor = _tabular_actor(theta)
    critic = None
    if baseline:  # any state-dependent baseline leaves the estimator unbiased
        torch.manual_seed(0)
        critic = ValueOperator(nn.Linear(S, 1).double(), in_keys=["observation"])
    loss = ReinforceLoss(actor, critic, gamma=1.0, reduction="none")
    td, episode_id = _episodes(mdp, torch.softmax(theta, -1), batches * episodes, torch.Generator().manual_seed(2))
    per_step = loss(td)["loss_actor"]  # -log pi(a_t|s_t) (G_t - b(s_t)), one entry per step
    group = episode_id // episodes  # independent batches of `episodes` episodes each
    sums = torch.zeros(batches, dtype=per_step.dtype).index_add(0, group, per_step)
    weight = actor.module[0].module.weight
    # the loss sums -log pi (G_t - b) over steps: its gradient, per episode, estimates -grad J
    est = torch.stack(
        [-torch.autograd.grad(sums[k], [weight], retain_graph=True)[0].T / episodes for k in range(batches)]
    )
    return exact, est.mean(0), est.std(0) / batches**0.5


@pytest.mark.parametrize("baseline", [False, True])
def test_gradient_estimate_converges_to_the_exact_policy_gradient(baseline):
    exact, mean, se = _estimate(baseline, batches=20, episodes=1000)
    assert se.max() < 0.15 * exact.abs().max(), "the Monte Carlo budget is too small for the test to have power"
    assert ((mean - exact).abs() <= 4 * se).all(), f"{mean} vs exact {exact} (se {se})"


@pytest.mark.slow
@pytest.mark.parametrize("baseline", [False, True])
def test_gradient_estimate_converges_to_the_exact_policy_gradient_tightly(baseline):
    exact, mean, se = _estimate(baseline, batches=40, episodes=10_000)
    assert se.max() < 0.03 * exact.abs().max(), "the Monte Carlo budget is too small for the test to have power"
    assert ((mean - exact).abs() <= 4 * se).all(), f"{mean} vs exact {exact} (se {se})"


def _two_episodes():
    obs = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    return TensorDict(
        {"observation": obs, "action": torch.tensor([0, 1, 1, 0, 1]),
         "next": {"reward": torch.tensor([[1.0], [2.0], [0.0], [1.0], [3.0]]),
                  "done": torch.tensor([[False], [True], [False], [False], [True]]),
                  "terminated": torch.tensor([[False], [True], [False], [False], [True]]),
                  "observation": torch.roll(obs, -1, 0)}}, [5],
    )  # fmt: skip


def _small_actor_critic():
    torch.manual_seed(0)
    actor = ProbabilisticActor(
        TensorDictModule(nn.Linear(2, 2), in_keys=["observation"], out_keys=["logits"]),
        in_keys=["logits"], distribution_class=torch.distributions.Categorical, return_log_prob=True,
    )  # fmt: skip
    return actor, ValueOperator(nn.Linear(2, 1), in_keys=["observation"])


def test_losses_hand_computed_on_two_episodes():
    actor, critic = _small_actor_critic()
    td = _two_episodes()
    # gamma = 0.5: episode 1 G = (1 + 0.5*2, 2) = (2, 2); episode 2 G = (0 + 0.5*2.5, 1 + 0.5*3, 3) = (1.25, 2.5, 3)
    g = torch.tensor([[2.0], [2.0], [1.25], [2.5], [3.0]])
    with torch.no_grad():
        log_pi = torch.log_softmax(actor.module[0].module(td["observation"]), -1).gather(-1, td["action"][:, None])
        v = critic.module(td["observation"])
    out = ReinforceLoss(actor, critic, gamma=0.5, loss_critic_type="l2")(td)
    torch.testing.assert_close(out["loss_actor"], (-log_pi * (g - v)).mean())
    torch.testing.assert_close(out["loss_value"], (v - g).pow(2).mean())
    torch.testing.assert_close(out["return_mean"], g.mean())
    plain = ReinforceLoss(actor, gamma=0.5)(td)
    torch.testing.assert_close(plain["loss_actor"], (-log_pi * g).mean())
    assert "loss_value" not in plain.keys()


def test_td1_estimator_gives_the_monte_carlo_advantage_on_complete_episodes():
    actor, critic = _small_actor_critic()
    td = _two_episodes()
    mc = ReinforceLoss(actor, critic, gamma=0.9)(td)
    td1 = ReinforceLoss(actor, critic, gamma=0.9).make_value_estimator(ValueEstimators.TD1)(td)
    for key in ("loss_actor", "loss_value", "return_mean"):
        torch.testing.assert_close(mc[key], td1[key], msg=key)


def test_set_keys_renaming_end_to_end():
    actor, critic = _small_actor_critic()
    td = _two_episodes()
    plain = ReinforceLoss(actor, critic, gamma=0.7)(td)
    renamed = td.clone().rename_key_("action", "act").rename_key_(("next", "reward"), ("next", "rew"))
    renamed = renamed.rename_key_(("next", "done"), ("next", "fin"))
    loss = ReinforceLoss(actor, critic, gamma=0.7)
    with pytest.raises(KeyError, match="set_keys"):
        loss(renamed)
    loss.set_keys(action="act", reward="rew", done="fin")
    out = loss(renamed)
    for key in ("loss_actor", "loss_value"):
        torch.testing.assert_close(out[key], plain[key], msg=key)


def test_validation():
    actor, _ = _small_actor_critic()
    with pytest.raises(ValueError, match="gamma"):
        ReinforceLoss(actor, gamma=1.5)
    with pytest.raises(ValueError, match="needs a critic"):
        ReinforceLoss(actor).make_value_estimator(ValueEstimators.GAE)
