"""Writing a recipe's figure: matplotlib saves it under a temporary name beside the target, which is then renamed
into place, so a run killed mid-write leaves the previous PNG (or none), never a truncated one."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["save_figure"]


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """Save ``fig`` to ``path`` (its folder made if missing) through ``<stem>.tmp<suffix>`` and ``os.replace``, close
    it, and return ``path``. If saving fails the temporary file is removed and the old ``path`` is left as it was."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.tmp{path.suffix}")
    try:
        fig.savefig(tmp, dpi=dpi)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        plt.close(fig)
    os.replace(tmp, path)
    return path
