"""TabularMDPEnv: specs, sampling law, seeding, partial resets, batching, sparse == dense, devices."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from rlblocks.envs import TabularMDPEnv, gridworld, random_mdp, river_swim
from rlblocks.planning import TabularMDP

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _bernstein(p: torch.Tensor, n: torch.Tensor, delta: float) -> torch.Tensor:
    """Bernstein's half-width for a frequency of n Bernoulli(p) draws: sqrt(2 p(1-p) L / n) + L / (3 n)."""
    L = math.log(2 / delta)
    n = n.clamp(min=1).double()
    return (2 * p * (1 - p) * L / n).sqrt() + L / (3 * n)


def _cycle_mdp(S: int, shifts: list[int], starts: list[int]) -> TabularMDP:
    """A batch of deterministic MDPs: every action moves s -> (s + shift_b) mod S; MDP b starts at starts[b]."""
    B = len(shifts)
    P = torch.zeros(B, S, 2, S)
    for b, k in enumerate(shifts):
        for s in range(S):
            P[b, s, :, (s + k) % S] = 1.0
    R = torch.arange(S, dtype=torch.float32).expand(B, 2, S).transpose(1, 2).contiguous()
    mu = torch.nn.functional.one_hot(torch.tensor(starts), S).float()
    return TabularMDP(P, R, 0.9, mu)


def _actions(shape, A, seed):
    return torch.randint(0, A, shape, generator=torch.Generator().manual_seed(seed))


def _run(env, actions):
    """Step ``env`` through ``actions [T, *batch]`` from a reset; return the stacked transitions [T, *batch]."""
    td, out = env.reset(), []
    for a in actions:
        td["action"] = a.to(env.device)
        td = env.step(td)
        out.append(td.clone())
        td = step_mdp(td)
    return torch.stack(out)


@pytest.mark.parametrize("observation", ["index", "onehot"])
@pytest.mark.parametrize(
    "make, num_envs",
    [
        (lambda: gridworld(height=3, width=4), None),
        (lambda: gridworld(height=3, width=4, sparse=True), 5),
        (lambda: random_mdp(5, 3, batch_shape=(2,)), None),
        (lambda: random_mdp(5, 3, batch_shape=(2,), branching=2), 3),
    ],
)
def test_check_env_specs(make, num_envs, observation):
    env = TabularMDPEnv(make(), num_envs=num_envs, observation=observation, seed=0)
    check_env_specs(env)
    expected = tuple(env.mdp.batch_shape) if num_envs is None else (num_envs, *env.mdp.batch_shape)
    assert tuple(env.batch_size) == expected
    roll = env.rollout(7, break_when_any_done=False)
    assert roll["next", "reward"].shape == (*expected, 7, 1)
    assert roll["next", "terminated"].dtype == torch.bool
    if observation == "onehot":
        assert roll["observation"].shape == (*expected, 7, env.mdp.num_states)
        assert (roll["observation"].sum(-1) == 1).all()


def test_transition_frequencies_match_P_per_batch_member():
    # two different MDPs in one batch; branching 2 leaves zeros in P that must never be sampled
    mdp = random_mdp(4, 2, batch_shape=(2,), branching=2, seed=5, dtype=torch.float64)
    env = TabularMDPEnv(mdp, num_envs=400, seed=1)
    T = 60
    roll = _run(env, _actions((T, 400, 2), 2, 0))
    s, a, s2 = roll["observation"], roll["action"], roll["next", "observation"]
    b = torch.arange(2).expand_as(s)
    counts = torch.zeros(2, 4, 2, 4, dtype=torch.float64)
    counts.index_put_((b, s, a, s2), torch.ones_like(s, dtype=torch.float64), accumulate=True)
    n = counts.sum(-1, keepdim=True)
    assert n.min() > 500
    freq = counts / n
    assert (counts[mdp.P == 0] == 0).all(), "a successor of probability zero was sampled"
    bound = _bernstein(mdp.P, n, delta=1e-4 / mdp.P.numel())
    assert ((freq - mdp.P).abs() <= bound).all(), ((freq - mdp.P).abs() / bound).max()
    # and the bound has power: the other batch member's P is rejected
    assert ((freq - mdp.P.flip(0)).abs() > bound).any()


def test_reward_and_termination_follow_the_mdp():
    mdp = gridworld(["S..", ".#X", "..G"], slip=0.3, step_reward=-0.1, gamma=0.9)
    env = TabularMDPEnv(mdp, num_envs=64, seed=2)
    roll = _run(env, _actions((40, 64), 4, 1))
    s, a, s2 = roll["observation"], roll["action"], roll["next", "observation"]
    torch.testing.assert_close(roll["next", "reward"].squeeze(-1), mdp.R[s, a])
    assert torch.equal(roll["next", "terminated"].squeeze(-1), mdp.terminal[s2])
    assert torch.equal(roll["next", "done"], roll["next", "terminated"])
    assert roll["next", "terminated"].any() and not roll["next", "terminated"].all()
    assert (roll["observation"][0] == 0).all()  # the single start cell


def test_seeding_reproduces_exactly():
    mdp = random_mdp(6, 3, seed=0)
    acts = _actions((30, 8), 3, 3)
    r1 = _run(TabularMDPEnv(mdp, num_envs=8, seed=123), acts)
    r2 = _run(TabularMDPEnv(mdp, num_envs=8, seed=123), acts)
    r3 = _run(TabularMDPEnv(mdp, num_envs=8, seed=124), acts)
    assert torch.equal(r1["next", "observation"], r2["next", "observation"])
    assert not torch.equal(r1["next", "observation"], r3["next", "observation"])
    env = TabularMDPEnv(mdp, num_envs=8, seed=7)
    _run(env, acts)
    env.set_seed(123)  # re-seeding restarts the stream
    assert torch.equal(_run(env, acts)["next", "observation"], r1["next", "observation"])
    torch.manual_seed(9)  # without a seed, torch's global RNG decides
    r4 = _run(TabularMDPEnv(mdp, num_envs=8), acts)
    torch.manual_seed(9)
    assert torch.equal(_run(TabularMDPEnv(mdp, num_envs=8), acts)["next", "observation"], r4["next", "observation"])


def test_partial_reset_keeps_the_other_envs():
    mdp = _cycle_mdp(7, shifts=[1], starts=[0])[0]
    env = TabularMDPEnv(mdp, num_envs=6, seed=0)
    td = env.reset()
    for _ in range(3):
        td = step_mdp(env.step(td.set("action", torch.zeros(6, dtype=torch.long))))
    assert (env.state == 3).all()
    mask = torch.tensor([True, False, True, False, False, True])
    td.set("_reset", mask.unsqueeze(-1))
    td = env.reset(td)
    expected = torch.where(mask, 0, 3)
    assert torch.equal(env.state, expected) and torch.equal(td["observation"], expected)
    assert "_reset" not in td.keys() and not td["done"].any()
    td = env.step(td.set("action", torch.zeros(6, dtype=torch.long)))
    assert torch.equal(td["next", "observation"], expected + 1)
    torch.testing.assert_close(td["next", "reward"].squeeze(-1), expected.float())


def test_partial_resets_inside_a_rollout_with_step_counter():
    # envs that truncate reset alone: with a time limit of 4, each env's state follows (t mod 4) + start
    mdp = _cycle_mdp(9, shifts=[1], starts=[2])[0]
    env = TransformedEnv(TabularMDPEnv(mdp, num_envs=3, seed=0), StepCounter(4))
    env.train()
    roll = env.rollout(10, break_when_any_done=False)
    t = torch.arange(10)
    assert torch.equal(roll["observation"], (2 + t % 4).expand(3, 10))
    assert torch.equal(roll["next", "truncated"].squeeze(-1), (t % 4 == 3).expand(3, 10))


def test_batched_mdps_step_independently():
    mdp = _cycle_mdp(5, shifts=[1, -1, 2], starts=[0, 4, 1])
    env = TabularMDPEnv(mdp, num_envs=2, seed=0)  # batch [2, 3]: env (i, b) follows MDP b
    roll = _run(env, _actions((6, 2, 3), 2, 4))
    t = torch.arange(6)
    for b, (k, s0) in enumerate([(1, 0), (-1, 4), (2, 1)]):
        assert torch.equal(roll["observation"][:, :, b], ((s0 + k * t) % 5)[:, None].expand(6, 2))


@pytest.mark.parametrize(
    "make",
    [
        lambda sparse: gridworld(["S..#", "..X.", "#..G"], slip=0.25, sparse=sparse, dtype=torch.float64),
        lambda sparse: random_mdp(7, 3, batch_shape=(2,), branching=3, seed=2, dtype=torch.float64)
        if not sparse
        else _sparse(random_mdp(7, 3, batch_shape=(2,), branching=3, seed=2, dtype=torch.float64)),
    ],
)
def test_sparse_and_dense_give_identical_trajectories(make):
    dense, sparse = make(False), make(True)
    assert sparse.is_sparse and not dense.is_sparse
    shape = (20, *TabularMDPEnv(dense, num_envs=16).batch_size)
    acts = _actions((40, *shape[1:]), dense.num_actions, 5)
    r_dense = _run(TabularMDPEnv(dense, num_envs=16, seed=11), acts)
    r_sparse = _run(TabularMDPEnv(sparse, num_envs=16, seed=11), acts)
    assert torch.equal(r_dense["next", "observation"], r_sparse["next", "observation"])
    assert torch.equal(r_dense["next", "reward"], r_sparse["next", "reward"])


def _sparse(mdp: TabularMDP) -> TabularMDP:
    return TabularMDP(mdp.P.to_sparse(), mdp.R, mdp.gamma, mdp.initial)


def test_large_sparse_gridworld_is_never_densified():
    mdp = gridworld(height=100, width=100, sparse=True)  # S = 10,000: a dense P would hold 4e8 entries
    env = TabularMDPEnv(mdp, num_envs=32, seed=0)
    assert env._cdf.shape == (mdp.num_states * 4, 4)
    roll = env.rollout(20, break_when_any_done=False)
    assert roll["next", "observation"].max() < mdp.num_states


def test_river_swim_start_and_one_hot_observation():
    env = TabularMDPEnv(river_swim(6), num_envs=4, observation="onehot", seed=0)
    td = env.reset()
    assert td["observation"].dtype == torch.float32
    assert torch.equal(td["observation"], torch.nn.functional.one_hot(torch.zeros(4, dtype=torch.long), 6).float())
    # one-hot actions are accepted as well as indices
    td = env.step(td.set("action", torch.nn.functional.one_hot(torch.ones(4, dtype=torch.long), 2).float()))
    assert td["next", "observation"].argmax(-1).le(1).all()


def test_bad_inputs_raise():
    mdp = random_mdp(4, 2)
    with pytest.raises(ValueError, match="observation"):
        TabularMDPEnv(mdp, observation="pixels")
    with pytest.raises(ValueError, match="num_envs"):
        TabularMDPEnv(mdp, num_envs=0)
    with pytest.raises(TypeError, match="TabularMDP"):
        TabularMDPEnv(mdp.P)
    env = TabularMDPEnv(mdp, num_envs=3, seed=0)
    td = env.reset()
    with pytest.raises(ValueError, match=r"\[0, 2\)"):
        env.step(td.clone().set("action", torch.tensor([0, 2, 1])))
    with pytest.raises(ValueError, match="shape"):
        env.step(TensorDict({"action": torch.zeros(3, 5, dtype=torch.long)}, batch_size=[3]))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("sparse", [False, True])
def test_runs_on_the_mdp_device(device, sparse):
    mdp = gridworld(height=3, width=3, sparse=sparse, device=device)
    env = TabularMDPEnv(mdp, num_envs=4, observation="onehot", seed=0)
    assert env.device.type == device
    check_env_specs(env)
    roll = env.rollout(5, break_when_any_done=False)
    assert roll["next", "observation"].device.type == device
    moved = TabularMDPEnv(gridworld(height=3, width=3, sparse=sparse), num_envs=4, device=device)
    assert moved.mdp.device.type == device and moved.state.device.type == device
