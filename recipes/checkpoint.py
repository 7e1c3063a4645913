"""Seeding and checkpoints: weights, optimizer states, a frame counter and the global RNG states in one file,
written to a temporary name and renamed into place, so a killed run leaves the old checkpoint or the new one."""

from __future__ import annotations

import random
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

__all__ = ["seed_everything", "save_checkpoint", "load_checkpoint"]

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
