"""Exploration bonuses: counts against a reference count, the bonus formula, SimHash against sgn(A s) by hand and
its angle theorem, RND's bonus falling on trained states, and counts shared through (cloud)pickling and processes."""

import math
import multiprocessing as mp
import pickle
from collections import Counter

import cloudpickle
import pytest
import torch

from rlblocks.modules.bonuses import CountBonus, HashCountBonus, RNDBonus, count_bonus, simhash_bits


def test_count_bonus_counts_equal_bincount_and_the_formula():
    gen = torch.Generator().manual_seed(0)
    s = torch.randint(0, 7, (50, 3), generator=gen)
    a = torch.randint(0, 2, (50, 3), generator=gen)
    bonus = CountBonus(7, 2, beta=0.3)
    for t in range(50):  # step by step, like an env transform
        bonus.update(s[t], a[t])
    ref = torch.bincount((s * 2 + a).reshape(-1), minlength=14).reshape(7, 2)
    assert torch.equal(bonus.counts, ref)
    grid_s, grid_a = torch.meshgrid(torch.arange(7), torch.arange(2), indexing="ij")
    expected = 0.3 / ref.clamp_min(1).double().sqrt()
    assert torch.allclose(bonus.bonus(grid_s, grid_a).double(), expected, atol=1e-6)
    assert bonus.bonus(grid_s, grid_a).shape == (7, 2)


def test_state_count_bonus_reads_one_hot_like_indices():
    idx = torch.tensor([3, 3, 0, 4])
    by_index, by_onehot = CountBonus(5), CountBonus(5)
    by_index.update(idx)
    by_onehot.update(torch.nn.functional.one_hot(idx, 5).float())
    assert torch.equal(by_index.counts, by_onehot.counts)
    assert by_index.counts.tolist() == [Counter(idx.tolist())[i] for i in range(5)]
    assert torch.equal(by_onehot.bonus(torch.eye(5)), count_bonus(by_index.counts, 1.0))


def test_count_bonus_errors_name_the_fix():
    with pytest.raises(ValueError, match="pass the action"):
        CountBonus(3, 2).bonus(torch.tensor([0]))
    with pytest.raises(ValueError, match="pass no action"):
        CountBonus(3).update(torch.tensor([0]), torch.tensor([1]))
    with pytest.raises(ValueError, match=r"\[0, 3\)"):
        CountBonus(3).update(torch.tensor([3]))
    with pytest.raises(ValueError, match="one-hot"):
        CountBonus(3).update(torch.ones(2, 4))
    with pytest.raises(ValueError, match="table_size"):
        HashCountBonus(4, k=40)


def test_simhash_code_equals_signs_of_the_projection_by_hand():
    h = HashCountBonus(3, k=10, seed=1)
    x = torch.randn(64, 3, generator=torch.Generator().manual_seed(2))
    A = h.projection
    signs = torch.sign(x @ A.T)  # no exact zeros for Gaussian data
    assert torch.equal(h.bits(x), signs)
    by_hand = torch.tensor([sum(2**i for i in range(10) if signs[n, i] > 0) for n in range(64)])
    assert torch.equal(h.code(x), by_hand)
    # -x flips every sign: the complementary code
    assert torch.equal(h.code(-x), (2**10 - 1) - by_hand)


def test_simhash_identical_observations_share_a_bucket_and_counts_match():
    h = HashCountBonus(4, k=12, beta=0.5)
    gen = torch.Generator().manual_seed(3)
    points = torch.randn(5, 4, generator=gen)
    visits = torch.tensor([0, 0, 0, 1, 2, 2, 4, 0, 3, 3, 3, 3])
    for i in visits:
        h.update(points[i].unsqueeze(0).clone())
    codes = h.code(points)
    per_code = Counter(codes[visits].tolist())
    assert h.counts.sum() == len(visits)
    assert all(int(h.counts[c]) == n for c, n in per_code.items())
    expected = torch.tensor([0.5 / math.sqrt(per_code[int(c)]) for c in codes])
    assert torch.allclose(h.bonus(points), expected)


def test_simhash_bits_differ_with_probability_angle_over_pi():
    """Charikar (2002): P[sgn(a.x) != sgn(a.y)] = angle(x, y) / pi for a ~ N(0, I)."""
    gen = torch.Generator().manual_seed(4)
    A = torch.randn(20_000, 6, generator=gen)
    x = torch.randn(6, generator=gen)
    for scale in (0.05, 0.5, 3.0):
        y = x + scale * torch.randn(6, generator=gen)
        angle = torch.arccos(torch.nn.functional.cosine_similarity(x, y, dim=0).clamp(-1, 1))
        differ = (simhash_bits(x, A) != simhash_bits(y, A)).double().mean()
        assert float(differ) == pytest.approx(float(angle) / math.pi, abs=0.015)


def test_simhash_nearby_points_usually_share_a_bucket_far_ones_do_not():
    h = HashCountBonus(8, k=16, seed=5)
    gen = torch.Generator().manual_seed(6)
    x = torch.randn(200, 8, generator=gen)
    near = x + 1e-3 * torch.randn(200, 8, generator=gen)
    far = torch.randn(200, 8, generator=gen)
    assert (h.code(x) == h.code(near)).float().mean() > 0.9
    assert (h.code(x) == h.code(far)).float().mean() < 0.05


def test_hashed_buckets_with_table_size():
    h = HashCountBonus(5, k=64, table_size=1000, seed=0)
    x = torch.randn(30, 5, generator=torch.Generator().manual_seed(7))
    codes = h.code(x)
    assert bool(((codes >= 0) & (codes < 1000)).all())
    ref = ((h.bits(x) > 0).long() * h.weights).sum(-1) % 1000
    assert torch.equal(codes, ref)
    h.update(x)
    assert torch.equal(h.counts, torch.bincount(codes, minlength=1000))


def _mlp(seed):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(4, 32), torch.nn.ReLU(), torch.nn.Linear(32, 16))


def test_rnd_bonus_falls_on_visited_states_relative_to_unvisited():
    rnd = RNDBonus(_mlp(0), _mlp(1), lr=3e-3, steps=200, update_fraction=1.0)
    gen = torch.Generator().manual_seed(8)
    visited = torch.randn(64, 4, generator=gen) * 0.5 + 2.0
    unvisited = torch.randn(64, 4, generator=gen) * 0.5 - 2.0
    before = rnd.bonus(visited).mean() / rnd.bonus(unvisited).mean()
    rnd.update(visited)
    after = rnd.bonus(visited).mean() / rnd.bonus(unvisited).mean()
    assert after < 0.2 * before
    # the bonus is the per-sample term of TorchRL's RNDLoss
    x = visited[:5]
    assert torch.allclose(rnd.bonus(x), (rnd.predictor_network(x) - rnd.target_network(x)).pow(2).mean(-1))
    assert not any(p.requires_grad for p in rnd.target_network.parameters())


def test_shared_counts_survive_cloudpickle_and_plain_counts_do_not():
    shared, plain = CountBonus(4).share_memory(), CountBonus(4)
    for dumps, loads in ((cloudpickle.dumps, cloudpickle.loads), (pickle.dumps, pickle.loads)):
        shared_copy, plain_copy = loads(dumps(shared)), loads(dumps(plain))
        shared_copy.update(torch.tensor([1, 1, 2]))
        plain_copy.update(torch.tensor([1, 1, 2]))
    assert shared.counts.tolist() == [0, 4, 2, 0]
    assert plain.counts.tolist() == [0, 0, 0, 0]


def _hammer(payload: bytes, n: int) -> None:
    bonus = cloudpickle.loads(payload)
    for _ in range(n):
        bonus.update(torch.tensor([0, 1]))


def test_shared_counts_lose_no_visit_under_concurrent_processes():
    bonus = CountBonus(2).share_memory()
    payload = cloudpickle.dumps(bonus)
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_hammer, args=(payload, 3000)) for _ in range(2)]
    for p in procs:
        p.start()
    _hammer(payload, 3000)
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert bonus.counts.tolist() == [9000, 9000]
