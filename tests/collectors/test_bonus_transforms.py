"""Bonus transforms: counts inside a Collector equal a bincount of the collected data, the intrinsic reward equals
beta / sqrt(N) recomputed from the data, the key is in the specs, the replay-buffer transform uses the current
counts, and counts are shared with the processes of a MultiSyncCollector."""

import cloudpickle
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs import StepCounter, TransformedEnv, check_env_specs

from rlblocks.collectors.bonus_transforms import BonusRelabel, IntrinsicBonus
from rlblocks.envs import TabularMDPEnv, river_swim
from rlblocks.modules.bonuses import CountBonus, HashCountBonus, RNDBonus

S, A = 6, 2


def make_env(bonus, *, num_envs=3, observation="index", seed=0, **kwargs):
    env = TransformedEnv(TabularMDPEnv(river_swim(S), num_envs=num_envs, observation=observation, seed=seed),
                         StepCounter(7))
    env.append_transform(IntrinsicBonus(bonus, **kwargs))  # leaves the transform in eval mode: it must count anyway
    return env


def collect(env, frames=120, per_batch=30):
    collector = Collector(env, None, frames_per_batch=per_batch, total_frames=frames)
    collector.set_seed(0)
    batches = [b.clone() for b in collector]
    collector.shutdown()
    return torch.cat(batches, dim=-1)  # [num_envs, time]


def running_counts(index: torch.Tensor, size: int) -> torch.Tensor:
    """N_t of each frame of a [envs, time] index table: visits up to and including step t, all envs together."""
    counts, out = torch.zeros(size, dtype=torch.long), torch.empty_like(index)
    for t in range(index.shape[1]):
        counts += torch.bincount(index[:, t], minlength=size)
        out[:, t] = counts[index[:, t]]
    return out


def test_state_bonus_counts_reached_states_and_rewards_beta_over_sqrt_n():
    bonus = CountBonus(S, beta=0.7)
    env = make_env(bonus)
    assert not env.transform[-1].training
    data = collect(env)
    reached = data["next", "observation"]
    assert torch.equal(bonus.counts, torch.bincount(reached.reshape(-1), minlength=S))
    expected = 0.7 / running_counts(reached, S).double().sqrt()
    assert torch.allclose(data["next", "intrinsic_reward"].squeeze(-1).double(), expected, atol=1e-6)


def test_state_action_bonus_with_one_hot_states_and_reward_coefficient():
    mdp = river_swim(S)
    bonus = CountBonus(S, A, beta=0.5)
    env = make_env(bonus, observation="onehot", action_key="action", reward_coeff=2.0)
    data = collect(env)
    pair = data["observation"].argmax(-1) * A + data["action"]
    assert torch.equal(bonus.counts.reshape(-1), torch.bincount(pair.reshape(-1), minlength=S * A))
    intrinsic = data["next", "intrinsic_reward"].squeeze(-1)
    assert torch.allclose(intrinsic.double(), 0.5 / running_counts(pair, S * A).double().sqrt(), atol=1e-6)
    extrinsic = mdp.R.reshape(-1)[pair]
    assert torch.allclose(data["next", "reward"].squeeze(-1), extrinsic + 2.0 * intrinsic, atol=1e-6)


def test_intrinsic_key_is_in_the_specs_and_check_env_specs_passes():
    env = make_env(CountBonus(S))
    assert ("intrinsic_reward") in env.full_reward_spec.keys()
    assert env.full_reward_spec["intrinsic_reward"].shape == env.full_reward_spec["reward"].shape
    check_env_specs(env, seed=0)


def test_update_bonus_false_scores_without_counting():
    bonus = CountBonus(S)
    bonus.update(torch.tensor([0, 0, 0, 0, 1]))
    before = bonus.counts.clone()
    data = collect(make_env(bonus, update_bonus=False), frames=30)
    assert torch.equal(bonus.counts, before)
    assert torch.allclose(data["next", "intrinsic_reward"].squeeze(-1), bonus.bonus(data["next", "observation"]))


def test_hash_count_bonus_in_the_env_counts_codes_of_reached_states():
    bonus = HashCountBonus(S, k=12, beta=0.2)
    data = collect(make_env(bonus, observation="onehot"))
    codes = bonus.code(data["next", "observation"])
    assert torch.equal(bonus.counts, torch.bincount(codes.reshape(-1), minlength=2**12))
    expected = 0.2 / running_counts(codes, 2**12).double().sqrt()
    assert torch.allclose(data["next", "intrinsic_reward"].squeeze(-1).double(), expected, atol=1e-6)


def test_rnd_bonus_in_the_env_equals_its_prediction_error():
    torch.manual_seed(0)
    nets = [torch.nn.Sequential(torch.nn.Linear(S, 16), torch.nn.ReLU(), torch.nn.Linear(16, 8)) for _ in range(2)]
    rnd = RNDBonus(*nets)
    data = collect(make_env(rnd, observation="onehot", update_bonus=False), frames=30)
    assert torch.allclose(data["next", "intrinsic_reward"].squeeze(-1), rnd.bonus(data["next", "observation"]))


def test_replay_buffer_transform_recomputes_with_current_counts():
    bonus = CountBonus(S, A, beta=1.0)
    data = collect(make_env(CountBonus(S)), frames=60).reshape(-1)  # counted by another bonus: ours starts at 0
    rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=60, sampler=SamplerWithoutReplacement(),
                      transform=BonusRelabel(bonus, action_key="action", update_on_extend=True))
    rb.extend(data)
    pair = data["observation"] * A + data["action"]
    assert torch.equal(bonus.counts.reshape(-1), torch.bincount(pair, minlength=S * A))

    def sampled():  # all 60 stored transitions (no replacement), sorted by their pair
        s = rb.sample()
        assert torch.allclose(s["next", "intrinsic_reward"].squeeze(-1), bonus.bonus(s["observation"], s["action"]))
        return s[torch.argsort(s["observation"] * A + s["action"], stable=True)]

    first = sampled()
    bonus.update(first["observation"], first["action"])  # every stored pair seen once more
    second = sampled()
    n = bonus.counts.reshape(-1)[first["observation"] * A + first["action"]].double()
    assert torch.allclose(second["next", "intrinsic_reward"].squeeze(-1).double(), n.rsqrt(), atol=1e-6)
    assert bool((second["next", "intrinsic_reward"] < first["next", "intrinsic_reward"]).all())
    # the stored data keeps what the env transform wrote when it was collected
    assert torch.equal(rb.storage[:]["next", "intrinsic_reward"], data["next", "intrinsic_reward"])


def test_bonus_transform_rejects_a_non_bonus_and_names_a_missing_key():
    with pytest.raises(TypeError, match="bonus"):
        IntrinsicBonus(torch.nn.Linear(2, 2))
    env = make_env(CountBonus(S), observation_key="pixels")
    with pytest.raises(KeyError, match="pixels"):
        env.rollout(2)


def test_counts_shared_with_a_copy_made_the_way_workers_get_it():
    """In-process version of the MultiSyncCollector check: the env factory goes through cloudpickle, as TorchRL's
    CloudpickleWrapper ships it to a worker; the parent's counts see the copy's visits."""
    bonus = CountBonus(S).share_memory()
    factory = cloudpickle.loads(cloudpickle.dumps(lambda: make_env(bonus, seed=1)))
    data = collect(factory())
    assert torch.equal(bonus.counts, torch.bincount(data["next", "observation"].reshape(-1), minlength=S))


@pytest.mark.slow
def test_multisync_collector_workers_share_the_counts():
    from torchrl.collectors import MultiSyncCollector

    bonus = CountBonus(S).share_memory()
    mdp = river_swim(S)

    def factory():  # only library names: the workers unpickle it without importing this test module
        return TransformedEnv(TabularMDPEnv(mdp, num_envs=2), IntrinsicBonus(bonus))

    collector = MultiSyncCollector([factory] * 2, None, frames_per_batch=40, total_frames=200)
    collector.set_seed(0)
    reached = torch.cat([b["next", "observation"].reshape(-1) for b in collector])
    collector.shutdown()
    assert reached.numel() == 200
    assert torch.equal(bonus.counts, torch.bincount(reached, minlength=S))
