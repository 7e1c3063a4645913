"""A run's metrics: :class:`RunLog` (TorchRL's logger and one ``metrics.csv``, a header and a row per step),
:class:`MetricsCSV` and the learning-curve PNG."""

from __future__ import annotations

import csv
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from rlblocks.recipes.figures import save_figure

__all__ = ["MetricsCSV", "LOGGERS", "make_logger", "RunLog", "plot_learning_curve"]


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


def _cell(value) -> str:
    return "" if value is None else repr(float(value))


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
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)
