"""bc-pixels: behavioural cloning from pixels through a LeRobot video dataset, where only the picture shows the goal.

PointMaze (default the open 5 x 3 arena) with a random start and goal each episode. The policy's state is the ball's
position and velocity (4 dims, ``observation.state``), without the goal; the goal is the red marker in a top-down
render (``observation.image``, ``--image-size`` pixels square). The scripted expert (``pointmaze_expert``, which
reads the goal) is rolled out with rendering on and recorded with ``record`` (``LeRobotWriter``: the frames as an
h264 video feature); ``load_lerobot`` reads the dataset back and decodes the video frames of each sampled batch.
Two actors are fitted by BC (``train_bc``, MSE, Adam with a cosine-decayed learning rate): the pixel actor
``tanh(MLP(concat(ConvEncoder(image), state)))`` (a spatial-softmax CNN, ``rlblocks.modules.conv_encoder``; optional
DrQ random shifts of its training images, ``--shift``) and, as the ablation, the same MLP on the state alone.
The pixel actor is evaluated in the rendering env (from the rendered frames), the expert and the no-image actor in
the same env without rendering; all three on the same ``--eval-episodes`` start/goal pairs.
Rendering is headless MuJoCo: ``MUJOCO_GL=egl`` unless the user set it (needs the system EGL and Mesa libraries,
e.g. ``apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri``).

    rlblocks run bc-pixels --record-episodes 300 --steps 4000 --lr-schedule cosine --eval-episodes 100
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from rlblocks.recipes._config import flag, parse_config, registered_env, valid_device
from rlblocks.recipes.checkpoint import load_checkpoint, save_checkpoint, seed_everything
from rlblocks.recipes.demo_folders import find_dataset
from rlblocks.recipes.figures import save_figure
from rlblocks.recipes.metrics import MetricsCSV
from rlblocks.recipes.run_dir import RunDir, recipe_name

#: LeRobot feature -> TorchRL key, written by the recording and read back for training.
RECORD_KEY_MAP = {"observation.state": "observation", "observation.image": "pixels", "action": "action",
                  "next.reward": ("next", "reward"), "next.success": ("next", "success"),
                  "next.done": ("next", "terminated")}
KEY_MAP = {"observation.state": "observation", "observation.image": "pixels"}
STATE_DIM = 4  # PointMaze's observation: ball position (2) and velocity (2); the goal is not in it
TASK = "roll the ball to the red goal"
#: MuJoCo's offscreen multisamples and shadow-map size for the rendered frames (PointMaze's model: 4 and 2048)
RENDER_QUALITY = (0, 256)


def _pointmaze(env_id: str) -> str:
    env_id = registered_env(env_id)
    if not env_id.startswith("PointMaze"):
        raise ValueError(f"bc-pixels renders the goal of a PointMaze env (e.g. PointMaze_UMaze-v3); got {env_id!r}")
    return env_id


def _layers(text: str) -> str:
    try:
        values = [int(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"expected comma-separated positive integers, e.g. 32,32,32; got {text!r}") from None
    if min(values) < 1:
        raise ValueError(f"expected comma-separated positive integers, e.g. 32,32,32; got {text!r}")
    return text


@dataclass
class Config:
    env: str = flag("PointMaze_Open-v3", "a PointMaze id (random start and goal cells)", check=_pointmaze)
    dataset: str = flag("", "LeRobot folder with an observation.image video (default OUT_DIR/demos, recorded if "
                            "missing)")
    record_episodes: int = flag(300, "expert episodes to record when the dataset is missing", range="[1, inf)")
    noise: float = flag(0.1, "expert action noise (std) when recording", range="[0, inf)")
    image_size: int = flag(64, "rendered image height and width, in pixels", range="[16, 512]")
    camera_distance: float = flag(7.0, "top-down camera distance (7 frames the open maze's 5 x 3 free cells)",
                                  range="(0, inf)")
    steps: int = flag(4000, "gradient steps of each actor", range="[1, inf)", shapes_run=False)
    batch_size: int = flag(64, "frames per gradient step", range="[1, inf)")
    lr: float = flag(1e-3, "Adam learning rate (the start of the schedule)", range="(0, inf)")
    lr_schedule: str = flag("cosine", "constant, or cosine: decayed to 0 over --steps (set per --log-every chunk)",
                            choices=("constant", "cosine"))
    shift: int = flag(0, "random-shift augmentation of the pixel actor's training images (DrQ): the largest shift in "
                         "pixels (0: none)", range="[0, 32]")
    hidden: int = flag(256, "width of the two hidden layers of both actors", range="[1, inf)")
    channels: str = flag("16,32,32", "output channels of the CNN's convolutions (kernels 5, 3, 3, ...; strides 2, "
                                     "2, 1, ...)", check=_layers)
    prefetch: int = flag(2, "video batches decoded ahead in background threads (0: none)", range="[0, inf)",
                         shapes_run=False)
    eval_episodes: int = flag(100, "evaluation episodes per policy (same start/goal pairs)", range="[0, inf)",
                              shapes_run=False)
    max_steps: int = flag(150, "steps per episode (recording and evaluation; the expert needs at most ~100)",
                          range="[1, inf)")
    log_every: int = flag(100, "gradient steps between logged (averaged) losses", range="[1, inf)")
    threads: int = flag(1, "torch intra-op threads (0: torch's default); several threads thrash on a loaded box",
                        range="[0, inf)", shapes_run=False)
    seed: int = flag(0, "random seed", range="[0, inf)")
    device: str = flag("cpu", "torch device of the actors", check=valid_device, shapes_run=False)
    out_dir: str = flag("outputs/bc-pixels", "metrics.csv, checkpoint, PNG, recorded demos")
    checkpoint_every: int = flag(10, "logged chunks (of --log-every steps) between checkpoints", range="[1, inf)")
    resume: bool = flag(False, "continue the run in --out-dir from its checkpoint (same settings)")
    overwrite: bool = flag(False, "replace the run in --out-dir (only the files this recipe writes)")


def top_down_camera(distance: float) -> dict:
    """MuJoCo free-camera settings looking straight down at the maze's centre (x to the right, y up)."""
    import numpy as np

    return {"distance": float(distance), "elevation": -90.0, "azimuth": 90.0, "lookat": np.zeros(3)}


def current_context_render(env):
    """``env`` (a gymnasium MuJoCo env) whose ``render()`` first makes its own GL context current and whose
    ``close()`` frees its MuJoCo render context in that GL context. Gymnasium's offscreen viewer does neither: with
    several renderers in one process, or after another one was closed (EGL's ``eglReleaseThread`` unbinds the
    thread's context), frames come out black, and a closed viewer's ``MjrContext``, freed when it is garbage
    collected, deletes the GL buffers of whichever context is current then (black frames in a live env)."""
    import gymnasium as gym

    class CurrentContextRender(gym.Wrapper):
        def _viewer(self):
            return getattr(self.env.unwrapped.point_env.mujoco_renderer, "viewer", None)

        def render(self):
            viewer = self._viewer()
            if viewer is not None:
                viewer.make_context_current()
            return self.env.render()

        def close(self):
            viewer = self._viewer()
            if viewer is not None and getattr(viewer, "opengl_context", None) is not None:
                viewer.make_context_current()
                viewer.con.free()
            super().close()

    return CurrentContextRender(env)


def make_pixel_env(env_id: str, *, image_size: int, camera_distance: float, max_steps: int, seed: int | None = None,
                   device: str = "cpu", render: bool = True):
    """A PointMaze TorchRL env (episodes end at the goal) writing ``observation`` (position, velocity: float32
    ``[4]``), ``expert_observation`` (``concat(observation, desired_goal)``, what ``pointmaze_expert`` reads),
    ``pixels`` (the top-down render, float32 ``[3, S, S]`` in [0, 1], the layout ``load_lerobot`` decodes video to;
    only with ``render``) and ``("next", "success")``."""
    import gymnasium as gym
    import gymnasium_robotics
    import tensordict  # noqa: F401  (before the first GL context: importing triton after Mesa's EGL crashes)
    from gymnasium.wrappers import AddRenderObservation
    from torchrl.envs import CatTensors, Compose, DoubleToFloat, GymWrapper, ToTensorImage, TransformedEnv

    from rlblocks.envs.goal_env import SuccessReader

    gym.register_envs(gymnasium_robotics)
    kwargs = {"render_mode": "rgb_array", "width": image_size, "height": image_size} if render else {}
    raw = gym.make(env_id, continuing_task=False, max_episode_steps=max_steps, **kwargs)
    if render:
        point = raw.unwrapped.point_env
        point.mujoco_renderer.default_cam_config = top_down_camera(camera_distance)
        # before the first render makes the GL context: no multisampling, a small shadow map (software GL then
        # renders a 64 x 64 frame in ~1.6 ms instead of 7-17 ms; the marker and the ball stay as sharp)
        point.model.vis.quality.offsamples, point.model.vis.quality.shadowsize = RENDER_QUALITY
        raw = AddRenderObservation(current_context_render(raw), render_only=False, render_key="pixels")
    base = GymWrapper(raw, device=device)
    base.set_info_dict_reader(SuccessReader("success"))
    transforms = [CatTensors(["observation", "desired_goal"], "expert_observation", del_keys=False,
                             sort=False), DoubleToFloat()]
    if render:
        transforms.append(ToTensorImage(in_keys=["pixels"]))
    env = TransformedEnv(base, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env


def check_rendering(env_id: str, image_size: int, camera_distance: float) -> None:
    """Render one frame headless, or stop (SystemExit) with what to install."""
    try:
        env = make_pixel_env(env_id, image_size=image_size, camera_distance=camera_distance, max_steps=2, seed=0)
        env.reset()
        env.close()
    except Exception as err:  # mujoco.FatalError, OpenGL / EGL errors: any failure here means no headless GL
        backend = os.environ.get("MUJOCO_GL")
        raise SystemExit(f"bc-pixels: headless rendering failed with MUJOCO_GL={backend} ({type(err).__name__}: "
                         f"{str(err)[:200]}). Install the EGL and Mesa libraries (`apt-get install libegl1 "
                         "libgl1-mesa-dri libegl-mesa0`), or install libosmesa6 and set MUJOCO_GL=osmesa") from err


def record_pixel_demos(root: Path, cfg: Config) -> Path:
    """Roll the (noisy) scripted expert out with rendering on and write the episodes as a LeRobot v3.0 dataset with
    an h264 ``observation.image`` video feature (``record`` -> ``LeRobotWriter``)."""
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import AdditiveGaussianModule

    from rlblocks.imitation import pointmaze_expert
    from rlblocks.imitation.lerobot import record

    torch.manual_seed(cfg.seed + 10_000)
    env = make_pixel_env(cfg.env, image_size=cfg.image_size, camera_distance=cfg.camera_distance,
                         max_steps=cfg.max_steps, seed=cfg.seed + 10_000)
    policy = pointmaze_expert(env, observation_key="expert_observation")
    if cfg.noise > 0:
        policy = TensorDictSequential(policy, AdditiveGaussianModule(env.action_spec, sigma_init=cfg.noise,
                                                                     sigma_end=cfg.noise))
    try:
        return record(env, policy, root, cfg.record_episodes, task=TASK, frames_per_batch=cfg.max_steps,
                      key_map=RECORD_KEY_MAP, robot_type="point")
    finally:
        env.close()


def check_video_dataset(root: Path, image_size: int, fix: str) -> None:
    """Stop (SystemExit ending with ``fix``) unless ``root`` has a ``[S, S, 3]`` ``observation.image`` video and a
    4-dim ``observation.state``."""
    from rlblocks.imitation.lerobot.format import read_info

    features = read_info(root)["features"]
    image, state = features.get("observation.image", {}), features.get("observation.state", {})
    if image.get("dtype") != "video" or list(image.get("shape", [])) != [image_size, image_size, 3]:
        raise SystemExit(f"{root} has no {image_size}x{image_size} RGB video feature observation.image (found "
                         f"{image.get('dtype')} {image.get('shape')}): {fix}")
    if list(state.get("shape", [])) != [STATE_DIM]:
        raise SystemExit(f"{root}: observation.state has shape {state.get('shape')}, not [{STATE_DIM}] (position, "
                         f"velocity; no goal): {fix}")


def make_pixel_actor(cfg: Config, act_dim: int):
    """The pixel actor: ``TensorDictModule(ImageStateMLP(ConvEncoder), ["pixels", "observation"] -> "action")``."""
    from tensordict.nn import TensorDictModule

    from rlblocks.modules.conv_encoder import ConvEncoder, ImageStateMLP

    channels = [int(x) for x in cfg.channels.split(",")]
    kernels = [5] + [3] * (len(channels) - 1)
    strides = [2, 2, *[1] * len(channels)][: len(channels)]
    encoder = ConvEncoder(3, channels=channels, kernel_sizes=kernels, strides=strides,
                          image_size=(cfg.image_size, cfg.image_size))
    net = ImageStateMLP(encoder, STATE_DIM, act_dim, hidden=(cfg.hidden, cfg.hidden))
    return TensorDictModule(net, in_keys=["pixels", "observation"], out_keys=["action"]).to(cfg.device)


class ShiftedBCLoss(torch.nn.Module):
    """``BCLoss(actor)`` on the batch with its ``pixels`` randomly shifted (:class:`RandomShift`, DrQ); the sampled
    batch itself is left as it was."""

    def __init__(self, actor, pad: int):
        super().__init__()
        from rlblocks.imitation import BCLoss
        from rlblocks.modules.conv_encoder import RandomShift

        self.bc, self.shift = BCLoss(actor), RandomShift(pad)

    def forward(self, batch):
        return self.bc(batch.clone(False).set("pixels", self.shift(batch["pixels"])))


def scheduled_lr(cfg: Config, done: int) -> float:
    """The learning rate of the chunk that starts after ``done`` steps: ``lr``, or
    ``lr * (1 + cos(pi * done / steps)) / 2`` for ``lr_schedule="cosine"`` (Loshchilov & Hutter 2017, no restarts)."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(done, cfg.steps) / cfg.steps))


def plot_summary(rates: dict, counts: dict, frames, curves: dict, path: Path, *, title: str) -> Path:
    """Success bars (expert / pixel BC / no-image BC, the 80%-of-expert line), the BC losses, and a few recorded
    frames (decoded from the dataset's video); written to a temporary name and renamed into place."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 4))
    grid = fig.add_gridspec(2, 5, width_ratios=[1.3, 1.3, 0.55, 0.55, 0.02])
    ax = fig.add_subplot(grid[:, 0])
    names = list(rates)
    bars = ax.bar(names, [rates[n] for n in names], color=["grey", "tab:blue", "tab:red"][: len(names)])
    for bar, name in zip(bars, names, strict=True):
        ax.text(bar.get_x() + bar.get_width() / 2, bar.get_height() + 0.02, counts[name], ha="center", fontsize=8)
    if "expert" in rates:
        ax.axhline(0.8 * rates["expert"], color="k", linestyle="--", linewidth=1, label="80% of the expert")
        ax.legend(fontsize=8, loc="upper right")
    ax.set_ylim(0, 1.15)
    ax.set_ylabel("success rate")
    ax.set_title("success (same start/goal pairs)", fontsize=9)
    ax = fig.add_subplot(grid[:, 1])
    for label, (x, y) in curves.items():
        ax.plot(x, y, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("gradient step")
    ax.set_ylabel("BC loss (MSE)")
    ax.set_title("training", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    for k, image in enumerate(frames[:4]):
        ax = fig.add_subplot(grid[k // 2, 2 + k % 2])
        ax.imshow(image.permute(1, 2, 0).clamp(0, 1).numpy())
        ax.set_xticks([]), ax.set_yticks([])
        ax.set_title(f"demo {k}, frame 0 (goal: red)", fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def main(argv=None, prog: str = "bc-pixels", defaults: dict | None = None) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless MuJoCo, unless the user chose a backend
    cfg = parse_config(Config, argv, prog=prog, description=__doc__.splitlines()[0], defaults=defaults)
    out = Path(cfg.out_dir)
    logs = ["bc-pixels"]
    run = RunDir(out, recipe=recipe_name(prog), cfg=cfg,
                 outputs=[*logs, "bc_pixels.png", *([] if cfg.dataset else ["demos"])])
    settings = {"env": cfg.env, "noise": cfg.noise, "seed": cfg.seed, "image_size": cfg.image_size,
                "camera_distance": cfg.camera_distance, "max_steps": cfg.max_steps}
    root, present = find_dataset(cfg.dataset, out, episodes=cfg.record_episodes, settings=settings,
                                 robot_type="point", recorded=run.recorded(), replacing=run.overwrite)
    fix = ("pass another --dataset (a new or empty folder to record into)" if cfg.dataset
           else "pass --overwrite true to record it again, or --dataset DIR")
    if present:
        check_video_dataset(root, cfg.image_size, fix)
    check_rendering(cfg.env, cfg.image_size, cfg.camera_distance)
    run.open()
    if not present:
        print(f"no LeRobot dataset at {root}: recording {cfg.record_episodes} expert episodes with "
              f"{cfg.image_size}x{cfg.image_size} video there")
        record_start = time.perf_counter()
        record_pixel_demos(root, cfg)
        run.note_recording(root, settings)
        record_seconds = time.perf_counter() - record_start
    else:
        record_seconds = 0.0
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)  # after a recording (which seeds on its own): the same run with or without one

    from rlblocks.imitation import bc_actor, load_lerobot, pointmaze_expert, train_bc
    from rlblocks.imitation.dagger import evaluate_policy

    video = load_lerobot(root, key_map=KEY_MAP, device=cfg.device, progress=False, batch_size=cfg.batch_size,
                         prefetch=cfg.prefetch or None)  # the frames of each sampled batch decoded from the mp4
    states = load_lerobot(root, key_map=KEY_MAP, video=False, device=cfg.device, progress=False)
    act_dim = states[:1]["action"].shape[-1]
    n_demos = len(video.meta.episodes)
    print(f"{prog}: {n_demos} demonstrations, {len(video)} frames with {cfg.image_size}x{cfg.image_size} video "
          f"from {root}")
    actors = {"pixels": make_pixel_actor(cfg, act_dim), "state": bc_actor(STATE_DIM, act_dim, cfg.hidden, cfg.device)}
    data = {"pixels": video, "state": states}
    optims = {name: torch.optim.Adam(a.parameters(), lr=cfg.lr) for name, a in actors.items()}
    done = {"pixels": 0, "state": 0}
    curves = {"pixels": ([], []), "state": ([], [])}
    if cfg.resume:
        meta = load_checkpoint(run.checkpoint, modules=actors, optimizers=optims)
        done, curves = meta["extra"]["done"], {k: tuple(v) for k, v in meta["extra"]["curves"].items()}
        run.truncate_csv(logs, meta["extra"]["csv_rows"])
    table = MetricsCSV(out / logs[0] / "metrics.csv", step="step")  # a row per logged chunk, then the evaluation

    def checkpoint() -> None:  # "frames" counts gradient steps of both actors here
        save_checkpoint(run.checkpoint, modules=actors, optimizers=optims, frames=sum(done.values()),
                        extra={"done": done, "curves": curves, "csv_rows": run.csv_rows(logs)})

    # where training time goes: decoding a batch's frames from the mp4 (10 random batches, indexed without the
    # prefetching threads) against a whole step
    decode_start = time.perf_counter()
    for _ in range(10):
        video[torch.randint(len(video), (cfg.batch_size,))]
    decode_seconds = (time.perf_counter() - decode_start) / 10
    step_seconds = {}
    losses = {"pixels": ShiftedBCLoss(actors["pixels"], cfg.shift) if cfg.shift else None, "state": None}
    start = time.perf_counter()
    chunks = 0
    for name in ("pixels", "state"):
        actor_start, actor_from = time.perf_counter(), done[name]
        with tqdm(total=cfg.steps, initial=min(done[name], cfg.steps), desc=f"{prog} [{name}]", unit="step") as bar:
            while done[name] < cfg.steps:  # train_bc in chunks of log_every steps: one logged row per chunk
                chunk = min(cfg.log_every, cfg.steps - done[name])
                for group in optims[name].param_groups:
                    group["lr"] = scheduled_lr(cfg, done[name])
                m = train_bc(actors[name], data[name], steps=chunk, optimizer=optims[name],
                             batch_size=cfg.batch_size, loss_module=losses[name], progress=False)
                done[name] += chunk
                loss = m["loss"].mean().item()
                curves[name][0].append(done[name])
                curves[name][1].append(loss)
                table.log(done[name], {f"{name}/loss_bc": loss})
                bar.set_postfix(loss=f"{loss:.4f}")
                bar.update(chunk)
                chunks += 1
                if chunks % cfg.checkpoint_every == 0 and done[name] < cfg.steps:
                    checkpoint()
        if done[name] > actor_from:
            step_seconds[name] = (time.perf_counter() - actor_start) / (done[name] - actor_from)
    checkpoint()
    train_seconds = time.perf_counter() - start

    summary = {"demos": n_demos, "frames": len(video), "record_seconds": record_seconds, "train_seconds": train_seconds,
               "decode_seconds_per_batch": decode_seconds, "step_seconds": step_seconds,
               "final_loss_pixels": curves["pixels"][1][-1], "final_loss_state": curves["state"][1][-1]}
    rates, counts = {}, {}
    if cfg.eval_episodes:
        env = make_pixel_env(cfg.env, image_size=cfg.image_size, camera_distance=cfg.camera_distance,
                             max_steps=cfg.max_steps, device=cfg.device)
        # the expert and the no-image actor read no pixels: they run in the same env without rendering, on the same
        # start/goal pairs (rendering draws no random numbers)
        blind = make_pixel_env(cfg.env, image_size=cfg.image_size, camera_distance=cfg.camera_distance,
                               max_steps=cfg.max_steps, device=cfg.device, render=False)
        eval_start = time.perf_counter()
        policies = {"expert": (blind, pointmaze_expert(env, observation_key="expert_observation").to(cfg.device)),
                    "pixel BC": (env, actors["pixels"]), "no-image BC": (blind, actors["state"])}
        for label, (where, policy) in tqdm(policies.items(), desc=f"{prog} [eval]", unit="policy"):
            where.set_seed(cfg.seed + 1)  # every policy meets the same start/goal pairs
            ev = evaluate_policy(where, policy, episodes=cfg.eval_episodes, max_steps=cfg.max_steps)
            wins = int(ev["success"].sum())
            rates[label], counts[label] = wins / cfg.eval_episodes, f"{wins}/{cfg.eval_episodes}"
        env.close()
        blind.close()
        summary["eval_seconds"] = time.perf_counter() - eval_start
        key = {"expert": "expert", "pixel BC": "pixel_bc", "no-image BC": "no_image_bc"}
        summary.update({f"{key[k]}_success_rate": v for k, v in rates.items()})
        table.log(cfg.steps, {f"{key[k]}/success_rate": v for k, v in rates.items()})
    first = video.meta.episodes
    frames = video[[int(ep["dataset_from_index"]) for ep in first[:4]]]["pixels"].cpu()
    png = plot_summary(rates, counts, frames, {f"{n} BC": c for n, c in curves.items()}, out / "bc_pixels.png",
                       title=f"{cfg.env}: BC from {n_demos} demos; the state lacks the goal, the image shows it")
    summary["png"] = str(png)
    result = "; ".join(f"{k} {v:.0%} ({counts[k]})" for k, v in rates.items())
    timing = ", ".join(f"{n} {t * 1e3:.0f} ms/step" for n, t in step_seconds.items())
    recorded = f"recorded {n_demos} demos in {record_seconds:.0f} s; " if record_seconds else ""
    evaluated = f" ({summary['eval_seconds']:.0f} s)" if rates else ""
    print(f"{prog}: {recorded}trained {cfg.steps} steps per actor ({train_seconds:.0f} s: {timing}; decoding a "
          f"batch {decode_seconds * 1e3:.0f} ms)" + (f"; success {result}{evaluated}" if rates else "")
          + f"; saved {table.path}, {png}, {run.checkpoint}")
    return summary


if __name__ == "__main__":
    main()
