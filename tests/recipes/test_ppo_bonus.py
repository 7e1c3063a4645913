"""ppo-bonus at a CI budget: with the count bonus PPO reaches the chain's far reward, without it PPO never sees it.

Chain of 20 states, 30-step episodes, 10,000 frames per variant, seed 0. Checked by hand over seeds 0-15 at this
budget: the bonus run first reaches the far reward within 2,000-6,000 frames and its greedy policy earns the
optimal 11.0 in every seed; the plain run never reaches it and its greedy policy earns the distractor's 0.3.
"""

import pytest

from rlblocks.recipes import RECIPES
from rlblocks.recipes.ppo_bonus import main

BUDGET = ["--chain", "20", "--total-frames", "10000", "--frames-per-batch", "1000", "--seed", "0"]


def test_count_bonus_reaches_the_far_reward_and_plain_ppo_does_not(tmp_path):
    results = main([*BUDGET, "--out-dir", str(tmp_path)])
    count, plain = results["count"], results["plain"]
    # the bonus run found the far reward and its greedy policy collects it (19 steps right, then 1 per step)
    assert count["first_far_frame"] is not None
    assert count["greedy_return"] == pytest.approx(11.0)
    # plain PPO never got the far reward in training; its greedy policy sits on the 0.01 distractor
    assert plain["first_far_frame"] is None and max(plain["curve"][1]) == 0.0
    assert plain["greedy_return"] < 1.0
    # the env transform counted every frame (and only those)
    assert count["visits"] == count["frames"] == 10_000
    assert (tmp_path / "ppo_bonus.png").stat().st_size > 10_000
    for variant in ("plain", "count"):
        rows = (tmp_path / variant / "scalars" / "far_reward_fraction.csv").read_text().strip().splitlines()
        assert len(rows) == 10


def test_recipe_is_registered_and_rejects_bad_variants(tmp_path):
    assert RECIPES["ppo-bonus"][0] == "rlblocks.recipes.ppo_bonus"
    with pytest.raises(SystemExit):
        main(["--variants", "plain,rnd", "--out-dir", str(tmp_path)])


@pytest.mark.slow
def test_two_workers_share_the_counts(tmp_path):
    results = main(["--variants", "count", "--backend", "process", "--workers", "2", "--total-frames", "4000",
                    "--out-dir", str(tmp_path)])
    assert results["count"]["visits"] == results["count"]["frames"] == 4000


def test_ray_backend_refuses_the_shared_counts(tmp_path):
    pytest.importorskip("ray")  # without Ray, --backend ray stops earlier, naming pip install 'rlblocks[ray]'
    with pytest.raises(SystemExit, match="--backend ray with the count variant.*pass --backend process"):
        main([*BUDGET, "--backend", "ray", "--workers", "2", "--out-dir", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()
