"""A recipe's output folder, checked before anything is written: :class:`RunDir` (``--resume`` /
``--overwrite``, the run marker, CSV logs cut back to a checkpoint) and the default ``outputs/<recipe>``."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

__all__ = ["RUN_MARKER", "recipe_name", "default_out_dir", "run_config", "RunDir", "flag_name"]

#: The file that makes a folder an rlblocks run folder: the recipe, the settings that shape the run, what it writes.
RUN_MARKER = "rlblocks-run.json"


#: Fields never compared on --resume (how the run is driven, not what it computes).
_CONTROL_FIELDS = ("resume", "overwrite", "out_dir")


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


def flag_name(name: str) -> str:
    """The command-line flag of a Config field: ``out_dir`` -> ``--out-dir``."""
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
            diff = [f"{flag_name(k)} {self.config.get(k)!r} (saved run: {saved.get(k)!r})"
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
