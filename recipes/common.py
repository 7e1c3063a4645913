"""The parts every training recipe shares: seeding, one place that builds the collector, checkpoints with
``--resume``, and the learning-curve PNG. Library parts only; no trainer class."""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

__all__ = ["seed_everything", "make_collector", "save_checkpoint", "load_checkpoint", "plot_learning_curve"]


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


def _rng_state() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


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
    random.setstate(state["rng"]["python"])
    np.random.set_state(state["rng"]["numpy"])
    torch.set_rng_state(state["rng"]["torch"])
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
