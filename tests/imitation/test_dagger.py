"""DAgger: beta schedules, the mixture policy, aggregation into LeRobot buffers, and DAgger beating BC."""

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import StepCounter, TransformedEnv

from rlblocks.envs.control import LinearQuadraticEnv
from rlblocks.imitation.dagger import MixturePolicy, aggregate, beta_schedule, dagger, evaluate_policy
from rlblocks.imitation.lerobot import load_lerobot

REACH = Path(__file__).resolve().parents[1] / "data" / "lerobot" / "reach"


def lq_env(init_cov, seed, batch=8, horizon=20):
    """x' = 1.2 x + u (unstable without control), cost x^T x + 0.1 u^T u, episodes of ``horizon`` steps."""
    env = LinearQuadraticEnv(1.2 * torch.eye(2), torch.eye(2), torch.eye(2), 0.1 * torch.eye(2), init_cov=init_cov,
                             batch_size=[batch], seed=seed)
    return TransformedEnv(env, StepCounter(horizon))


EXPERT = TensorDictModule(lambda x: -0.9 * x, in_keys=["observation"], out_keys=["action"])


def linear_policy():
    lin = nn.Linear(2, 2, bias=False)
    nn.init.zeros_(lin.weight)
    return lin, TensorDictModule(lin, in_keys=["observation"], out_keys=["action"])


def test_beta_schedules():
    assert [beta_schedule(0.5)(i) for i in range(4)] == [1.0, 0.5, 0.25, 0.125]
    assert [beta_schedule(0.0)(i) for i in range(3)] == [1.0, 0.0, 0.0]  # the paper's 1[i = 1]
    assert [beta_schedule([0.3, 0.1])(i) for i in range(3)] == [0.3, 0.1, 0.1]
    assert beta_schedule(lambda i: 1 / (i + 1))(3) == 0.25
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        beta_schedule(1.5)


def test_mixture_policy_picks_per_step_and_env():
    torch.manual_seed(0)
    _, learner = linear_policy()  # acts 0
    td = TensorDict({"observation": torch.randn(4000, 2)}, [4000])
    mix = MixturePolicy(learner, EXPERT, beta=0.0)
    assert (mix(td.clone())["action"] == 0).all()
    mix.beta = 1.0
    torch.testing.assert_close(mix(td.clone())["action"], -0.9 * td["observation"])
    mix.beta = 0.3
    out = mix(td.clone())
    flag = out["expert_acted"].squeeze(-1)
    assert abs(flag.float().mean().item() - 0.3) < 0.03
    torch.testing.assert_close(out["action"][flag], -0.9 * td["observation"][flag])
    assert (out["action"][~flag] == 0).all()
    assert mix.in_keys == ["observation"] and mix.out_keys == ["action", "expert_acted"]


def test_aggregate_into_a_lerobot_buffer_keeps_its_layout():
    rb = load_lerobot(REACH, key_map={"observation.state": "observation"}, episodes=[0, 1], capacity=130)
    frames = TensorDict({"observation": torch.randn(2, 10, 13), "action": torch.rand(2, 10, 4),
                         "extra": torch.zeros(2, 10), "next": {"observation": torch.randn(2, 10, 13)},
                         "collector": {"traj_ids": torch.tensor([[3] * 10, [4] * 10])}}, [2, 10])
    assert aggregate(rb, frames, required=["observation", "action"]) == 20
    stored = rb.storage[:len(rb)]
    assert len(rb) == 120 and set(stored.keys()) == set(rb.storage[:100].keys()) and "extra" not in stored.keys()
    torch.testing.assert_close(stored["action"][100:], frames["action"].reshape(20, 4))
    assert stored["episode"][100:].tolist() == [2] * 10 + [3] * 10  # the stored ids continue
    assert not stored["next", "success"][100:].any()  # absent entries are zero
    with pytest.raises(ValueError, match="capacity"):
        aggregate(rb, frames)
    with pytest.raises(KeyError, match="key_map"):
        aggregate(rb, frames.exclude("observation"), required=["observation"])


def test_evaluate_policy_return_by_hand():
    """Unbatched, noise-free, fixed start m: x_t = 0.3^t m and u_t = -0.9 x_t, so the return over 20 steps is
    -(1 + 0.1 * 0.81) |m|^2 sum_t 0.09^t."""
    m = torch.tensor([1.0, -2.0])
    env = TransformedEnv(LinearQuadraticEnv(1.2 * torch.eye(2), torch.eye(2), torch.eye(2), 0.1 * torch.eye(2),
                                            init_mean=m, init_cov=0.0), StepCounter(20))
    ev = evaluate_policy(env, EXPERT, episodes=2, max_steps=50)
    hand = -1.081 * 5.0 * sum(0.09**t for t in range(20))
    assert ev["length"].tolist() == [20, 20] and "success" not in ev.keys()
    torch.testing.assert_close(ev["return"], torch.full((2,), hand))


def test_dagger_labels_per_round_and_beats_bc_on_initial_data():
    """Demonstrations start on the x1 axis (x2 = 0 forever), so BC never learns to control x2 and the unstable
    x2 blows up from general starts; DAgger visits those states, gets them labelled and recovers the expert."""
    torch.manual_seed(0)
    demos = lq_env(torch.diag(torch.tensor([1.0, 0.0])), seed=0).rollout(20, EXPERT, break_when_any_done=False)
    rb = ReplayBuffer(storage=LazyTensorStorage(1000))
    rb.extend(demos.reshape(-1).select("observation", "action"))
    lin, policy = linear_policy()
    env = lq_env(torch.eye(2), seed=1)
    m = dagger(env, policy, EXPERT, rb, rounds=2, beta=[0.0], frames_per_round=160, train_steps=150, lr=0.05,
               batch_size=64, eval_episodes=8, eval_max_steps=20, progress=False)
    assert m["round"].tolist() == [0, 1, 2]
    assert m["labels"].tolist() == [160, 320, 480] and m["new_labels"].tolist() == [160, 160, 160]
    assert len(rb) == 480 and m["expert_fraction"][1:].tolist() == [0.0, 0.0]
    expert_return = evaluate_policy(env, EXPERT, episodes=8, max_steps=20)["return"].mean()
    bc_return, dagger_return = m["eval_return"][0], m["eval_return"][-1]
    assert bc_return < 100 * expert_return  # BC's x2 grows like 1.2^t
    assert dagger_return > 2 * expert_return  # DAgger is within a factor 2 of the expert's cost
    torch.testing.assert_close(lin.weight.detach(), -0.9 * torch.eye(2), atol=1e-2, rtol=0)


def test_dagger_validates():
    _, policy = linear_policy()
    rb = ReplayBuffer(storage=LazyTensorStorage(10))
    with pytest.raises(ValueError, match="rounds"):
        dagger(lq_env(torch.eye(2), 0), policy, EXPERT, rb, rounds=-1)
    with pytest.raises(ValueError, match="room"):
        dagger(lq_env(torch.eye(2), 0), policy, EXPERT, rb, rounds=1, frames_per_round=16, progress=False)


@pytest.mark.slow
def test_dagger_on_fetch_reach_from_few_lerobot_demos():
    from rlblocks.envs.goal_env import make_goal_env
    from rlblocks.imitation.experts import fetch_reach_expert

    torch.manual_seed(0)
    rb = load_lerobot(REACH, key_map={"observation.state": "observation"}, episodes=range(2), capacity=600)
    env = make_goal_env("FetchReach-v4", seed=0)
    net = nn.Sequential(nn.Linear(13, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 4), nn.Tanh())
    policy = TensorDictModule(net, ["observation"], ["action"])
    m = dagger(env, policy, fetch_reach_expert(), rb, rounds=3, beta=[0.0], frames_per_round=100, train_steps=400,
               lr=3e-3, batch_size=64, eval_episodes=10, eval_max_steps=50, progress=False)
    assert m["labels"].tolist() == [100, 200, 300, 400]  # 2 demos of 50 frames, then 100 labels per round
    assert m["success_rate"][-1] >= 0.8 and m["success_rate"][-1] > m["success_rate"][0], m["success_rate"]


def test_dagger_on_other_backends_needs_an_env_factory():
    _, policy = linear_policy()
    rb = ReplayBuffer(storage=LazyTensorStorage(10))
    with pytest.raises(ValueError, match="pass make_env"):
        dagger(lq_env(torch.eye(2), 0), policy, EXPERT, rb, rounds=1, backend="process", workers=2)
    with pytest.raises(ValueError, match="backend must be one of"):
        dagger(lq_env(torch.eye(2), 0), policy, EXPERT, rb, rounds=1, backend="mpi")


@pytest.mark.slow
def test_dagger_rounds_collected_by_worker_processes_are_labelled_here_and_learn():
    """The test above with each round collected by 2 worker processes: the labels are counted and written in this
    process (the expert's action on every collected observation), and DAgger still recovers the expert."""
    import functools

    torch.manual_seed(0)
    demos = lq_env(torch.diag(torch.tensor([1.0, 0.0])), seed=0).rollout(20, EXPERT, break_when_any_done=False)
    rb = ReplayBuffer(storage=LazyTensorStorage(1000))
    rb.extend(demos.reshape(-1).select("observation", "action"))
    lin, policy = linear_policy()
    gain = nn.Linear(2, 2, bias=False)  # the expert as a picklable module (it travels to the workers)
    with torch.no_grad():
        gain.weight.copy_(-0.9 * torch.eye(2))
    expert = TensorDictModule(gain, in_keys=["observation"], out_keys=["action"])
    make_env = functools.partial(LinearQuadraticEnv, 1.2 * torch.eye(2), torch.eye(2), torch.eye(2),
                                 0.1 * torch.eye(2), init_cov=torch.eye(2), batch_size=[8])
    m = dagger(lq_env(torch.eye(2), seed=1), policy, expert, rb, rounds=2, beta=[0.0], frames_per_round=160,
               train_steps=150, lr=0.05, batch_size=64, progress=False, backend="process", workers=2,
               make_env=make_env, seed=5)
    assert m["labels"].tolist() == [160, 320, 480] and m["new_labels"].tolist() == [160, 160, 160]
    new = rb.storage[160:480]
    torch.testing.assert_close(new["action"], -0.9 * new["observation"])
    torch.testing.assert_close(lin.weight.detach(), -0.9 * torch.eye(2), atol=1e-2, rtol=0)
