"""A picture of a gridworld solution: the value map as a heatmap, the greedy policy as arrows."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from ..planning.tabular_mdp import TabularMDP

__all__ = ["plot_gridworld"]


def plot_gridworld(mdp: TabularMDP, value: Tensor, action: Tensor, path: str | Path, *, title: str = "") -> Path:
    """Save a PNG of ``value [S]`` over the grid of ``gridworld(...)`` with an arrow per greedy ``action [S]``.

    Walls are drawn black, goals marked ``G`` and pits ``X``; terminal cells get no arrow.
    """
    if "cells" not in mdp.meta:
        raise ValueError("plot_gridworld needs an MDP built by rlblocks.envs.gridworld (mdp.meta['cells'])")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    H, W = mdp.meta["grid_shape"]
    cells = mdp.meta["cells"]
    grid = torch.full((H, W), float("nan"))
    grid[cells[:, 0], cells[:, 1]] = value.detach().float().cpu()
    moves = torch.tensor(mdp.meta["actions"], dtype=torch.float32)[action.cpu()]  # [S, 2] (drow, dcol)
    fig, ax = plt.subplots(figsize=(0.45 * W + 2, 0.45 * H + 1))
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="black")
    im = ax.imshow(grid.numpy(), cmap=cmap)
    fig.colorbar(im, ax=ax, label="V*(s)")
    live = torch.ones(len(cells), dtype=torch.bool) if mdp.terminal is None else ~mdp.terminal.cpu()
    ax.quiver(
        cells[live, 1].numpy(), cells[live, 0].numpy(), moves[live, 1].numpy(), -moves[live, 0].numpy(),
        color="white", scale=1.4, scale_units="xy", width=0.004, pivot="middle",
    )
    for r, row in enumerate(mdp.meta["layout"]):
        for c, ch in enumerate(row):
            if ch in "GX":
                ax.text(c, r, ch, ha="center", va="center", color="red" if ch == "X" else "white", weight="bold")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
