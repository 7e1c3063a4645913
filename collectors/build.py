"""Building collectors for every backend: the one place a recipe (or a user) gets its collector.

:func:`make_collector` is TorchRL's ``Collector(backend=...)`` with the settings the recipes need:

* ``"direct"``: one ``Collector`` in this process (``workers`` must be 1); for a plain
  :class:`~rlblocks.collectors.VectorGymEnv` and a :class:`~rlblocks.modules.GaussianSampler` (the on-policy recipes),
  :class:`~rlblocks.collectors.vector_gym_env.VectorGymCollector`: the same batches at ~0.4x the CPU time;
* ``"process"``: a ``MultiSyncCollector`` over ``workers`` processes of this machine, new weights shared through
  ``SharedMemWeightSyncScheme(atomic=True)`` (a worker never sees a half-written mix);
* ``"ray"``: a ``RayCollector`` over ``workers`` Ray actors (``sync=True``), on a local Ray or on the cluster that
  ``ray_init_config`` (or ``RAY_ADDRESS``) names; the workers must be able to import rlblocks (same packages on
  every node, or a ``runtime_env``).

Batches are ``frames_per_batch`` frames on every backend, time on the last dim: ``[*env_batch, T]`` from
``"direct"``, ``[workers, *env_batch, T / workers]`` from ``"process"`` and ``"ray"`` (one batch per worker stacked
on a new leading dim), e.g. ``[8, 128]`` and ``[2, 4, 64]`` for 1024 frames of 8 and 2 x 4 env copies.
"""

from __future__ import annotations

import contextlib
import importlib.util
import random
from collections.abc import Callable, Iterator, Mapping

import numpy as np
import torch

from rlblocks.collectors.vector_gym_env import VectorGymCollector

__all__ = ["BACKENDS", "RAY_INSTALL", "make_collector", "reseed_collector", "check_backend", "keep_rng_state"]

#: The values of ``backend`` (``--backend``).
BACKENDS = ("direct", "process", "ray")
#: What to run when Ray is missing.
RAY_INSTALL = "pip install 'rlblocks[ray]'"
# TorchRL 0.15's RayCollector loops while collected < total_frames, so its "endless" -1 yields nothing.
_ENDLESS = 2**62


def check_backend(backend: str, workers: int = 1) -> str:
    """``backend`` if it is one of :data:`BACKENDS`, can run ``workers`` workers and is installed; else a
    ValueError naming the fix (``--backend ray`` without Ray: :data:`RAY_INSTALL`)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1; got {workers!r}")
    if backend == "direct" and workers > 1:
        raise ValueError(f"backend 'direct' collects in this process with one worker; got workers={workers}: pass "
                         "backend 'process' (processes of this machine) or 'ray' (a Ray cluster)")
    if backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ValueError(f"backend 'ray' needs Ray, which is not installed: {RAY_INSTALL}")
    return backend


@contextlib.contextmanager
def keep_rng_state() -> Iterator[None]:
    """Restore Python's, NumPy's and torch's (CPU) global generator states on exit."""
    state = random.getstate(), np.random.get_state(), torch.get_rng_state()
    try:
        yield
    finally:
        random.setstate(state[0])
        np.random.set_state(state[1])
        torch.set_rng_state(state[2])


def make_collector(
    make_env: Callable[[], object],
    policy: torch.nn.Module | None,
    *,
    frames_per_batch: int,
    total_frames: int,
    backend: str = "direct",
    workers: int = 1,
    device: str | torch.device = "cpu",
    seed: int | None = None,
    ray_init_config: Mapping | None = None,
    remote_configs: Mapping | None = None,
    **collector_kwargs,
):
    """A TorchRL collector of ``frames_per_batch``-frame batches on ``backend`` (module docstring for the shapes).

    Args:
        make_env: builds one env (called once per worker, in the worker; it is pickled for ``process`` / ``ray``).
        policy: the collector's policy (``None``: random actions). For ``ray`` its weights are sent to the workers
            here; after each update call ``collector.update_policy_weights_()``, on every backend.

    Keyword Args:
        frames_per_batch: frames per batch, all workers together (a multiple of ``workers``).
        total_frames: frames in all (``-1``: endless, on every backend).
        backend: one of :data:`BACKENDS`. workers: collector workers (1 for ``direct``).
        device: the collector's device. seed: seed the envs (worker ``i`` after worker ``i - 1``, TorchRL's
            chaining) and reset them, drawing nothing from the global generators.
        ray_init_config: ``ray.init`` arguments (``address``, ``runtime_env``, ...; default TorchRL's with
            ``log_to_driver=False``: a local Ray, or the cluster of ``RAY_ADDRESS``; ignored when Ray is already
            initialised in this process). remote_configs: each Ray actor's resources (default TorchRL's:
            ``num_cpus=1``, 2 GiB, and 0.2 GPU only when ``device`` is CUDA).
        **collector_kwargs: more ``Collector`` arguments (e.g. ``reset_at_each_iter``, ``postproc``).

    Raises:
        ValueError naming the fix: an unknown backend, ``workers < 1``, several workers on ``direct``,
        ``frames_per_batch`` not divisible by ``workers``, ``ray`` without Ray installed.
    """
    check_backend(backend, workers)
    if frames_per_batch % workers:
        raise ValueError(f"frames_per_batch={frames_per_batch} must be divisible by workers={workers}: pass a "
                         f"multiple of {workers}")
    if backend != "ray" and (ray_init_config is not None or remote_configs is not None):
        raise ValueError(f"ray_init_config and remote_configs are for backend 'ray', not {backend!r}")
    from torchrl.collectors import Collector

    common = dict(frames_per_batch=frames_per_batch, total_frames=total_frames, device=device, **collector_kwargs)
    with keep_rng_state():  # building and seeding draws nothing from the global generators (exact --resume)
        if backend == "direct":
            env = make_env()
            if not collector_kwargs and torch.device(device).type == "cpu" and VectorGymCollector.applies(
                env, policy, frames_per_batch=frames_per_batch, total_frames=total_frames
            ):  # Collector's own batches at ~0.4x its CPU time (VectorGymCollector's docstring has the figures)
                collector = VectorGymCollector(env, policy, frames_per_batch=frames_per_batch,
                                               total_frames=total_frames)
            else:
                # the recipes' policies are feed-forward: no InitTracker/primer to register (TorchRL 0.15 warns else)
                collector = Collector(env, policy, **{"auto_register_policy_transforms": False, **common})
        elif backend == "process":
            if isinstance(policy, torch.nn.Module) and "weight_sync_schemes" not in common:
                from torchrl.weight_update import SharedMemWeightSyncScheme

                common["weight_sync_schemes"] = {"policy": SharedMemWeightSyncScheme(atomic=True)}
            collector = Collector(make_env, policy, backend="process", num_collectors=workers, sync=True, **common)
        else:
            if total_frames < 0:
                common["total_frames"] = _ENDLESS
            from torchrl.collectors.distributed.ray import DEFAULT_RAY_INIT_CONFIG, DEFAULT_REMOTE_CLASS_CONFIG

            if ray_init_config is None:  # TorchRL's, without every worker's collector printed into this terminal
                ray_init_config = {**DEFAULT_RAY_INIT_CONFIG, "log_to_driver": False}
            if remote_configs is None and torch.device(device).type != "cuda":
                # TorchRL's asks 0.2 GPU per actor whenever this process sees CUDA: CPU workers need none
                remote_configs = {**DEFAULT_REMOTE_CLASS_CONFIG, "num_gpus": None}
            options = {k: dict(v) for k, v in (("ray_init_config", ray_init_config),
                                                ("remote_configs", remote_configs)) if v is not None}
            collector = Collector(make_env, policy, backend="ray", num_collectors=workers, sync=True,
                                  **options, **common)
            if isinstance(policy, torch.nn.Module):
                collector.update_policy_weights_(policy)  # the workers start from the trainer's weights
        if seed is not None:
            reseed_collector(collector, seed)
    return collector


def reseed_collector(collector, seed: int) -> None:
    """Seed the collector's envs with ``seed`` and reset them (the next batch starts new episodes), drawing nothing
    from the global generators: what :func:`make_collector` with ``seed`` does to a fresh collector."""
    with keep_rng_state():
        collector.set_seed(seed)
        if hasattr(collector, "reset"):
            collector.reset()
        else:  # a RayCollector: reset each remote collector
            collector.map_fn("reset")
