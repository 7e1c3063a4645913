"""Every policy-gradient recipe runs at a tiny budget; checkpoints resume where they stopped."""

import math

import pytest
import torch

from rlblocks.recipes import RECIPES
from rlblocks.recipes.policy_gradient import main

TINY = ["--total-frames", "256", "--frames-per-batch", "128", "--epochs", "1", "--eval-episodes", "1"]
PG_RECIPES = [name for name, (module, _, _) in RECIPES.items() if module.endswith("policy_gradient")]


@pytest.mark.parametrize("name", PG_RECIPES)
def test_recipe_runs_tiny(name, tmp_path):
    defaults = RECIPES[name][2]
    summary = main([*TINY, "--out-dir", str(tmp_path)], prog=name, defaults=defaults)
    assert summary["frames"] == 256
    assert math.isfinite(summary["eval_return"])
    assert (tmp_path / "checkpoint.pt").is_file()


def test_torchrl_ppo_runs_in_the_same_loop(tmp_path):
    summary = main([*TINY, "--loss", "torchrl-ppo", "--out-dir", str(tmp_path)], defaults=RECIPES["ppo-pendulum"][2])
    assert summary["frames"] == 256


def test_resume_continues_from_the_checkpoint(tmp_path):
    args = ["--frames-per-batch", "128", "--epochs", "1", "--eval-episodes", "0", "--out-dir", str(tmp_path)]
    main([*args, "--total-frames", "256"], defaults=RECIPES["ppo-pendulum"][2])
    first = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    summary = main([*args, "--total-frames", "384", "--resume", "true"], defaults=RECIPES["ppo-pendulum"][2])
    second = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert first["frames"] == 256 and summary["frames"] == second["frames"] == 384
    # one more batch of learning moved the weights; the learning curve kept its earlier points
    changed = [not torch.equal(a, b) for a, b in zip(first["modules"]["loss"].values(),
                                                      second["modules"]["loss"].values(), strict=True)]
    assert any(changed)
    assert second["extra"]["curve"][0][: len(first["extra"]["curve"][0])] == first["extra"]["curve"][0]


def test_bad_loss_name_is_rejected(tmp_path):
    with pytest.raises(SystemExit, match="--loss must be one of"):
        main(["--loss", "a2c", "--out-dir", str(tmp_path)])


WORKERS = pytest.param(["--num-envs", "4", "--workers", "2"], marks=[pytest.mark.slow])
LAYOUTS = [["--num-envs", "1", "--policy", "tanh-normal"], WORKERS]


@pytest.mark.parametrize("extra", LAYOUTS)
def test_env_layouts_and_policies_run(extra, tmp_path):
    summary = main([*TINY, *extra, "--out-dir", str(tmp_path)], defaults=RECIPES["ppo-pendulum"][2])
    assert summary["frames"] == 256 and math.isfinite(summary["eval_return"])


def test_frames_per_batch_must_split_over_the_envs(tmp_path):
    with pytest.raises(SystemExit, match="multiple of --num-envs"):
        main([*TINY, "--num-envs", "3", "--out-dir", str(tmp_path)])


@pytest.mark.slow
@pytest.mark.parametrize("loss", ["ppo", "trpo"])
def test_compiled_minibatch_loss_runs(loss, tmp_path):
    summary = main([*TINY, "--loss", loss, "--compile", "true", "--out-dir", str(tmp_path)])
    assert summary["frames"] == 256 and math.isfinite(summary["eval_return"])


def test_orthogonal_init_matches_stable_baselines3_gains():
    from rlblocks.recipes.policy_gradient import make_actor_critic, make_env, orthogonal_init_

    actor, critic = make_actor_critic(make_env("Pendulum-v1"), 64)
    orthogonal_init_(actor, 0.01)
    layers = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)]
    hidden, head = layers[1].weight, layers[-1].weight  # 64 x 64, and 1 x 64
    torch.testing.assert_close(hidden @ hidden.T, 2.0 * torch.eye(64), atol=1e-5, rtol=0)
    torch.testing.assert_close(head.norm(), torch.tensor(0.01), atol=1e-6, rtol=0)
    assert all(torch.count_nonzero(m.bias) == 0 for m in layers)
