"""Continuous MaxEnt IRL: episode sums against hand loops, the gradient identity, and the outer loop on a 1-D task."""

import copy
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from rlblocks.imitation.lerobot import load_lerobot
from rlblocks.imitation.maxent_irl_continuous import (
    as_episode_rows,
    discounted_returns,
    feature_expectations,
    maxent_irl_continuous,
)
from rlblocks.imitation.maxent_irl_features import (
    ConcatFeatures,
    LinearReward,
    QuadraticFeatures,
    RBFFeatures,
    StateActionFeatures,
    discounted_episode_sums,
    episode_index,
    feature_gap_noise_floor,
    maxent_irl_loss,
    projected_ascent_step,
)

REACH = Path(__file__).resolve().parents[1] / "data" / "lerobot" / "reach"  # 20 episodes x 50 frames, 13-dim state


def hand_sums(x, done, gamma):
    """The per-episode discounted sums by a plain Python loop over rows and steps."""
    out = []
    for r in range(x.shape[0]):
        acc, t = torch.zeros(x.shape[-1], dtype=torch.float64), 0
        for s in range(x.shape[1]):
            acc = acc + gamma**t * x[r, s].double()
            t += 1
            if done[r, s] or s == x.shape[1] - 1:
                out.append(acc)
                acc, t = torch.zeros_like(acc), 0
    return torch.stack(out)


def test_episode_sums_equal_a_hand_loop_across_boundaries():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 7, 2, generator=g, dtype=torch.float64)
    done = torch.zeros(3, 7, dtype=torch.bool)
    done[0, 1] = done[0, 4] = True  # row 0: episodes [0,1], [2,4], [5,6] (the last cut short)
    done[2, 6] = True  # row 2: one episode ending at the row's end
    episode, t, n = episode_index(done)
    assert n == 5 and t[0].tolist() == [0, 1, 0, 1, 2, 0, 1] and episode[0].tolist() == [0, 0, 1, 1, 1, 2, 2]
    torch.testing.assert_close(discounted_episode_sums(x, done, 0.8), hand_sums(x, done, 0.8))
    # gamma = 1: the plain sums; their total is the sum over all steps
    torch.testing.assert_close(discounted_episode_sums(x, done, 1.0).sum(0), x.sum((0, 1)))


def test_feature_expectations_on_a_lerobot_buffer_count_time_from_each_episode():
    rb = load_lerobot(REACH, key_map={"observation.state": "observation"})
    td = rb[:]
    phi = lambda obs, act: torch.cat([obs[..., :3], act], -1)  # noqa: E731
    gamma = 0.95
    mu = feature_expectations(rb, phi, gamma=gamma)  # the buffer itself, its storage in order
    # reference: the dataset's own frame index as t, averaged over its episode ids
    w = gamma ** td["frame"].double()
    per_frame = w.unsqueeze(-1) * phi(td["observation"], td["action"]).double()
    episodes = td["episode"].unique()
    ref = torch.stack([per_frame[td["episode"] == e].sum(0) for e in episodes]).mean(0)
    torch.testing.assert_close(mu.double(), ref, rtol=1e-5, atol=1e-5)
    # episode ids alone delimit episodes: without the done flags the estimate is unchanged
    no_done = td.clone()
    no_done["next", "done"] = torch.zeros_like(no_done["next", "done"])
    torch.testing.assert_close(feature_expectations(no_done, phi, gamma=gamma), mu)


def test_linear_reward_gradient_is_the_feature_expectation_gap():
    g = torch.Generator().manual_seed(1)
    feats = StateActionFeatures(RBFFeatures.grid([-1.0], [1.0], [5]), QuadraticFeatures(2))
    reward = LinearReward(feats)
    with torch.no_grad():
        reward.theta.copy_(torch.randn(7, generator=g))

    def data(rows, steps, shift):
        done = torch.zeros(rows, steps, 1, dtype=torch.bool)
        done[:, steps // 2] = True
        return TensorDict({"observation": torch.randn(rows, steps, 1, generator=g) + shift,
                           "action": torch.randn(rows, steps, 2, generator=g), ("next", "done"): done},
                          batch_size=[rows, steps])

    expert, policy = data(4, 9, 0.5), data(6, 9, -0.5)
    loss = maxent_irl_loss(discounted_returns(expert, reward, gamma=0.9), discounted_returns(policy, reward, gamma=0.9))
    (grad,) = torch.autograd.grad(-loss, reward.theta)
    gap = feature_expectations(expert, feats, gamma=0.9) - feature_expectations(policy, feats, gamma=0.9)
    torch.testing.assert_close(grad, gap)
    # the loss value is the difference of mean discounted returns, i.e. theta^T (mu_pi - mu_E)
    torch.testing.assert_close(loss.detach(), -(reward.theta.detach() @ gap))


def test_importance_weights_are_uniform_when_q_is_the_maxent_distribution():
    g = torch.Generator().manual_seed(2)
    theta = torch.randn(4, generator=g, requires_grad=True)
    phi_e, phi_p = torch.randn(5, 4, generator=g), torch.randn(8, 4, generator=g)
    r_e, r_p = phi_e @ theta, phi_p @ theta
    (uniform,) = torch.autograd.grad(maxent_irl_loss(r_e, r_p), theta, retain_graph=True)
    # q(tau) ∝ exp(R(tau)): the guided-cost-learning weights exp(R)/q are constant
    (weighted,) = torch.autograd.grad(maxent_irl_loss(r_e, r_p, r_p.detach() + 3.0), theta, retain_graph=True)
    torch.testing.assert_close(weighted, uniform)
    torch.testing.assert_close(uniform, phi_p.mean(0) - phi_e.mean(0))
    # any other q: the gradient is the self-normalised weighted mean of the samples' features
    log_q = torch.randn(8, generator=g)
    (grad,) = torch.autograd.grad(maxent_irl_loss(r_e, r_p, log_q), theta)
    w = torch.softmax(r_p.detach() - log_q, 0)
    torch.testing.assert_close(grad, (w.unsqueeze(-1) * phi_p).sum(0) - phi_e.mean(0))


def test_rbf_features_plain_and_normalised():
    rbf = RBFFeatures(torch.tensor([[0.0, 0.0], [1.0, 0.0]]), 0.5, dims=[1, 2])
    obs = torch.tensor([9.0, 0.5, 0.0])  # dims 1, 2 -> (0.5, 0): halfway between the centres
    torch.testing.assert_close(rbf(obs), torch.full((2,), float(torch.exp(torch.tensor(-0.5)))))
    norm = RBFFeatures.grid([-1.0, -1.0], [1.0, 1.0], [3, 3], normalize=True)
    x = torch.randn(10, 2) * 3
    torch.testing.assert_close(norm(x).sum(-1), torch.ones(10))
    far = norm(torch.tensor([50.0, 0.0]))  # far right of the grid: all weight on the column x = 1 (ids 6, 7, 8)
    torch.testing.assert_close(far[6:], torch.softmax(-torch.tensor([1.0, 0.0, 1.0]) / 2, 0))  # sigma = 1
    assert far[:6].sum() < 1e-20
    with pytest.raises(ValueError, match="dims"):
        RBFFeatures(torch.zeros(3, 2), 1.0, dims=[0])


def _lq_setup(seed: int, rows: int = 16, horizon: int = 20, minibatch_size: int | None = None):
    from tensordict.nn import AddStateIndependentNormalScale
    from torchrl.envs import StepCounter, TransformedEnv
    from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator
    from torchrl.objectives import ValueEstimators

    from rlblocks.collectors.learned_reward import LearnedReward
    from rlblocks.envs.control import LinearQuadraticEnv
    from rlblocks.losses import OnPolicyUpdate, PPOLoss

    def lq(s):  # x' = x + 0.2 u, starts x0 ~ N(-1, 0.5^2)
        one = torch.ones(rows, 1, 1)
        return LinearQuadraticEnv(one, 0.2 * one, one, one, init_mean=torch.full((rows, 1), -1.0),
                                  init_cov=0.25 * torch.eye(1), seed=s)

    expert = TensorDictModule(lambda x: 2.0 * (1.0 - x), in_keys=["observation"], out_keys=["action"])  # goal x = 1
    demos = TransformedEnv(lq(seed), StepCounter(horizon)).rollout(horizon, expert)
    reward = LinearReward(StateActionFeatures(RBFFeatures.grid([-2.5], [2.5], [11], sigma=0.5, normalize=True)))
    env = TransformedEnv(lq(seed + 1), LearnedReward(reward, original_key="true_reward"))
    env.append_transform(StepCounter(horizon))
    net = torch.nn.Sequential(MLP(in_features=1, out_features=1, num_cells=[16], activation_class=torch.nn.Tanh),
                              AddStateIndependentNormalScale(1))
    actor = ProbabilisticActor(TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
                               in_keys=["loc", "scale"], distribution_class=IndependentNormal, return_log_prob=True)
    critic = ValueOperator(MLP(in_features=1, out_features=1, num_cells=[16], activation_class=torch.nn.Tanh),
                           in_keys=["observation"])
    loss = PPOLoss(actor, critic, entropy_coeff=0.0, functional=False)
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.9, lmbda=0.95)
    update = OnPolicyUpdate(loss, torch.optim.Adam(loss.parameters(), lr=3e-3), epochs=4,
                            minibatch_size=minibatch_size or min(64, rows * horizon))  # at most a batch
    return env, actor, reward, demos, update


def _fit(seed: int, iterations: int):
    from torchrl.collectors import Collector

    torch.manual_seed(seed)
    env, actor, reward, demos, update = _lq_setup(1 + 10 * seed)
    collector = Collector(env, actor, frames_per_batch=16 * 20, total_frames=-1, reset_at_each_iter=True)
    m = maxent_irl_continuous(collector, reward, demos, update, gamma=0.9, iterations=iterations, lr=0.1,
                              true_reward_key=("next", "true_reward"))
    collector.shutdown()
    xs = torch.linspace(-2.5, 2.5, 51).unsqueeze(-1)
    with torch.no_grad():
        r = reward(xs)
    return m, xs.squeeze(-1), r


def test_a_few_outer_steps_already_rank_the_goal_above_the_start():
    m, xs, r = _fit(0, 3)
    assert m.shape == (3,) and torch.isfinite(m["true_return"]).all() and (m["reward_norm"] > 0).all()
    # the expert dwells at x = 1, the untrained policy near its start x = -1: the reward rises at 1, falls at -1
    assert r[(xs - 1.0).abs().argmin()] > r[(xs + 1.0).abs().argmin()] + 0.2


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_outer_loop_closes_the_gap_and_ranks_the_goal_first(seed):
    m, xs, r = _fit(seed, 18)
    gap = m["feature_gap"]
    assert gap[-3:].mean() < 0.5 * gap[0], gap  # the policy's feature expectations approach the expert's
    assert abs(float(xs[r.argmax()]) - 1.0) <= 0.5  # the learned reward peaks at the expert's goal x = 1
    assert r[(xs - 1.0).abs().argmin()] > r[(xs + 1.0).abs().argmin()] + 1.0  # goal well above the start


def test_outer_loop_rejects_a_collector_that_does_not_reset():
    from torchrl.collectors import Collector

    env, actor, reward, demos, update = _lq_setup(3, rows=2, horizon=5)
    collector = Collector(env, actor, frames_per_batch=10, total_frames=10)
    with pytest.raises(ValueError, match="reset_at_each_iter=True"):
        maxent_irl_continuous(collector, reward, demos, update, iterations=1)
    collector.reset_at_each_iter = True
    with pytest.raises(RuntimeError, match="total_frames"):
        maxent_irl_continuous(collector, reward, demos, update, iterations=2)
    collector.shutdown()


def test_projected_ascent_step_is_its_formula():
    g = torch.Generator().manual_seed(4)
    theta, grad = torch.randn(6, generator=g, dtype=torch.float64), torch.randn(6, generator=g, dtype=torch.float64)
    # no penalty, no ball: plain ascent theta + lr g
    torch.testing.assert_close(projected_ascent_step(theta, grad, lr=0.3), theta + 0.3 * grad)
    # the L2 penalty: theta + lr (g - lambda theta); its fixed point is theta = g / lambda
    torch.testing.assert_close(projected_ascent_step(theta, grad, lr=0.3, weight_decay=0.5),
                               0.85 * theta + 0.3 * grad)
    torch.testing.assert_close(projected_ascent_step(grad / 0.5, grad, lr=0.3, weight_decay=0.5), grad / 0.5)
    # the ball: outside it, the unprojected point scaled back onto the sphere; inside it, unchanged
    free = theta + 0.3 * grad
    out = projected_ascent_step(theta, grad, lr=0.3, max_norm=0.5 * float(free.norm()))
    torch.testing.assert_close(out, 0.5 * free)
    torch.testing.assert_close(projected_ascent_step(theta, grad, lr=0.3, max_norm=2 * float(free.norm())), free)
    with pytest.raises(ValueError, match="lr > 0"):
        projected_ascent_step(theta, grad, lr=0.0)


def _short_run(best: bool = False, **kwargs):
    from torchrl.collectors import Collector

    torch.manual_seed(5)
    env, actor, reward, demos, update = _lq_setup(7, rows=4, horizon=10)
    collector = Collector(env, actor, frames_per_batch=4 * 10, total_frames=-1, reset_at_each_iter=True)
    states = [(copy.deepcopy(actor.state_dict()), reward.theta.detach().clone())]  # before iteration 0

    def record(i, m):
        states.append((copy.deepcopy(actor.state_dict()), reward.theta.detach().clone()))

    m = maxent_irl_continuous(collector, reward, demos, update, gamma=0.9, callback=record,
                              keep_best=actor if best else None, **kwargs)
    collector.shutdown()
    return m, actor, reward, states


def test_gradient_rule_steps_by_lr_times_the_gap_and_stays_in_the_ball():
    m, _, reward, _ = _short_run(iterations=1, lr=0.2, reward_rule="gradient")
    # from theta = 0 one step is lr (mu_E - mu_pi): its norm is lr times the reported gap (Adam's would be
    # lr sqrt(F) whatever the gap)
    torch.testing.assert_close(m["reward_norm"][0], 0.2 * m["feature_gap"][0])
    m, _, reward, _ = _short_run(iterations=3, lr=0.2, reward_rule="gradient", max_norm=0.05)
    assert m["feature_gap"][0] * 0.2 > 0.05  # the first step would leave the ball
    torch.testing.assert_close(m["reward_norm"], torch.full((3,), 0.05, dtype=m["reward_norm"].dtype))
    with pytest.raises(ValueError, match="reward_rule"):
        _short_run(iterations=1, reward_rule="sgd")


def test_demo_margin_after_one_gradient_step_is_lr_times_the_squared_gap():
    # theta_0 = 0 scores everything 0; theta_1 = lr (mu_E - mu_first), and the first batch is the one mu_first came
    # from, so the margin mean R(demos) - mean R(first batch) = theta_1 . (mu_E - mu_first) = lr ||gap_0||^2
    m, *_ = _short_run(iterations=2, lr=0.2, reward_rule="gradient")
    assert m["demo_margin"][0] == 0.0
    torch.testing.assert_close(m["demo_margin"][1], 0.2 * m["feature_gap"][0] ** 2)


def test_keep_best_restores_the_policy_and_reward_of_the_min_gap_iterate():
    m, actor, reward, states = _short_run(best=True, iterations=5, lr=0.2, reward_rule="gradient")
    gap, flag = m["feature_gap"], m["is_best"]
    admissible = m["demo_margin"] > 0  # rewards that score the demos above the untrained policy's first batch
    assert not admissible[0] and admissible[1:].any()
    best = int(torch.where(admissible, gap, torch.inf).argmin())
    assert flag.sum() == 1 and int(flag.argmax()) == best
    # iteration i's batch was collected by the policy left by iteration i - 1, scored by the reward before step i
    policy_state, theta = states[best]
    for k, v in actor.state_dict().items():
        torch.testing.assert_close(v, policy_state[k])
    torch.testing.assert_close(reward.theta.detach(), theta)
    assert not torch.equal(reward.theta.detach(), states[-1][1])  # not left at the last iterate


def test_keep_best_skips_rewards_that_rank_the_demos_below_the_first_batch():
    # iteration 0's reward (theta = 0) ranks nothing: as the only iterate it is kept, with a warning; of two, the
    # second is kept (its margin is lr ||gap_0||^2 > 0)
    with pytest.warns(UserWarning, match="demo_margin <= 0"):
        m, *_ = _short_run(best=True, iterations=1, lr=0.2, reward_rule="gradient")
    assert m["is_best"].tolist() == [1.0]
    m, *_ = _short_run(best=True, iterations=2, lr=50.0, reward_rule="gradient")
    assert m["demo_margin"][1] > 0 and m["is_best"].tolist() == [0.0, 1.0]


def test_rbf_features_of_the_displacement_and_concatenated_maps():
    obs = torch.tensor([[0.5, 0.0, 0.3, 0.0], [2.0, 1.0, 2.0, 1.0]])  # (x, y, goal_x, goal_y)
    rel = RBFFeatures(torch.tensor([[0.0, 0.0], [0.2, 0.0]]), 0.1, dims=[0, 1], relative_to=[2, 3])
    d = torch.tensor([[0.2, 0.0], [0.0, 0.0]])  # position - goal of each row
    expected = torch.exp(-((d.unsqueeze(1) - rel.centers) ** 2).sum(-1) / (2 * 0.1**2))
    torch.testing.assert_close(rel(obs), expected)
    plain = RBFFeatures.grid([0.0, 0.0], [1.0, 1.0], [2, 2])
    both = ConcatFeatures(plain, rel)
    assert both.num_features == 6
    torch.testing.assert_close(both(obs), torch.cat([plain(obs), rel(obs)], -1))
    with pytest.raises(ValueError, match="relative_to"):
        RBFFeatures(torch.zeros(2, 2), 1.0, relative_to=[2])
    with pytest.raises(ValueError, match="num_features"):
        ConcatFeatures(torch.nn.Identity())


def test_noise_floor_is_the_expected_gap_between_two_sample_means():
    g = torch.Generator().manual_seed(0)
    scale = torch.tensor([1.0, 2.0, 0.5])
    draws = torch.randn(200_000, 3, generator=g) * scale
    floor = feature_gap_noise_floor(draws, 4)  # about sqrt((1 + 4 + 0.25) (1/200000 + 1/4))
    assert floor == pytest.approx(((1 + 4 + 0.25) * (1 / 200_000 + 1 / 4)) ** 0.5, rel=1e-2)
    # Monte Carlo: the RMS gap between means of N = 6 and M = 4 independent episodes of one distribution
    demos = torch.randn(6, 3, generator=g) * scale
    trials = torch.randn(20_000, 10, 3, generator=g) * scale
    rms = ((trials[:, :6].mean(1) - trials[:, 6:].mean(1)).norm(dim=-1) ** 2).mean().sqrt()
    assert float(rms) == pytest.approx(((1 + 4 + 0.25) * (1 / 6 + 1 / 4)) ** 0.5, rel=3e-2)
    assert feature_gap_noise_floor(demos, 4) == pytest.approx(float((demos.var(0).sum() * (1 / 6 + 1 / 4)).sqrt()))
    with pytest.raises(ValueError, match="N >= 2"):
        feature_gap_noise_floor(demos[:1], 4)


def test_rows_of_a_multi_worker_batch_are_merged():
    data = TensorDict({"observation": torch.arange(24.0).reshape(2, 3, 4, 1),
                       ("next", "done"): torch.zeros(2, 3, 4, 1, dtype=torch.bool)}, batch_size=[2, 3, 4])
    rows, done = as_episode_rows(data)
    assert rows.shape == (6, 4) and done.shape == (6, 4)
    torch.testing.assert_close(rows["observation"][4], torch.arange(16.0, 20.0).unsqueeze(-1))  # worker 1, env 1


def _recorded_run(**kwargs):
    """A short run whose policy update records every batch it receives, and the reward after each iteration."""
    from torchrl.collectors import Collector

    torch.manual_seed(6)
    env, actor, reward, demos, update = _lq_setup(8, rows=4, horizon=10)
    collector = Collector(env, actor, frames_per_batch=4 * 10, total_frames=-1, reset_at_each_iter=True)
    batches, thetas = [], []

    def recording_update(batch):
        batches.append(batch.clone())
        return update(batch)

    m = maxent_irl_continuous(collector, reward, demos, recording_update, gamma=0.9, reward_rule="gradient", lr=0.2,
                              callback=lambda i, m: thetas.append(reward.theta.detach().clone()), **kwargs)
    collector.shutdown()
    return m, reward, demos, batches, thetas


def test_replay_steps_on_the_episodes_of_the_last_batches():
    m, reward, demos, batches, thetas = _recorded_run(iterations=3, replay=2)
    feats = reward.features
    mu_e = feature_expectations(demos, feats, gamma=0.9)
    mus = [feature_expectations(b.select("observation", "action", ("next", "done")), feats, gamma=0.9)
           for b in batches]
    torch.testing.assert_close(thetas[0], 0.2 * (mu_e - mus[0]))  # one batch so far
    # then the mean over the episodes of the last two batches (4 episodes each: the mean of their means)
    torch.testing.assert_close(thetas[1] - thetas[0], 0.2 * (mu_e - (mus[0] + mus[1]) / 2))
    torch.testing.assert_close(thetas[2] - thetas[1], 0.2 * (mu_e - (mus[1] + mus[2]) / 2))
    # the reported gap reads the newest batch alone
    torch.testing.assert_close(m["feature_gap"][2], (mu_e - mus[2]).norm().to(m["feature_gap"].dtype))
    with pytest.raises(ValueError, match="replay must be >= 1"):
        _recorded_run(iterations=1, replay=0)


def test_average_last_returns_the_mean_of_the_last_iterates():
    m, reward, _, _, thetas = _recorded_run(iterations=4, average_last=3)
    torch.testing.assert_close(reward.theta.detach(), torch.stack(thetas[1:]).mean(0))
    assert not torch.allclose(reward.theta.detach(), thetas[-1])
    with pytest.raises(ValueError, match="pass one of them"):
        _recorded_run(iterations=1, average_last=2, keep_best=torch.nn.Linear(1, 1))
