"""bc-pixels: the rendering env, the LeRobot video round trip (rendered frames -> h264 -> decoded frames), the
refusals, and the recipe at a tiny budget. Needs headless MuJoCo rendering (MUJOCO_GL=egl: the system EGL and Mesa
libraries, which .ci/run installs); where none works the tests skip and say why."""

import csv
import gc
import os

import pytest
import torch
from tensordict import TensorDict

from rlblocks.imitation import load_lerobot, pointmaze_expert
from rlblocks.imitation.demos import record_demos
from rlblocks.imitation.lerobot import LeRobotWriter
from rlblocks.modules.conv_encoder import RandomShift
from rlblocks.recipes import bc_pixels
from rlblocks.recipes._config import FlagError

ENV = "PointMaze_Open-v3"
os.environ.setdefault("MUJOCO_GL", "egl")  # what the recipe sets when the user has not


def _rendering_error() -> str | None:
    try:
        bc_pixels.check_rendering(ENV, 16, 7.0)
    except SystemExit as err:
        return str(err)
    return None


@pytest.fixture(scope="module")
def rendering():
    """Skip (saying why) where no headless MuJoCo rendering works; probed once, when a test first needs it."""
    error = _rendering_error()
    if error is not None:
        pytest.skip(f"no headless MuJoCo rendering here: {error}")


needs_rendering = pytest.mark.usefixtures("rendering")


def _red_centroid(frames):
    """(row, col) centroid of the red goal marker in ``[T, 3, H, W]`` frames (clearly red pixels only)."""
    weight = (frames[:, 0] - torch.maximum(frames[:, 1], frames[:, 2]) - 0.4).clamp(min=0)
    rows, cols = torch.meshgrid(torch.arange(frames.shape[-2]), torch.arange(frames.shape[-1]), indexing="ij")
    total = weight.sum((-2, -1))
    assert (total > 0).all(), "a frame shows no red goal"
    return torch.stack([(weight * rows).sum((-2, -1)) / total, (weight * cols).sum((-2, -1)) / total], -1)


def _env(**kwargs):
    return bc_pixels.make_pixel_env(ENV, **{"image_size": 32, "camera_distance": 7.0, "max_steps": 40, **kwargs})


@needs_rendering
def test_env_hides_the_goal_from_the_state_and_shows_it_in_the_picture():
    env = _env(seed=3)
    td = env.reset()
    assert td["observation"].shape == (4,) and td["pixels"].shape == (3, 32, 32)
    assert td["pixels"].dtype == torch.float32 and 0 <= td["pixels"].min() and td["pixels"].max() <= 1
    goal = td["expert_observation"][4:]
    torch.testing.assert_close(td["expert_observation"][:4], td["observation"])  # the expert's extra: the goal
    assert not torch.isclose(td["observation"][:2], goal, atol=0.3).all()
    # the red goal marker: its pixels move with the goal (a reset elsewhere draws it elsewhere)
    red = (td["pixels"][0] - td["pixels"][1:].max(0).values > 0.4)
    other = env.reset()
    red_other = (other["pixels"][0] - other["pixels"][1:].max(0).values > 0.4)
    assert red.sum() >= 2 and red_other.sum() >= 2 and not torch.equal(red, red_other)
    # another renderer opened and closed in this process leaves this env's frames intact (EGL's eglReleaseThread
    # unbinds the current context: gymnasium alone then renders black frames)
    other_env = _env(seed=4)
    other_env.reset()
    other_env.close()
    assert env.reset()["pixels"].max() > 0.5
    env.close()


@needs_rendering
def test_the_blind_env_meets_the_same_start_goal_pairs():
    seen, blind = _env(seed=5), _env(seed=5, render=False)
    assert "pixels" not in blind.reset().keys()
    seen.set_seed(11), blind.set_seed(11)
    for _ in range(3):
        a, b = seen.reset(), blind.reset()
        torch.testing.assert_close(a["expert_observation"], b["expert_observation"])
    seen.close(), blind.close()


@needs_rendering
def test_video_dataset_decodes_back_to_the_rendered_frames(tmp_path):
    env = _env(seed=7, image_size=64)
    expert = pointmaze_expert(env, observation_key="expert_observation")
    episodes = [env.rollout(40, expert) for _ in range(2)]
    env.close()
    with LeRobotWriter(tmp_path / "d", fps=50, key_map=bc_pixels.RECORD_KEY_MAP, robot_type="point") as writer:
        for ep in episodes:
            writer.add_episode(ep, bc_pixels.TASK)
    bc_pixels.check_video_dataset(tmp_path / "d", 64, "fix")  # an h264 video feature, a 4-dim state
    rb = load_lerobot(tmp_path / "d", key_map=bc_pixels.KEY_MAP, progress=False)
    data = rb[:]
    rendered = torch.cat([ep["pixels"] for ep in episodes])
    assert data["pixels"].shape == rendered.shape == (len(rb), 3, 64, 64)
    assert (data["pixels"] - rendered).abs().mean() < 0.04  # h264 at crf 30 (lerobot's setting): lossy, close
    torch.testing.assert_close(data["observation"], torch.cat([ep["observation"] for ep in episodes]))
    # what the policy needs survives the codec: the goal marker where it was rendered, frame by frame (< 1.5 px),
    # and in another place in the other episode
    goal, goal_rendered = _red_centroid(data["pixels"]), _red_centroid(rendered)
    assert (goal - goal_rendered).abs().max() < 1.5
    assert (goal_rendered[0] - goal_rendered[-1]).abs().max() > 5


def test_a_state_only_dataset_is_refused_before_anything_is_written(tmp_path):
    root = tmp_path / "state_only"
    record_demos(root, env_id=ENV, episodes=1, noise=0.0, frames_per_batch=50)
    out = tmp_path / "run"
    with pytest.raises(SystemExit, match="no 32x32 RGB video feature observation.image"):
        bc_pixels.main(["--dataset", str(root), "--record-episodes", "1", "--image-size", "32",
                        "--out-dir", str(out)])
    assert not out.exists()
    with pytest.raises(FlagError, match="argument --env: .*renders the goal of a PointMaze env"):
        bc_pixels.main(["--env", "FetchReach-v4", "--out-dir", str(out)])
    with pytest.raises(FlagError, match=r"argument --image-size: must be in \[16, 512\], got 8"):
        bc_pixels.main(["--image-size", "8", "--out-dir", str(out)])
    with pytest.raises(FlagError, match="argument --channels: expected comma-separated positive integers"):
        bc_pixels.main(["--channels", "16,x", "--out-dir", str(out)])
    assert not out.exists()


# gymnasium's half-built OffScreenViewer fails in its __del__ (no opengl_context): noise, collected here
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_broken_gl_backend_names_the_install(tmp_path, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")  # the user's choice is kept, and its failure explained
    with pytest.raises(SystemExit, match=r"MUJOCO_GL=no-such-backend .*apt-get install libegl1 libgl1-mesa-dri"):
        bc_pixels.main(["--record-episodes", "1", "--out-dir", str(tmp_path / "run")])
    gc.collect()
    assert not (tmp_path / "run").exists()


@needs_rendering
def test_recipe_tiny_records_trains_evaluates_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--record-episodes", "2", "--image-size", "32", "--steps", "20", "--log-every", "10",
            "--batch-size", "16", "--hidden", "16", "--channels", "4,8", "--eval-episodes", "2", "--max-steps", "30",
            "--prefetch", "0", "--shift", "2", "--out-dir", str(out)]
    summary = bc_pixels.main(args)
    # where the time went: a batch's decoding, and a step of each actor (the pixel one decodes, shifts, convolves)
    assert summary["decode_seconds_per_batch"] > 0 and set(summary["step_seconds"]) == {"pixels", "state"}
    assert summary["step_seconds"]["pixels"] > summary["step_seconds"]["state"] > 0
    info = load_lerobot(out / "demos", key_map=bc_pixels.KEY_MAP, video=False, progress=False).meta.info
    assert info["features"]["observation.image"]["dtype"] == "video"
    assert info["features"]["observation.image"]["info"]["video.codec"] == "h264"
    assert summary["demos"] == 2 and summary["frames"] == info["total_frames"]
    for key in ("expert_success_rate", "pixel_bc_success_rate", "no_image_bc_success_rate"):
        assert summary[key] in (0.0, 0.5, 1.0)  # 2 episodes each
    rows = list(csv.DictReader((out / "bc-pixels" / "metrics.csv").read_text().splitlines()))
    assert [r["step"] for r in rows] == ["10", "20", "10", "20", "20"]  # pixel chunks, state chunks, evaluation
    assert rows[0]["pixels/loss_bc"] and rows[2]["state/loss_bc"] and rows[-1]["pixel_bc/success_rate"]
    assert (out / "bc_pixels.png").stat().st_size > 10_000 and (out / "checkpoint.pt").is_file()
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert "metrics.csv" in last and "bc_pixels.png" in last and "checkpoint.pt" in last
    with pytest.raises(SystemExit, match="--resume true to continue it"):
        bc_pixels.main(args)
    # a finished run resumed with more steps trains only the new ones and keeps the earlier rows
    resumed = bc_pixels.main([*args[:-2], "--steps", "30", "--eval-episodes", "0", "--out-dir", str(out),
                              "--resume", "true"])
    rows = list(csv.DictReader((out / "bc-pixels" / "metrics.csv").read_text().splitlines()))
    assert [r["step"] for r in rows] == ["10", "20", "10", "20", "30", "30"] and resumed["demos"] == 2


def test_cosine_schedule_decays_to_zero_and_constant_keeps_the_rate():
    cfg = bc_pixels.Config(lr=2e-3, steps=400)
    assert [bc_pixels.scheduled_lr(cfg, d) for d in (0, 200, 400, 900)] == pytest.approx([2e-3, 1e-3, 0.0, 0.0])
    assert bc_pixels.scheduled_lr(cfg, 100) == pytest.approx(1e-3 * (1 + 2 ** -0.5))  # cos(pi / 4)
    constant = bc_pixels.Config(lr=2e-3, steps=400, lr_schedule="constant")
    assert bc_pixels.scheduled_lr(constant, 300) == 2e-3
    with pytest.raises(FlagError, match="argument --lr-schedule: must be one of constant, cosine"):
        bc_pixels.main(["--lr-schedule", "step", "--out-dir", "unused"])


def test_shifted_bc_loss_trains_on_shifted_pixels_and_leaves_the_batch_alone():
    from rlblocks.imitation import BCLoss

    torch.manual_seed(0)
    cfg = bc_pixels.Config(image_size=16, channels="4,4", hidden=8)
    actor = bc_pixels.make_pixel_actor(cfg, 2)
    batch = TensorDict({"pixels": torch.rand(6, 3, 16, 16), "observation": torch.randn(6, 4),
                        "action": torch.rand(6, 2) * 2 - 1}, batch_size=[6])
    before = batch["pixels"].clone()
    torch.manual_seed(1)
    shifted = bc_pixels.ShiftedBCLoss(actor, 2)(batch)["loss_bc"]
    torch.testing.assert_close(batch["pixels"], before)  # the sampled batch is not modified in place
    torch.manual_seed(1)  # the same offsets, drawn from the global generator: the loss of BC on shifted images
    reference = BCLoss(actor)(batch.clone().set("pixels", RandomShift(2)(before)))["loss_bc"]
    torch.testing.assert_close(shifted, reference)
    assert not torch.isclose(shifted, BCLoss(actor)(batch)["loss_bc"])
