"""Demonstration folders of the imitation recipes: use the LeRobot dataset ``--dataset`` names (checked against
the flags), or record one into a missing or empty folder; never into anything else."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from rlblocks.recipes.run_dir import RunDir, flag_name

__all__ = ["demo_folder", "check_demos", "find_dataset", "ensure_dataset"]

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
        diff = [f"{flag_name(k)} {settings[k]!r} (recorded with {saved[k]!r})" for k in sorted(settings)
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
