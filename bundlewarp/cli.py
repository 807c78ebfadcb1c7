"""The ``bundlewarp`` command.

    bundlewarp run quadrotor --method none --method cbf --method mcbf --trials 100 --seed 0
    bundlewarp train-policy quadrotor --scale quick
    bundlewarp list

Each subcommand is a module of `bundlewarp.commands`; this file only builds the parser, sends
Warp's start-up lines to stderr (stdout carries only results), applies ``--quiet``, turns a bad
argument (``ValueError``) into one line on stderr and exit status 2, a failing file operation
(``OSError``) into one line and exit status 1, and Ctrl-C into one line and exit status 130 (every stage resumes: rerunning the command continues where it stopped).
"""

from __future__ import annotations

import argparse
import sys

from . import __version__
from .commands import subcommands

#: Exit status after Ctrl-C (128 + SIGINT, as a shell reports it).
INTERRUPTED = 130


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: X)`` after an option's help unless the default is ``None`` or a flag's
    ``False`` (the help then says what happens), or the help names its default already."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if default is None or default is False or default == argparse.SUPPRESS or "default" in text \
                or not action.option_strings:
            return text
        return super()._get_help_string(action)


def _parser() -> tuple[argparse.ArgumentParser, dict]:
    p = argparse.ArgumentParser(prog="bundlewarp", description="Learned dynamics and measurement-aware safety "
                                "filters on Warp/Newton scenes (Zheng & Mei, ICML 2025): run experiments, train "
                                "policies, report and render results.",
                                epilog="`bundlewarp COMMAND --help` lists a command's options with units and defaults.")
    p.add_argument("--version", action="version", version=f"bundlewarp {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    handlers = {}
    for module in subcommands():
        sp = sub.add_parser(module.NAME, help=module.HELP.replace("%", "%%"), description=module.HELP,
                            formatter_class=HelpFormatter)
        module.add_arguments(sp)
        handlers[module.NAME] = module.main
    return p, handlers


def main(argv: list[str] | None = None) -> int:
    parser, handlers = _parser()
    args = parser.parse_args(argv)
    from .progress import is_quiet, set_quiet, warp_to_stderr

    quiet_here = getattr(args, "quiet", False) and not is_quiet()
    try:
        warp_to_stderr()
        if quiet_here:
            set_quiet(True)
        return handlers[args.command](args)
    except ValueError as err:
        print(f"bundlewarp: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # the machine, not the input: a full disk, a file taken away, permissions
        print(f"bundlewarp: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\nbundlewarp: interrupted; rerun the same command to resume", file=sys.stderr)
        return INTERRUPTED
    finally:
        if quiet_here:  # a caller's own setting is left as it was
            set_quiet(False)


if __name__ == "__main__":
    sys.exit(main())
