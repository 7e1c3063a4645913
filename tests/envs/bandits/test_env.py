"""BanditEnv / ContextualBanditEnv: specs, hand-computed steps, seeding, common random numbers, errors."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from rlblocks.envs.bandits import BanditEnv, ContextualBanditEnv


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
@pytest.mark.parametrize("kwargs", [{}, {"distribution": "gaussian"}, {"common_random_numbers": True},
                                    {"distribution": "gaussian", "common_random_numbers": True}])
def test_bandit_env_specs(batch, kwargs):
    env = BanditEnv(torch.rand(*batch, 4), seed=0, **kwargs)
    check_env_specs(env)
    td = env.rollout(20)
    assert td.batch_size == (*batch, 20)
    assert not td["next", "done"].any()  # continuing


@pytest.mark.parametrize("batch", [(), (3,)])
def test_contextual_env_specs(batch):
    env = ContextualBanditEnv.random(4, 3, batch, seed=0)
    check_env_specs(env)
    assert not env.rollout(20)["next", "done"].any()


def test_bandit_env_step_by_hand():
    # Means 0 and 1 make Bernoulli rewards deterministic.
    env = BanditEnv([[0.0, 1.0], [1.0, 0.0]], seed=0)
    td = env.reset()
    assert (td["optimal_mean"] == 0).all() and (td["chosen_mean"] == 0).all()  # no decision yet
    td["action"] = torch.tensor([1, 1])
    out = env.step(td)["next"]
    assert out["reward"].squeeze(-1).tolist() == [1.0, 0.0]
    assert out["chosen_mean"].squeeze(-1).tolist() == [1.0, 0.0]
    assert out["optimal_mean"].squeeze(-1).tolist() == [1.0, 1.0]
    assert env.gaps.tolist() == [[1.0, 0.0], [0.0, 1.0]]


def test_bandit_env_reward_law():
    # 20,000 identical instances pulled once each: the rewards are i.i.d. draws of the chosen arm.
    n = 20_000
    env = BanditEnv(torch.tensor([0.2, 0.7, -1.0]).expand(n, 3), distribution="gaussian", noise_std=0.5, seed=1)
    r = env.pull(torch.ones(n, dtype=torch.long))[0]
    assert abs(r.mean().item() - 0.7) < 0.02 and abs(r.std().item() - 0.5) < 0.02
    bern = BanditEnv(torch.tensor([0.3, 0.8]).expand(n, 2), seed=2)
    r = bern.pull(torch.ones(n, dtype=torch.long))[0]
    assert set(r.unique().tolist()) <= {0.0, 1.0} and abs(r.mean().item() - 0.8) < 0.015


def test_contextual_step_by_hand():
    theta = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [-1.0, -1.0]]])  # [B=1, K=3, d=2]
    env = ContextualBanditEnv(theta, noise_std=0.0, seed=0)
    td = env.reset()
    x = td["observation"]
    assert torch.allclose(x.norm(dim=-1), torch.ones(1))  # unit sphere
    td["action"] = torch.tensor([2])
    out = env.step(td)["next"]
    mu = (theta @ x.unsqueeze(-1)).squeeze(-1)  # [1, 3]
    assert torch.allclose(out["chosen_mean"].squeeze(-1), mu[:, 2])
    assert torch.allclose(out["optimal_mean"].squeeze(-1), mu.amax(-1))
    assert torch.allclose(out["reward"], out["chosen_mean"])  # noise_std = 0
    assert not torch.equal(out["observation"], x)  # a fresh context every step
    assert torch.equal(env.context, out["observation"])


def test_seeding_reproduces_and_differs():
    def rewards(seed):
        env = BanditEnv(torch.full((5, 3), 0.5), seed=seed)
        return torch.stack([env.pull(torch.zeros(5, dtype=torch.long))[0] for _ in range(50)])

    assert torch.equal(rewards(0), rewards(0))
    assert not torch.equal(rewards(0), rewards(1))
    env = BanditEnv(torch.full((5, 3), 0.5), seed=7)
    env.set_seed(3)
    a = env.pull(torch.zeros(5, dtype=torch.long))[0]
    env.set_seed(3)
    assert torch.equal(a, env.pull(torch.zeros(5, dtype=torch.long))[0])


def test_common_random_numbers_fix_the_reward_table():
    means = torch.tensor([0.3, 0.5, 0.6])
    tables = []
    for arm in range(3):  # pull one arm throughout: that arm's column of the table
        env = BanditEnv(means, common_random_numbers=True, seed=4)
        tables.append(torch.stack([env.pull(torch.tensor(arm))[0] for _ in range(40)]))
    table = torch.stack(tables, -1)  # [T, K]
    env = BanditEnv(means, common_random_numbers=True, seed=4)
    actions = torch.randint(3, (40,), generator=torch.Generator().manual_seed(0))
    got = torch.stack([env.pull(a)[0] for a in actions])
    assert torch.equal(got, table[torch.arange(40), actions])


def test_with_gap_places_one_best_arm_at_random():
    env = BanditEnv.with_gap(10, 0.1, (200,), best_mean=0.5, seed=0)
    assert torch.allclose(env.optimal_mean, torch.full((200,), 0.5))
    assert ((env.gaps > 0.05).sum(-1) == 9).all()
    assert env.means.argmax(-1).unique().numel() == 10  # positions vary across instances


def test_errors_name_the_fix():
    with pytest.raises(ValueError, match="K >= 2"):
        BanditEnv([0.5])
    with pytest.raises(ValueError, match="gaussian"):
        BanditEnv([0.5, 1.5])
    with pytest.raises(ValueError, match="bernoulli"):
        BanditEnv([0.5, 0.1], distribution="poisson")
    env = BanditEnv(torch.rand(3, 2), seed=0)
    with pytest.raises(ValueError, match="batch_size"):
        env.pull(torch.zeros(3, 1, dtype=torch.long))
    with pytest.raises(ValueError, match=r"\[\*B, K, d\]"):
        ContextualBanditEnv(torch.rand(3))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_env():
    env = BanditEnv.with_gap(4, 0.2, (8,), seed=0, device="cuda")
    r, chosen, optimal = env.pull(torch.zeros(8, dtype=torch.long, device="cuda"))
    assert r.device.type == chosen.device.type == optimal.device.type == "cuda"
    check_env_specs(ContextualBanditEnv.random(4, 3, (2,), seed=0, device="cuda"))
