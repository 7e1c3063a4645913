"""The ``rlblocks`` console entry: ``rlblocks list`` and ``rlblocks run NAME [args]`` (no arguments: the help)."""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import sys
from collections.abc import Sequence

from .recipes import RECIPES

COMMANDS = ("list", "run")


def _list() -> int:
    width = max(len(name) for name in RECIPES)
    for name, (_, description) in sorted(RECIPES.items()):
        print(f"{name:<{width}}  {description}")
    return 0


def did_you_mean(word: str, choices: Sequence[str]) -> str:
    """`` Did you mean 'x'?`` for the closest of ``choices`` (difflib, or one containing ``word``), else ``""``."""
    close = difflib.get_close_matches(word, choices, n=1, cutoff=0.6)
    close = close or [c for c in choices if word and (word in c or c in word)]
    return f" Did you mean {close[0]!r}?" if close else ""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rlblocks", description="Run the rlblocks recipes (RL course components on TorchRL).",
        epilog="First run: rlblocks run ppo-pendulum (PPO on Pendulum-v1, a few minutes on 2 cores).",
    )
    sub = parser.add_subparsers(dest="command", metavar="{list,run}")
    sub.add_parser("list", help="list the recipes with one line each")
    run = sub.add_parser("run", help="run one recipe: rlblocks run NAME [--help | recipe flags]")
    run.add_argument("name", help="recipe name (see `rlblocks list`)")
    return parser


def _main(argv: list[str]) -> int:
    parser = _parser()
    if not argv:
        parser.print_help()
        return 0
    first = argv[0]
    if not first.startswith("-") and first not in COMMANDS:
        if first in RECIPES:
            parser.error(f"unknown command {first!r}: to run that recipe, type rlblocks run {first}")
        parser.error(f"unknown command {first!r}.{did_you_mean(first, COMMANDS)} Commands: {', '.join(COMMANDS)}.")
    # Everything after `run NAME` belongs to the recipe (its own --help included).
    head, rest = (argv[:2], argv[2:]) if first == "run" else (argv, [])
    args = parser.parse_args(head)
    if args.command == "list":
        return _list()
    if args.name not in RECIPES:
        parser.error(f"unknown recipe {args.name!r}.{did_you_mean(args.name, list(RECIPES))} "
                     "`rlblocks list` shows them all.")
    module_name, _ = RECIPES[args.name]
    module = importlib.import_module(module_name)
    result = module.main(rest, prog=f"rlblocks run {args.name}")
    return 0 if result is None or not isinstance(result, int) else result


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        code = _main(argv)
        sys.stdout.flush()
    except BrokenPipeError:  # `rlblocks list | head`: the reader left; no traceback, and none at exit either
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    return code


if __name__ == "__main__":
    raise SystemExit(main())
