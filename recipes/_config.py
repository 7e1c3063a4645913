"""Command-line parsing for recipe ``Config`` dataclasses (cleanrl style: every field is a ``--flag``).

A field declares what it accepts next to its default: ``metadata={"range": "(0, 1]"}`` (an interval, ``inf`` for
no bound), ``{"choices": (...)}`` or ``{"check": fn}`` (``fn(value) -> value``, raising ``ValueError`` with the
reason). A bad value stops the parse with one line, ``prog: error: argument --gamma: must be in (0, 1], got 2``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import sys
from collections.abc import Callable, Sequence
from typing import TypeVar, get_type_hints

C = TypeVar("C")

__all__ = ["FlagError", "flag", "parse_config", "in_range", "describe_range", "valid_device", "registered_env",
           "valid_backend", "check_workers", "BACKEND_HELP", "WORKERS_HELP"]

#: ``--help`` of the ``--backend`` / ``--workers`` flags of the recipes that collect.
BACKEND_HELP = ("where the collector runs: direct (this process), process (--workers processes of this machine) or "
                "ray (--workers Ray actors, local or on the cluster of RAY_ADDRESS; pip install 'rlblocks[ray]')")
WORKERS_HELP = "collector workers (--backend process or ray; 1 for direct)"

_INTERVAL = re.compile(r"^\s*([\[(])\s*(-?inf|[-+0-9.e]+)\s*,\s*(-?inf|[-+0-9.e]+)\s*([\])])\s*$")


class FlagError(SystemExit):
    """A flag's value was refused: exits with status 2 (argparse's); ``str()`` is the one-line message."""

    def __init__(self, message: str):
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line (no 15-line usage), the exception carries it for callers
        line = f"{self.prog}: error: {message} (see --help)"
        print(line, file=sys.stderr)
        raise FlagError(line)


def in_range(value: float, interval: str) -> bool:
    """Whether ``value`` lies in ``interval`` written as ``"(0, 1]"``, ``"[1, inf)"``, ..."""
    match = _INTERVAL.match(interval)
    if match is None:
        raise ValueError(f"bad interval {interval!r}; write it like '(0, 1]' or '[1, inf)'")
    left, lo, hi, right = match.groups()
    lo, hi = float(lo), float(hi)
    if isinstance(value, float) and math.isnan(value):
        return False
    above = value > lo or (left == "[" and value == lo)
    below = value < hi or (right == "]" and value == hi)
    return above and below


def describe_range(interval: str) -> str:
    """``"[1, inf)"`` -> ``">= 1"``, ``"(0, inf)"`` -> ``"> 0"``, else ``"in (0, 1]"``."""
    left, lo, hi, _ = _INTERVAL.match(interval).groups()
    if hi == "inf" and lo != "-inf":
        return (">= " if left == "[" else "> ") + lo
    return f"in {interval}"


def valid_device(text: str) -> str:
    """A torch device string this machine has (``cpu``, ``cuda``, ``cuda:1``, ``mps``); ValueError naming the fix."""
    import torch

    try:
        device = torch.device(text)
    except (RuntimeError, ValueError):
        raise ValueError(f"{text!r} is not a torch device; pass cpu or cuda") from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"{text!r}: no CUDA device is available here; pass --device cpu")
        if device.index is not None and device.index >= count:
            raise ValueError(f"{text!r}: this machine has {count} CUDA device(s) (cuda:0..cuda:{count - 1})")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"{text!r}: MPS is not available here; pass --device cpu")
    elif device.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"{text!r}: the recipes run on cpu, cuda or mps")
    return text


def registered_env(env_id: str) -> str:
    """A Gymnasium id that is registered (gymnasium-robotics' ids included); ValueError with gymnasium's hint."""
    import gymnasium as gym

    if env_id not in gym.registry:
        try:  # registers the Fetch / PointMaze / ... ids on import
            import gymnasium_robotics

            gym.register_envs(gymnasium_robotics)
        except ImportError:
            pass
    try:
        gym.spec(env_id)
    except gym.error.Error as err:
        raise ValueError(f"{env_id!r} is not a registered Gymnasium id ({err})") from None
    return env_id


def valid_backend(text: str) -> str:
    """A collector backend of :data:`rlblocks.collectors.build.BACKENDS` that is installed; ValueError naming the fix
    (``ray`` without Ray: ``pip install 'rlblocks[ray]'``)."""
    from rlblocks.collectors.build import check_backend

    return check_backend(text)


def check_workers(backend: str, workers: int) -> None:
    """Stop (``SystemExit``, one line) when ``--workers`` does not fit ``--backend`` (several on ``direct``)."""
    if backend == "direct" and workers > 1:
        raise SystemExit(f"--workers {workers} with --backend direct (one collector in this process): pass --backend "
                         "process (processes of this machine) or --backend ray, or --workers 1")


def _flag_type(base: Callable, field: dataclasses.Field) -> Callable:
    interval, check, choices = (field.metadata.get(k) for k in ("range", "check", "choices"))

    def convert(text: str):
        value = base(text)
        if interval is not None and not in_range(value, interval):
            raise argparse.ArgumentTypeError(f"must be {describe_range(interval)}, got {text}")
        if choices is not None and value not in choices:
            raise argparse.ArgumentTypeError(f"must be one of {', '.join(map(str, choices))}; got {text!r}")
        if check is not None:
            try:
                value = check(value)
            except ValueError as err:
                raise argparse.ArgumentTypeError(str(err)) from None
        return value

    convert.__name__ = base.__name__  # argparse names the type in "invalid int value: 'x'"
    return convert


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean (true/false), got {text!r}")


def parse_config(
    cls: type[C], argv: Sequence[str] | None, *, prog: str, description: str, defaults: dict | None = None
) -> C:
    """Build an ``argparse`` parser from the dataclass ``cls`` (``field_name`` -> ``--field-name``) and parse.

    Field docs come from ``metadata={"help": ...}``, valid values from ``"range"`` / ``"check"`` (module
    docstring); ``defaults`` (a recipe's own settings, e.g. ``{"loss": "trpo"}``) override the dataclass
    defaults; defaults are shown in ``--help``. A refused value raises :class:`FlagError` (exit status 2).
    """
    defaults = dict(defaults or {})
    unknown = set(defaults) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise TypeError(f"defaults name fields {sorted(unknown)} that {cls.__name__} does not have")
    parser = _Parser(prog=prog, description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    hints = get_type_hints(cls)
    for field in dataclasses.fields(cls):
        typ = hints[field.name]
        kind = _parse_bool if typ is bool else typ
        if getattr(typ, "__origin__", None) is not None or kind not in (int, float, str, _parse_bool):
            kind = str
        if field.name in defaults:
            default = defaults[field.name]
        elif field.default is not dataclasses.MISSING:
            default = field.default
        else:
            default = field.default_factory()
        interval = field.metadata.get("range")
        if interval is not None and not in_range(default, interval):  # a recipe's own default: a programming error
            raise ValueError(f"{cls.__name__}.{field.name} defaults to {default!r}, outside its range {interval}")
        help_text = field.metadata.get("help", " ") + (f"; {describe_range(interval)}" if interval else "")
        parser.add_argument(
            "--" + field.name.replace("_", "-"),
            type=_flag_type(kind, field),
            default=default,
            help=help_text,
            metavar=field.name.upper() if kind is not _parse_bool else "BOOL",
        )
    return cls(**vars(parser.parse_args(argv)))


def flag(default, help: str, *, range: str | None = None, choices: Sequence | None = None,
         check: Callable | None = None, shapes_run: bool = True):
    """A Config field: ``default``, its ``--help`` text, and what it accepts (module docstring). ``shapes_run=False``
    marks a field that may change on ``--resume`` (a budget, the evaluation, the device)."""
    meta = {"help": help, "range": range, "choices": tuple(choices) if choices is not None else None, "check": check,
            "shapes_run": shapes_run}
    return dataclasses.field(default=default, metadata={k: v for k, v in meta.items() if v is not None})
