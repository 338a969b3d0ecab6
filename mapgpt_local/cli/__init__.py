"""The command line: each module of this package holds one group of commands,
its arguments and the functions that hand them to the library."""

from __future__ import annotations

import argparse
import sys

from ..errors import MapGPTError
from . import navigator, observations, reading, running

GROUPS = (running, navigator, observations, reading)


def build_parser() -> argparse.ArgumentParser:
    """The parser; each command's parsed arguments carry its function as ``func``."""
    parser = argparse.ArgumentParser(prog="mapgpt-local", description="MapGPT vision-and-language navigation with local models.")
    sub = parser.add_subparsers(dest="command")
    for group in GROUPS:
        for name, func in group.add_commands(sub).items():
            sub.choices[name].set_defaults(func=func)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else argv
    args = parser.parse_args(argv or ["run"])
    if args.command is None:
        args = parser.parse_args(["run", *argv])
    try:
        return args.func(args)
    except MapGPTError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.command == "train":
            print("interrupted: rerun the same command to resume from the last checkpoint", file=sys.stderr)
        else:
            print("interrupted: finished episodes are kept in the run directory; rerun the same command to resume",
                  file=sys.stderr)
        return 130
