"""The ``bundlewarp`` command.

    bundlewarp run quadrotor --method none --method cbf --method mcbf --trials 100 --seed 0
    bundlewarp train-policy quadrotor --scale quick
    bundlewarp list

Each subcommand is a module of `bundlewarp.commands`; this file only builds the parser and turns
a bad argument (``ValueError``) into one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import sys

from . import __version__
from .commands import subcommands


def _parser() -> tuple[argparse.ArgumentParser, dict]:
    p = argparse.ArgumentParser(prog="bundlewarp", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"bundlewarp {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    handlers = {}
    for module in subcommands():
        sp = sub.add_parser(module.NAME, help=module.HELP.replace("%", "%%"), description=module.HELP)
        module.add_arguments(sp)
        handlers[module.NAME] = module.main
    return p, handlers


def main(argv: list[str] | None = None) -> int:
    parser, handlers = _parser()
    args = parser.parse_args(argv)
    try:
        return handlers[args.command](args)
    except ValueError as err:
        print(f"bundlewarp: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
