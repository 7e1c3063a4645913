"""The parts every training recipe shares: seeding, the run folder (``--resume`` / ``--overwrite``), checkpoints,
CSV logs cut back to a checkpoint, the per-run ``metrics.csv``, demonstration folders, and the learning-curve PNG.
Collectors are built by :func:`rlblocks.collectors.build.make_collector`. Library parts only; no trainer class."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import random
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "seed_everything", "save_checkpoint", "load_checkpoint", "plot_learning_curve", "RUN_MARKER", "RunDir",
    "run_config", "recipe_name", "default_out_dir", "demo_folder", "check_demos", "find_dataset", "ensure_dataset",
    "make_adam", "MetricsCSV", "LOGGERS", "make_logger", "RunLog",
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


def _rng_state() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def _set_rng_state(state: Mapping) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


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


class MetricsCSV:
    """One CSV file of a run's metrics with a header: ``step`` (default ``frames``) then each metric, a row per
    :meth:`log` call.

    A metric first seen in a later row adds a column (the file is rewritten, through a temporary file renamed into
    place; earlier rows get an empty cell there, as does a row without a metric). An existing file (``--resume``,
    after :meth:`RunDir.truncate_csv`) is continued with its columns. Put it in a log folder of the run so that
    ``csv_rows`` / ``truncate_csv`` cut it back with the other logs."""

    def __init__(self, path: str | Path, step: str = "frames") -> None:
        self.path = Path(path)
        self.columns: list[str] = [step]
        if self.path.is_file() and self.path.stat().st_size:
            with self.path.open(newline="") as f:
                self.columns = next(csv.reader(f))
            if self.columns[:1] != [step]:
                raise SystemExit(f"{self.path} is not a metrics file of this run (its header {self.columns[:3]} does "
                                 f"not start with {step}): pass another --out-dir")

    def log(self, step: int, metrics: Mapping[str, float]) -> None:
        """Append the row ``step, metrics...``."""
        if self.columns[0] in metrics:
            raise ValueError(f"metrics must not hold {self.columns[0]!r}: it is the first column")
        new = [k for k in metrics if k not in self.columns]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if new or not self.path.is_file():
            rows = []
            if self.path.is_file():
                with self.path.open(newline="") as f:
                    rows = list(csv.reader(f))[1:]
            self.columns += new
            tmp = self.path.with_name(self.path.name + ".tmp")
            with tmp.open("w", newline="") as f:
                writer = csv.writer(f)
                writer.writerow(self.columns)
                writer.writerows(row + [""] * (len(self.columns) - len(row)) for row in rows)
            os.replace(tmp, self.path)
        row = [int(step)] + [_cell(metrics.get(k)) for k in self.columns[1:]]
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerow(row)


#: ``--logger`` values: TorchRL's ``get_logger`` types (the non-CSV ones need their package installed).
LOGGERS = ("csv", "tensorboard", "wandb", "mlflow")


def make_logger(kind: str, out: str | Path, name: str):
    """TorchRL's logger of ``kind`` writing the run ``name`` under ``out`` (``out/name/...`` for csv and
    tensorboard); a missing package is a ``SystemExit`` naming it."""
    from torchrl.record.loggers import get_logger

    if kind not in LOGGERS:
        raise SystemExit(f"--logger must be one of {LOGGERS}; got {kind!r}")
    try:
        return get_logger(kind, logger_name=str(out), experiment_name=name)
    except ImportError as err:
        raise SystemExit(f"--logger {kind} needs its package ({err}): pip install it, or pass --logger csv") from None


class RunLog:
    """A run's metrics, written twice: through TorchRL's logger of ``kind`` (csv: one file per scalar under
    ``out/name/scalars``) and as one :class:`MetricsCSV` table, ``out/name/metrics.csv`` (a header, a row per
    :meth:`log` call, first column ``step``)."""

    def __init__(self, out: str | Path, name: str, *, kind: str = "csv", step: str = "frames") -> None:
        self.logger = make_logger(kind, out, name)
        self.table = MetricsCSV(Path(out) / name / "metrics.csv", step=step)
        self.path = self.table.path

    def log(self, step: int, metrics: Mapping[str, float]) -> None:
        """Log every metric at ``step`` and append their row to ``metrics.csv``."""
        for key, value in metrics.items():
            self.logger.log_scalar(key, value, step=step)
        self.table.log(step, metrics)


def _cell(value) -> str:
    return "" if value is None else repr(float(value))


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
    from rlblocks.imitation.lerobot.format import UNFINISHED_MARKER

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


def ensure_dataset(dataset: str, out: Path, *, episodes: int, noise: float, env_id: str, seed: int,
                   run: RunDir | None = None) -> Path:
    """``dataset`` (or ``out/demos``) if it holds the described demonstrations, else a fresh expert recording there
    (:func:`rlblocks.imitation.demos.record_demos`, only into a missing or empty folder; see :func:`find_dataset`).
    ``run``: the run folder that notes what it recorded (opened before recording)."""
    from rlblocks.imitation.demos import record_demos, robot_type_of

    settings = {"env": env_id, "noise": noise, "seed": seed}
    root, present = find_dataset(dataset, out, episodes=episodes, settings=settings, robot_type=robot_type_of(env_id),
                                 recorded=run.recorded() if run is not None else None,
                                 replacing=run is not None and run.overwrite)
    if run is not None:
        run.open()
    if not present:
        print(f"no LeRobot dataset at {root}: recording {episodes} expert episodes there")
        record_demos(root, env_id=env_id, episodes=episodes, noise=noise, seed=seed + 10_000)
        if run is not None:
            run.note_recording(root, settings)
    return root
