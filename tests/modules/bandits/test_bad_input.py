"""Bad input to the bandit agents' tensor paths: the same refusals as the fused kernels (arm index, finite reward,
reward bounds), worded alike, and nothing written (state_dict unchanged); LinUCB refuses non-finite contexts."""

import math

import pytest
import torch
from tensordict import TensorDict

from rlblocks._native import native_available
from rlblocks.modules.bandits import UCB1, EpsilonGreedy
from rlblocks.modules.bandits.linucb import LinUCB
from rlblocks.modules.bandits.thompson import ThompsonSampling

NAN, INF = float("nan"), float("inf")
AGENTS = {
    "ucb1": lambda fused=False: UCB1(4, (5,), dtype=torch.float64, fused=fused),
    "epsilon_greedy": lambda fused=False: EpsilonGreedy(4, (5,), seed=0, fused=fused),
    "thompson_beta": lambda fused=False: ThompsonSampling(4, (5,), seed=0, fused=fused),
    "thompson_gaussian": lambda fused=False: ThompsonSampling(4, (5,), prior="gaussian", seed=0, fused=fused),
}
OK_ARMS = torch.tensor([0, 1, 2, 3, 0])


def _snapshot(agent) -> dict:
    return {k: (v.clone() if isinstance(v, torch.Tensor) else dict(v)) for k, v in agent.state_dict().items()}


def _assert_unchanged(agent, before: dict) -> None:
    after = agent.state_dict()
    assert after.keys() == before.keys()
    for k, v in before.items():
        if isinstance(v, torch.Tensor):
            assert torch.equal(after[k], v), k
        else:
            assert after[k] == v, k  # the extra state: plays


def _trained(make, **kwargs):
    agent = make(**kwargs)
    for _ in range(3):  # a non-trivial state to keep
        agent.observe(agent.select(), torch.tensor([0.0, 1.0, 0.5, 1.0, 0.25], dtype=agent.counts.dtype))
    return agent


def _cases(bounded: bool):
    cases = [(torch.tensor([0, 1, 4, 3, 0]), torch.zeros(5), r"action 4 at instance 2 \(flat index into batch_size "
              r"\(5,\)\) is not an arm index in \[0, 4\)"),
             (torch.tensor([0, -1, 2, 3, 0]), torch.zeros(5),
              r"action -1 at instance 1 .* not an arm index in \[0, 4\)"),
             (OK_ARMS, torch.tensor([0.0, 1.0, NAN, 0.0, 1.0]), r"reward nan at instance 2 .* is not finite: check the "
              "environment's reward"),
             (OK_ARMS, torch.tensor([0.0, 1.0, 0.0, -INF, 1.0]), r"reward -inf at instance 3 .* is not finite")]
    if bounded:
        cases.append((OK_ARMS, torch.tensor([0.0, 1.0, 0.0, 1.5, 1.0]),
                      r"reward 1.5 at instance 3 .* lies outside \[0.0, 1.0\], which this agent needs "
                      r"\(prior='beta'\): use prior='gaussian'"))
    return cases


@pytest.mark.parametrize("name", list(AGENTS))
def test_tensor_path_refuses_bad_entries_and_writes_nothing(name):
    agent = _trained(AGENTS[name])
    before = _snapshot(agent)
    assert before["_extra_state"]["plays"] == 3
    for action, reward, match in _cases(agent.reward_bounds is not None):
        with pytest.raises(ValueError, match=match):
            agent.observe(action, reward.to(agent.counts.dtype))
        _assert_unchanged(agent, before)
    with pytest.raises(ValueError, match=r"integer arm indices .*got dtype torch.float32: cast whole-number arms with "
                                         r"\.long\(\)"):
        agent.observe(OK_ARMS.float() + 0.7, torch.zeros(5, dtype=agent.counts.dtype))  # 0.7 would be truncated
    with pytest.raises(ValueError, match="torch.bool"):
        agent.observe(OK_ARMS > 0, torch.zeros(5, dtype=agent.counts.dtype))
    with pytest.raises(ValueError, match="not finite"):  # the TensorDict layer takes the same path
        agent.update(TensorDict({"action": OK_ARMS, ("next", "reward"): torch.full((5, 1), NAN)}, [5]))
    _assert_unchanged(agent, before)
    # what passes is recorded exactly: int32 arms are integers
    agent.observe(OK_ARMS.int(), torch.ones(5, dtype=agent.counts.dtype))
    assert torch.equal(agent.counts - before["counts"], torch.nn.functional.one_hot(OK_ARMS, 4).to(agent.counts))
    assert agent.plays == 4


@pytest.mark.parametrize("name", list(AGENTS))
def test_multi_step_update_names_instance_and_step(name):
    agent = _trained(AGENTS[name])
    before = _snapshot(agent)
    arms = torch.zeros(5, 3, dtype=torch.long)
    arms[4, 1] = 7
    with pytest.raises(ValueError, match=r"action 7 at instance 4 \(flat index into batch_size \(5,\)\), step 1 of "
                                         r"T=3 is not an arm index in \[0, 4\)"):
        agent.observe(arms, torch.zeros(5, 3, dtype=agent.counts.dtype))
    reward = torch.zeros(5, 3, dtype=agent.counts.dtype)
    reward[2, 2] = NAN
    with pytest.raises(ValueError, match=r"reward nan at instance 2 \(.*\), step 2 of T=3 is not finite"):
        agent.observe(torch.zeros(5, 3, dtype=torch.long), reward)
    _assert_unchanged(agent, before)


@pytest.mark.skipif(not native_available(), reason="fused=True needs Linux, a C++ compiler and ninja")
@pytest.mark.parametrize("name", ["ucb1", "thompson_beta", "epsilon_greedy"])
def test_tensor_path_words_its_errors_as_the_fused_kernel(name):
    fused, plain = _trained(AGENTS[name], fused=True), _trained(AGENTS[name])
    assert torch.equal(fused.counts, plain.counts)
    for action, reward, _ in _cases(plain.reward_bounds is not None):
        messages = []
        for agent in (fused, plain):
            with pytest.raises(ValueError) as err:
                agent.observe(action, reward.to(agent.counts.dtype))
            messages.append(str(err.value))
        assert messages[0] == messages[1]
    with pytest.raises(ValueError, match="integer arm indices"):  # the kernel itself would truncate a float arm
        fused.observe(OK_ARMS.double() + 0.5, torch.zeros(5, dtype=fused.counts.dtype))
    assert torch.equal(fused.counts, plain.counts) and fused.plays == plain.plays == 3


def test_linucb_refuses_non_finite_contexts_and_rewards():
    g = torch.Generator().manual_seed(0)
    agent = LinUCB(3, 4, (5,), dtype=torch.float64)
    for _ in range(3):
        x = torch.randn(5, 4, generator=g, dtype=torch.float64)
        agent.observe(agent.select(x), torch.rand(5, generator=g, dtype=torch.float64), x)
    before = _snapshot(agent)
    x = torch.randn(5, 4, generator=g, dtype=torch.float64)
    bad = x.clone()
    bad[1, 2] = NAN
    with pytest.raises(ValueError, match=r"context entry nan at instance 1 \(flat index into batch_size \(5,\)\), "
                                         r"feature 2 is not finite: LinUCB needs finite contexts.*'observation'"):
        agent.select(bad)
    bad[1, 2] = INF
    with pytest.raises(ValueError, match=r"context entry inf at instance 1 .*feature 2"):
        agent.scores(bad)
    with pytest.raises(ValueError, match=r"context entry inf at instance 1 .*feature 2"):
        agent.observe(OK_ARMS % 3, torch.zeros(5, dtype=torch.float64), bad)
    with pytest.raises(ValueError, match="reward nan at instance 0 .* is not finite"):
        agent.observe(OK_ARMS % 3, torch.tensor([NAN, 0, 0, 0, 0], dtype=torch.float64), x)
    with pytest.raises(ValueError, match=r"action 3 at instance 3 .* not an arm index in \[0, 3\)"):
        agent.observe(OK_ARMS, torch.zeros(5, dtype=torch.float64), x)
    _assert_unchanged(agent, before)
    # a context checked by select is not checked again, but one changed in place since then is
    a = agent.select(x)
    x[0, 0] = NAN
    with pytest.raises(ValueError, match=r"context entry nan at instance 0 .*feature 0"):
        agent.observe(a, torch.zeros(5, dtype=torch.float64), x)
    _assert_unchanged(agent, before)
    xs = torch.randn(5, 2, 4, generator=g, dtype=torch.float64)
    xs[3, 1, 0] = -INF
    with pytest.raises(ValueError, match=r"context entry -inf at instance 3 \(.*\), step 1 of T=2, feature 0"):
        agent.observe(torch.zeros(5, 2, dtype=torch.long), torch.zeros(5, 2, dtype=torch.float64), xs)
    _assert_unchanged(agent, before)


def test_linucb_update_still_matches_the_ridge_solution():
    """The checks change nothing for good input: theta = (l2 I + X^T X)^-1 X^T r per arm after select/observe."""
    g = torch.Generator().manual_seed(1)
    agent = LinUCB(2, 3, (1,), l2=0.5, dtype=torch.float64)
    X, arms, rewards = [], [], []
    for _ in range(12):
        x = torch.randn(1, 3, generator=g, dtype=torch.float64)
        a = agent.select(x)
        r = torch.rand(1, generator=g, dtype=torch.float64)
        agent.observe(a, r, x)  # the reused products of select
        X.append(x[0]), arms.append(int(a)), rewards.append(float(r))
    X, arms, rewards = torch.stack(X), torch.tensor(arms), torch.tensor(rewards, dtype=torch.float64)
    for k in range(2):
        Xa, ra = X[arms == k], rewards[arms == k]
        theta = torch.linalg.solve(0.5 * torch.eye(3, dtype=torch.float64) + Xa.T @ Xa, Xa.T @ ra)
        torch.testing.assert_close(agent.theta[0, k], theta, atol=1e-10, rtol=0)
    assert math.isclose(float(agent.counts.sum()), 12)
