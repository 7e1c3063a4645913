"""The parts every training recipe shares: seeding, one place that builds the collector, the run folder
(``--resume`` / ``--overwrite``), checkpoints, CSV logs cut back to a checkpoint, demonstration folders, and the
learning-curve PNG. Library parts only; no trainer class."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import random
import shutil
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "seed_everything", "make_collector", "reseed_collector", "keep_rng_state", "save_checkpoint", "load_checkpoint",
    "plot_learning_curve", "RUN_MARKER", "RunDir", "run_config", "recipe_name", "default_out_dir", "demo_folder",
    "check_demos", "find_dataset", "orthogonal_init_", "collection_policy", "make_adam",
]

#: The file that makes a folder an rlblocks run folder: the recipe, the settings that shape the run, what it writes.
RUN_MARKER = "rlblocks-run.json"
#: Fields never compared on --resume (how the run is driven, not what it computes).
_CONTROL_FIELDS = ("resume", "overwrite", "out_dir")


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def make_collector(
    make_env: Callable[[], object],
    policy: torch.nn.Module,
    *,
    frames_per_batch: int,
    total_frames: int,
    workers: int = 1,
    device: str | torch.device = "cpu",
    seed: int | None = None,
    **collector_kwargs,
):
    """The one place a recipe builds its collector: ``torchrl.collectors.Collector`` in this process when
    ``workers <= 1``, ``MultiSyncCollector`` over ``workers`` processes otherwise (each worker's env is built
    by ``make_env``; batches are the same size either way). ``collector_kwargs`` (e.g. ``reset_at_each_iter``)
    go to either. For several machines swap in TorchRL's distributed collectors here."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    with keep_rng_state():  # building and seeding draws nothing from the global generators (exact --resume)
        return _build_collector(make_env, policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
                                workers=workers, device=device, seed=seed, **collector_kwargs)


def _build_collector(make_env, policy, *, frames_per_batch, total_frames, workers, device, seed, **collector_kwargs):
    from torchrl.collectors import Collector, MultiSyncCollector

    common = dict(frames_per_batch=frames_per_batch, total_frames=total_frames, device=device, **collector_kwargs)
    if workers == 1:
        collector = Collector(make_env(), policy, **common)
    else:
        if frames_per_batch % workers:
            raise ValueError(f"frames_per_batch={frames_per_batch} must be divisible by workers={workers}")
        if isinstance(policy, torch.nn.Module) and "weight_sync_schemes" not in common:
            from torchrl.weight_update import SharedMemWeightSyncScheme

            # atomic: a worker sees new weights only at update_policy_weights_(), never a half-written mix
            common["weight_sync_schemes"] = {"policy": SharedMemWeightSyncScheme(atomic=True)}
        collector = MultiSyncCollector([make_env] * workers, policy, **common)
    if seed is not None:
        collector.set_seed(seed)
        collector.reset()  # the env was reset before seeding: start the first batch from a seeded reset
    return collector


def reseed_collector(collector, seed: int) -> None:
    """Seed the collector's envs with ``seed`` and reset them (the next batch starts new episodes), drawing nothing
    from the global generators: what :func:`make_collector` with ``seed`` does to a fresh collector."""
    with keep_rng_state():
        collector.set_seed(seed)
        collector.reset()


def _rng_state() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def _set_rng_state(state: Mapping) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


@contextlib.contextmanager
def keep_rng_state() -> Iterator[None]:
    """Restore Python's, NumPy's and torch's (CPU) global generator states on exit."""
    state = _rng_state()
    try:
        yield
    finally:
        _set_rng_state(state)


def save_checkpoint(
    path: str | Path,
    *,
    modules: Mapping[str, torch.nn.Module],
    optimizers: Mapping[str, torch.optim.Optimizer],
    frames: int,
    extra: Mapping | None = None,
) -> Path:
    """Write weights, optimizer states, the frame counter and the global RNG states to ``path``
    (atomically: a temporary file renamed into place)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "modules": {k: m.state_dict() for k, m in modules.items()},
        "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
        "frames": int(frames),
        "rng": _rng_state(),
        "extra": dict(extra or {}),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(
    path: str | Path,
    *,
    modules: Mapping[str, torch.nn.Module],
    optimizers: Mapping[str, torch.optim.Optimizer],
) -> dict:
    """Restore what :func:`save_checkpoint` wrote, in place; returns ``{"frames": ..., "extra": ...}``.

    Raises FileNotFoundError naming the path, and KeyError naming a module/optimizer the file lacks.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}; run without --resume first")
    state = torch.load(path, weights_only=False)
    for group, targets in (("modules", modules), ("optimizers", optimizers)):
        missing = set(targets) - set(state[group])
        if missing:
            raise KeyError(f"checkpoint {path} has no {group} {sorted(missing)}; it was written by another recipe")
        for key, target in targets.items():
            target.load_state_dict(state[group][key])
    _set_rng_state(state["rng"])
    return {"frames": state["frames"], "extra": state["extra"]}


def plot_learning_curve(
    curves: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | Path,
    *,
    xlabel: str = "frames",
    ylabel: str = "return",
    title: str = "",
) -> Path:
    """Save a PNG with one line per ``label -> (x, y)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, (x, y) in curves.items():
        ax.plot(list(x), list(y), label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if len(curves) > 1:
        ax.legend()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


@torch.no_grad()
def orthogonal_init_(module: torch.nn.Module, head_gain: float) -> None:
    """Orthogonal weights with gain sqrt(2) and zero biases for the hidden layers, ``head_gain`` for the output
    layer (stable-baselines3's ``ortho_init``: 0.01 for the policy head, 1 for the value head)."""
    layers = [m for m in module.modules() if isinstance(m, torch.nn.Linear)]
    for i, layer in enumerate(layers):
        torch.nn.init.orthogonal_(layer.weight, gain=head_gain if i == len(layers) - 1 else math.sqrt(2))
        torch.nn.init.zeros_(layer.bias)


def collection_policy(actor):
    """The collector's policy: the lean :class:`~rlblocks.modules.GaussianSampler` over the actor's own parameters
    for the diagonal Gaussian (same samples' law, half the per-step cost), else the actor itself."""
    from rlblocks.modules import GaussianSampler

    try:
        return GaussianSampler(actor)
    except TypeError:
        return actor


def make_adam(params, *, lr: float, eps: float = 1e-8) -> torch.optim.Optimizer:
    """Adam with the fused kernel (one call for all parameters; the per-parameter loop is a third of a small
    network's update on CPU), falling back to the multi-tensor one where fused is unavailable."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr, eps=eps, foreach=True)


def recipe_name(prog: str) -> str:
    """The recipe's name from its ``prog`` (``"rlblocks run ppo-pendulum"`` -> ``"ppo-pendulum"``)."""
    return prog.split()[-1] if prog.split() else prog


def default_out_dir(prog: str, defaults: Mapping | None) -> dict:
    """``defaults`` with ``out_dir`` set to ``outputs/<recipe name>`` unless they set it: recipes that share a script
    never share a folder."""
    return {"out_dir": f"outputs/{recipe_name(prog)}", **(defaults or {})}


def run_config(cfg) -> dict:
    """The fields of a recipe's ``Config`` that shape the run (all but ``--resume``, ``--overwrite``, ``--out-dir``
    and those marked ``metadata={"shapes_run": False}``), as JSON values."""
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)
            if f.name not in _CONTROL_FIELDS and f.metadata.get("shapes_run", True)}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _write_json(path: Path, data: Mapping) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, path)


class RunDir:
    """A recipe's output folder, checked before anything is written.

    A new or empty folder is taken; a non-empty one must hold :data:`RUN_MARKER` of the same recipe and then needs
    ``--resume true`` (the saved settings must equal this run's; a checkpoint must be there) or ``--overwrite true``
    (which removes only what the recipe wrote there: the ``outputs`` of the old marker and of this run). Any other
    case is a ``SystemExit`` naming the flag to change. Nothing is written until :meth:`open`.

    Args:
        out: the folder. recipe: the recipe's name. cfg: its Config (``resume`` / ``overwrite`` read when present).
        outputs: the files and folders (relative to ``out``) the recipe writes, the checkpoint included.
        checkpoint: the checkpoint's name in ``out`` (None: the recipe has none; ``--resume`` is then refused).
    """

    def __init__(self, out: str | Path, *, recipe: str, cfg, outputs: Sequence[str],
                 checkpoint: str | None = "checkpoint.pt") -> None:
        self.path, self.recipe = Path(out), recipe
        self.config = run_config(cfg)
        self.resume, self.overwrite = bool(getattr(cfg, "resume", False)), bool(getattr(cfg, "overwrite", False))
        self.outputs = [*outputs, *([checkpoint, checkpoint + ".tmp"] if checkpoint else [])]
        self.checkpoint = self.path / checkpoint if checkpoint else None
        self.previous: dict | None = None
        if self.resume and self.overwrite:
            raise SystemExit("--resume true and --overwrite true exclude each other: pass one of them")
        if self.path.exists() and not self.path.is_dir():
            raise SystemExit(f"--out-dir {self.path} is a file: pass a folder (new or empty)")
        empty = not self.path.exists() or not any(self.path.iterdir())
        marker = self.path / RUN_MARKER
        if empty:
            if self.resume:
                raise SystemExit(f"--resume true: {self.path} holds no run to continue; run without --resume")
            return
        if not marker.is_file():
            raise SystemExit(f"--out-dir {self.path} is not empty and is not an rlblocks run folder (no {RUN_MARKER}):"
                             " pass a new or empty --out-dir")
        try:
            self.previous = json.loads(marker.read_text())
            old_recipe = self.previous["recipe"]
        except (ValueError, KeyError, TypeError):
            raise SystemExit(f"{marker} is unreadable: pass another --out-dir") from None
        if old_recipe != recipe:
            raise SystemExit(f"--out-dir {self.path} holds a run of {old_recipe}, not {recipe}: pass another --out-dir")
        if self.resume:
            if self.checkpoint is None:
                raise SystemExit(f"{recipe} has no checkpoints to resume from: pass --overwrite true to run it again")
            if not self.checkpoint.is_file():
                raise SystemExit(f"--resume true: no checkpoint at {self.checkpoint} (the run stopped before its first"
                                 " one): pass --overwrite true to start again")
            saved = self.previous.get("config", {})
            diff = [f"{_flag(k)} {self.config.get(k)!r} (saved run: {saved.get(k)!r})"
                    for k in sorted(set(saved) | set(self.config)) if saved.get(k) != self.config.get(k)]
            if diff:
                raise SystemExit(f"--resume true: {self.path} was run with other settings: " + "; ".join(diff)
                                 + ". Pass the saved values, or another --out-dir")
        elif not self.overwrite:
            raise SystemExit(f"--out-dir {self.path} holds an earlier {recipe} run: pass --resume true to continue it,"
                             " --overwrite true to replace it, or another --out-dir")

    def recorded(self) -> dict:
        """``{resolved dataset path: recording settings}`` of the demonstrations this run folder recorded."""
        return dict((self.previous or {}).get("recorded", {}))

    def open(self) -> RunDir:
        """Create the folder; on ``--overwrite`` remove what the recipe wrote; write the marker (atomically)."""
        self.path.mkdir(parents=True, exist_ok=True)
        root = self.path.resolve()
        marker = {"recipe": self.recipe, "config": self.config, "outputs": sorted(set(self.outputs)),
                  "recorded": self.recorded()}
        if self.previous is not None and not self.resume:  # --overwrite
            for rel in set(self.previous.get("outputs", [])) | set(self.outputs):
                target = (self.path / rel).resolve()
                if target == root or root not in target.parents:
                    continue  # never anything outside the folder, nor the folder itself
                if target.is_dir() and not target.is_symlink():
                    shutil.rmtree(target)
                elif target.exists() or target.is_symlink():
                    target.unlink()
            marker["recorded"] = {p: s for p, s in marker["recorded"].items() if Path(p).exists()}
        _write_json(self.path / RUN_MARKER, marker)
        self.previous = marker
        return self

    def note_recording(self, root: str | Path, settings: Mapping) -> None:
        """Store the settings a demonstration folder was recorded with (in the marker, never in the dataset)."""
        marker = json.loads((self.path / RUN_MARKER).read_text())
        marker.setdefault("recorded", {})[str(Path(root).resolve())] = dict(settings)
        _write_json(self.path / RUN_MARKER, marker)
        self.previous = marker

    def _csv_files(self, logs: Sequence[str]) -> list[Path]:
        return sorted(p for name in logs for p in (self.path / name).rglob("*.csv"))

    def csv_rows(self, logs: Sequence[str]) -> dict[str, int]:
        """Rows of every CSV file under the log folders ``logs`` (for the checkpoint)."""
        return {str(p.relative_to(self.path)): len(p.read_text().splitlines()) for p in self._csv_files(logs)}

    def truncate_csv(self, logs: Sequence[str], rows: Mapping[str, int]) -> None:
        """Cut the CSV logs back to ``rows`` (what :meth:`csv_rows` gave at the checkpoint); a file the checkpoint
        does not know is removed. Each rewrite goes to a temporary file renamed into place."""
        for path in self._csv_files(logs):
            keep = rows.get(str(path.relative_to(self.path)))
            if keep is None:
                path.unlink()
                continue
            lines = path.read_text().splitlines(keepends=True)
            if len(lines) > keep:
                tmp = path.with_name(path.name + ".tmp")
                tmp.write_text("".join(lines[:keep]))
                os.replace(tmp, path)


def demo_folder(root: str | Path, *, fix: str) -> bool:
    """Whether ``root`` holds a finished LeRobot dataset (True) or is free to record into (False: missing or empty).

    Anything else (a non-empty folder without ``meta/info.json``, an interrupted recording, a file) is a
    ``SystemExit`` ending with ``fix`` (what to pass instead)."""
    from rlblocks.imitation.lerobot_format import UNFINISHED_MARKER

    root = Path(root)
    if (root / UNFINISHED_MARKER).exists():
        raise SystemExit(f"{root} holds an interrupted recording ({UNFINISHED_MARKER}): {fix}")
    if (root / "meta" / "info.json").is_file():
        return True
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise SystemExit(f"{root} is not empty and is not a LeRobot dataset (no meta/info.json): {fix}")
    return False


def check_demos(root: str | Path, *, robot_type: str, episodes: int, settings: Mapping, recorded: Mapping | None,
                fix: str) -> None:
    """Stop (``SystemExit`` ending with ``fix``) when the dataset at ``root`` is not what the flags describe: another
    robot, another episode count than ``episodes`` (``--record-episodes``), or, when this run folder recorded it
    (``recorded``: path -> settings), other recording ``settings`` (flag name -> value)."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    robot, count = info.get("robot_type"), int(info.get("total_episodes", -1))
    if robot is not None and robot != robot_type:
        raise SystemExit(f"{root} holds robot_type {robot!r} episodes, not {robot_type!r} ones for this --env: {fix}")
    if count != episodes:
        raise SystemExit(f"{root} holds {count} episodes but --record-episodes asks for {episodes}: pass "
                         f"--record-episodes {count} to train on it, or {fix}")
    saved = (recorded or {}).get(str(root.resolve()))
    if saved:
        diff = [f"{_flag(k)} {settings[k]!r} (recorded with {saved[k]!r})" for k in sorted(settings)
                if k in saved and saved[k] != settings[k]]
        if diff:
            raise SystemExit(f"{root} was recorded with other settings: " + "; ".join(diff) + f": {fix}")


def find_dataset(dataset: str, out: Path, *, episodes: int, settings: dict, robot_type: str,
                 recorded: dict | None = None, replacing: bool = False) -> tuple[Path, bool]:
    """Where the demonstrations are (``dataset``, default ``out/demos``) and whether they are there already (else
    they are to be recorded there). Reads only: a dataset that is not what the flags describe (robot, episode count,
    or, if this run folder recorded it, ``settings`` such as the noise; see :func:`check_demos`), or a non-empty
    folder that is no LeRobot dataset, is a ``SystemExit`` naming the fix. ``replacing``: the default folder is
    about to be removed by ``--overwrite true``."""
    root = Path(dataset) if dataset else out / "demos"
    if dataset:
        fix = "pass another --dataset (a new or empty folder to record into, or a LeRobot dataset)"
    else:
        fix = "pass --overwrite true to record it again, or --dataset DIR"
        if replacing:
            return root, False
    if not demo_folder(root, fix=fix):
        return root, False
    check_demos(root, robot_type=robot_type, episodes=episodes, settings=settings, recorded=recorded, fix=fix)
    return root, True
